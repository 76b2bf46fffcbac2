//! The command line end to end: real binary, real physics.

use std::process::Command;

mod common;
use common::Cleanup;

fn gains() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gains"))
}

/// A fresh empty folder under the temp dir, unique to this test process, removed when the
/// test passes.
fn empty_dir(name: &str) -> Cleanup {
    let dir = std::env::temp_dir().join(format!("gains-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Cleanup(dir)
}

/// Fails unless the command failed and its stderr names every one of `needles`.
fn assert_fails_saying(out: &std::process::Output, needles: &[&str]) {
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(needles.iter().all(|n| err.contains(n)), "{err}");
}

fn last_json_line(stdout: &[u8]) -> serde_json::Value {
    let text = String::from_utf8_lossy(stdout);
    let line = text.lines().last().expect("some output");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("last line is not JSON ({e}): {line}"))
}

#[test]
fn expert_json_reports_the_documented_keys() {
    let out = gains()
        .args([
            "expert",
            "--task",
            "pick-cube",
            "--episodes",
            "3",
            "--seed",
            "5",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = last_json_line(&out.stdout);
    assert_eq!(v["task"], "pick-cube");
    assert_eq!(v["episodes"], 3);
    for k in ["success_rate", "mean_episode_len", "violations"] {
        assert!(v[k].is_number(), "{k} missing in {v}");
    }
    assert!(v["mean_episode_len"].as_f64().unwrap() > 1.0);
}

#[test]
fn bench_sim_json_has_rates_and_ratio() {
    let out = gains()
        .args([
            "bench",
            "sim",
            "--task",
            "pick-cube",
            "--steps",
            "20",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = last_json_line(&out.stdout);
    assert_eq!(v["task"], "pick-cube");
    let c = v["control_steps_per_s"].as_f64().unwrap();
    let p = v["physics_only_steps_per_s"].as_f64().unwrap();
    let r = v["ratio"].as_f64().unwrap();
    assert!(c > 0.0 && p > 0.0);
    assert!((r - c / p).abs() < 1e-9 * r.max(1.0));
}

#[test]
fn unknown_task_is_a_clear_error() {
    let out = gains()
        .args(["expert", "--task", "fold-laundry"])
        .output()
        .unwrap();
    assert_fails_saying(&out, &["unknown task `fold-laundry`", "pick-cube"]);
}

#[test]
fn missing_assets_are_a_clear_error() {
    let out = gains()
        .args(["expert", "--episodes", "1"])
        .env("GAINS_DEPS_DIR", empty_dir("empty-deps"))
        .output()
        .unwrap();
    assert_fails_saying(&out, &["scripts/setup", "panda.xml"]);
}

#[test]
fn wrapper_refuses_a_deps_folder_without_the_library() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/gains");
    let out = Command::new("bash")
        .args([script, "expert"])
        .env("GAINS_DEPS_DIR", empty_dir("empty-lib"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert_fails_saying(&out, &["libmujoco.so.3.17.0", "scripts/setup"]);
}

#[test]
fn in_process_training_runs_labels_interventions_and_checkpoints() {
    let out = std::env::temp_dir().join(format!("gains-train-smoke-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let _cleanup = Cleanup(out.clone());
    let o = gains()
        .args([
            "train",
            "--in-process",
            "--task",
            "pick-cube",
            "--steps",
            "60",
            "--warmup",
            "40",
        ])
        .args([
            "--eval-every",
            "60",
            "--eval-trials",
            "2",
            "--operator",
            "rule",
        ])
        .args([
            "--patience",
            "3",
            "--hold",
            "4",
            "--seed",
            "4",
            "--spread",
            "wide",
            "--json",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v = last_json_line(&o.stdout);
    assert_eq!(v["env_steps"], 60);
    assert_eq!(v["updates"], 42); // two updates per step (--utd 2) from step 40 on
    assert!(v["intervention_ratio"].as_f64().unwrap() > 0.0, "{v}");
    assert_eq!(v["curve"].as_array().unwrap().len(), 1);
    assert!(out.join("checkpoints/latest.safetensors").is_file());
    let csv = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    assert_eq!(csv.lines().count(), 2, "{csv}");
    let metrics = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 2, "{metrics}");
    let header: Vec<&str> = metrics.lines().next().unwrap().split(',').collect();
    let row: Vec<&str> = metrics.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(header.len(), row.len(), "{metrics}");
    assert!(header.contains(&"target_mean") && header.contains(&"grip_close_rate"));
    // The observation normalisation was fitted at the end of warm-up and recorded.
    let config = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(config.contains("obs_norm = true"), "{config}");
    assert!(!config.contains("obs_scale = []"), "{config}");
    assert!(config.contains("spread = \"wide\""), "{config}");
    // The deterministic policy is the average of the actor's steps (task default).
    assert!(config.contains("policy_average = 0.001"), "{config}");
    // The run evaluates on its own layout, with the deterministic policy (averaged, or the
    // latest weights) or the exploring one.
    let mut q_start = vec![];
    for extra in [&[][..], &["--latest"][..], &["--explore"][..]] {
        let e = gains()
            .args(["eval", "--trials", "2", "--json", "--run"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap();
        assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
        let j = last_json_line(&e.stdout);
        assert_eq!(j["trials"], 2, "{j}");
        let rate = j["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate), "{j}");
        // The critics' estimate at the start and what the first actions earned (sparse
        // reward: between -1 and the success reward).
        assert!(j["q_start"].as_f64().unwrap().is_finite(), "{j}");
        let ret = j["return_start"].as_f64().unwrap();
        assert!((-1.0..=10.0).contains(&ret), "{j}");
        q_start.push(j["q_start"].as_f64().unwrap());
    }
    // Same first state, another first action: the average is not the latest weights.
    assert_ne!(
        q_start[0], q_start[1],
        "--latest acted with the averaged policy"
    );
    // The step-by-step trace: Pick-Cube's 29 observation columns, 7 action columns for the
    // policy and 7 for the expert, the critics' readouts, one row per step, every episode
    // ending once, in agreement with the report.
    let trace = out.join("trace.csv");
    let e = gains()
        .args(["eval", "--trials", "3", "--json", "--run"])
        .arg(&out)
        .arg("--trace")
        .arg(&trace)
        .output()
        .unwrap();
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let j = last_json_line(&e.stdout);
    let text = std::fs::read_to_string(&trace).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 2 + 29 + 7 + 7 + 6 + 2, "{header:?}");
    assert_eq!(&header[..3], &["episode", "step", "q.0"]);
    assert!(header.contains(&"p_cube.2") && header.contains(&"a.gripper"));
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.iter().all(|r| r.len() == header.len()));
    for r in &rows {
        // The expert's action is inside the action space; the critics' readouts are numbers
        // and the lower tail is never above the mean.
        let e: f32 = r[col("e.dx")].parse().unwrap();
        assert!((-1.0..=1.0).contains(&e), "{r:?}");
        let g: f32 = r[col("e.gripper")].parse().unwrap();
        assert!(g == 0.0 || g == 1.0, "{r:?}");
        for (q, lo) in [("q.pi", "lo.pi"), ("q.expert", "lo.expert")] {
            let (q, lo): (f32, f32) = (r[col(q)].parse().unwrap(), r[col(lo)].parse().unwrap());
            assert!(q.is_finite() && lo <= q + 1e-5, "{r:?}");
        }
        let num = |c: &str| r[col(c)].parse::<f32>().unwrap();
        assert!(num("tgt.pi") <= num("avg.pi") + 1e-5, "{r:?}");
        assert!(num("q.pi") <= num("avg.pi") + 1e-5, "{r:?}");
    }
    let ends: Vec<&Vec<&str>> = rows
        .iter()
        .filter(|r| !r[header.len() - 1].is_empty())
        .collect();
    assert_eq!(ends.len(), 3, "one end per episode");
    let mean_len = j["mean_episode_len"].as_f64().unwrap();
    assert!(
        (rows.len() as f64 - 3.0 * mean_len).abs() < 1e-9,
        "{} rows, {j}",
        rows.len()
    );
    let successes = ends
        .iter()
        .filter(|r| r[header.len() - 1] == "success")
        .count();
    assert!((successes as f64 / 3.0 - j["success_rate"].as_f64().unwrap()).abs() < 1e-9);
    for (i, r) in ends.iter().enumerate() {
        assert_eq!(r[0], i.to_string());
    }
    // The expert's steps went to the intervention buffer too (header + records).
    let online = std::fs::metadata(out.join("buffers/online.buf"))
        .unwrap()
        .len();
    assert!(online > 0);
}

#[test]
fn keyboard_needs_real_time_and_a_terminal() {
    let dir = empty_dir("kbd-cli");
    let out = gains()
        .args([
            "train",
            "--operator",
            "keyboard",
            "--mode",
            "lockstep",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert_fails_saying(&out, &["keyboard", "--mode realtime"]);
    // No controlling terminal (a new session): a clear error before anything starts.
    let mut cmd = gains();
    cmd.args(["train", "--operator", "keyboard", "--out"])
        .arg(&dir);
    // SAFETY: setsid in the forked child only.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            libc::setsid();
            Ok(())
        });
    }
    let out = cmd.output().unwrap();
    assert_fails_saying(&out, &["needs a terminal", "/dev/tty"]);
    assert!(!dir.join("config.toml").exists(), "a run was started");
}

#[test]
fn a_bad_operator_placement_or_spread_in_the_config_is_refused_before_anything_starts() {
    let dir = empty_dir("bad-config");
    for (file, needles) in [
        (
            "[teleop]\noperator = \"sim-inconsistent\"\n[teleop.sim]\nlapse_p = 1.5\n",
            &["lapse_p = 1.5", "[0, 1]"][..],
        ),
        (
            "[teleop]\noperator = \"sim-consistent\"\n[teleop.sim]\nmin_hold = 9\nmax_hold = 3\n",
            &["min_hold = 9", "max_hold = 3"][..],
        ),
        (
            "[teleop]\noperator = \"sim-lazy\"\n",
            &["unknown simulated operator", "sim-lazy"][..],
        ),
        (
            "[supervisor]\ncpu_placement = \"split\"\ncontrol_cpus = [4096]\n",
            &["control_cpus names CPU 4096"][..],
        ),
        (
            "[run]\nspread = \"huge\"\n",
            &["[run] spread", "unknown spread \"huge\"", "standard | wide"][..],
        ),
    ] {
        let cfg = dir.join("bad.toml");
        std::fs::write(&cfg, file).unwrap();
        let run = dir.join("run");
        let out = gains()
            .args(["train", "--steps", "10", "--quiet", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&run)
            .output()
            .unwrap();
        assert_fails_saying(&out, needles);
        assert!(
            !run.join("logs").exists(),
            "a process was started for {file}"
        );
    }
}

#[test]
fn operator_sim_flags_are_checked_before_any_run_folder_is_made() {
    let dir = empty_dir("bad-sim-flag");
    for (flag, needles) in [
        ("stal = 3", &["--operator-sim", "stal"][..]),
        ("stall_steps = 0", &["stall_steps = 0"][..]),
        ("recover_gain = -1", &["recover_gain = -1"][..]),
        ("follow_cos = nan", &["follow_cos = NaN"][..]),
    ] {
        for in_process in [true, false] {
            let run = dir.join("run");
            let mut cmd = gains();
            cmd.arg("train");
            if in_process {
                cmd.arg("--in-process");
            }
            let out = cmd
                .args(["--operator", "sim-inconsistent", "--steps", "10", "--quiet"])
                .args(["--operator-sim", flag, "--out"])
                .arg(&run)
                .output()
                .unwrap();
            assert_fails_saying(&out, needles);
            assert!(
                !run.exists(),
                "{flag} (in-process {in_process}) made {}",
                run.display()
            );
        }
    }
}
