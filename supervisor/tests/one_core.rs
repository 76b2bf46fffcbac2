//! Both runtimes run the same role cores: a seed through the five processes (lockstep) and
//! through `train --in-process` (the cores chained in one thread) stores the same
//! transitions (observations, actions, rewards, labels, terminals, which buffer) while the
//! weights stay fixed (no update before the run ends), and IBRL pre-trains in both.

use std::path::Path;
use std::process::Command;

use agents::{Batch, ReplayBuffers};

mod common;
#[path = "common/runs.rs"]
mod runs;
use common::Cleanup;
use runs::{agent_config, records};

fn gains() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gains"))
}

fn dir(name: &str) -> Cleanup {
    let d = std::env::temp_dir().join(format!("gains-onecore-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    Cleanup(d)
}

fn run(args: &[&str], out: &Path) {
    let o = gains()
        .args(["train", "--quiet", "--out"])
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "gains train {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The first `n` records of `a` and `b` are identical, field by field.
fn assert_same_prefix(what: &str, a: &Batch, b: &Batch, n: usize, obs: usize, act: usize) {
    assert!(
        a.len() >= n && b.len() >= n,
        "{what}: {} / {} records",
        a.len(),
        b.len()
    );
    for i in 0..n {
        let row = |v: &[f32], w: usize| v[i * w..(i + 1) * w].to_vec();
        assert_eq!(
            (a.reward[i], a.done[i], a.flags[i], a.gripper[i]),
            (b.reward[i], b.done[i], b.flags[i], b.gripper[i]),
            "{what} record {i}: reward, done, flags, gripper"
        );
        assert_eq!(row(&a.obs, obs), row(&b.obs, obs), "{what} record {i}: obs");
        assert_eq!(
            row(&a.act, act),
            row(&b.act, act),
            "{what} record {i}: action"
        );
        assert_eq!(
            row(&a.next_obs, obs),
            row(&b.next_obs, obs),
            "{what} record {i}: next obs"
        );
    }
}

fn same_transitions_in_both_runtimes(task: &str, operator: &str, seed: &str) {
    let (mp, ip) = (dir(&format!("{task}-mp")), dir(&format!("{task}-ip")));
    // No update before the end: the weights are the seed's initial ones throughout.
    let common = [
        "--task",
        task,
        "--seed",
        seed,
        "--steps",
        "300",
        "--warmup",
        "1000000",
        "--operator",
        operator,
        "--grip-epsilon",
        "0",
        "--eval-trials",
        "1",
    ];
    run(&common, &mp.0);
    let mut in_process = vec!["--in-process", "--eval-every", "300"];
    in_process.extend(common);
    run(&in_process, &ip.0);
    let cfg = agent_config(&mp.0);
    assert_eq!(cfg, agent_config(&ip.0), "both runs build the same agent");
    let a = ReplayBuffers::open(&mp.0.join("buffers"), &cfg).unwrap();
    let b = ReplayBuffers::open(&ip.0.join("buffers"), &cfg).unwrap();
    let (o, n) = (cfg.obs_dim, cfg.act_dim);
    // The processes may run a few steps past the end; the trainer holds the last one back.
    // An intervention starting in those extra steps labels the steps before it (Sirius's
    // pre-intervention window), so the last window's labels may differ too.
    assert_same_prefix(
        "online",
        &records(&a.online),
        &records(&b.online),
        290 - cfg.sirius.pre_intervention_steps,
        o,
        n,
    );
    let (ia, ib) = (records(&a.intervention), records(&b.intervention));
    let k = ia.len().min(ib.len());
    assert!(k > 20, "{task} {operator}: only {k} intervention records");
    assert_same_prefix("intervention", &ia, &ib, k - 2, o, n);
    // Something to compare: the operator intervened and episodes ended.
    let on = records(&b.online);
    assert!(on.done.iter().any(|&d| d != 0.0), "no episode ended");
    assert!(
        on.flags
            .iter()
            .any(|&f| f & agents::flags::PRE_INTERVENTION != 0),
        "no step before an intervention"
    );
}

#[test]
fn pick_cube_with_the_rule_operator_stores_the_same_transitions_in_both_runtimes() {
    same_transitions_in_both_runtimes("pick-cube", "rule", "3");
}

#[test]
fn arrange_boxes_with_the_inconsistent_operator_stores_the_same_transitions_in_both_runtimes() {
    same_transitions_in_both_runtimes("arrange-boxes", "sim-inconsistent", "4");
}

#[test]
fn ibrl_pretrains_its_bc_policy_in_process() {
    let d = dir("ibrl");
    run(
        &[
            "--in-process",
            "--method",
            "ibrl",
            "--steps",
            "400",
            "--warmup",
            "300",
            "--eval-every",
            "400",
            "--eval-trials",
            "1",
            "--agent",
            "batch_size = 32",
            "--agent",
            "ibrl.bc_pretrain_steps = 50",
        ],
        &d.0,
    );
    let cfg = agent_config(&d.0);
    let mut agent = agents::Agent::new(&cfg).unwrap();
    agent
        .load(&d.0.join("checkpoints").join("latest.safetensors"))
        .unwrap();
    let c = agent.counters();
    // 101 steps x utd 2 = 202 learner steps: the first 50 clone the BC policy.
    assert_eq!(c.bc_updates, 50, "{c:?}");
    assert!(c.updates > 100, "{c:?}");
}
