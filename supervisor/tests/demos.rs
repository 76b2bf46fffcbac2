//! `gains demos` and `gains train --demos`: the expert's demonstrations written and read
//! back, refused for another task before anything is created, and in both runtimes put
//! into the intervention buffer ahead of every env step, with IBRL's BC pre-training done
//! on them before its first RL update.

use std::path::Path;
use std::process::{Command, Output};

use agents::{ReplayBuffers, flags};

mod common;
#[path = "common/runs.rs"]
mod runs;
use common::Cleanup;
use runs::{agent_config, records};

fn gains(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gains"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = gains(args);
    assert!(
        o.status.success(),
        "gains {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `gains args` must fail: its stderr.
fn refused(args: &[&str]) -> String {
    let o = gains(args);
    assert!(!o.status.success(), "gains {args:?} succeeded");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn dir(name: &str) -> Cleanup {
    let d = std::env::temp_dir().join(format!("gains-demos-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    Cleanup(d)
}

/// The run's intervention buffer starts with the demonstrations, record for record, and
/// its checkpoint counts every BC pre-training step.
fn check_run(run: &Path, demos: &agents::demos::Demos, bc_steps: u64) {
    let cfg = agent_config(run);
    assert!(!cfg.obs_scale.is_empty(), "normalisation fitted");
    let b = ReplayBuffers::open(&run.join("buffers"), &cfg).unwrap();
    let iv = records(&b.intervention);
    let n = demos.records.len();
    assert!(iv.len() > n, "{} intervention records, {n} demos", iv.len());
    for i in 0..n {
        assert_eq!(iv.row(i).obs, demos.records.row(i).obs, "record {i}");
        assert_eq!(iv.row(i).action, demos.records.row(i).action, "record {i}");
        assert_eq!(iv.flags[i], demos.records.flags[i], "record {i}");
    }
    // The run's own intervention records come after them, without the DEMO flag.
    assert!(iv.flags[n..].iter().all(|&f| f & flags::DEMO == 0));
    // The online buffer holds env steps only.
    assert!(
        records(&b.online)
            .flags
            .iter()
            .all(|&f| f & flags::DEMO == 0)
    );
    let mut agent = agents::Agent::new(&cfg).unwrap();
    agent
        .load(&run.join("checkpoints").join("latest.safetensors"))
        .unwrap();
    let c = agent.counters();
    assert_eq!(c.bc_updates, bc_steps, "{c:?}");
    assert!(c.updates > 0, "{c:?}");
}

#[test]
fn demonstrations_prefill_both_runtimes_and_ibrl_clones_them_first() {
    let root = dir("both");
    let d = root.join("demos");
    let out = ok(&[
        "demos",
        "--task",
        "pick-cube",
        "--episodes",
        "3",
        "--seed",
        "2",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(out.contains("of 3 expert episodes succeeded"), "{out}");
    let demos = agents::demos::load(&d).unwrap();
    assert_eq!(demos.meta.episodes, 3);
    assert!(demos.meta.kept_episodes >= 1);
    assert!(
        demos
            .records
            .flags
            .iter()
            .all(|&f| f & flags::DEMO != 0 && f & flags::INTERVENTION != 0)
    );
    // Never written over.
    assert!(
        refused(&["demos", "--episodes", "1", "--out", d.to_str().unwrap()]).contains("not empty")
    );

    // Another task's run is refused before its folder exists.
    let other = root.join("other");
    let err = refused(&[
        "train",
        "--in-process",
        "--task",
        "open-cabinet",
        "--demos",
        d.to_str().unwrap(),
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(
        err.contains("task pick-cube (the run: open-cabinet)"),
        "{err}"
    );
    assert!(!other.exists());
    refused(&[
        "train",
        "--task",
        "open-cabinet",
        "--demos",
        d.to_str().unwrap(),
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(!other.exists());

    // Damaged ones too.
    let bad = root.join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    for f in [agents::demos::META, agents::demos::RECORDS] {
        std::fs::copy(d.join(f), bad.join(f)).unwrap();
    }
    let mut bytes = std::fs::read(bad.join(agents::demos::RECORDS)).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(bad.join(agents::demos::RECORDS), bytes).unwrap();
    let err = refused(&[
        "train",
        "--in-process",
        "--demos",
        bad.to_str().unwrap(),
        "--out",
        other.to_str().unwrap(),
    ]);
    assert!(err.contains("damaged"), "{err}");
    assert!(!other.exists());

    let common = [
        "--method",
        "ibrl",
        "--steps",
        "300",
        "--warmup",
        "200",
        "--eval-trials",
        "1",
        "--agent",
        "batch_size = 32",
        "--agent",
        "ibrl.bc_pretrain_steps = 40",
        "--demos",
        d.to_str().unwrap(),
        "--quiet",
    ];
    let ip = root.join("ip");
    let mut a = vec!["train", "--in-process", "--eval-every", "300", "--out"];
    a.push(ip.to_str().unwrap());
    a.extend(common);
    ok(&a);
    let text = std::fs::read_to_string(ip.join("config.toml")).unwrap();
    assert!(
        text.contains(&format!("demos = \"{}\"", d.display())),
        "{text}"
    );
    check_run(&ip, &demos, 40);

    let mp = root.join("mp");
    let mut a = vec!["train", "--out", mp.to_str().unwrap()];
    a.extend(common);
    ok(&a);
    let cfg = shm_schema::config::RunConfig::load(&mp.join("config.toml")).unwrap();
    assert_eq!(cfg.learner.demos.as_deref(), Some(d.as_path()));
    check_run(&mp, &demos, 40);
    // A resume refuses other demonstrations.
    let d2 = root.join("demos2");
    ok(&[
        "demos",
        "--episodes",
        "1",
        "--seed",
        "9",
        "--out",
        d2.to_str().unwrap(),
    ]);
    let err = refused(&[
        "train",
        "--resume",
        "--steps",
        "400",
        "--quiet",
        "--demos",
        d2.to_str().unwrap(),
        "--out",
        mp.to_str().unwrap(),
    ]);
    assert!(err.contains("[learner] demos"), "{err}");
}
