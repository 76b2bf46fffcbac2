//! iceoryx2's settings for every gains process, so that its files belong to this user only.
//!
//! iceoryx2 0.10 keeps its files under one root folder (`/tmp/iceoryx2/` by default) and its
//! shared memory in `/dev/shm`, all named with one prefix (`iox2_`). Its config sets the root
//! and the prefix (`global.root_path`, `global.prefix`) but no permissions: the files it
//! creates are owner-only (0600 shared memory, 0400 static service files) except the global
//! management segment, the node counter behind every node id, which
//! `GlobalManagementSegment::open_or_create` creates with `enable_global_access(true)`
//! (0666) whatever the config says. Sixteen bytes written into it by anyone make every later
//! node creation fail (`UnableToGenerateUniqueNodeId`), and a truncated one makes it spin.
//!
//! So gains uses
//! - its own root `/tmp/iceoryx2-gains-u<uid>/`, created 0700 and refused when it is a
//!   symlink or someone else's;
//! - its own prefix `iox2_gains_u<uid>_`, so no other user's iceoryx2 files are opened;
//! - the management segment made owner-only (chmod 0600) once it exists, checked before
//!   every node is created: a damaged one of ours is removed (iceoryx2 makes a new one; the
//!   counter only needs to differ per process, and node ids also hold the pid and time), one
//!   of another user is named in the error with the command that clears it.

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use iceoryx2::prelude::*;
use iceoryx2_bb_system_types::file_name::FileName;
use iceoryx2_bb_system_types::path::Path as IoxPath;

use crate::SchemaError;

/// Where POSIX shared memory lives on Linux.
pub const SHM_DIR: &str = "/dev/shm";
/// The management segment's name ends so (after the package version).
const MGMT_SUFFIX: &str = ".global_mgmt";

fn uid() -> u32 {
    // SAFETY: getuid cannot fail.
    unsafe { libc::getuid() }
}

/// The prefix of every iceoryx2 file of this user's gains processes.
pub fn file_prefix() -> String {
    format!("iox2_gains_u{}_", uid())
}

/// iceoryx2's root folder for this user's gains processes.
pub fn root_dir() -> PathBuf {
    PathBuf::from(format!("/tmp/iceoryx2-gains-u{}/", uid()))
}

/// The iceoryx2 config of every gains node and listing (root folder and prefix of this user).
pub fn config() -> &'static Config {
    static CONFIG: OnceLock<Config> = OnceLock::new();
    CONFIG.get_or_init(|| {
        let mut c = Config::default();
        c.global.prefix =
            FileName::new(file_prefix().as_bytes()).expect("the prefix is a valid file name");
        let root = root_dir();
        c.global.set_root_path(
            &IoxPath::new(root.to_string_lossy().as_bytes()).expect("the root is a valid path"),
        );
        c
    })
}

/// Creates this user's root folder owner-only, or checks the one there: a symlink, a file or
/// someone else's folder is refused, named, with the command that clears it.
pub fn ensure_root() -> Result<(), SchemaError> {
    let root = root_dir();
    let dir = root.as_path();
    match std::fs::symlink_metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            match std::fs::DirBuilder::new().mode(0o700).create(dir) {
                Ok(()) => {}
                // Another process of this run made it first: check that one below.
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(unsafe_file(dir, &format!("cannot be created ({e})"))),
            }
        }
        Err(e) => return Err(unsafe_file(dir, &format!("cannot be read ({e})"))),
        Ok(_) => {}
    }
    let m = std::fs::symlink_metadata(dir)
        .map_err(|e| unsafe_file(dir, &format!("cannot be read ({e})")))?;
    if !m.file_type().is_dir() {
        return Err(unsafe_file(dir, "is not a folder (a symlink or a file)"));
    }
    if m.uid() != uid() {
        return Err(unsafe_file(
            dir,
            &format!("belongs to user {}, not to you (uid {})", m.uid(), uid()),
        ));
    }
    if m.mode() & 0o077 != 0 {
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
            .map_err(|e| unsafe_file(dir, &format!("cannot be made owner-only ({e})")))?;
    }
    Ok(())
}

fn unsafe_file(path: &Path, why: &str) -> SchemaError {
    SchemaError::Unsafe(format!(
        "{} {why}; gains keeps iceoryx2's files there for you alone: remove it (`rm -rf {}`, \
         with sudo if it is another user's) and start again",
        path.display(),
        path.display()
    ))
}

/// The state of one management segment file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Mgmt {
    /// Ours, readable, with the version its name says.
    Healthy,
    /// Still being initialised by its creator (not yet readable).
    Initialising,
    /// Ours, but its content is not what iceoryx2 wrote (a version that its name does not
    /// say, or too short).
    Damaged(String),
    /// Another user's.
    Foreign(u32),
}

/// This user's management segment files in `/dev/shm`.
pub fn mgmt_files() -> Vec<PathBuf> {
    mgmt_files_in(Path::new(SHM_DIR), &file_prefix())
}

fn mgmt_files_in(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut out: Vec<PathBuf> = rd
        .flatten()
        .filter(|e| {
            let n = e.file_name();
            let n = n.to_string_lossy();
            n.starts_with(prefix) && n.ends_with(MGMT_SUFFIX)
        })
        .map(|e| e.path())
        .collect();
    out.sort();
    out
}

