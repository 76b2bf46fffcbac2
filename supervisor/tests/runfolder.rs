//! Run folders that are never clobbered, values refused before anything starts, evaluations
//! that read the checkpoint's own configuration, learners that resume or stop. Real `gains`
//! binaries throughout; the multi-process cases run the five real processes.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use shm_schema::config::RunConfig;
use shm_schema::{Bus, Channel, Heartbeat, LearnerCounters, Role};

mod common;
use common::Cleanup;

fn gains() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gains"))
}

/// A scratch folder path (not created), unique to this test process.
fn scratch(name: &str) -> Cleanup {
    let dir = std::env::temp_dir().join(format!("gains-rf-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&dir);
    Cleanup(dir)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn assert_ok(o: &Output) {
    assert!(o.status.success(), "{}", stderr(o));
}

/// Fails unless the command failed and its stderr names every one of `needles`.
fn assert_fails_saying(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert!(!o.status.success(), "succeeded: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
}

/// A tiny in-process run (30 steps, one evaluation trial) into `out`, with `extra` flags.
fn in_process(out: &Path, extra: &[&str]) -> Output {
    gains()
        .args([
            "train",
            "--in-process",
            "--steps",
            "30",
            "--warmup",
            "20",
            "--eval-every",
            "30",
            "--eval-trials",
            "1",
            "--seed",
            "3",
        ])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// Every file under `dir` (relative path, bytes), sorted: what a refused command must leave
/// exactly as it was.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            let m = std::fs::symlink_metadata(&p).unwrap();
            if m.is_dir() {
                walk(root, &p, out);
            } else if m.file_type().is_symlink() {
                let t = std::fs::read_link(&p).unwrap();
                out.push((
                    p.strip_prefix(root).unwrap().into(),
                    t.into_os_string().into_encoded_bytes(),
                ));
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().into(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    let mut v = vec![];
    walk(dir, dir, &mut v);
    v.sort();
    v
}

/// Holds `<dir>/.lock` as a run would (flock, this process's pid in it) until dropped.
fn hold_lock(dir: &Path) -> File {
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(dir.join(".lock"))
        .unwrap();
    // SAFETY: flock on a descriptor this test owns.
    assert_eq!(
        unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) },
        0
    );
    std::fs::write(dir.join(".lock"), format!("{}\n", std::process::id())).unwrap();
    f
}

#[test]
fn an_existing_run_is_refused_continued_only_where_possible_or_moved_aside() {
    let dir = scratch("clobber");
    assert_ok(&in_process(&dir, &[]));
    let marker = std::fs::read_to_string(dir.join(".gains-run")).unwrap();
    assert!(
        marker.contains("schema = \"gains-run-folder-1\""),
        "{marker}"
    );
    assert!(marker.contains("run_id = "), "{marker}");
    // Someone's notes beside the run: gains never touches them.
    std::fs::write(dir.join("notes.txt"), "my notes").unwrap();
    let before = snapshot(&dir);

    // The same command again: refused with the folder named, nothing changed.
    let o = in_process(&dir, &[]);
    assert_fails_saying(
        &o,
        &[
            &dir.display().to_string(),
            "already holds a run",
            "--resume",
            "--overwrite",
        ],
    );
    // A finished in-process run has nothing to continue, and says so instead of starting over.
    let o = in_process(&dir, &["--resume"]);
    assert_fails_saying(&o, &["--resume", "is finished", "nothing was changed"]);
    let o = gains()
        .args(["train", "--resume", "--overwrite", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert_eq!(
        snapshot(&dir),
        before,
        "a refused command changed the run folder"
    );

    // --overwrite moves what gains wrote into .trash-<time>, byte for byte, and starts over.
    let o = in_process(&dir, &["--overwrite"]);
    assert_ok(&o);
    assert!(stderr(&o).contains(".trash-"), "{}", stderr(&o));
    let trash: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(".trash-")
        })
        .collect();
    assert_eq!(trash.len(), 1, "{trash:?}");
    for (rel, bytes) in &before {
        let name = rel.to_string_lossy();
        if name == "notes.txt" || name.starts_with('.') {
            continue;
        }
        assert_eq!(
            &std::fs::read(trash[0].join(rel)).unwrap(),
            bytes,
            "{name} moved aside changed"
        );
    }
    assert_eq!(
        std::fs::read_to_string(dir.join("notes.txt")).unwrap(),
        "my notes"
    );
    assert!(dir.join("checkpoints/latest.safetensors").is_file());
    assert!(dir.join("metrics.csv").is_file());
}

#[test]
fn a_folder_that_is_not_a_run_folder_is_refused_and_left_untouched() {
    let dir = scratch("foreign");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("thesis.tex"), "\\begin{document}").unwrap();
    let before = snapshot(&dir);
    for flag in [&[][..], &["--overwrite"][..]] {
        let o = in_process(&dir, flag);
        assert_fails_saying(
            &o,
            &[
                &dir.display().to_string(),
                "not a gains run folder",
                "thesis.tex",
            ],
        );
        let o = gains()
            .args(["train", "--steps", "10", "--quiet"])
            .args(flag)
            .arg("--out")
            .arg(&dir)
            .output()
            .unwrap();
        assert_fails_saying(&o, &["not a gains run folder"]);
    }
    assert_eq!(
        snapshot(&dir),
        before,
        "no lock or marker is written into someone's folder"
    );
    // The root directory is nobody's run folder.
    let root_lock = Path::new("/.lock").exists();
    let o = in_process(Path::new("/"), &["--overwrite"]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("--out / is not empty and is not a gains run folder")
            || err.contains("/ belongs to user id"),
        "{err}"
    );
    assert_eq!(Path::new("/.lock").exists(), root_lock);
    // A file, and a link to a folder, are not run folders either.
    let file = scratch("a-file");
    std::fs::write(&file, "x").unwrap();
    assert_fails_saying(&in_process(&file, &[]), &["is not a folder"]);
    let link = scratch("a-link");
    std::os::unix::fs::symlink(&dir, &link).unwrap();
    assert_fails_saying(&in_process(&link, &[]), &["symbolic link"]);
    let _ = std::fs::remove_file(&link);
}

#[test]
fn links_planted_in_a_run_folder_are_never_written_through() {
    let victim = scratch("victim");
    std::fs::write(&victim, "precious").unwrap();
    for planted in [
        "metrics.csv",
        "config.toml",
        "events.csv",
        "checkpoints/latest.safetensors",
        ".lock",
    ] {
        let dir = scratch("planted");
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        std::fs::write(
            dir.join(".gains-run"),
            "schema = \"gains-run-folder-1\"\nrun_id = 1\n",
        )
        .unwrap();
        if planted != "config.toml" {
            std::fs::write(dir.join("config.toml"), "").unwrap();
        }
        std::os::unix::fs::symlink(&*victim, dir.join(planted)).unwrap();
        for flag in ["--overwrite", "--resume"] {
            let o = gains()
                .args(["train", "--steps", "10", "--quiet", flag, "--out"])
                .arg(&dir)
                .output()
                .unwrap();
            assert_fails_saying(&o, &["symbolic link"]);
        }
        assert_fails_saying(
            &in_process(&dir, &["--overwrite"]),
            &["symbolic link", planted],
        );
        assert_eq!(
            std::fs::read_to_string(&victim).unwrap(),
            "precious",
            "{planted}"
        );
    }
}

#[test]
fn a_held_lock_refuses_a_second_run_and_a_stale_one_is_taken_over() {
    let dir = scratch("lock");
    std::fs::create_dir_all(&dir).unwrap();
    {
        let _held = hold_lock(&dir);
        let o = in_process(&dir, &[]);
        assert_fails_saying(
            &o,
            &[
                "is in use",
                &format!("process {}", std::process::id()),
                "two runs cannot share",
            ],
        );
        // Reading a run folder needs no lock: gains eval of a live run works (here: none yet).
        let o = gains()
            .args(["eval", "--trials", "1", "--run"])
            .arg(&dir)
            .output()
            .unwrap();
        assert!(!stderr(&o).contains("in use"), "{}", stderr(&o));
    }
    // A lock file left by a process that is gone (its flock went with it).
    let mut dead = Command::new("true").spawn().unwrap();
    let dead_pid = dead.id();
    dead.wait().unwrap();
    std::fs::write(dir.join(".lock"), format!("{dead_pid}\n")).unwrap();
    let o = in_process(&dir, &[]);
    assert_ok(&o);
    let err = stderr(&o);
    assert!(
        err.contains(&format!("process {dead_pid}")) && err.contains("stale lock"),
        "{err}"
    );
    // gains eval reads the run while another process holds its lock.
    let _held = hold_lock(&dir);
    let o = gains()
        .args(["eval", "--trials", "1", "--json", "--run"])
        .arg(&dir)
        .output()
        .unwrap();
    assert_ok(&o);
}

#[test]
fn evaluation_refuses_a_config_toml_that_disagrees_with_the_checkpoint() {
    let a = scratch("eval-a");
    let b = scratch("eval-b");
    assert_ok(&in_process(&a, &[]));
    assert_ok(&in_process(&b, &["--agent", "hidden = 64"]));
    let eval = |run: &Path| {
        gains()
            .args(["eval", "--trials", "1", "--json", "--run"])
            .arg(run)
            .output()
            .unwrap()
    };
    assert_ok(&eval(&a));
    let own = std::fs::read(a.join("config.toml")).unwrap();
    std::fs::copy(b.join("config.toml"), a.join("config.toml")).unwrap();
    let o = eval(&a);
    assert_fails_saying(
        &o,
        &[
            "config.toml disagrees with the checkpoint",
            "hidden (checkpoint 256, config.toml 64)",
        ],
    );
    // The curve refuses it too (every snapshot is judged by its own configuration).
    std::fs::write(a.join("config.toml"), &own).unwrap();
    assert_ok(&eval(&a));
    // A config.toml that leaves keys out: the checkpoint's values are used.
    let text = String::from_utf8(own).unwrap();
    let trimmed: String = text
        .lines()
        .filter(|l| !l.starts_with("hidden ="))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_ne!(trimmed, text);
    std::fs::write(a.join("config.toml"), trimmed).unwrap();
    assert_ok(&eval(&a));
}

#[test]
fn values_no_run_can_use_are_refused_before_anything_starts() {
    let dir = scratch("values");
    let out = dir.join("run");
    for (agent, needles) in [
        ("gamma = 1.5", &["gamma = 1.5", "(0, 1]"][..]),
        ("gamma = 0.0", &["gamma = 0", "(0, 1]"][..]),
        (
            "learning_rate = nan",
            &["learning_rate = NaN", "finite and > 0"][..],
        ),
        ("learning_rate = -0.1", &["learning_rate = -0.1", "> 0"][..]),
        (
            "obs_dim = 20",
            &["obs_dim = 20", "pick-cube's observation has 29 values"][..],
        ),
        ("act_dim = 9", &["act_dim = 9", "1..=6"][..]),
        ("hidden = 100000000", &["hidden = 100000000", "memory"][..]),
        (
            "online_capacity = 1000000000000000",
            &["online_capacity = 1000000000000000", "on disk"][..],
        ),
    ] {
        for in_process in [false, true] {
            let mut cmd = gains();
            cmd.args([
                "train", "--steps", "10", "--quiet", "--agent", agent, "--out",
            ])
            .arg(&out);
            if in_process {
                cmd.arg("--in-process");
            }
            assert_fails_saying(&cmd.output().unwrap(), needles);
            assert!(!out.exists(), "{agent}: the run folder was created");
        }
    }
    // The multi-process runtime's weights channel has a size; the in-process trainer has not.
    let o = gains()
        .args([
            "train",
            "--steps",
            "10",
            "--agent",
            "hidden = 1024",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert_fails_saying(&o, &["hidden = 1024", "weights channel", "--in-process"]);
    assert!(!out.exists());
    let o = gains()
        .args(["train", "--steps", "0", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_fails_saying(&o, &["[run] steps = 0"]);
    let o = gains()
        .args(["train", "--in-process", "--steps", "0", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_fails_saying(&o, &["--steps 0", "at least 1"]);
    assert!(!out.exists());
    let o = gains()
        .args(["expert", "--episodes", "0"])
        .output()
        .unwrap();
    assert_fails_saying(&o, &["--episodes 0", "at least 1"]);
    let o = gains()
        .args(["eval", "--trials", "0", "--run"])
        .arg(&out)
        .output()
        .unwrap();
    assert_fails_saying(&o, &["--trials 0", "at least 1"]);
}

// ---- The five processes ------------------------------------------------------------------

/// A config file beside `dir` for short runs: early updates and checkpoints, no evaluation.
fn write_config(dir: &Path) -> PathBuf {
    let p = dir.with_extension("toml");
    std::fs::write(
        &p,
        "[learner]\nwarmup = 64\ncheckpoint_every = 25\npublish_every = 5\n\
         snapshot_every_steps = 100\n\n[supervisor]\ncurve_trials = 0\neval_trials = 0\n\n\
         [agent]\nbatch_size = 64\n",
    )
    .unwrap();
    p
}

fn train(dir: &Path, cfg: Option<&Path>, extra: &[&str]) -> Command {
    let mut c = gains();
    c.args(["train", "--quiet", "--json"]).args(extra);
    if let Some(cfg) = cfg {
        c.arg("--config").arg(cfg);
    }
    c.arg("--out").arg(dir);
    c
}

fn last_json_line(stdout: &[u8]) -> serde_json::Value {
    let text = String::from_utf8_lossy(stdout);
    let line = text.lines().last().expect("some output");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("last line is not JSON ({e}): {line}"))
}

/// `updates` of every metrics.csv row, in file order.
fn metrics_updates(dir: &Path) -> Vec<u64> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect()
}

/// The environment steps a checkpoint records (its safetensors metadata).
fn checkpoint_env_steps(path: &Path) -> u64 {
    let b = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let v: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    v["__metadata__"]["env_steps"]
        .as_str()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn a_multi_process_run_is_resumed_where_its_checkpoint_stopped() {
    let dir = scratch("resume");
    let cfg = write_config(&dir);
    let o = train(&dir, Some(&cfg), &["--steps", "150"])
        .output()
        .unwrap();
    assert_ok(&o);
    let ck = dir.join("checkpoints/latest.safetensors");
    let done = checkpoint_env_steps(&ck);
    assert!(done >= 140, "{done}");
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap_or_default();
    let before = snapshot(&dir);
    // Repeating the command is refused; --resume with a --config is too (the run's own
    // config.toml is the base), and so is a --steps the run already has.
    assert_fails_saying(
        &train(&dir, Some(&cfg), &["--steps", "150"])
            .output()
            .unwrap(),
        &["already holds a run"],
    );
    assert_fails_saying(
        &train(&dir, Some(&cfg), &["--steps", "300", "--resume"])
            .output()
            .unwrap(),
        &["drop --config"],
    );
    assert_fails_saying(
        &train(&dir, None, &["--steps", "100", "--resume"])
            .output()
            .unwrap(),
        &[
            &format!("already holds {done} of the 100"),
            "larger --steps",
        ],
    );
    assert_fails_saying(
        &train(
            &dir,
            None,
            &["--steps", "300", "--resume", "--agent", "critics = 3"],
        )
        .output()
        .unwrap(),
        &["--resume", "critics (checkpoint 2, now 3)"],
    );
    assert_eq!(
        snapshot(&dir),
        before,
        "a refused command changed the run folder"
    );

    let o = train(&dir, None, &["--steps", "300", "--resume"])
        .output()
        .unwrap();
    assert_ok(&o);
    let j = last_json_line(&o.stdout);
    assert_eq!(j["resumed_from_steps"], done, "{j}");
    assert_eq!(j["stopped_because"], "steps reached", "{j}");
    // This session took the run from its checkpoint's steps to the total asked for.
    let steps = j["env_steps"].as_u64().unwrap();
    assert!(done + steps >= 300 && steps < 300, "{j}");
    let now = checkpoint_env_steps(&ck);
    assert_eq!(
        now,
        done + j["transitions_received"].as_u64().unwrap(),
        "{j}"
    );
    // The learner resumed: its second start had the first's updates; metrics.csv counts on.
    let log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    let ready: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("learner ready"))
        .collect();
    assert_eq!(ready.len(), 2, "{log}");
    assert!(
        !ready[1].contains("updates=0 ") && ready[1].contains(&format!("env_steps={done}")),
        "{}",
        ready[1]
    );
    let u = metrics_updates(&dir);
    assert!(
        u.windows(2).all(|w| w[0] < w[1]),
        "updates went back: {u:?}"
    );
    // The watchdog's events of the first session are still there, the second's appended.
    let events2 = std::fs::read_to_string(dir.join("events.csv")).unwrap_or_default();
    assert!(events2.starts_with(&events), "events.csv was rewritten");
    let _ = std::fs::remove_file(&cfg);
}

/// Reads heartbeats of `child`'s run until `pred` holds (bounded by a generous limit).
fn wait_beats(
    sub: &iceoryx2::port::subscriber::Subscriber<shm_schema::Ipc, Heartbeat, ()>,
    run: u64,
    child: &mut Child,
    what: &str,
    mut pred: impl FnMut(&[Option<Heartbeat>; 5]) -> bool,
) -> [Option<Heartbeat>; 5] {
    let mut beats = [None; 5];
    let t0 = Instant::now();
    loop {
        while let Some(h) = sub.receive().unwrap() {
            if let Some(r) = Role::from_u32(h.role).filter(|_| h.run == run) {
                beats[r as usize] = Some(*h);
            }
        }
        if pred(&beats) {
            return beats;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended while waiting for {what}"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "gave up waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_learner_that_lost_its_checkpoint_stops_the_run_instead_of_starting_over() {
    let dir = scratch("lost");
    let cfg = write_config(&dir);
    let mut child = train(&dir, Some(&cfg), &["--steps", "100000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let rc = loop {
        if let Ok(c) = RunConfig::load(&dir.join("config.toml")) {
            break c;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        assert!(t0.elapsed() < Duration::from_secs(120), "no config.toml");
        std::thread::sleep(Duration::from_millis(50));
    };
    // A second run on the live run's folder is refused, naming the owner.
    let o = train(&dir, None, &["--steps", "100000", "--resume"])
        .output()
        .unwrap();
    assert_fails_saying(&o, &["is in use", &format!("gains process {}", child.id())]);
    let bus = Bus::<shm_schema::Ipc>::new(&rc.run.prefix, "test-lost").unwrap();
    let sub = bus.subscriber::<Heartbeat>(Channel::Heartbeat).unwrap();
    let beats = wait_beats(&sub, rc.run.run_id, &mut child, "a checkpoint", |b| {
        b[Role::Learner as usize].is_some_and(|h| {
            let c: LearnerCounters = h.counters_of();
            c.checkpoints >= 1 && c.updates >= 100
        })
    });
    // The checkpoints vanish, then the learner dies: its successor must not start over.
    std::fs::rename(dir.join("checkpoints"), dir.join("gone")).unwrap();
    let learner = beats[Role::Learner as usize].unwrap().pid;
    // SAFETY: kill(2) on a pid the run reported.
    unsafe { libc::kill(learner as i32, libc::SIGKILL) };
    drop(sub);
    drop(bus);
    let out = child.wait_with_output().unwrap();
    assert_fails_saying(
        &out,
        &[
            "learner cannot continue",
            "latest.safetensors is missing",
            "does not start over",
        ],
    );
    let log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert_eq!(
        log.lines().filter(|l| l.contains("learner ready")).count(),
        1,
        "{log}"
    );
    let u = metrics_updates(&dir);
    assert!(
        u.windows(2).all(|w| w[0] < w[1]),
        "updates went back: {u:?}"
    );
    // Everything written so far is kept; --resume explains why it cannot go on.
    assert!(dir.join("gone/latest.safetensors").is_file());
    let o = train(&dir, None, &["--steps", "100000", "--resume"])
        .output()
        .unwrap();
    assert_fails_saying(
        &o,
        &["--resume", "has made progress", "checkpoint", "is missing"],
    );
    let _ = std::fs::remove_file(&cfg);
}
