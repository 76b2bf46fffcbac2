//! Shared by the integration tests.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

/// Removes a test's scratch folder (and its `<dir>.toml` config beside it) when the test
/// passes; a failed test keeps both to look at. Runs leave ~20 MB each (buffers,
/// checkpoints, logs), and the temp dir outlives many test runs on a workstation.
pub struct Cleanup(pub PathBuf);

impl Drop for Cleanup {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
            let _ = std::fs::remove_file(self.0.with_extension("toml"));
        }
    }
}

impl std::ops::Deref for Cleanup {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Cleanup {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<OsStr> for Cleanup {
    fn as_ref(&self) -> &OsStr {
        self.0.as_os_str()
    }
}
