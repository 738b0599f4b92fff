//! Every daemon configuration shipped in `deploy/` parses, and each agent it declares
//! resolves to a valid spec with a buildable model (what `foresightd --config` does first).

#![cfg(feature = "service")]

use std::path::PathBuf;

use foresight_server::agent::{build_model, resolve_spec};
use foresight_server::service::DaemonConfig;

fn deploy_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

#[test]
fn shipped_configs_parse_and_their_agents_resolve() {
    let mut files = vec![deploy_dir().join("foresightd.toml")];
    for e in std::fs::read_dir(deploy_dir().join("examples")).unwrap() {
        files.push(e.unwrap().path());
    }
    let mut agents = 0;
    for f in &files {
        let cfg = DaemonConfig::load(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        for a in &cfg.agents {
            let spec = resolve_spec(a.clone())
                .unwrap_or_else(|e| panic!("{}: agent {}: {e}", f.display(), a.name));
            build_model(&spec).unwrap_or_else(|e| panic!("{}: {}: {e}", f.display(), a.name));
            agents += 1;
        }
    }
    assert!(
        files.len() >= 4 && agents >= 3,
        "{files:?}: {agents} agents"
    );
    // The RAZER example asks for noisy ground-truth particles.
    let razer =
        DaemonConfig::load(&deploy_dir().join("examples/three-bridges-razer.toml")).unwrap();
    assert_eq!(razer.agents[0].planner.ground_truth_particles, 3);
}
