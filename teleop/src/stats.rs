//! `gains operator-stats`: the paper's Fig. 1 measurement, run on a simulated operator.
//!
//! A fixed set of failure episodes is recorded once (the "videos"): a failing policy follows
//! the expert for a few steps, then gets stuck, drifts off or moves erratically, and the
//! episode goes on to `horizon` steps with safety not enforced, as a video of a failure
//! would. Each video is replayed `repeats` times to the operator with a fresh seed; the
//! step of its first takeover is its mark. Every pair of marks of the same video gives one
//! difference, in frames at 30 fps (control step × 3 at 10 Hz); we report the share of
//! differences > 10 frames, within 20–50 frames and > 100 frames.

use anyhow::{Context, Result};
use hilrm::TaskId;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use shm_schema::{Command, EpisodeEnd, Frame, MAX_ACT, Reason, Source, Verdict, frame};
use simhost::EnvConfig;
use simhost::process::Plant;

use crate::Operator;
use crate::operator::{CONTROL_DT, Cue, SimOperator, SimParams};

/// Frames per second of the paper's videos.
pub const VIDEO_FPS: f64 = 30.0;

#[derive(Clone, Debug)]
pub struct StatsOptions {
    pub task: TaskId,
    pub episodes: u32,
    pub repeats: u32,
    /// Steps per failure video.
    pub horizon: u32,
    pub seed: u64,
}

