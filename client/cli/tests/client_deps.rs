//! The client library stands alone: `foresight-client` must not depend on the daemon
//! (`foresight-server`), directly or through another workspace crate, nor on the crates
//! only the `foresight` CLI needs. Read from `cargo metadata`, so a dependency added to any
//! manifest is caught.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// The workspace's packages by name, from `cargo metadata --no-deps`.
fn workspace_packages() -> HashMap<String, Value> {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../Cargo.toml");
    let out = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .arg("--manifest-path")
        .arg(&manifest)
        .output()
        .expect("run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON");
    meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| (p["name"].as_str().expect("name").to_string(), p.clone()))
        .collect()
}

/// Names of `package`'s dependencies of the given kinds (`None`: normal; `Some("dev")`).
fn deps(package: &Value, kinds: &[Option<&str>]) -> Vec<String> {
    package["dependencies"]
        .as_array()
        .expect("dependencies")
        .iter()
        .filter(|d| kinds.contains(&d["kind"].as_str()))
        .map(|d| d["name"].as_str().expect("dependency name").to_string())
        .collect()
}

/// Every crate `root`'s build links: its dependencies of `root_kinds`, then the normal
/// dependencies of the workspace crates among them, transitively.
fn closure(
    packages: &HashMap<String, Value>,
    root: &str,
    root_kinds: &[Option<&str>],
) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = deps(&packages[root], root_kinds);
    while let Some(name) = todo.pop() {
        if seen.insert(name.clone()) {
            if let Some(p) = packages.get(&name) {
                todo.extend(deps(p, &[None]));
            }
        }
    }
    seen
}

#[test]
fn client_library_does_not_depend_on_the_server_or_cli_crates() {
    let packages = workspace_packages();
    assert!(
        packages.contains_key("foresight-client"),
        "foresight-client in the workspace"
    );
    let direct = deps(&packages["foresight-client"], &[None]);
    // Guards the reading of the metadata: an empty list would pass vacuously.
    assert!(direct.iter().any(|d| d == "foresight-proto"), "{direct:?}");
    assert!(
        !direct.iter().any(|d| d == "foresight-server"),
        "foresight-client depends on foresight-server: {direct:?}"
    );
    let all = closure(&packages, "foresight-client", &[None]);
    for forbidden in [
        "foresight-server",
        "clap",
        "indicatif",
        "plotters",
        "tracing-subscriber",
    ] {
        assert!(
            !all.contains(forbidden),
            "foresight-client depends on {forbidden} (directly or through a workspace crate): {all:?}"
        );
    }
}

#[test]
fn client_tests_do_not_build_the_server() {
    let packages = workspace_packages();
    let all = closure(&packages, "foresight-client", &[None, Some("dev")]);
    assert!(all.contains("foresight-testkit"), "{all:?}");
    assert!(
        !all.contains("foresight-server"),
        "the client's tests pull in foresight-server: {all:?}"
    );
}
