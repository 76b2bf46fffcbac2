//! `gains train --in-process --resume`: a run killed (SIGKILL, at no chosen moment) after
//! its first resume points continues from the last one and ends with the same curve, the
//! same training windows and the same stored transitions as an uninterrupted run of the
//! same seed; wall-clock columns aside. A finished run given a larger `--steps` trains on
//! to the same figures as a run of that budget from the start.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use agents::{AgentConfig, Batch, ReplayBuffers};

mod common;
use common::Cleanup;

const ARGS: &[&str] = &[
    "--in-process",
    "--task",
    "pick-cube",
    "--method",
    "gains",
    "--operator",
    "sim-inconsistent",
    "--seed",
    "3",
    "--warmup",
    "200",
    "--eval-every",
    "250",
    "--eval-trials",
    "3",
    "--quiet",
];

/// The run's budget; `train_for` gives another.
const STEPS: &str = "1500";

fn train(out: &Path, extra: &[&str]) -> Command {
    train_for(out, STEPS, extra)
}

fn train_for(out: &Path, steps: &str, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gains"));
    c.arg("train")
        .args(ARGS)
        .args(["--steps", steps])
        .args(extra)
        .arg("--out")
        .arg(out);
    c
}

fn dir(name: &str) -> Cleanup {
    let d = std::env::temp_dir().join(format!("gains-resume-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    Cleanup(d)
}

/// A CSV without its `wall_s` column (the last).
fn without_wall(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| l.rsplit_once(',').map_or(l, |(a, _)| a).to_string())
        .collect()
}

fn records(dir: &Path) -> (Batch, Batch) {
    let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let t: toml::Table = toml::from_str(&text).unwrap();
    let cfg = AgentConfig::from_toml_str(&toml::to_string(t["agent"].as_table().unwrap()).unwrap())
        .unwrap();
    let b = ReplayBuffers::open(&dir.join("buffers"), &cfg).unwrap();
    let all = |r: &agents::buffer::MmapRing| {
        let mut out = Batch::default();
        for i in 0..r.len() {
            r.copy_into(i, &mut out);
        }
        out
    };
    (all(&b.online), all(&b.intervention))
}

/// Runs `cmd` and SIGKILLs it as soon as `ready` holds (polled every 5 ms), wherever it is
/// by then; fails if it ends first or `what` does not come within 600 s.
fn kill_once(mut cmd: Command, what: &str, ready: impl Fn() -> bool) {
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !ready() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before {what}"
        );
        assert!(t0.elapsed() < Duration::from_secs(600), "no {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
}

fn data_rows(path: &Path) -> usize {
    std::fs::read_to_string(path).map_or(0, |t| t.lines().count().saturating_sub(1))
}

#[test]
fn a_killed_in_process_run_resumes_exactly_where_an_uninterrupted_one_would_be() {
    let whole = dir("whole");
    let o = train(&whole, &[]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Killed once two evaluations are written (so a resume point exists), wherever the
    // trainer is by then.
    let cut = dir("cut");
    kill_once(train(&cut, &[]), "a resume point", || {
        cut.join("resume.json").exists() && data_rows(&cut.join("eval.csv")) >= 2
    });
    assert!(
        !cut.join("checkpoints/latest.safetensors").exists(),
        "the run finished before the kill"
    );

    // Without --resume the folder is refused; a resume with other options too, naming them;
    // with the run's own options it continues.
    let refused = train(&cut, &[]).output().unwrap();
    assert!(!refused.status.success());
    let o = train(&cut, &["--resume", "--utd", "3"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("options the run"), "{e}");
    let o = train(&cut, &["--resume"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    for f in ["eval.csv", "metrics.csv"] {
        assert_eq!(
            without_wall(&whole.join(f)),
            without_wall(&cut.join(f)),
            "{f} differs"
        );
    }
    assert_eq!(
        std::fs::read_to_string(whole.join("events.csv"))
            .unwrap()
            .lines()
            .count(),
        std::fs::read_to_string(cut.join("events.csv"))
            .unwrap()
            .lines()
            .count(),
        "events.csv"
    );
    let (a, b) = (records(&whole), records(&cut));
    assert_eq!(a.0.len(), b.0.len(), "online records");
    assert_eq!(a.1.len(), b.1.len(), "intervention records");
    assert_eq!(a.0.obs, b.0.obs, "online observations");
    assert_eq!(a.0.act, b.0.act, "online actions");
    assert_eq!(a.0.reward, b.0.reward, "online rewards");
    assert_eq!(a.0.flags, b.0.flags, "online labels");
    assert_eq!(a.1.obs, b.1.obs, "intervention observations");

    // Finished: a further --resume has nothing to continue.
    let o = train(&cut, &["--resume"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("is finished"), "{e}");

    extended_run_equals_the_whole(&whole);
}

fn assert_same_run(whole: &Path, other: &Path) {
    for f in ["eval.csv", "metrics.csv"] {
        assert_eq!(
            without_wall(&whole.join(f)),
            without_wall(&other.join(f)),
            "{f} differs"
        );
    }
    let (a, b) = (records(whole), records(other));
    assert_eq!(a.0.obs, b.0.obs, "online observations");
    assert_eq!(a.0.act, b.0.act, "online actions");
    assert_eq!(a.1.obs, b.1.obs, "intervention observations");
}

/// A finished run of 1000 steps, trained on with `--resume --steps 1500`, ends as the
/// 1500-step run did; a budget not above the run's own is refused with nothing changed.
fn extended_run_equals_the_whole(whole: &Path) {
    let short = dir("short");
    let o = train_for(&short, "1000", &[]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let final_1000 = std::fs::read(short.join("checkpoints/latest.safetensors")).unwrap();
    for steps in ["1000", "800"] {
        let o = train_for(&short, steps, &["--resume"]).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("is finished"), "{e}");
        assert_eq!(
            std::fs::read(short.join("checkpoints/latest.safetensors")).unwrap(),
            final_1000
        );
    }
    // Killed as soon as it has taken the larger budget (config.toml rewritten, no new resume
    // point yet), then resumed again with it.
    kill_once(
        train_for(&short, "1500", &["--resume"]),
        "the new budget",
        || {
            std::fs::read_to_string(short.join("config.toml"))
                .is_ok_and(|t| t.contains("steps = 1500"))
        },
    );
    let o = train_for(&short, "1500", &["--resume"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_run(whole, &short);
    // The shorter run's final policy is kept beside the longer one's.
    assert_eq!(
        std::fs::read(short.join("checkpoints/final-1000.safetensors")).unwrap(),
        final_1000
    );
    assert!(short.join("checkpoints/latest.safetensors").exists());
}
