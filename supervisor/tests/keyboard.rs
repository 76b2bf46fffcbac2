//! The keyboard operator end to end: `gains train --operator keyboard` in a detached tmux
//! session (a real terminal), keys sent with `tmux send-keys`, their effects read from the
//! run's `operator.csv`, the frames, the screen (`tmux capture-pane`) and `events.csv`.
//! Needs tmux (`scripts/setup` installs it).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use shm_schema::config::RunConfig;
use shm_schema::{Bus, Channel, Frame, Source};

/// Generous: a loaded two-core machine starts five processes and MuJoCo slowly.
const START: Duration = Duration::from_secs(180);
/// From a key to its effect (a frame comes every 100 ms; this is only a bound).
const EFFECT: Duration = Duration::from_secs(45);
const POLL: Duration = Duration::from_millis(100);

/// A tmux server of our own (its own socket), killed on drop whatever happens.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn start(socket: &str, command: &str) -> Self {
        match Command::new("tmux").arg("-V").output() {
            Ok(o) if o.status.success() => {}
            _ => panic!(
                "this test needs tmux: install it (`apt-get install tmux`, or run scripts/setup)"
            ),
        }
        let t = Tmux {
            socket: socket.into(),
        };
        let ok = t
            .cmd()
            .args(["new-session", "-d", "-s", "gains", "-x", "100", "-y", "30"])
            .arg(command)
            .status()
            .expect("running tmux");
        assert!(ok.success(), "tmux new-session failed");
        t
    }

    fn cmd(&self) -> Command {
        let mut c = Command::new("tmux");
        c.args(["-L", &self.socket]).stdin(Stdio::null());
        c
    }

    fn send(&self, key: &str) {
        let ok = self
            .cmd()
            .args(["send-keys", "-t", "gains", key])
            .status()
            .expect("running tmux send-keys");
        assert!(ok.success(), "tmux send-keys {key} failed");
    }

    /// The visible screen (empty once the session is gone).
    fn screen(&self) -> String {
        self.cmd()
            .args(["capture-pane", "-p", "-t", "gains"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.cmd().arg("kill-server").stderr(Stdio::null()).status();
    }
}

/// Polls `what` every 100 ms until it gives a value; fails after `limit` with `msg` and
/// what the screen showed.
fn wait_for<T>(tmux: &Tmux, limit: Duration, msg: &str, mut what: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = what() {
            return v;
        }
        assert!(
            t0.elapsed() < limit,
            "gave up after {:?} waiting for {msg}; the screen:\n{}",
            limit,
            tmux.screen()
        );
        std::thread::sleep(POLL);
    }
}

/// `operator.csv` rows as (episode, step, event).
fn rows(dir: &Path) -> Vec<(u64, u32, String)> {
    let text = std::fs::read_to_string(dir.join("operator.csv")).unwrap_or_default();
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let mut p = l.split(',');
            let ep = p.next()?.parse().ok()?;
            let step = p.next()?.parse().ok()?;
            Some((ep, step, p.next()?.to_string()))
        })
        .collect()
}

/// The first episode whose rows include press, applied, release, press, refused in a row:
/// (episode, step of each of the five rows).
fn refused_after_one(rows: &[(u64, u32, String)]) -> Option<(u64, [u32; 5])> {
    const WANT: [&str; 5] = ["press", "applied", "release", "press", "refused"];
    rows.windows(5).find_map(|w| {
        let same = w.iter().all(|r| r.0 == w[0].0);
        let events = w.iter().zip(WANT).all(|(r, e)| r.2 == e);
        (same && events).then(|| (w[0].0, [w[0].1, w[1].1, w[2].1, w[3].1, w[4].1]))
    })
}

