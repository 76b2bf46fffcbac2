//! `gains bench sim`: the cost of the controller and bookkeeping against physics alone.
//!
//! Both sides start from the very same states: before each control step of an expert run the
//! full integration state is saved; after timing `Env::step` (validation, disturbance, 50 x
//! (OSC + physics), observation, rewards, safety) the saved state is restored and the same 50
//! substeps are timed with `mj_step` alone (torques held), then the controlled state is put
//! back so the run continues as if never interrupted.

use std::time::Instant;

use serde::Serialize;

use crate::env::{Env, EnvConfig};
use crate::sim::{N_SUBSTEPS, SimError};
use crate::task::TaskId;

#[derive(Clone, Debug, Serialize)]
pub struct SimBench {
    pub task: String,
    pub control_steps: u64,
    pub control_steps_per_s: f64,
    pub physics_only_steps_per_s: f64,
    pub ratio: f64,
    pub control_step_us: f64,
    pub physics_only_step_us: f64,
}

pub fn bench_task(task: TaskId, control_steps: u64, seed: u64) -> Result<SimBench, SimError> {
    let mut env = Env::new(EnvConfig::new(task, seed))?;
    let mut action = vec![0.0f32; env.spec().action.dim()];
    let (mut before, mut after) = (Vec::new(), Vec::new());
    let (mut t_control, mut t_physics) = (0.0f64, 0.0f64);
    env.reset();
    for _ in 0..control_steps {
        env.expert_action(&mut action);
        env.sim().save_state(&mut before);
        let t0 = Instant::now();
        let out = env.step(&action).expect("expert actions are valid");
        t_control += t0.elapsed().as_secs_f64();

        env.sim().save_state(&mut after);
        env.sim_mut().load_state(&before);
        let t0 = Instant::now();
        env.sim_mut().physics_only_step(N_SUBSTEPS);
        t_physics += t0.elapsed().as_secs_f64();
        env.sim_mut().load_state(&after);
        env.sim_mut().forward();

        if out.terminated || out.truncated {
            env.reset();
        }
    }
    let n = control_steps as f64;
    Ok(SimBench {
        task: task.name().into(),
        control_steps,
        control_steps_per_s: n / t_control,
        physics_only_steps_per_s: n / t_physics,
        ratio: t_physics / t_control,
        control_step_us: t_control / n * 1e6,
        physics_only_step_us: t_physics / n * 1e6,
    })
}
