//! Teleop's per-frame work allocates nothing once warm: a simulated inconsistent operator
//! watching real Pick-Cube frames, taking over and handing back, its presses logged.

use shm_schema::{Command, EpisodeEnd, MAX_ACT, Reason, Source, Verdict, frame};
use simhost::process::Plant;
use simhost::{EnvConfig, TaskId};
use teleop::operator::{Preset, SimOperator};
use teleop::{OperatorLog, Teleop};

#[path = "../../shm-schema/tests/common/counting.rs"]
mod counting;

#[test]
fn operator_frames_allocate_nothing_once_warm() {
    counting::check();
    let dir = std::env::temp_dir().join(format!("teleop-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut plant = Plant::new(EnvConfig::new(TaskId::PickCube, 4), 1).unwrap();
    plant.reset(EpisodeEnd::None, Reason::None);
    let spec = *plant.env.spec();
    let op = SimOperator::new(Preset::Inconsistent.params(), spec, 9);
    let mut teleop = Teleop::new(TaskId::PickCube, Box::new(op))
        .unwrap()
        .with_log(OperatorLog::create(&dir.join("operator.csv")).unwrap());
    let mut c = Command::zeroed();
    let (mut allocs, mut measured, mut active_steps) = (0u64, 0u32, 0u32);
    for i in 0..1200u32 {
        let before = counting::so_far();
        let msg = *teleop.on_frame(&plant.frame);
        if i >= 100 {
            allocs += counting::so_far() - before;
            measured += 1;
            active_steps += msg.active;
        }
        // A policy that stalls by holding still (the operator's stall cue), the operator's
        // action while it is in control.
        c.id = plant.frame.id;
        c.dim = plant.frame.act_dim;
        c.action = [0.0; MAX_ACT];
        if msg.active != 0 {
            c.action = msg.action;
            c.source = Source::Intervention as u32;
        } else {
            c.source = Source::Policy as u32;
        }
        c.verdict = if plant.frame.has(frame::DONE) {
            Verdict::Reset
        } else {
            Verdict::Apply
        } as u32;
        assert!(plant.apply(&c).unwrap());
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(allocs, 0, "{allocs} allocations in {measured} frames");
    // The operator did take over (and hand back) along the way.
    assert!(
        active_steps > 20 && active_steps < measured,
        "{active_steps} of {measured} frames under the operator"
    );
}