/// Every frame the run publishes as (episode, step, applied source). The channel keeps
/// only the newest frame, so a thread with its own node reads it every 5 ms.
struct FrameLog {
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<Vec<(u64, u32, u32)>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FrameLog {
    fn start(prefix: &str) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let seen = Arc::new(Mutex::new(Vec::new()));
        let (s, v, prefix) = (stop.clone(), seen.clone(), prefix.to_string());
        let thread = std::thread::spawn(move || {
            let bus = Bus::<shm_schema::Ipc>::new(&prefix, "test-keyboard").unwrap();
            let frames = bus.subscriber::<Frame>(Channel::Frame).unwrap();
            let mut last = None;
            while !s.load(Ordering::Relaxed) {
                while let Some(f) = frames.receive().unwrap() {
                    let key = (f.id.episode, f.id.step);
                    if last != Some(key) {
                        last = Some(key);
                        v.lock().unwrap().push((key.0, key.1, f.applied_source));
                    }
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        Self {
            stop,
            seen,
            thread: Some(thread),
        }
    }

    /// The applied sources of `episode`'s frames with a step in `(after, upto]`.
    fn sources(&self, episode: u64, after: u32, upto: u32) -> Vec<u32> {
        let v = self.seen.lock().unwrap();
        v.iter()
            .filter(|f| f.0 == episode && f.1 > after && f.1 <= upto)
            .map(|f| f.2)
            .collect()
    }

    /// The newest frame seen: (episode, step).
    fn latest(&self) -> Option<(u64, u32)> {
        self.seen.lock().unwrap().last().map(|f| (f.0, f.1))
    }

    /// Stops the reader and closes its node (before the run's leftovers are checked).
    fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().expect("the frame reader panicked");
        }
    }
}

impl Drop for FrameLog {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// The step the screen shows ("step N / LEN").
fn screen_step(screen: &str) -> Option<u32> {
    let rest = &screen[screen.find("step ")? + 5..];
    rest.split_whitespace().next()?.parse().ok()
}

fn quote(p: &Path) -> String {
    format!("'{}'", p.display().to_string().replace('\'', r"'\''"))
}

#[test]
fn keyboard_operator_in_tmux_intervenes_releases_and_is_refused_past_n_interv() {
    let t_start = Instant::now();
    let dir: PathBuf = std::env::temp_dir().join(format!("gains-kbd-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.with_extension("toml");
    // Long episodes; one segment allowed; the learner stays idle.
    std::fs::write(
        &cfg,
        "[run]\nepisode_len = 100000\nn_interv = 1\n\n[learner]\nwarmup = 1000000\n",
    )
    .unwrap();
    let exit_file = dir.join("exit_code");
    let command = format!(
        "{} train --operator keyboard --mode realtime --steps 1000000 --eval-trials 0 \
         --config {} --out {} 2> {}; echo $? > {}",
        quote(Path::new(env!("CARGO_BIN_EXE_gains"))),
        quote(&cfg),
        quote(&dir),
        quote(&dir.with_extension("stderr")),
        quote(&exit_file),
    );
    let tmux = Tmux::start(&format!("gains-kbd-{}", std::process::id()), &command);

    // The run is up and the policy acts, as the operator's screen shows.
    let rc = wait_for(&tmux, START, "the run's config.toml", || {
        RunConfig::load(&dir.join("config.toml")).ok()
    });
    assert_eq!(rc.run.mode, shm_schema::config::Mode::Realtime);
    let mut frames = FrameLog::start(&rc.run.prefix);
    wait_for(
        &tmux,
        START,
        "the screen to show the policy stepping",
        || {
            let s = tmux.screen();
            (s.contains("in control: POLICY") && screen_step(&s).is_some_and(|n| n > 3))
                .then_some(())
        },
    );
    let screen = tmux.screen();
    assert!(screen.contains("1 left of 1"), "{screen}");

    // Space toggles. Wanted, within one episode: press, applied (a segment), release,
    // press, refused (the N_interv + 1-th). The untrained policy ends episodes with
    // violations every few seconds, so keys go on until one episode shows it all and the
    // screen said REFUSED before that episode ended.
    let mut keys = 0;
    let (episode, at) = loop {
        let r = rows(&dir);
        if let Some((ep, at)) = refused_after_one(&r) {
            let shown = wait_for(&tmux, EFFECT, "the screen to show the refusal", || {
                let s = tmux.screen();
                let here = s.contains(&format!("episode {ep} "));
                if here && s.contains("REFUSED (limit)") {
                    assert!(s.contains("0 left of 1"), "{s}");
                    assert!(!s.contains("updates"), "progress lines on the screen:\n{s}");
                    Some(true)
                } else {
                    // That episode ended before the screen was read: try in a later one.
                    rows(&dir).iter().any(|x| x.0 > ep).then_some(false)
                }
            });
            if shown {
                break (ep, at);
            }
        }
        keys += 1;
        assert!(
            keys <= 40,
            "no episode with press, applied, release, press, refused: {r:?}"
        );
        let n = r.len();
        let key_episode = frames.latest().map_or(0, |f| f.0);
        tmux.send("Space");
        // The key's row, and after a press its outcome, before the next key. A key that
        // meets an episode's end (a violation at the very step a segment began) may toggle
        // a segment the new episode has already dropped and leave no row: once the next
        // episode is a few steps in without one, the next key goes.
        wait_for(&tmux, EFFECT, "operator.csv to answer the key", || {
            let r = rows(&dir);
            let new = r.get(n..).unwrap_or_default();
            match new.first().map(|x| x.2.as_str()) {
                None => frames
                    .latest()
                    .is_some_and(|f| f.0 > key_episode && f.1 >= 3)
                    .then_some(()),
                Some("press") => (new.len() >= 2).then_some(()),
                Some(_) => Some(()),
            }
        });
    };
    // The frames agree: the plant took the intervention from the step after the press up
    // to the release, and the policy's actions after it (the refused attempt included).
    // (A first step may miss the intervention: in real time the actor waits only so long
    // for the message; the segment starts at the frame the applied row names.)
    let [_, applied, release, _, refused] = at;
    wait_for(&tmux, EFFECT, "the frames up to the refusal", || {
        (frames.sources(episode, refused - 1, refused).len() == 1).then_some(())
    });
    let during = frames.sources(episode, applied - 1, release);
    let after = frames.sources(episode, release, refused);
    let iv = Source::Intervention as u32;
    assert!(
        !during.is_empty() && during.iter().all(|s| *s == iv),
        "{during:?} ({at:?})"
    );
    assert!(
        !after.is_empty() && after.iter().all(|s| *s != iv),
        "{after:?} ({at:?})"
    );
    assert!(
        after.contains(&(Source::Policy as u32)),
        "{after:?} ({at:?})"
    );
    frames.stop();
    // The supervisor's progress lines (every 2 s) go to its log, not over the screen.
    let log = dir.join("logs/supervisor.log");
    wait_for(
        &tmux,
        EFFECT,
        "a progress line in logs/supervisor.log",
        || {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            text.contains(" steps ").then_some(())
        },
    );
    let s = tmux.screen();
    assert!(!s.contains("updates"), "progress lines on the screen:\n{s}");

    // q: the run ends cleanly.
    tmux.send("q");
    let code = wait_for(&tmux, EFFECT, "gains to exit after q", || {
        std::fs::read_to_string(&exit_file).ok()
    });
    let stderr = std::fs::read_to_string(dir.with_extension("stderr")).unwrap_or_default();
    assert_eq!(code.trim(), "0", "gains failed: {stderr}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["stopped_because"], "stopped", "{summary}");
    assert!(summary["segments_refused"].as_u64() >= Some(1), "{summary}");
    let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
    assert!(events.contains("segment_refused"), "{events}");
    // No service or node of the run is left.
    let prefix = &rc.run.prefix;
    assert!(
        shm_schema::services_of(prefix).unwrap().is_empty(),
        "{:?}",
        shm_schema::services_of(prefix)
    );
    assert!(
        shm_schema::nodes_of(prefix).unwrap().is_empty(),
        "{:?}",
        shm_schema::nodes_of(prefix)
    );
    for p in [dir.with_extension("toml"), dir.with_extension("stderr")] {
        let _ = std::fs::remove_file(p);
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "keyboard test: {keys} keys, {:.1} s",
        t_start.elapsed().as_secs_f64()
    );
}

/// `gains status --run DIR` (listening one second).
fn status_of(dir: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_gains"))
        .args(["status", "--listen", "1", "--run"])
        .arg(dir)
        .output()
        .expect("running gains status");
    String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr)
}

#[test]
fn an_operator_e_stop_shows_in_status_and_on_the_progress_line_and_only_a_reset_clears_it() {
    let dir: PathBuf = std::env::temp_dir().join(format!("gains-kbd-estop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.with_extension("toml");
    // Long episodes, an idle learner; the progress watch's stall bound is short, so a
    // latched e-stop that a person can reset would end the run if the watch took it for a
    // stall.
    std::fs::write(
        &cfg,
        "[run]\nepisode_len = 100000\n\n[learner]\nwarmup = 1000000\n\n\
         [supervisor]\nstall_s = 20\n",
    )
    .unwrap();
    let exit_file = dir.join("exit_code");
    let command = format!(
        "{} train --operator keyboard --mode realtime --steps 1000000 --eval-trials 0 \
         --config {} --out {} 2> {}; echo $? > {}",
        quote(Path::new(env!("CARGO_BIN_EXE_gains"))),
        quote(&cfg),
        quote(&dir),
        quote(&dir.with_extension("stderr")),
        quote(&exit_file),
    );
    let tmux = Tmux::start(&format!("gains-kbd-estop-{}", std::process::id()), &command);
    wait_for(&tmux, START, "the run's config.toml", || {
        RunConfig::load(&dir.join("config.toml")).ok()
    });
    wait_for(
        &tmux,
        START,
        "the screen to show the policy stepping",
        || {
            let s = tmux.screen();
            (s.contains("in control: POLICY") && screen_step(&s).is_some_and(|n| n > 3))
                .then_some(())
        },
    );
    let status = status_of(&dir);
    assert!(!status.contains("E-STOP"), "{status}");

    // e: latched. The screen, gains status and the progress line say so.
    tmux.send("e");
    wait_for(&tmux, EFFECT, "the screen to show the e-stop", || {
        tmux.screen().contains("E-STOP").then_some(())
    });
    let status = wait_for(&tmux, EFFECT, "gains status to show the e-stop", || {
        let s = status_of(&dir);
        s.contains("E-STOP latched").then_some(s)
    });
    assert!(status.contains("operator"), "{status}");
    assert!(status.contains("reset clears it"), "{status}");
    let log = dir.join("logs/supervisor.log");
    wait_for(&tmux, EFFECT, "a progress line with the e-stop", || {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        text.lines()
            .any(|l| l.contains(" steps ") && l.contains("E-STOP latched (operator)"))
            .then_some(())
    });
    // The plant stays stopped for longer than the stall bound: a person's e-stop is no
    // stall (the run is still there when the stop is reset).
    let seen_at = std::fs::read_to_string(&log).unwrap_or_default().len();
    wait_for(
        &tmux,
        Duration::from_secs(120),
        "progress lines for longer than the stall bound",
        || {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let later = text.get(seen_at..).unwrap_or_default();
            // One every 2 s: 12 of them span more than the 20 s bound.
            (later
                .lines()
                .filter(|l| l.contains("E-STOP latched"))
                .count()
                >= 12)
                .then_some(())
        },
    );
    assert!(
        !exit_file.exists(),
        "the run ended during a resettable e-stop: {}",
        std::fs::read_to_string(dir.with_extension("stderr")).unwrap_or_default()
    );

    // r: a fault reset; gains status shows no e-stop any more, and the plant steps again.
    tmux.send("r");
    wait_for(&tmux, EFFECT, "gains status without the e-stop", || {
        let s = status_of(&dir);
        (!s.contains("E-STOP") && s.contains("watchdog")).then_some(())
    });
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(log_text.contains("e-stop reset"), "{log_text}");

    tmux.send("q");
    let code = wait_for(&tmux, EFFECT, "gains to exit after q", || {
        std::fs::read_to_string(&exit_file).ok()
    });
    let stderr = std::fs::read_to_string(dir.with_extension("stderr")).unwrap_or_default();
    assert_eq!(code.trim(), "0", "gains failed: {stderr}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["stopped_because"], "stopped", "{summary}");
    for p in [dir.with_extension("toml"), dir.with_extension("stderr")] {
        let _ = std::fs::remove_file(p);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
