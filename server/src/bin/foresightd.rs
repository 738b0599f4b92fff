//! `foresightd`: the Foresight planning daemon.

use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use foresight_server::service::config::FsyncMode;
use foresight_server::service::{Daemon, DaemonConfig, Mode};

/// Hosts learned ensembles and model-predictive controllers and answers
/// observation → action queries over Zenoh.
#[derive(Debug, Parser)]
#[command(name = "foresightd", version)]
struct Args {
    /// Config file (TOML, or JSON5 with a .json5/.json extension).
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Endpoint to listen on (repeatable; replaces the config's list).
    #[arg(long)]
    listen: Vec<String>,
    /// Endpoint to connect to (repeatable; replaces the config's list).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh configuration file (JSON5: TLS, authentication, access control…) merged under
    /// Foresight's own settings; replaces the config's `zenoh_config`.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Zenoh mode: peer, router or client.
    #[arg(long)]
    mode: Option<Mode>,
    /// Data directory.
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Key-expression prefix.
    #[arg(long)]
    prefix: Option<String>,
    /// This daemon's name among several behind one router (agents are then created
    /// through `<prefix>/admin/daemons/<instance>/agents`).
    #[arg(long)]
    instance: Option<String>,
    /// Log filter, e.g. `info` or `foresight_server=debug`.
    #[arg(long)]
    log_level: Option<String>,
    /// Logs as JSON lines.
    #[arg(long)]
    log_json: bool,
    /// Planning threads (0 = all cores but `--training-cores`).
    #[arg(long)]
    compute_threads: Option<usize>,
    /// Cores kept free of planning for the training workers (with compute_threads = 0).
    #[arg(long)]
    training_cores: Option<usize>,
    /// `nice` increment of the training threads (0 = same priority as acting).
    #[arg(long)]
    trainer_nice: Option<i32>,
    /// Linux: training threads in the SCHED_IDLE class too (`true` or `false`).
    #[arg(long)]
    trainer_sched_idle: Option<bool>,
    /// When ingests are fsynced: `always` (one fsync each) or `group` (group commit).
    #[arg(long)]
    fsync: Option<FsyncMode>,
    /// Group commit: extra wait (µs) for more ingests before a group's fsync.
    #[arg(long)]
    group_commit_window_us: Option<u64>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut cfg = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        None => DaemonConfig::default(),
    };
    if !args.listen.is_empty() {
        cfg.listen = args.listen.clone();
    }
    if !args.connect.is_empty() {
        cfg.connect = args.connect.clone();
    }
    if let Some(z) = &args.zenoh_config {
        cfg.zenoh_config = Some(z.clone());
    }
    if let Some(m) = args.mode {
        cfg.mode = m;
    }
    if let Some(d) = &args.data_dir {
        cfg.data_dir = d.clone();
    }
    if let Some(p) = &args.prefix {
        cfg.prefix = p.clone();
    }
    if let Some(i) = &args.instance {
        cfg.instance = Some(i.clone());
    }
    if let Some(l) = &args.log_level {
        cfg.log_level = l.clone();
    }
    if let Some(t) = args.compute_threads {
        cfg.compute_threads = t;
    }
    if let Some(t) = args.training_cores {
        cfg.training_cores = t;
    }
    if let Some(n) = args.trainer_nice {
        cfg.trainer_nice = n;
    }
    if let Some(i) = args.trainer_sched_idle {
        cfg.trainer_sched_idle = i;
    }
    if let Some(f) = args.fsync {
        cfg.store.fsync = f;
    }
    if let Some(w) = args.group_commit_window_us {
        cfg.store.group_commit_window_us = w;
    }
    cfg.log_json |= args.log_json;
    init_logging(&cfg.log_level, cfg.log_json)?;

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let daemon = Daemon::start(cfg).await?;
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: shutting down"),
            _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        }
        daemon.shutdown(Duration::from_secs(10)).await
    })
}

fn init_logging(filter: &str, json: bool) -> anyhow::Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .map_err(|e| anyhow::anyhow!("log level {filter:?}: {e}"))?;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
    Ok(())
}
