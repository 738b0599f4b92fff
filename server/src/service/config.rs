//! The daemon's configuration: a TOML or JSON5 file plus command-line overrides.

use std::path::{Path, PathBuf};

use foresight_proto::AgentSpec;
use serde::{Deserialize, Serialize};

pub use crate::resources::Limits;
pub use crate::store::{FsyncMode, StoreConfig};

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// A peer (default): talks directly to the peers and routers it connects to or that
    /// connect to it.
    #[default]
    Peer,
    /// A router: also routes between its clients and peers.
    Router,
    /// A client: needs a router or peer to connect to.
    Client,
}

impl Mode {
    /// Zenoh's name for the mode.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Router => "router",
            Mode::Client => "client",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "peer" => Ok(Mode::Peer),
            "router" => Ok(Mode::Router),
            "client" => Ok(Mode::Client),
            _ => Err(format!("mode {s:?} is not one of peer, router, client")),
        }
    }
}

/// The default listen endpoint: loopback only.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// Everything `foresightd` is configured with.
///
/// ```toml
/// mode = "peer"
/// listen = ["tcp/127.0.0.1:7447"]
/// connect = []
/// multicast_scouting = false
/// prefix = "foresight"
/// data_dir = "foresight-data"
/// compute_threads = 0        # 0 = all cores but training_cores
/// training_cores = 1         # cores kept for the training workers
/// pin_cores = true           # Linux: training threads on those cores, planning on the rest
/// trainer_nice = 10          # training threads run at lower priority than acting
/// trainer_sched_idle = false # Linux: SCHED_IDLE instead (starves on a loaded machine)
/// heavy_nice = 10            # planning steps over limits.heavy_step_flops run at this nice
///
/// [store]                    # how ingests are made durable (acknowledged = fsynced)
/// fsync = "group"            # "always": one fsync per ingest; "group": group commit
/// group_commit_window_us = 0 # extra wait for more ingests before a group's fsync
///
/// [limits]                   # what one agent may cost (see `Limits`)
/// max_step_flops = 2e11
/// max_agents = 64
///
/// [[agents]]
/// name = "pendulum"
/// env = "pendulum"
/// planner = { kind = "icem", budget = 300, horizon = 30 }
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// Zenoh mode.
    pub mode: Mode,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Multicast scouting (off by default: nothing leaves the machine unless configured).
    pub multicast_scouting: bool,
    /// Key-expression prefix.
    pub prefix: String,
    /// This daemon's name among several behind one router (an agent name's syntax). With
    /// it, agents are created through `<prefix>/admin/daemons/<instance>/agents` only; a
    /// creation on the shared `<prefix>/admin/agents`, which every daemon receives, is
    /// refused with a pointer to that key, so one request never creates an agent on each.
    pub instance: Option<String>,
    /// Data directory (one sub-directory per agent).
    pub data_dir: PathBuf,
    /// Planning threads (0 = all cores but `training_cores`, see
    /// [`DaemonConfig::planning_threads`]).
    pub compute_threads: usize,
    /// Cores kept free of planning for the training workers when `compute_threads` is 0.
    /// Training on the cores that plan slows acting by far more than its CPU share (it
    /// evicts the planner's weights from the core's L2 cache), so by default one core is
    /// the trainer's. 0 lets planning use every core (e.g. a daemon hosting only
    /// ground-truth agents).
    pub training_cores: usize,
    /// Linux, with `compute_threads` = 0: the training threads run on the last
    /// `training_cores` CPUs only, and every other thread of the process (the planning and
    /// io pools, Zenoh's, and an embedding application's) on the others (see
    /// [`crate::affinity`]): a thread that answers `act` on a core a trainer holds is
    /// late by milliseconds, whatever the trainer's priority.
    pub pin_cores: bool,
    /// Threads for ingest, status, config and admin queries.
    pub io_threads: usize,
    /// Largest number of `act` queries queued or running before new ones are refused with
    /// `unavailable`.
    pub max_inflight_acts: usize,
    /// `nice` increment of the training threads (0–19): training runs at a lower priority
    /// than acting so that `act` latency does not depend on whether a job is running.
    pub trainer_nice: i32,
    /// Linux: the training threads also run in the `SCHED_IDLE` class, so they only get a
    /// core no planning (or any normal) thread wants and are preempted as soon as one wakes;
    /// `nice` alone still leaves them a share of a contended core and a wake-up delay.
    /// Off by default: in `SCHED_IDLE` the trainer also yields to *every other process*,
    /// so on a machine loaded by anything else it starves and the model falls behind the
    /// data. Turn it on where the daemon has the machine to itself and act latency matters.
    pub trainer_sched_idle: bool,
    /// `nice` increment (0–19) of the heavy planning pool, where steps priced above
    /// `limits.heavy_step_flops` run (as many threads as the planning pool).
    pub heavy_nice: i32,
    /// Log filter (`tracing` env-filter syntax).
    pub log_level: String,
    /// Logs as JSON lines.
    pub log_json: bool,
    /// How the replay logs are `fsync`ed (`[store]`; see [`StoreConfig`]).
    pub store: StoreConfig,
    /// What agents may cost (`[limits]`; see [`Limits`]): checked at creation, config patch
    /// and when a persisted spec is loaded.
    pub limits: Limits,
    /// A Zenoh configuration file (JSON5) merged under the settings above: everything Zenoh
    /// offers (TLS, mutual TLS, user/password authentication, `access_control`, interfaces)
    /// is set there, while `mode`, `listen`, `connect` and `multicast_scouting` of this file
    /// win. A relative path is relative to the directory of the daemon's config file.
    pub zenoh_config: Option<PathBuf>,
    /// Agents to host (an agent's persisted spec in the data directory wins over this).
    pub agents: Vec<AgentSpec>,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Peer,
            listen: vec![DEFAULT_LISTEN.to_string()],
            connect: Vec::new(),
            multicast_scouting: false,
            prefix: foresight_proto::keys::DEFAULT_PREFIX.to_string(),
            instance: None,
            data_dir: PathBuf::from("foresight-data"),
            compute_threads: 0,
            training_cores: 1,
            pin_cores: true,
            io_threads: 2,
            max_inflight_acts: 1024,
            trainer_nice: 10,
            trainer_sched_idle: false,
            heavy_nice: 10,
            log_level: "info".to_string(),
            log_json: false,
            store: StoreConfig::default(),
            limits: Limits::default(),
            zenoh_config: None,
            agents: Vec::new(),
        }
    }
}

