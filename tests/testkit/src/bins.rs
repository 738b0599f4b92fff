//! Where the workspace's binaries are.

use std::path::{Path, PathBuf};

/// The profile directory (`target/release` or `target/debug`) the running test was built
/// into: test executables live in `target/<profile>/deps/`.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps")
        .to_path_buf()
}

/// Path of the workspace binary `name`: `$var` if set, else `name` in the running test's
/// profile directory, else in the workspace's `target/release`.
///
/// Panics with what to build when none exists.
pub fn binary(name: &str, var: &str) -> PathBuf {
    if let Some(p) = std::env::var_os(var) {
        return PathBuf::from(p);
    }
    let candidates = [
        profile_dir().join(name),
        // The testkit is `<workspace>/tests/testkit`.
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../target/release")
            .join(name),
    ];
    for c in &candidates {
        if c.exists() {
            return c.clone();
        }
    }
    panic!(
        "{name} not found at {candidates:?}: build the binaries first \
         (cargo build --release --bins) or set {var}"
    );
}

/// Path of `foresightd` (`$FORESIGHTD` overrides).
pub fn foresightd() -> PathBuf {
    binary("foresightd", "FORESIGHTD")
}

/// Path of the `foresight` CLI (`$FORESIGHT_CLI` overrides).
pub fn foresight_cli() -> PathBuf {
    binary("foresight", "FORESIGHT_CLI")
}