/// The package version iceoryx2 writes first into the segment, from the name's
/// `.<major>_<minor>_<patch>.global_mgmt` (`PackageVersion::to_u64`).
fn version_in_name(name: &str) -> Option<u64> {
    let stem = name.strip_suffix(MGMT_SUFFIX)?;
    let ver = &stem[stem.rfind('.')? + 1..];
    let mut it = ver.split('_').map(|p| p.parse::<u64>().ok());
    let (maj, min, pat) = (it.next()??, it.next()??, it.next()??);
    Some((maj << 32) | (min << 16) | pat)
}

/// Looks at one management segment file.
pub fn inspect(path: &Path) -> Result<Mgmt, std::io::Error> {
    let m = std::fs::symlink_metadata(path)?;
    if m.uid() != uid() {
        return Ok(Mgmt::Foreign(m.uid()));
    }
    if !m.file_type().is_file() {
        return Ok(Mgmt::Damaged("it is not a plain file".into()));
    }
    if m.mode() & 0o400 == 0 {
        return Ok(Mgmt::Initialising);
    }
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let Some(want) = version_in_name(&name) else {
        return Ok(Mgmt::Damaged("its name carries no version".into()));
    };
    let bytes = std::fs::read(path)?;
    if bytes.len() < 8 {
        return Ok(Mgmt::Damaged(format!("it holds {} bytes", bytes.len())));
    }
    let have = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    if have != want {
        return Ok(Mgmt::Damaged(format!(
            "it starts with version {have:#x}, not {want:#x}"
        )));
    }
    Ok(Mgmt::Healthy)
}

/// Checks this user's management segment before a node is made: a damaged one of ours is
/// removed (returns what was repaired), another user's is an error naming it.
pub fn check_mgmt() -> Result<Vec<String>, SchemaError> {
    let mut repaired = Vec::new();
    for path in mgmt_files() {
        let state = match inspect(&path) {
            Ok(s) => s,
            // Gone meanwhile (another process repaired it), or unreadable: iceoryx2 decides.
            Err(_) => continue,
        };
        match state {
            Mgmt::Healthy | Mgmt::Initialising => {}
            Mgmt::Damaged(why) => match std::fs::remove_file(&path) {
                Ok(()) => repaired.push(format!(
                    "removed the damaged iceoryx2 management file {} ({why}); iceoryx2 makes a \
                     new one",
                    path.display()
                )),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(damaged(&path, &format!("{why}; removing it: {e}"))),
            },
            Mgmt::Foreign(owner) => {
                return Err(damaged(
                    &path,
                    &format!("it belongs to user {owner}, not to you (uid {})", uid()),
                ));
            }
        }
    }
    Ok(repaired)
}

fn damaged(path: &Path, why: &str) -> SchemaError {
    SchemaError::Unsafe(format!(
        "iceoryx2's management file {} cannot be used: {why}. Clear it with `rm {}` (with sudo \
         if it is another user's; no gains run of yours may be running) and start again",
        path.display(),
        path.display()
    ))
}

/// Makes this user's management segment owner-only (iceoryx2 creates it 0666).
pub fn secure_mgmt() -> Result<(), SchemaError> {
    for path in mgmt_files() {
        let Ok(m) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        if m.uid() == uid() && m.file_type().is_file() && m.mode() & 0o077 != 0 {
            // Keep the owner's bits (write-only while its creator initialises it).
            let mode = m.mode() & 0o700;
            match std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    return Err(damaged(&path, &format!("making it owner-only failed: {e}")));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_version_comes_from_the_name() {
        assert_eq!(
            version_in_name("iox2_gains_u0_9204dd_node.0_10_0.global_mgmt"),
            Some(10 << 16)
        );
        assert_eq!(
            version_in_name("x.1_2_3.global_mgmt"),
            Some((1 << 32) | (2 << 16) | 3)
        );
        assert_eq!(version_in_name("x.global_mgmt"), None);
        assert_eq!(version_in_name("x.a_b_c.global_mgmt"), None);
    }

    #[test]
    fn damaged_and_healthy_segments_are_told_apart() {
        let dir = std::env::temp_dir().join(format!("gains-iox-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("pre_abc_node.0_10_0.global_mgmt");
        let mut good = (10u64 << 16).to_le_bytes().to_vec();
        good.extend([3, 0, 0, 0, 0, 0, 0, 0]);
        std::fs::write(&p, &good).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(mgmt_files_in(&dir, "pre_"), vec![p.clone()]);
        assert!(mgmt_files_in(&dir, "other_").is_empty());
        assert_eq!(inspect(&p).unwrap(), Mgmt::Healthy);
        std::fs::write(&p, [0xa5; 16]).unwrap();
        assert!(matches!(inspect(&p).unwrap(), Mgmt::Damaged(w) if w.contains("version")));
        std::fs::write(&p, b"").unwrap();
        assert!(matches!(inspect(&p).unwrap(), Mgmt::Damaged(w) if w.contains("0 bytes")));
        // Write-only: its creator is still initialising it.
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o200)).unwrap();
        assert_eq!(inspect(&p).unwrap(), Mgmt::Initialising);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
