//! `gains experiment` / `gains report` end to end: the real binary running its grid as child
//! `gains train --in-process` processes (experiments/smoke.toml's quick preset: Pick-Cube,
//! GAINS and HIL-SERL, 2 seeds).

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

mod common;
use common::Cleanup;

const CELLS: [&str; 4] = [
    "pick-cube-gains-default-s0",
    "pick-cube-gains-default-s1",
    "pick-cube-hil-serl-default-s0",
    "pick-cube-hil-serl-default-s1",
];

fn gains() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gains"))
}

fn smoke() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/smoke.toml")
}

fn scratch(name: &str) -> Cleanup {
    let dir = std::env::temp_dir().join(format!("gains-exp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    Cleanup(dir)
}

fn experiment(out: &Path, jobs: &str) -> std::process::Output {
    let out = gains()
        .arg("experiment")
        .arg(smoke())
        .args(["--quick", "--jobs", jobs, "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn finished(run: &Path) -> bool {
    run.join("checkpoints/latest.safetensors").is_file()
        && std::fs::read_to_string(run.join("eval.csv"))
            .is_ok_and(|t| t.lines().last().is_some_and(|l| l.starts_with("300,")))
}

/// Every file under `dir` (not following links) with its bytes and modification time.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>, SystemTime)> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap();
            let m = e.metadata().unwrap();
            if m.is_dir() {
                stack.push(e.path());
            } else if e.file_name() != ".lock" {
                v.push((
                    e.path(),
                    std::fs::read(e.path()).unwrap(),
                    m.modified().unwrap(),
                ));
            }
        }
    }
    v.sort();
    v
}

fn non_empty(p: &Path) {
    let len = std::fs::metadata(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .len();
    assert!(len > 100, "{} has {len} bytes", p.display());
}

#[test]
fn an_experiment_runs_its_grid_reports_and_a_second_run_trains_nothing() {
    let out = scratch("grid");
    let first = experiment(&out, "2");
    let stdout = String::from_utf8_lossy(&first.stdout);
    for c in CELLS {
        assert!(finished(&out.join("runs").join(c)), "{c} not finished");
        assert!(
            stdout.contains(&format!("done {c}: final success")),
            "{stdout}"
        );
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(
        md.contains("## pick-cube") && md.contains("| hil-serl | default | 2 |"),
        "{md}"
    );
    assert!(md.contains("disjoint"), "{md}");
    non_empty(&out.join("curves/pick-cube.csv"));
    // The value distribution: each run kept its agent at the stages, and every atom of both
    // critics (GAINS: 2 x 25; HIL-SERL: 2 scalar critics) at 2 states is in the CSV.
    for c in CELLS {
        for stage in [100, 300] {
            let ck = out
                .join("runs")
                .join(c)
                .join(format!("checkpoints/step_{stage:08}.safetensors"));
            assert!(ck.is_file(), "{}", ck.display());
        }
    }
    let vd = std::fs::read_to_string(out.join("curves/value-distribution.csv")).unwrap();
    let rows = |m: &str| vd.lines().filter(|l| l.contains(&format!(",{m},"))).count();
    assert_eq!(
        rows("gains"),
        2 * 2 * 2 * 2 * 25,
        "seeds x stages x states x critics x atoms"
    );
    assert_eq!(rows("hil-serl"), 2 * 2 * 2 * 2);
    assert!(
        md.contains("## Value distribution")
            && md.contains("| pick-cube | gains | default | 300 |"),
        "{md}"
    );
    for p in [
        "success",
        "violations",
        "episode_length",
        "intervention",
        "final_success",
        "total_violations",
        "value-distribution",
    ] {
        let png = out.join(format!("plots/{p}.png"));
        non_empty(&png);
        assert_eq!(
            &std::fs::read(&png).unwrap()[..4],
            b"\x89PNG",
            "{}",
            png.display()
        );
        let svg = std::fs::read_to_string(out.join(format!("plots/{p}.svg"))).unwrap();
        assert!(svg.contains("<svg") && svg.contains("pick-cube"), "{p}.svg");
    }

    // The trainer evaluates on env seed `seed + 1_000_003` (what the report's seed check
    // assumes): `gains eval` of the final checkpoint there reproduces the final evaluation.
    let run = out.join("runs").join(CELLS[1]);
    let e = gains()
        .args([
            "eval", "--trials", "10", "--seed", "1000004", "--json", "--run",
        ])
        .arg(&run)
        .output()
        .unwrap();
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let text = String::from_utf8_lossy(&e.stdout);
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let eval_csv = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let last: Vec<&str> = eval_csv.lines().last().unwrap().split(',').collect();
    assert_eq!(
        format!("{:.2}", v["mean_episode_len"].as_f64().unwrap()),
        last[5],
        "gains eval at seed + 1_000_003 against eval.csv's final row {last:?}"
    );
    assert_eq!(
        format!("{:.4}", v["success_rate"].as_f64().unwrap()),
        last[3]
    );

    // Again: nothing trains, nothing in the runs changes, the same results.md.
    let before = snapshot(&out.join("runs"));
    let second = experiment(&out, "2");
    let stdout = String::from_utf8_lossy(&second.stdout);
    assert!(
        stdout.contains("4 finished (skipped), 0 to run"),
        "{stdout}"
    );
    for c in CELLS {
        assert!(
            stdout.contains(&format!("skipped {c}: finished")),
            "{stdout}"
        );
    }
    assert!(!stdout.contains("done "), "{stdout}");
    assert_eq!(before, snapshot(&out.join("runs")), "a run folder changed");
    assert_eq!(md, std::fs::read_to_string(out.join("results.md")).unwrap());

    // `gains report` alone rewrites the same results.md.
    let r = gains()
        .arg("report")
        .arg(smoke())
        .arg("--quick")
        .arg("--out")
        .arg(&*out)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(md, std::fs::read_to_string(out.join("results.md")).unwrap());

    // Another experiment's folder is refused, nothing in it touched; so is the full preset
    // in the quick preset's folder.
    let other = out.with_extension("toml");
    std::fs::write(
        &other,
        format!(
            "name = \"other\"\n{}",
            std::fs::read_to_string(smoke()).unwrap()
        ),
    )
    .unwrap();
    for (file, quick, needle) in [
        (other.as_path(), true, "belongs to experiment \"smoke\""),
        (
            smoke().as_path(),
            false,
            "belongs to experiment \"smoke\" (--quick)",
        ),
    ] {
        let mut cmd = gains();
        cmd.arg("experiment").arg(file).arg("--out").arg(&*out);
        if quick {
            cmd.arg("--quick");
        }
        let r = cmd.output().unwrap();
        assert!(!r.status.success());
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(err.contains(needle), "{err}");
    }
    assert_eq!(before, snapshot(&out.join("runs")));
}

#[test]
fn a_killed_experiment_continues_where_it_stopped() {
    use std::os::unix::process::CommandExt;
    let out = scratch("killed");
    // One job at a time, in a process group of its own, so the kill takes the experiment
    // and the run it has started.
    let mut child = gains()
        .arg("experiment")
        .arg(smoke())
        .args(["--quick", "--jobs", "1", "--out"])
        .arg(&*out)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let stdout = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for l in std::io::BufReader::new(stdout).lines() {
            let Ok(l) = l else { break };
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut seen = Vec::new();
    while !seen.iter().any(|l: &String| l.starts_with("done ")) {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(l) => seen.push(l),
            Err(e) => panic!("no run finished in time ({e}); output so far: {seen:?}"),
        }
    }
    assert!(
        seen.iter()
            .any(|l| l.starts_with(&format!("done {}", CELLS[0]))),
        "{seen:?}"
    );
    // The second run has begun (it has written its config) when the experiment is killed.
    let second = out.join("runs").join(CELLS[1]);
    while !second.join("config.toml").exists() {
        assert!(Instant::now() < deadline, "the second run never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: kill(2) on the process group the test started.
    assert_eq!(
        unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) },
        0
    );
    child.wait().unwrap();
    assert!(finished(&out.join("runs").join(CELLS[0])));
    assert!(
        !finished(&second),
        "the second run finished before the kill"
    );
    let first_files = snapshot(&out.join("runs").join(CELLS[0]));

    let again = experiment(&out, "2");
    let stdout = String::from_utf8_lossy(&again.stdout);
    assert!(
        stdout.contains(&format!("skipped {}: finished", CELLS[0])),
        "{stdout}"
    );
    assert!(stdout.contains(&format!("resume {}", CELLS[1])), "{stdout}");
    assert!(
        stdout.contains("1 finished (skipped), 3 to run"),
        "{stdout}"
    );
    for c in CELLS {
        assert!(finished(&out.join("runs").join(c)), "{c}");
    }
    assert!(!stdout.contains(&format!("done {}", CELLS[0])), "{stdout}");
    assert_eq!(first_files, snapshot(&out.join("runs").join(CELLS[0])));
    // The stopped run continued in place (from its resume point, or from the start when it
    // was killed before its first): nothing moved aside.
    let trash = std::fs::read_dir(&second)
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| e.file_name().to_string_lossy().starts_with(".trash-"));
    assert!(!trash, "a .trash-<time> in {}", second.display());
    non_empty(&out.join("results.md"));
}

#[test]
fn every_experiment_file_of_the_project_is_accepted_in_both_presets() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 6, "{files:?}");
    let out = scratch("files");
    for f in &files {
        for quick in [false, true] {
            let stem = f.file_stem().unwrap().to_string_lossy().to_string();
            let o = gains()
                .arg("experiment")
                .arg(f)
                .args(quick.then_some("--quick"))
                .arg("--dry-run")
                .arg("--out")
                .arg(out.join(format!("{stem}-{quick}")))
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "{} (quick {quick}): {}",
                f.display(),
                String::from_utf8_lossy(&o.stderr)
            );
        }
    }
}
