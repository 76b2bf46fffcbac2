//! The progress watch end to end: real runs of the five processes brought to a standstill
//! with SIGSTOP (a process that is alive and does nothing), ended by the supervisor with a
//! message naming the stuck role, a non-zero exit and everything written so far kept.
//! Every wait is on a condition, with a generous give-up bound; no assertion is on time.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use shm_schema::config::RunConfig;
use shm_schema::{ActorCounters, Bus, Channel, Heartbeat, LearnerCounters, Role, WatchdogCounters};

mod common;
use common::Cleanup;

/// Give-up bound of every wait (a loaded two-core machine starts five processes slowly).
const LIMIT: Duration = Duration::from_secs(300);

fn gains() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gains"))
}

fn scratch(name: &str) -> Cleanup {
    let dir: PathBuf = std::env::temp_dir().join(format!("gains-pw-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    Cleanup(dir)
}

/// A run of `gains train` that would go on for long, with `config` as its config file.
fn spawn_run(dir: &Path, config: &str, extra: &[&str]) -> Child {
    let cfg = dir.with_extension("toml");
    std::fs::write(&cfg, config).unwrap();
    gains()
        .args(["train", "--steps", "1000000", "--eval-trials", "0"])
        .args(extra)
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn wait_config(dir: &Path, child: &mut Child) -> RunConfig {
    let t0 = Instant::now();
    loop {
        if let Ok(c) = RunConfig::load(&dir.join("config.toml")) {
            return c;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        assert!(t0.elapsed() < LIMIT, "no config.toml");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Reads the run's heartbeats until `pred` holds for the latest ones, or the run ended
/// (returns false then).
fn wait_beats(
    sub: &iceoryx2::port::subscriber::Subscriber<shm_schema::Ipc, Heartbeat, ()>,
    run: u64,
    child: &mut Child,
    what: &str,
    beats: &mut [Option<Heartbeat>; 5],
    mut pred: impl FnMut(&[Option<Heartbeat>; 5]) -> bool,
) -> bool {
    let t0 = Instant::now();
    loop {
        while let Some(h) = sub.receive().unwrap() {
            if let Some(r) = Role::from_u32(h.role).filter(|_| h.run == run) {
                beats[r as usize] = Some(*h);
            }
        }
        if pred(beats) {
            return true;
        }
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        assert!(t0.elapsed() < LIMIT, "gave up waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn counters<C: shm_schema::RoleCounters>(b: &[Option<Heartbeat>; 5]) -> C {
    b[C::ROLE as usize].map_or_else(Default::default, |h| h.counters_of())
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid the run reported in its heartbeat.
    unsafe { libc::kill(pid as i32, sig) };
}

/// Waits for the supervisor's log to say that the watch ended the run (or the run to end).
fn wait_verdict(dir: &Path, child: &mut Child) {
    let log = dir.join("logs/supervisor.log");
    let t0 = Instant::now();
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("progress watch:")
        && child.try_wait().unwrap().is_none()
    {
        assert!(
            t0.elapsed() < LIMIT,
            "the progress watch never ended the run"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn text(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The run failed, said `needles` on stderr, and kept its files; summary.json says why.
fn assert_stuck(dir: &Path, o: &Output, needles: &[&str]) -> serde_json::Value {
    let err = text(o);
    assert!(!o.status.success(), "the run exited 0: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
    assert!(err.contains("everything written so far is kept"), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let why = summary["stopped_because"].as_str().unwrap();
    assert!(why.starts_with("stuck: "), "{summary}");
    for n in needles {
        assert!(why.contains(n), "summary.json lacks {n:?}: {why}");
    }
    for kept in [
        "config.toml",
        "events.csv",
        "logs/supervisor.log",
        "logs/actor.stderr",
    ] {
        assert!(dir.join(kept).is_file(), "{kept} is gone");
    }
    summary
}

#[test]
fn an_e_stop_no_automated_operator_can_reset_ends_the_run_naming_the_watchdog() {
    let dir = scratch("estop");
    // Real time, the rule operator (it never sends a reset). The learner stays idle.
    let mut child = spawn_run(
        &dir,
        "[run]\nepisode_len = 100000\n\n[learner]\nwarmup = 1000000\n",
        &["--mode", "realtime"],
    );
    let rc = wait_config(&dir, &mut child);
    let bus = Bus::<shm_schema::Ipc>::new(&rc.run.prefix, "test-estop").unwrap();
    let sub = bus.subscriber::<Heartbeat>(Channel::Heartbeat).unwrap();
    let mut beats = [None; 5];
    let stepping = wait_beats(&sub, rc.run.run_id, &mut child, "steps", &mut beats, |b| {
        counters::<ActorCounters>(b).steps >= 20
    });
    // (A machine too loaded for real time may latch one on its own before: the same
    // verdict follows, so the assertions below hold either way.)
    if stepping {
        // A short stall of the actor: the watchdog misses its deadlines and latches an
        // e-stop.
        let actor = beats[Role::Actor as usize].unwrap().pid;
        signal(actor, libc::SIGSTOP);
        wait_beats(
            &sub,
            rc.run.run_id,
            &mut child,
            "the e-stop",
            &mut beats,
            |b| counters::<WatchdogCounters>(b).e_stop_latched != 0,
        );
        signal(actor, libc::SIGCONT);
    }
    drop(sub);
    drop(bus);
    let o = child.wait_with_output().unwrap();
    assert_stuck(
        &dir,
        &o,
        &[
            "watchdog is stuck",
            "e-stop is latched",
            "missed_deadline",
            "operator `rule` cannot reset it",
        ],
    );
    // The terminal was told when it latched; the watchdog logged it.
    assert!(
        text(&o).contains("gains: E-STOP latched (missed_deadline"),
        "{}",
        text(&o)
    );
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
    assert!(events.contains("e_stop"), "{events}");
    let _ = std::fs::remove_file(dir.with_extension("toml"));
}

#[test]
fn a_learner_that_stops_ends_the_run_once_the_actor_has_waited_beyond_the_bound() {
    let dir = scratch("learner");
    // Lockstep: the actor waits for the learner's updates (max_update_lag). The learner's
    // bound is short; the stall bound is long, so the learner's silence is not what ends it.
    let mut child = spawn_run(
        &dir,
        "[learner]\nwarmup = 64\ncheckpoint_every = 25\npublish_every = 5\n\
         snapshot_every_steps = 0\n\n[supervisor]\ncurve_trials = 0\nstall_s = 3000\n\
         learner_stall_s = 5\n\n[agent]\nbatch_size = 64\n",
        &[],
    );
    let rc = wait_config(&dir, &mut child);
    let bus = Bus::<shm_schema::Ipc>::new(&rc.run.prefix, "test-learner").unwrap();
    let sub = bus.subscriber::<Heartbeat>(Channel::Heartbeat).unwrap();
    let mut beats = [None; 5];
    let learning = wait_beats(
        &sub,
        rc.run.run_id,
        &mut child,
        "updates",
        &mut beats,
        |b| counters::<LearnerCounters>(b).updates >= 20,
    );
    assert!(
        learning,
        "the run ended before it learned: {:?}",
        child.wait_with_output()
    );
    let learner = beats[Role::Learner as usize].unwrap().pid;
    signal(learner, libc::SIGSTOP);
    // Let it go once the supervisor has decided, so that it stops cleanly.
    wait_verdict(&dir, &mut child);
    signal(learner, libc::SIGCONT);
    drop(sub);
    drop(bus);
    let o = child.wait_with_output().unwrap();
    let summary = assert_stuck(&dir, &o, &["learner is stuck", "for its updates"]);
    // The learner's checkpoint and metrics stay, and so do the steps it got to.
    assert!(dir.join("checkpoints/latest.safetensors").is_file());
    assert!(dir.join("metrics.csv").is_file());
    assert!(summary["env_steps"].as_u64() >= Some(64), "{summary}");
    let _ = std::fs::remove_file(dir.with_extension("toml"));
}