impl DaemonConfig {
    /// Reads a config file: `.json5`/`.json` as JSON5, anything else as TOML.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read config {}: {e}", path.display()))?;
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let mut cfg: Self = if ext == "json5" || ext == "json" {
            json5::from_str(&text)
                .map_err(|e| anyhow::anyhow!("config {} (JSON5): {e}", path.display()))?
        } else {
            toml::from_str(&text)
                .map_err(|e| anyhow::anyhow!("config {} (TOML): {e}", path.display()))?
        };
        if let (Some(z), Some(dir)) = (&cfg.zenoh_config, path.parent()) {
            if z.is_relative() {
                cfg.zenoh_config = Some(dir.join(z));
            }
        }
        Ok(cfg)
    }

    /// Threads of the planning pool: `compute_threads`, or if that is 0, the cores of this
    /// machine minus `training_cores` (at least 1).
    pub fn planning_threads(&self) -> usize {
        if self.compute_threads > 0 {
            return self.compute_threads;
        }
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        cores.saturating_sub(self.training_cores).max(1)
    }

    /// The Zenoh configuration: the `zenoh_config` file if any, then explicit endpoints and
    /// multicast scouting as configured here.
    pub fn zenoh(&self) -> anyhow::Result<zenoh::Config> {
        let mut c = match &self.zenoh_config {
            Some(p) => zenoh::Config::from_file(p)
                .map_err(|e| anyhow::anyhow!("zenoh config file {}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
        };
        set(&mut c, "mode", format!("{:?}", self.mode.as_str()))?;
        set(
            &mut c,
            "listen/endpoints",
            serde_json::to_string(&self.listen)?,
        )?;
        set(
            &mut c,
            "connect/endpoints",
            serde_json::to_string(&self.connect)?,
        )?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planning_threads_keep_the_training_cores_free() {
        let cores = std::thread::available_parallelism().unwrap().get();
        let mut c = DaemonConfig::default();
        assert_eq!(c.training_cores, 1);
        assert_eq!(c.planning_threads(), (cores - 1).max(1));
        c.training_cores = 0;
        assert_eq!(c.planning_threads(), cores);
        c.training_cores = cores + 5;
        assert_eq!(c.planning_threads(), 1);
        c.compute_threads = 3;
        assert_eq!(c.planning_threads(), 3);
    }

    #[test]
    fn toml_and_json5_agree() {
        let toml_text = r#"
            listen = ["tcp/127.0.0.1:9000"]
            prefix = "lab"
            [store]
            fsync = "always"
            group_commit_window_us = 250
            [[agents]]
            name = "p"
            env = "pendulum"
            planner = { kind = "random_shooting", budget = 500 }
        "#;
        let json5_text = r#"{
            listen: ["tcp/127.0.0.1:9000"], prefix: "lab",
            store: { fsync: "always", group_commit_window_us: 250 },
            agents: [{ name: "p", env: "pendulum", planner: { kind: "random_shooting", budget: 500 } }],
        }"#;
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.toml");
        let b = dir.path().join("b.json5");
        std::fs::write(&a, toml_text).unwrap();
        std::fs::write(&b, json5_text).unwrap();
        let ca = DaemonConfig::load(&a).unwrap();
        let cb = DaemonConfig::load(&b).unwrap();
        assert_eq!(ca, cb);
        assert_eq!(ca.agents[0].planner.budget, 500);
        assert_eq!(ca.store.fsync, FsyncMode::Always);
        assert_eq!(ca.store.group_commit_window_us, 250);
        assert_eq!(
            ca.store.group_commit_max_records,
            StoreConfig::default().group_commit_max_records
        );
        assert_eq!(DaemonConfig::default().store.fsync, FsyncMode::Group);
        assert!(!ca.multicast_scouting);
        ca.zenoh().unwrap();
        let bad = dir.path().join("c.toml");
        std::fs::write(&bad, "listen = 3").unwrap();
        assert!(DaemonConfig::load(&bad).is_err());
        std::fs::write(&bad, "[store]\nfsync = \"sometimes\"").unwrap();
        assert!(DaemonConfig::load(&bad).is_err());
    }

    #[test]
    fn a_zenoh_file_is_merged_under_foresights_settings() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("z.json5"),
            r#"{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:1"] },
                 transport: { link: { tls: { root_ca_certificate: "ca.pem" } } } }"#,
        )
        .unwrap();
        let cfg_path = dir.path().join("d.toml");
        std::fs::write(
            &cfg_path,
            "zenoh_config = \"z.json5\"\nconnect = [\"tls/h:2\"]",
        )
        .unwrap();
        let cfg = DaemonConfig::load(&cfg_path).unwrap();
        // Relative to the daemon's config file.
        assert_eq!(cfg.zenoh_config, Some(dir.path().join("z.json5")));
        let z = cfg.zenoh().unwrap();
        // Zenoh's own options come from the file ...
        assert_eq!(
            z.get_json("transport/link/tls/root_ca_certificate")
                .unwrap(),
            "\"ca.pem\""
        );
        // ... mode, endpoints and scouting from Foresight's config.
        assert_eq!(z.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(
            z.get_json("listen/endpoints").unwrap(),
            format!("[\"{DEFAULT_LISTEN}\"]")
        );
        assert_eq!(z.get_json("connect/endpoints").unwrap(), "[\"tls/h:2\"]");
        let missing = DaemonConfig {
            zenoh_config: Some(dir.path().join("absent.json5")),
            ..DaemonConfig::default()
        };
        assert!(missing
            .zenoh()
            .unwrap_err()
            .to_string()
            .contains("absent.json5"));
    }
}
