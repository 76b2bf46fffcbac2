//! Shared memory and files only for this user: the iceoryx2 files of a real run are
//! owner-only, and a damaged management segment (16 garbage bytes, as any local user could
//! once write into the world-writable original) is repaired by the next run; one that
//! belongs to another user is named in the error with the command that clears it.
//!
//! One test function: the steps touch the one management segment of this user, so they
//! must not overlap each other.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use shm_schema::config::RunConfig;
use shm_schema::iox;
use shm_schema::{Bus, Channel, Heartbeat};

mod common;
use common::Cleanup;

fn gains() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gains"))
}

fn scratch(name: &str) -> Cleanup {
    let dir: PathBuf =
        std::env::temp_dir().join(format!("gains-shm-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    Cleanup(dir)
}

fn short_run(dir: &Path) -> Output {
    gains()
        .args(["train", "--steps", "40", "--eval-trials", "0", "--quiet"])
        .arg("--out")
        .arg(dir)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

/// Every file and folder below `dir` (not following links).
fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        out.push(p.clone());
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            walk(&p, out);
        }
    }
}

fn mode(p: &Path) -> u32 {
    std::fs::symlink_metadata(p).unwrap().mode() & 0o777
}

#[test]
fn iceoryx2_files_are_this_users_alone_and_a_damaged_management_file_is_repaired_or_named() {
    // 1. A live run: its shared memory in /dev/shm and its files under the root folder.
    let dir = scratch("live");
    let mut child = gains()
        .args([
            "train",
            "--steps",
            "1000000",
            "--eval-trials",
            "0",
            "--quiet",
        ])
        .arg("--out")
        .arg(&*dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let rc = loop {
        if let Ok(c) = RunConfig::load(&dir.join("config.toml")) {
            break c;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        assert!(t0.elapsed() < Duration::from_secs(300), "no config.toml");
        std::thread::sleep(Duration::from_millis(50));
    };
    {
        let bus = Bus::<shm_schema::Ipc>::new(&rc.run.prefix, "test-shm").unwrap();
        let sub = bus.subscriber::<Heartbeat>(Channel::Heartbeat).unwrap();
        // Every role beats: every service of the run exists.
        let mut seen = [false; 5];
        while !seen.iter().all(|&s| s) {
            while let Some(h) = sub.receive().unwrap() {
                if h.run == rc.run.run_id && h.role < 5 {
                    seen[h.role as usize] = true;
                }
            }
            assert!(child.try_wait().unwrap().is_none(), "the run ended early");
            assert!(
                t0.elapsed() < Duration::from_secs(300),
                "not every role beats"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let shm: Vec<PathBuf> = std::fs::read_dir(iox::SHM_DIR)
            .unwrap()
            .flatten()
            .filter(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with(&iox::file_prefix())
            })
            .map(|e| e.path())
            .collect();
        assert!(
            shm.len() > 5,
            "the run's shared memory is not under our prefix: {shm:?}"
        );
        assert_eq!(iox::mgmt_files().len(), 1, "{shm:?}");
        for p in &shm {
            assert_eq!(mode(p) & 0o077, 0, "{} is {:o}", p.display(), mode(p));
            assert_eq!(std::fs::metadata(p).unwrap().uid(), unsafe {
                libc::getuid()
            });
        }
        let root = iox::root_dir();
        assert_eq!(mode(&root), 0o700, "{}", root.display());
        let mut files = Vec::new();
        walk(&root, &mut files);
        assert!(!files.is_empty());
        for p in files.iter().filter(|p| p.is_file()) {
            assert_eq!(mode(p) & 0o077, 0, "{} is {:o}", p.display(), mode(p));
        }
    }
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    assert!(child.wait().unwrap().success());

    // 2. Sixteen garbage bytes in the management segment: the next run repairs it.
    let mgmt = iox::mgmt_files().pop().expect("the management segment");
    std::fs::write(&mgmt, [0x5a; 16]).unwrap();
    assert!(matches!(
        iox::inspect(&mgmt).unwrap(),
        iox::Mgmt::Damaged(_)
    ));
    let dir2 = scratch("repaired");
    let o = short_run(&dir2);
    assert!(
        o.status.success(),
        "a run after the damage failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let mgmt = iox::mgmt_files().pop().expect("a new management segment");
    assert_eq!(iox::inspect(&mgmt).unwrap(), iox::Mgmt::Healthy);
    assert_eq!(mode(&mgmt), 0o600);
    // Some process of the run said what it repaired.
    let mut logs = Vec::new();
    walk(&dir2.join("logs"), &mut logs);
    let said = logs
        .iter()
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .any(|t| t.contains("removed the damaged iceoryx2 management file"));
    assert!(said, "no process logged the repair");

    // 3. One that another user owns is not touched: the error names it and the command.
    if unsafe { libc::getuid() } == 0 {
        let nobody = 65534;
        std::os::unix::fs::chown(&mgmt, Some(nobody), Some(nobody)).unwrap();
        let err = Bus::<shm_schema::Ipc>::new("shm-test-foreign", "test")
            .err()
            .map(|e| e.to_string());
        // Ours again before anything else (a concurrent run of this user needs it).
        std::os::unix::fs::chown(&mgmt, Some(0), Some(0)).unwrap();
        let err = err.expect("a foreign management file was accepted");
        let name = mgmt.display().to_string();
        assert!(err.contains(&name), "{err}");
        assert!(err.contains("belongs to user 65534"), "{err}");
        assert!(err.contains(&format!("`rm {name}`")), "{err}");
        std::fs::set_permissions(&mgmt, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(iox::inspect(&mgmt).unwrap(), iox::Mgmt::Healthy);
    }
}
