//! # bellows-e2e
//!
//! The end-to-end suite (in `tests/`) and the `bellows-bench` binary, which
//! drive bellows from outside over its real paths. This library holds the
//! helpers they share.

use std::path::PathBuf;

/// The path of a workspace binary built beside the running test executable.
///
/// `CARGO_BIN_EXE_*` is only set for a package's own binaries, so tests that
/// need another crate's binary as a real process (e.g. to SIGKILL it) look in
/// the target directory the test executable was built into.
pub fn workspace_bin(name: &str) -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    // target/<profile>/deps/<test-binary> → target/<profile>/<name>
    let dir = exe.parent()?.parent()?;
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    path.is_file().then_some(path)
}