impl Default for StatsOptions {
    fn default() -> Self {
        Self {
            task: TaskId::PickCube,
            episodes: 100,
            repeats: 5,
            horizon: 200,
            seed: 0,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct OperatorStats {
    pub preset: String,
    pub task: String,
    pub episodes: u32,
    pub repeats: u32,
    /// Pairs of marks of the same video (both replays intervened).
    pub pairs: u64,
    /// Shares of pair differences, as fractions.
    pub gt10: f64,
    pub b20_50: f64,
    pub gt100: f64,
    /// Replays in which the operator never took over.
    pub missed: f64,
    /// Mean over videos of the spread (max − min) of its marks, in frames.
    pub mean_spread_frames: f64,
    /// First cues per kind over all replays: stall, imminent violation, deviation.
    pub cues: [u64; 3],
    pub params: SimParams,
}

/// How the recorded policy fails after following the expert.
#[derive(Clone, Copy, Debug)]
enum Failure {
    Stuck,
    Drift([f32; 3]),
    Erratic,
}

/// The command that applies `action` (rest zero) as the policy's at frame `f`.
fn policy_command(f: &Frame, action: &[f32]) -> Command {
    let mut c = Command::zeroed();
    c.id = f.id;
    c.verdict = Verdict::Apply as u32;
    c.source = Source::Policy as u32;
    c.action[..action.len()].copy_from_slice(action);
    c
}

/// Records `n` failure videos (frames as the teleop process would see them).
pub fn record_failures(task: TaskId, n: u32, horizon: u32, seed: u64) -> Result<Vec<Vec<Frame>>> {
    let mut cfg = EnvConfig::new(task, seed);
    cfg.episode_len = Some(horizon);
    let mut plant = Plant::new(cfg, 0).context("building the task for the failure videos")?;
    let spec = *plant.env.spec();
    let (n_cont, dim) = (spec.action.continuous.len(), spec.action.dim());
    let n_trans = n_cont.min(3);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7669_6465_6f73);
    let mut videos = Vec::with_capacity(n as usize);
    let mut expert = [0.0f32; MAX_ACT];
    while videos.len() < n as usize {
        let onset: u32 = rng.random_range(3..=15);
        let failure = match rng.random_range(0..3) {
            0 => Failure::Stuck,
            1 => {
                let mut d = [0.0f32; 3];
                for v in d.iter_mut().take(n_trans) {
                    *v = rng.random_range(-1.0..1.0);
                }
                let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-3);
                Failure::Drift(d.map(|v| 0.4 * v / norm))
            }
            _ => Failure::Erratic,
        };
        let mut frames = vec![*plant.reset(EpisodeEnd::None, Reason::None)];
        let mut held_discrete = None;
        loop {
            let f = *frames.last().expect("a frame");
            if f.has(frame::DONE) {
                break;
            }
            let mut c = policy_command(&f, &[]);
            plant.env.expert_action(&mut expert[..dim]);
            if f.id.step < onset {
                c.action[..dim].copy_from_slice(&expert[..dim]);
            } else {
                let g = *held_discrete.get_or_insert(expert.get(n_cont).copied());
                match failure {
                    Failure::Stuck => {}
                    Failure::Drift(d) => c.action[..n_trans].copy_from_slice(&d[..n_trans]),
                    Failure::Erratic => {
                        for v in c.action[..n_cont].iter_mut() {
                            *v = rng.random_range(-0.5..0.5);
                        }
                    }
                }
                if let Some(g) = g.filter(|_| dim > n_cont) {
                    c.action[n_cont] = g;
                }
            }
            plant.apply(&c)?;
            frames.push(plant.frame);
        }
        // A video of a failure: drop the few where the task got done anyway.
        if !frames.iter().any(|f| f.has(frame::SUCCESS)) {
            videos.push(frames);
        }
    }
    Ok(videos)
}

/// Replays every video `repeats` times to an operator with `params`.
pub fn measure(
    preset: &str,
    params: SimParams,
    task: TaskId,
    videos: &[Vec<Frame>],
    repeats: u32,
    seed: u64,
) -> Result<OperatorStats> {
    let spec = *task.spec();
    let dim = spec.action.dim();
    let (_sim, expert_task) = simhost::task::build(task)?;
    let frames_per_step = VIDEO_FPS * CONTROL_DT;
    let (mut pairs, mut gt10, mut b20_50, mut gt100, mut missed) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut cues = [0u64; 3];
    let mut spread_sum = 0.0;
    let mut spread_n = 0u32;
    let mut expert = vec![0.0f32; dim];
    for (v, video) in videos.iter().enumerate() {
        let mut marks = Vec::with_capacity(repeats as usize);
        for r in 0..repeats {
            let s = simhost::env::episode_seed(seed, (v as u64) << 8 | u64::from(r));
            let mut op = SimOperator::new(params, spec, s);
            let mut mark = None;
            for f in video {
                let mut f = *f;
                // A video: the policy stays in control whatever the viewer does.
                if !f.has(frame::FIRST) {
                    f.applied_source = Source::Policy as u32;
                }
                expert_task.expert(f.obs(), &mut expert);
                if op.decide(&f, &expert) {
                    mark = Some(f.id.step);
                    break;
                }
            }
            match op.last_cue {
                Some(Cue::Stall) => cues[0] += 1,
                Some(Cue::ImminentViolation) => cues[1] += 1,
                Some(Cue::Deviation) => cues[2] += 1,
                None => {}
            }
            match mark {
                Some(m) => marks.push(f64::from(m) * frames_per_step),
                None => missed += 1,
            }
        }
        for i in 0..marks.len() {
            for j in i + 1..marks.len() {
                let d = (marks[i] - marks[j]).abs();
                pairs += 1;
                gt10 += u64::from(d > 10.0);
                b20_50 += u64::from((20.0..=50.0).contains(&d));
                gt100 += u64::from(d > 100.0);
            }
        }
        if marks.len() >= 2 {
            let max = marks.iter().copied().fold(f64::MIN, f64::max);
            let min = marks.iter().copied().fold(f64::MAX, f64::min);
            spread_sum += max - min;
            spread_n += 1;
        }
    }
    let frac = |k: u64| k as f64 / pairs.max(1) as f64;
    Ok(OperatorStats {
        preset: preset.into(),
        task: task.name().into(),
        episodes: videos.len() as u32,
        repeats,
        pairs,
        gt10: frac(gt10),
        b20_50: frac(b20_50),
        gt100: frac(gt100),
        missed: missed as f64 / (videos.len() as u64 * u64::from(repeats)).max(1) as f64,
        mean_spread_frames: spread_sum / f64::from(spread_n.max(1)),
        cues,
        params,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::Preset;

    #[test]
    fn the_inconsistent_operator_spreads_its_marks_far_more_than_the_ideal_one() {
        let videos = record_failures(TaskId::PickCube, 12, 200, 5).unwrap();
        assert_eq!(videos.len(), 12);
        assert!(
            videos.iter().all(|v| v.len() == 201),
            "every video runs to the horizon"
        );
        let run =
            |p: Preset| measure(p.name(), p.params(), TaskId::PickCube, &videos, 5, 1).unwrap();
        let ideal = run(Preset::Ideal);
        // Without a delay every replay of a video is marked at the same step.
        assert_eq!(ideal.missed, 0.0);
        assert_eq!(ideal.pairs, 12 * 10);
        assert_eq!(ideal.gt10, 0.0);
        let inc = run(Preset::Inconsistent);
        assert!(inc.gt10 > 0.5, "{inc:?}");
        assert!(inc.b20_50 > 0.2, "{inc:?}");
        let con = run(Preset::Consistent);
        assert!(con.gt100 < inc.gt100 || inc.gt100 == 0.0, "{con:?} {inc:?}");
        assert!(con.mean_spread_frames < inc.mean_spread_frames);
    }
}

#[cfg(test)]
mod expert_tests {
    use super::*;
    use crate::operator::Preset;

    /// A person watching the expert itself should see nothing to intervene on.
    #[test]
    fn the_experts_own_episodes_give_no_imminent_violation_cue() {
        for task in [TaskId::PickCube, TaskId::OpenCabinet] {
            let mut plant = Plant::new(EnvConfig::new(task, 3), 0).unwrap();
            let spec = *plant.env.spec();
            let dim = spec.action.dim();
            let mut expert = vec![0.0f32; dim];
            let mut causes = std::collections::BTreeMap::new();
            for _ in 0..10 {
                let mut op = SimOperator::new(Preset::Ideal.params(), spec, 1);
                let mut f = *plant.reset(EpisodeEnd::None, Reason::None);
                loop {
                    plant.env.expert_action(&mut expert);
                    let mut g = f;
                    g.applied_source = Source::Policy as u32;
                    if op.decide(&g, &expert) {
                        *causes.entry(op.cause()).or_insert(0) += 1;
                        op = SimOperator::new(Preset::Ideal.params(), spec, 1);
                    }
                    if f.has(frame::DONE) {
                        break;
                    }
                    plant.apply(&policy_command(&f, &expert)).unwrap();
                    f = plant.frame;
                }
            }
            eprintln!("{task}: {causes:?}");
            assert!(
                !causes.keys().any(|k| k.starts_with("imminent")),
                "{task}: {causes:?}"
            );
        }
    }
}
