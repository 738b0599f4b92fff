//! `foresight`: the command-line client of `foresightd`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use foresight_cli::free_port;
use foresight_client::runner::{run_episodes, EpisodeReport, RunOptions};
use foresight_client::{Client, ClientConfig, DEFAULT_ENDPOINT};
use foresight_proto::{ActMode, AgentSpec, AgentStatus, PlannerKind};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

#[derive(Debug, Parser)]
#[command(
    name = "foresight",
    version,
    about = "Query and drive foresightd planning agents"
)]
struct Cli {
    /// Daemon endpoint to connect to (repeatable).
    #[arg(long, global = true)]
    connect: Vec<String>,
    /// Key prefix the daemon serves under.
    #[arg(long, global = true, default_value = "foresight")]
    prefix: String,
    /// Reply timeout in milliseconds.
    #[arg(long, global = true, default_value_t = 10_000)]
    timeout_ms: u64,
    /// One JSON object per result line instead of human output.
    #[arg(long, global = true)]
    json: bool,
    /// Zenoh mode of the client session: `peer`, or `client` (through a router).
    #[arg(long, global = true, default_value = "peer")]
    mode: String,
    /// Zenoh configuration file (JSON5: TLS certificates, user/password, …) merged under
    /// the options above.
    #[arg(long, global = true, env = "FORESIGHT_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Start an embedded daemon with a pendulum agent and run the simulator client on it.
    Demo {
        /// Episodes to run.
        #[arg(long, default_value_t = 3)]
        episodes: u32,
        /// Seed of the first episode.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Planning budget (trajectories per step).
        #[arg(long, default_value_t = 1000)]
        budget: u32,
    },
    /// Run episodes of an environment against a daemon's agent (the simulator client).
    Run {
        /// Environment (`foresight envs` lists them), e.g. `pendulum`.
        #[arg(long)]
        env: String,
        /// Agent name.
        #[arg(long)]
        agent: String,
        /// Episodes to run.
        #[arg(long, default_value_t = 1)]
        episodes: u32,
        /// Seed of the first episode.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Cap on steps per episode.
        #[arg(long)]
        max_steps: Option<u32>,
        /// Planning deadline per step, in milliseconds.
        #[arg(long)]
        deadline_ms: Option<f64>,
        /// Do not stream transitions to the daemon.
        #[arg(long)]
        no_ingest: bool,
        /// After each episode, wait up to this many seconds for the daemon to retrain on it.
        #[arg(long, value_name = "SECONDS")]
        wait_training: Option<f64>,
        /// Also write the episode returns as an SVG plot to this file (for a CWYC agent: its
        /// competence per task over environment steps).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Which controller answers: `auto` (the agent's schedule: the planner, or the
        /// APEX schedule of an agent with a policy), `plan`, or `policy` (the policy alone).
        #[arg(long, default_value = "auto", value_parser = parse_act_mode)]
        act_mode: ActMode,
        /// CWYC agents: make every trial's final task this task space (goals drawn by the
        /// environment, seeded); default: the agent's scheduler picks.
        #[arg(long)]
        task: Option<u32>,
        /// Id of the first episode, later ones counting up from it. The daemon seeds each
        /// planning step from the agent's seed, the episode id and the step, so with
        /// `--seed` this makes a run repeatable; default: random, so that clients do not
        /// share ids.
        #[arg(long, value_name = "ID")]
        episode_base: Option<u64>,
    },
    /// Ask an agent for one action.
    Act {
        /// Agent name.
        #[arg(long)]
        agent: String,
        /// Observation, comma-separated.
        #[arg(long, allow_hyphen_values = true)]
        obs: String,
        /// Episode id.
        #[arg(long, default_value_t = 0)]
        episode: u64,
        /// Step index.
        #[arg(long, default_value_t = 0)]
        step: u32,
    },
    /// Print agent status (all agents without --agent).
    Status {
        /// Agent name.
        #[arg(long)]
        agent: Option<String>,
    },
    /// Create an agent from a spec file (TOML or JSON).
    Create {
        /// Spec file.
        spec: PathBuf,
        /// The daemon to create it on, where several serve the prefix (its `instance`).
        #[arg(long)]
        daemon: Option<String>,
    },
    /// Delete an agent; its data directory is kept aside in the daemon's
    /// `agents/.deleted/` unless --remove-data.
    Delete {
        /// Agent name.
        name: String,
        /// Also remove its data (replay log, checkpoints) instead of keeping it aside.
        #[arg(long)]
        remove_data: bool,
    },
    /// List the environments with their observation and action specs.
    Envs,
    /// Reproduce a comparison of the thesis on our environments: writes `report.md`, the
    /// raw JSON of every cell and SVG plots into `--out`, prints the table. Resumable: a
    /// rerun with the same `--out` skips the finished cells.
    Experiment {
        /// Experiment name (`foresight experiment list` names them), or `all` for every
        /// experiment and an index page.
        name: String,
        /// Seeds per cell (default: the experiment's, 5 at full size).
        #[arg(long)]
        seeds: Option<u32>,
        /// Output directory (default `experiments/NAME`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Test size: fewer settings, seeds and steps (a few CPU-minutes each).
        #[arg(long)]
        quick: bool,
    },
    /// Run a Zenoh router (no agents) from a Zenoh configuration file (`--zenoh-config`;
    /// e.g. `deploy/secure/router.json5`) until SIGINT/SIGTERM, for machines without
    /// `zenohd`. `--listen` replaces the file's listen endpoints.
    Router {
        /// Endpoint to listen on (repeatable).
        #[arg(long)]
        listen: Vec<String>,
    },
    /// Relay TCP connections from `--listen` to `--to`, delaying every byte by `--delay-ms`
    /// each way, until SIGINT/SIGTERM: link delay without root or `tc netem`, to try a
    /// deployment under latency. Bytes pass untouched, so TLS runs end to end.
    Relay {
        /// Address to listen on, e.g. `127.0.0.1:17447`.
        #[arg(long)]
        listen: std::net::SocketAddr,
        /// Address to relay to, e.g. a router's `127.0.0.1:7447`.
        #[arg(long)]
        to: std::net::SocketAddr,
        /// Delay added to each direction, milliseconds.
        #[arg(long, default_value_t = 0.0)]
        delay_ms: f64,
    },
    /// Benchmarks (tables, or JSON lines with --json); figures are ratios against baselines
    /// measured in the same run.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Environment steps per second, single-threaded and on all cores.
    Envs {
        /// Steps per measurement.
        #[arg(long, default_value_t = 200_000)]
        steps: u64,
        /// Threads of the multi-threaded measurement (0 = all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// A CWYC agent on an embedded daemon: served-loop steps/s and act latency with its
    /// trainer idle vs busy, and SAC update throughput against the sgemm peak.
    Cwyc {
        /// Served-loop steps per phase.
        #[arg(long, default_value_t = 1000)]
        steps: u32,
        /// The agent's `cwyc.config` as JSON (empty = Table B.1).
        #[arg(long, default_value = "")]
        config: String,
    },
    /// Ensemble forward / rollout / training throughput against this machine's sgemm peak.
    Model {
        /// Minimum measuring time per row, seconds.
        #[arg(long, default_value_t = 1.0)]
        min_seconds: f64,
    },
    /// `act` latency with the trainer idle vs busy, and the daemon's overhead per query
    /// against a raw Zenoh round trip, on an embedded daemon.
    Serve {
        /// Timed `act` queries per phase.
        #[arg(long, default_value_t = 300)]
        queries: u32,
        /// Run the daemon's training threads in SCHED_IDLE (Linux; `trainer_sched_idle`).
        #[arg(long)]
        trainer_sched_idle: bool,
        /// Planning threads of the embedded daemon (`compute_threads`; 0 = all cores but
        /// the one kept for training, `training_cores`).
        #[arg(long, default_value_t = 0)]
        compute_threads: usize,
        /// Measure instead what an attacker costs well-behaved clients: their act p99
        /// alone and while agents are created and patched at the largest sizes the
        /// limits allow, and the peak RSS against what the limits allow.
        #[arg(long)]
        adversarial: bool,
        /// Well-behaved clients (with `--adversarial`).
        #[arg(long, default_value_t = 8)]
        clients: u32,
        /// Seconds per phase (with `--adversarial`).
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
    },
    /// Policy inference rows/s against the single-thread sgemm peak, and `act` in `policy`
    /// mode against `plan` mode through an embedded daemon.
    Policy {
        /// Minimum measuring time per kernel row, seconds.
        #[arg(long, default_value_t = 1.0)]
        min_seconds: f64,
        /// Timed `act` queries per mode.
        #[arg(long, default_value_t = 300)]
        queries: u32,
        /// Policy hidden layers (Table C.5: 3).
        #[arg(long, default_value_t = 3)]
        hidden_layers: u32,
        /// Policy hidden width (Table C.5: 128).
        #[arg(long, default_value_t = 128)]
        hidden_width: u32,
    },
    /// `act` round trip through a router with the secure deployment (TLS, mutual TLS,
    /// passwords, access control) against plain TCP, on loopback with emulated link delay
    /// (a delaying relay); ratios and time above the emulated round trip.
    Router {
        /// Output directory of `deploy/secure/make-dev-certs.sh DIR` (default: made now in
        /// a temporary directory by that script, run from the repository's root).
        #[arg(long)]
        secure_dir: Option<PathBuf>,
        /// One-way delays of the client's link, milliseconds, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = [0.0f64, 5.0, 20.0])]
        delays_ms: Vec<f64>,
        /// Timed acts per side and delay.
        #[arg(long, default_value_t = 200)]
        queries: u32,
    },
    /// iCEM planning steps on the learned ensemble at HalfCheetah sizes.
    Plan {
        /// Minimum measuring time per row, seconds.
        #[arg(long, default_value_t = 1.0)]
        min_seconds: f64,
        /// iCEM budgets to measure (thesis Table 4.1), comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = [100u32, 300, 1000])]
        budgets: Vec<u32>,
        /// Particles per candidate to measure, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = [5u32, 20])]
        particles: Vec<u32>,
        /// Plan without the PETSUS mean path (P instead of P + E network rows per
        /// candidate and step), as a plain PETS planner does.
        #[arg(long)]
        pets: bool,
        /// Ensemble members.
        #[arg(long, default_value_t = 5)]
        members: u32,
        /// Hidden layers per member (the thesis' Table D.1 ensemble: 6).
        #[arg(long, default_value_t = 4)]
        hidden_layers: u32,
        /// Hidden width (Table D.1: 400).
        #[arg(long, default_value_t = 200)]
        hidden_width: u32,
    },
}

fn client_config(cli: &Cli) -> ClientConfig {
    ClientConfig {
        connect: if cli.connect.is_empty() {
            vec![DEFAULT_ENDPOINT.to_string()]
        } else {
            cli.connect.clone()
        },
        prefix: cli.prefix.clone(),
        timeout: Duration::from_millis(cli.timeout_ms),
        mode: cli.mode.clone(),
        zenoh_config: cli.zenoh_config.clone(),
        ..ClientConfig::default()
    }
}

/// `foresight relay`: a delaying TCP relay until SIGINT/SIGTERM.
async fn relay(
    listen: std::net::SocketAddr,
    to: std::net::SocketAddr,
    delay_ms: f64,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        delay_ms.is_finite() && delay_ms >= 0.0,
        "--delay-ms must be a non-negative number of milliseconds"
    );
    let delay = Duration::from_secs_f64(delay_ms / 1e3);
    let relay = foresight_cli::relay::Relay::start(listen, to, delay)
        .with_context(|| format!("cannot listen on {listen}"))?;
    eprintln!(
        "relay listening on {} → {to}, {delay_ms} ms each way",
        relay.local_addr()
    );
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    Ok(())
}

/// `foresight router`: a Zenoh session in router mode, configured from the file.
async fn router(cli: &Cli, listen: &[String]) -> anyhow::Result<()> {
    let zc = foresight_cli::router::config(cli.zenoh_config.as_deref(), listen)?;
    let session = zenoh::open(zc)
        .await
        .map_err(|e| anyhow::anyhow!("cannot start the router: {e}"))?;
    eprintln!("router {} running", session.zid());
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))
}

/// Restores the default `SIGPIPE` action, so that `foresight … | head` ends quietly when the
/// reader goes away, as Unix tools do, instead of panicking in `println!` (Rust ignores
/// `SIGPIPE` by default).
fn default_sigpipe() {
    #[cfg(unix)]
    {
        extern "C" {
            fn signal(signum: i32, handler: usize) -> usize;
        }
        const SIGPIPE: i32 = 13;
        const SIG_DFL: usize = 0;
        // SAFETY: plain libc call at start-up, before any thread is spawned.
        unsafe {
            signal(SIGPIPE, SIG_DFL);
        }
    }
}

fn main() {
    default_sigpipe();
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_env("FORESIGHT_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,zenoh=error"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("tokio runtime");
    if let Err(e) = rt.block_on(run(cli)) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Demo {
            episodes,
            seed,
            budget,
        } => demo(&cli, *episodes, *seed, *budget).await,
        Command::Run {
            env,
            agent,
            episodes,
            seed,
            max_steps,
            deadline_ms,
            no_ingest,
            wait_training,
            plot,
            act_mode,
            task,
            episode_base,
        } => {
            let client = Client::connect(&client_config(&cli)).await?;
            let opts = RunOptions {
                episodes: *episodes,
                seed: *seed,
                max_steps: *max_steps,
                ingest: !no_ingest,
                deadline_us: deadline_ms.map(|ms| (ms * 1e3) as u64),
                wait_training: wait_training.map(Duration::from_secs_f64),
                mode: *act_mode,
                cwyc_task: *task,
                episode_base: *episode_base,
                ..RunOptions::default()
            };
            let cwyc = client.agent(agent).status().await?.cwyc.is_some();
            if cwyc {
                simulate_cwyc(&client, agent, env, &opts, cli.json, plot.as_deref()).await?;
                client.close().await?;
                return Ok(());
            }
            let reports = simulate(&client, agent, env, &opts, cli.json).await?;
            summary(&reports, cli.json);
            if let Some(path) = plot {
                plot_returns(path, &format!("{agent} on {env}"), &reports)?;
                if !cli.json {
                    println!("returns plotted to {}", path.display());
                }
            }
            client.close().await?;
            Ok(())
        }
        Command::Act {
            agent,
            obs,
            episode,
            step,
        } => {
            let observation = parse_vector(obs)?;
            let client = Client::connect(&client_config(&cli)).await?;
            let reply = client
                .agent(agent)
                .act(*episode, *step, observation)
                .await?;
            if cli.json {
                println!(
                    "{}",
                    json!({
                        "agent": agent, "episode": reply.episode, "step": reply.step,
                        "action": reply.action, "controller": format!("{:?}", reply.controller).to_lowercase(),
                        "model_version": reply.model_version, "planning_us": reply.planning_us,
                        "iterations": reply.iterations, "predicted_cost": reply.predicted_cost,
                        "aleatoric": reply.aleatoric, "epistemic": reply.epistemic,
                    })
                );
            } else {
                println!(
                    "action {:?}  ({:?}, model v{}, {} iterations in {:.2} ms, predicted cost {:.3}, aleatoric {:.3}, epistemic {:.3})",
                    reply.action, reply.controller, reply.model_version, reply.iterations,
                    reply.planning_us as f64 / 1e3, reply.predicted_cost, reply.aleatoric, reply.epistemic
                );
            }
            client.close().await?;
            Ok(())
        }
        Command::Status { agent } => {
            let client = Client::connect(&client_config(&cli)).await?;
            let names = match agent {
                Some(a) => vec![a.clone()],
                None => client.list_agents().await?,
            };
            if names.is_empty() && !cli.json {
                println!("no agents");
            }
            for name in names {
                print_status(&client.agent(&name).status().await?, cli.json);
            }
            client.close().await?;
            Ok(())
        }
        Command::Create { spec, daemon } => {
            let text = std::fs::read_to_string(spec)
                .with_context(|| format!("reading {}", spec.display()))?;
            let spec: AgentSpec = if spec.extension().is_some_and(|e| e == "json") {
                serde_json::from_str(&text)?
            } else {
                toml::from_str(&text)?
            };
            let client = Client::connect(&client_config(&cli)).await?;
            let created = match daemon {
                Some(d) => client.create_agent_on(d, &spec).await?,
                None => client.create_agent(&spec).await?,
            };
            if cli.json {
                println!("{}", serde_json::to_string(&created)?);
            } else {
                println!(
                    "created agent {} (obs {}, act {})",
                    created.name, created.obs_dim, created.act_dim
                );
            }
            client.close().await?;
            Ok(())
        }
        Command::Delete { name, remove_data } => {
            let client = Client::connect(&client_config(&cli)).await?;
            let left = client.delete_agent(name, *remove_data).await?;
            if cli.json {
                println!("{}", json!({ "deleted": name, "agents": left }));
            } else {
                println!(
                    "deleted agent {name} (data {}); agents left: {}",
                    if *remove_data {
                        "removed"
                    } else {
                        "kept aside"
                    },
                    if left.is_empty() {
                        "none".to_string()
                    } else {
                        left.join(", ")
                    }
                );
            }
            client.close().await?;
            Ok(())
        }
        Command::Bench { which } => bench(which, cli.json).await,
        Command::Experiment {
            name,
            seeds,
            out,
            quick,
        } => experiment(name, *seeds, out.clone(), *quick, cli.json),
        Command::Router { listen } => router(&cli, listen).await,
        Command::Relay {
            listen,
            to,
            delay_ms,
        } => relay(*listen, *to, *delay_ms).await,
        Command::Envs => {
            for info in foresight_envs::registry() {
                let env = (info.make)(Default::default())
                    .map_err(|e| anyhow::anyhow!("{}: {e}", info.name))?;
                let (o, a) = (env.observation_space(), env.action_space());
                if cli.json {
                    println!(
                        "{}",
                        json!({
                            "name": info.name, "description": info.description, "options": info.options,
                            "obs_dim": o.dim(), "obs_low": o.low, "obs_high": o.high,
                            "act_dim": a.dim(), "act_low": a.low, "act_high": a.high,
                            "max_episode_steps": env.max_episode_steps(),
                            "observation_is_state": env.observation_is_state(),
                        })
                    );
                } else {
                    println!("{:<20} {}", info.name, info.description);
                    println!(
                        "{:<20} obs {} · act {} in {:?}..{:?} · {} steps · options: {}",
                        "",
                        o.dim(),
                        a.dim(),
                        a.low,
                        a.high,
                        env.max_episode_steps(),
                        if info.options.is_empty() {
                            "none"
                        } else {
                            info.options
                        }
                    );
                }
            }
            Ok(())
        }
    }
}

async fn bench(which: &BenchCommand, json_out: bool) -> anyhow::Result<()> {
    match which {
        BenchCommand::Router {
            secure_dir,
            delays_ms,
            queries,
        } => {
            use foresight_cli::bench_router::{print, run, secure_dir as dir, Options};
            anyhow::ensure!(
                delays_ms.iter().all(|d| d.is_finite() && *d >= 0.0),
                "--delays-ms must be non-negative numbers of milliseconds"
            );
            let (secure_dir, made) = dir(secure_dir.clone())?;
            let opts = Options {
                secure_dir,
                delays: delays_ms
                    .iter()
                    .map(|d| Duration::from_secs_f64(d / 1e3))
                    .collect(),
                queries: *queries,
            };
            let bar = ProgressBar::new_spinner();
            bar.enable_steady_tick(Duration::from_millis(200));
            let rows = run(&opts, |m| bar.set_message(m.to_string())).await;
            bar.finish_and_clear();
            if let Some(d) = made {
                let _ = std::fs::remove_dir_all(d);
            }
            let rows = rows?;
            if json_out {
                for r in &rows {
                    println!("{}", serde_json::to_string(r)?);
                }
            } else {
                print(&rows);
            }
        }
        BenchCommand::Envs { steps, threads } => {
            if !json_out {
                println!("{}", foresight_envs::bench::BenchRow::HEADER);
            }
            for info in foresight_envs::registry() {
                let r = foresight_envs::bench::try_run(info.name, *steps, *threads)?;
                if json_out {
                    println!(
                        "{}",
                        json!({
                            "env": r.name, "obs_dim": r.obs_dim, "act_dim": r.act_dim, "steps": r.steps,
                            "steps_per_s_1_thread": r.single_steps_per_s, "threads": r.threads,
                            "steps_per_s_all_threads": r.multi_steps_per_s,
                            "scaling": r.multi_steps_per_s / r.single_steps_per_s,
                            "snapshot_us": r.snapshot_us, "restore_us": r.restore_us,
                        })
                    );
                } else {
                    println!("{r}");
                }
            }
        }
        BenchCommand::Policy {
            min_seconds,
            queries,
            hidden_layers,
            hidden_width,
        } => {
            use foresight_server::policy::bench::{run, Options};
            let rows = run(&Options {
                min_seconds: *min_seconds,
                hidden_layers: *hidden_layers,
                hidden_width: *hidden_width,
                ..Options::default()
            })?;
            let acts =
                foresight_cli::bench_policy::act_rows(*queries, *hidden_layers, *hidden_width)
                    .await?;
            if json_out {
                for r in &rows {
                    println!("{}", serde_json::to_string(r)?);
                }
                for r in &acts {
                    println!("{}", serde_json::to_string(r)?);
                }
            } else {
                println!(
                    "{:<48} {:>9} {:>7} {:>12} {:>10} {:>10}",
                    "measurement", "GFLOP/s", "%sgemm", "rows/s", "best ms", "median ms"
                );
                for r in &rows {
                    let opt = |v: Option<f64>, f: &dyn Fn(f64) -> String| {
                        v.map(f).unwrap_or_else(|| "-".into())
                    };
                    println!(
                        "{:<48} {:>9} {:>7} {:>12} {:>10.4} {:>10.4}",
                        r.name,
                        opt(r.gflops, &|g| format!("{g:.1}")),
                        opt(r.ratio_to_peak, &|x| format!("{:.1}%", 100.0 * x)),
                        opt(r.evals_per_s, &|e| format!("{e:.3e}")),
                        r.best_ms,
                        r.median_ms
                    );
                }
                println!(
                    "\nact through the daemon (pendulum, ground truth, iCEM budget 300, H 30; {queries} queries per mode)"
                );
                println!(
                    "{:<8} {:>12} {:>12} {:>14} {:>14}",
                    "mode", "rtt p50 µs", "rtt p99 µs", "server p50 µs", "server p99 µs"
                );
                for r in &acts {
                    println!(
                        "{:<8} {:>12} {:>12} {:>14} {:>14}",
                        r.mode, r.rtt_p50_us, r.rtt_p99_us, r.server_p50_us, r.server_p99_us
                    );
                }
            }
        }
        BenchCommand::Model { min_seconds } => {
            use foresight_server::model::bench::{run, BenchOptions};
            let report = run(&BenchOptions {
                min_seconds: *min_seconds,
                ..BenchOptions::default()
            });
            if json_out {
                for r in &report.rows {
                    println!("{}", serde_json::to_string(r)?);
                }
            } else {
                println!(
                    "threads {} · path {} · sgemm peak (1500x200x200, all threads) {:.1} GFLOP/s",
                    report.threads, report.path, report.peak_gflops
                );
                println!(
                    "{:<48} {:>9} {:>7} {:>12} {:>10} {:>10}",
                    "measurement", "GFLOP/s", "%peak", "evals/s", "best ms", "median ms"
                );
                for r in &report.rows {
                    let opt = |v: Option<f64>, f: &dyn Fn(f64) -> String| {
                        v.map(f).unwrap_or_else(|| "-".into())
                    };
                    println!(
                        "{:<48} {:>9} {:>7} {:>12} {:>10.3} {:>10.3}",
                        r.name,
                        opt(r.gflops, &|g| format!("{g:.1}")),
                        opt(r.ratio_to_peak, &|x| format!("{:.1}%", 100.0 * x)),
                        opt(r.evals_per_s, &|e| format!("{e:.3e}")),
                        r.best_ms,
                        r.median_ms
                    );
                }
            }
        }
        BenchCommand::Cwyc { steps, config } => {
            use foresight_cli::bench_cwyc::{print, run, BenchCwycOptions};
            let r = run(BenchCwycOptions {
                steps: *steps,
                config: config.clone(),
                ..BenchCwycOptions::default()
            })
            .await?;
            if json_out {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print(&r);
            }
        }
        BenchCommand::Serve {
            adversarial: true,
            clients,
            seconds,
            compute_threads,
            ..
        } => {
            use foresight_cli::bench_adversarial::{run, AdversarialOptions};
            let r = run(AdversarialOptions {
                clients: *clients,
                seconds: *seconds,
                compute_threads: *compute_threads,
                ..AdversarialOptions::default()
            })
            .await?;
            if json_out {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let l = &r.options.limits;
                println!(
                    "limits: max_step_flops {:.1e}, max_agent_bytes {} MiB, max_agents {}; \
                     attacker budget {} at horizon 100",
                    l.max_step_flops,
                    l.max_agent_bytes >> 20,
                    l.max_agents,
                    r.attack.budget
                );
                println!(
                    "{:<10} {:>8} {:>8} {:>9} {:>9}",
                    "phase", "acts", "errors", "p50 ms", "p99 ms"
                );
                for (name, p) in [("alone", &r.alone), ("attacked", &r.attacked)] {
                    println!(
                        "{:<10} {:>8} {:>8} {:>9.3} {:>9.3}",
                        name,
                        p.acts,
                        p.errors,
                        p.p50_us as f64 / 1e3,
                        p.p99_us as f64 / 1e3
                    );
                }
                let a = &r.attack;
                println!(
                    "attacker: {} agents created, {} patched, {} refused, {} deleted, {} acts",
                    a.created, a.patched, a.refused, a.deleted, a.acts
                );
                println!(
                    "p99 attacked/alone: {:.2} (goal ≤ 2); peak RSS {} MiB, before {} MiB, \
                     the limits allow {} MiB",
                    r.p99_ratio,
                    r.rss_peak >> 20,
                    r.rss_before >> 20,
                    r.rss_allowed >> 20
                );
            }
        }
        BenchCommand::Serve {
            queries,
            trainer_sched_idle,
            compute_threads,
            ..
        } => {
            use foresight_cli::bench_serve::{run, BenchServeOptions};
            let r = run(BenchServeOptions {
                queries: *queries,
                trainer_sched_idle: *trainer_sched_idle,
                compute_threads: *compute_threads,
                ..BenchServeOptions::default()
            })
            .await?;
            if json_out {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "trainer: nice {}{}",
                    r.options.trainer_nice,
                    if r.options.trainer_sched_idle {
                        ", SCHED_IDLE"
                    } else {
                        ""
                    }
                );
                println!(
                    "{:<14} {:>9} {:>9} {:>13} {:>13} {:>10}",
                    "phase", "p50 ms", "p99 ms", "planning p50", "overhead p50", "training"
                );
                for (name, p) in [("trainer idle", &r.idle), ("trainer busy", &r.busy)] {
                    println!(
                        "{:<14} {:>9.3} {:>9.3} {:>10.3} ms {:>10.3} ms {:>9.0}%",
                        name,
                        p.p50_us as f64 / 1e3,
                        p.p99_us as f64 / 1e3,
                        p.planning_p50_us as f64 / 1e3,
                        p.overhead_p50_us as f64 / 1e3,
                        100.0 * p.training_share
                    );
                }
                println!(
                    "raw zenoh round trip, instant echo: p50 {:.3} ms, p99 {:.3} ms; \
                     replying from another thread: p50 {:.3} ms",
                    r.raw_p50_us as f64 / 1e3,
                    r.raw_p99_us as f64 / 1e3,
                    r.handoff_p50_us as f64 / 1e3,
                );
                println!(
                    "raw zenoh round trip after the same wait ({:.3} ms, as long as planning), \
                     beyond the wait: p50 {:.3} ms, p99 {:.3} ms",
                    r.raw_wait_us as f64 / 1e3,
                    r.raw_after_wait_p50_us as f64 / 1e3,
                    r.raw_after_wait_p99_us as f64 / 1e3
                );
                println!(
                    "plain loopback TCP ping-pong: p50 {:.3} ms back to back, {:.3} ms beyond the \
                     same wait",
                    r.tcp_loopback_p50_us.0 as f64 / 1e3,
                    r.tcp_loopback_p50_us.1 as f64 / 1e3
                );
                println!(
                    "replay store, {} concurrent ingests of 16: fsync=always {:.0}/s ({} fsyncs), \
                     fsync=group {:.0}/s ({} fsyncs)",
                    r.store_group.ingests,
                    r.store_always.ingests_per_s,
                    r.store_always.fsyncs,
                    r.store_group.ingests_per_s,
                    r.store_group.fsyncs
                );
                println!(
                    "busy/idle p99 {:.2} (goal <= 1.5: {}) · daemon overhead / raw zenoh after the \
                     same wait {:.2} (goal <= 1.5: {}) · / instant echo {:.2}",
                    r.goals.busy_idle_p99_ratio,
                    if r.goals.busy_idle_ok { "met" } else { "missed" },
                    r.goals.overhead_vs_raw,
                    if r.goals.overhead_ok { "met" } else { "missed" },
                    r.goals.overhead_vs_instant_echo
                );
            }
        }
        BenchCommand::Plan {
            min_seconds,
            budgets,
            particles,
            pets,
            members,
            hidden_layers,
            hidden_width,
        } => {
            use foresight_server::planning::bench::{run, Options};
            let report = run(&Options {
                min_seconds: *min_seconds,
                budgets: budgets.clone(),
                particles: particles.clone(),
                pets: *pets,
                members: *members,
                hidden_layers: *hidden_layers,
                hidden_width: *hidden_width,
                ..Options::default()
            })?;
            if json_out {
                for r in &report.rows {
                    println!("{}", serde_json::to_string(r)?);
                }
            } else {
                print!("{}", report.table());
            }
        }
    }
    Ok(())
}

/// Draws the experiment's cells as a progress bar.
struct ExperimentBar(ProgressBar);

impl foresight_server::experiment::Progress for ExperimentBar {
    fn start(&self, name: &str, total: u64, reused: u64) {
        self.0.reset();
        self.0.set_length(total);
        self.0.set_position(reused);
        self.0
            .set_message(format!("{name} ({reused} cells from an earlier run)"));
    }
    fn cell_done(&self, _key: &foresight_server::experiment::CellKey, _seconds: f64) {
        self.0.inc(1);
    }
    fn finish(&self, _name: &str) {
        self.0.finish_and_clear();
    }
}

fn experiment(
    name: &str,
    seeds: Option<u32>,
    out: Option<PathBuf>,
    quick: bool,
    json_out: bool,
) -> anyhow::Result<()> {
    use foresight_server::experiment::{self as exp, Options};
    if name == "list" {
        for e in exp::registry() {
            println!("{:<8} {}", e.name, e.description);
        }
        println!("{:<8} every experiment above, and an index page", "all");
        return Ok(());
    }
    let entry = (name != "all")
        .then(|| {
            exp::find(name).ok_or_else(|| {
                let names: Vec<&str> = exp::registry().iter().map(|e| e.name).collect();
                anyhow::anyhow!(
                    "no experiment {name:?}; there are {} and all",
                    names.join(", ")
                )
            })
        })
        .transpose()?;
    let opts = Options {
        seeds,
        out: out.unwrap_or_else(|| PathBuf::from("experiments").join(name)),
        quick,
    };
    let bar = if json_out {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0).with_style(
            ProgressStyle::with_template(
                "{spinner} {msg} [{bar:30}] {pos}/{len} cells · {elapsed} · eta {eta}",
            )
            .expect("template")
            .progress_chars("=> "),
        )
    };
    let progress = ExperimentBar(bar);
    let summaries = match entry {
        Some(e) => vec![(e.run)(&opts, &progress)?],
        None => exp::run_all(&opts, &progress)?,
    };
    for s in &summaries {
        if json_out {
            println!(
                "{}",
                json!({
                    "experiment": s.name, "report": s.report_path, "cells_run": s.cells_run,
                    "cells_reused": s.cells_reused, "headline": s.headline,
                })
            );
        } else {
            println!("== {} ==\n{}", s.name, s.table);
            println!(
                "report: {} ({} cells run, {} from an earlier run)\n",
                s.report_path.display(),
                s.cells_run,
                s.cells_reused
            );
        }
    }
    if name == "all" && !json_out {
        println!("index: {}", opts.out.join("report.md").display());
    }
    Ok(())
}

fn parse_vector(s: &str) -> anyhow::Result<Vec<f32>> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<f32>()
                .with_context(|| format!("{x:?} is not a number"))
        })
        .collect()
}

fn print_status(s: &AgentStatus, json_out: bool) {
    if json_out {
        println!(
            "{}",
            json!({
                "name": s.name, "model_version": s.model_version, "transitions": s.transitions,
                "episodes": s.episodes, "training": s.training, "trainings_done": s.trainings_done,
                "last_train_loss": s.last_train_loss, "last_validation": s.last_validation,
                "last_error": s.last_error, "acts": s.acts, "act_p50_us": s.act_p50_us,
                "act_p99_us": s.act_p99_us, "mean_iterations": s.mean_iterations,
                "live_episodes": s.live_episodes, "uptime_s": s.uptime_s, "cwyc": s.cwyc.as_ref().map(|c| json!({
                    "tasks": c.tasks, "trials": c.trials, "env_steps": c.env_steps,
                    "competence": c.competence, "success_rates": c.success_rates,
                    "probabilities": c.probabilities, "planner": c.planner,
                    "skill_updates": c.skill_updates, "mastered": c.mastered,
                })),
            })
        );
    } else {
        if let Some(c) = &s.cwyc {
            println!(
                "{}: CWYC · {} trials, {} steps learned · competence {:.3} · {} SAC updates",
                s.name, c.trials, c.env_steps, c.competence, c.skill_updates
            );
            let k = c.tasks.len();
            println!(
                "  task        success  p(schedule)  mastered   B: start {}",
                c.tasks.join(" ")
            );
            for (t, name) in c.tasks.iter().enumerate() {
                let row = c.planner.get(t * (k + 1)..(t + 1) * (k + 1)).unwrap_or(&[]);
                let b: Vec<String> = row.iter().map(|v| format!("{v:.2}")).collect();
                println!(
                    "  {name:<10} {:>8.2} {:>12.2} {:>9}   {}",
                    c.success_rates.get(t).copied().unwrap_or(0.0),
                    c.probabilities.get(t).copied().unwrap_or(0.0),
                    c.mastered.get(t).copied().unwrap_or(false),
                    b.join(" ")
                );
            }
        }
        println!(
            "{}: model v{} · {} transitions in {} episodes · {} acts, p50 {:.2} ms, p99 {:.2} ms, {:.1} iterations · training {}{}",
            s.name,
            s.model_version,
            s.transitions,
            s.episodes,
            s.acts,
            s.act_p50_us as f64 / 1e3,
            s.act_p99_us as f64 / 1e3,
            s.mean_iterations,
            if s.training { "running" } else { "idle" },
            s.last_error.as_ref().map(|e| format!(" · last error: {e}")).unwrap_or_default()
        );
    }
}

async fn simulate(
    client: &Client,
    agent: &str,
    env_name: &str,
    opts: &RunOptions,
    json_out: bool,
) -> anyhow::Result<Vec<EpisodeReport>> {
    let mut env = foresight_envs::make(env_name)?;
    let steps = opts.max_steps.unwrap_or(env.max_episode_steps()) as u64;
    let bar = if json_out {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(steps * opts.episodes as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} episode {msg} [{bar:30}] {pos}/{len} steps · {per_sec} · eta {eta}",
            )
            .expect("template")
            .progress_chars("=> "),
        );
        b
    };
    let handle = client.agent(agent);
    let total = opts.episodes;
    let reports = run_episodes(
        &handle,
        env.as_mut(),
        opts,
        |ep, _| {
            bar.set_message(format!("{}/{total}", ep + 1));
            bar.inc(1);
        },
        |r| {
            if json_out {
                println!(
                    "{}",
                    json!({
                        "type": "episode", "agent": agent, "env": env_name, "index": r.index,
                        "episode": r.episode, "return": r.episode_return, "steps": r.steps,
                        "mean_act_ms": r.mean_act_ms, "mean_iterations": r.mean_iterations,
                        "model_version": r.model_version, "terminated": r.terminated,
                        "policy_steps": r.policy_steps, "policy_version": r.policy_version,
                    })
                );
            } else {
                let mut line = format!(
                    "episode {}/{total}: return {:9.2} · {} steps · {:.2} ms/act · model v{}",
                    r.index + 1,
                    r.episode_return,
                    r.steps,
                    r.mean_act_ms,
                    r.model_version
                );
                if r.policy_steps > 0 {
                    line += &format!(" · {} by policy v{}", r.policy_steps, r.policy_version);
                }
                if bar.is_hidden() {
                    println!("{line}");
                } else {
                    bar.println(line);
                }
            }
        },
    )
    .await?;
    bar.finish_and_clear();
    Ok(reports)
}

/// `foresight run` against a CWYC agent: one trial per episode (the daemon picks the final
/// task and goal; the episode ends when an observation reaches it), then the agent's
/// competence and success rates per task as its trainer last published them.
async fn simulate_cwyc(
    client: &Client,
    agent: &str,
    env_name: &str,
    opts: &RunOptions,
    json_out: bool,
    plot: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let mut env = foresight_envs::make(env_name)?;
    let names: Vec<String> = env.task_spaces().into_iter().map(|t| t.name).collect();
    let handle = client.agent(agent);
    let base = opts.episode_base.unwrap_or_else(|| {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        (nanos as u64) << 32
    });
    let mut points: Vec<(u64, Vec<f32>)> = Vec::new();
    let mut successes = 0u32;
    for i in 0..opts.episodes {
        let one = RunOptions {
            episodes: 1,
            seed: opts.seed + i as u64,
            episode_base: Some(base + i as u64),
            ..opts.clone()
        };
        let r = run_episodes(&handle, env.as_mut(), &one, |_, _| {}, |_| {})
            .await?
            .pop()
            .context("no episode ran")?;
        let trial = r
            .cwyc
            .clone()
            .context("the agent did not answer as a CWYC agent")?;
        successes += trial.success as u32;
        let st = handle.status().await?;
        let Some(c) = st.cwyc else {
            anyhow::bail!("agent {agent} is no longer a CWYC agent");
        };
        let task = names
            .get(trial.final_task as usize)
            .cloned()
            .unwrap_or_else(|| trial.final_task.to_string());
        if json_out {
            println!(
                "{}",
                json!({
                    "type": "trial", "agent": agent, "index": i, "trial": trial.trial,
                    "final_task": trial.final_task, "success": trial.success, "steps": r.steps,
                    "competence": c.competence, "success_rates": c.success_rates,
                    "probabilities": c.probabilities, "learned_trials": c.trials,
                    "learned_env_steps": c.env_steps,
                })
            );
        } else {
            let rates: Vec<String> = names
                .iter()
                .zip(&c.success_rates)
                .map(|(n, r)| format!("{n} {r:.2}"))
                .collect();
            println!(
                "trial {}/{}: {task:>9} {} in {:4} steps · competence {:.3} · {} · learned {} trials",
                i + 1,
                opts.episodes,
                if trial.success { "reached" } else { "missed " },
                r.steps,
                c.competence,
                rates.join(", "),
                c.trials
            );
        }
        points.push((c.env_steps, c.success_rates));
    }
    if json_out {
        println!(
            "{}",
            json!({"type": "summary", "episodes": opts.episodes, "successes": successes})
        );
    } else {
        println!("{successes} of {} trials reached their goal", opts.episodes);
    }
    if let Some(path) = plot {
        plot_competence(path, &format!("{agent} on {env_name}"), &names, &points)?;
        if !json_out {
            println!("competence plotted to {}", path.display());
        }
    }
    Ok(())
}

/// Writes success rate per task over the environment steps learned from as an SVG plot.
fn plot_competence(
    path: &std::path::Path,
    title: &str,
    names: &[String],
    points: &[(u64, Vec<f32>)],
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let x_max = points.iter().map(|p| p.0).max().unwrap_or(1).max(1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..x_max, 0f64..1.05f64)?;
    chart
        .configure_mesh()
        .x_desc("environment steps learned from")
        .y_desc("success rate")
        .draw()?;
    for (t, name) in names.iter().enumerate() {
        let color = Palette99::pick(t).to_rgba();
        let pts: Vec<(f64, f64)> = points
            .iter()
            .filter_map(|(x, r)| r.get(t).map(|&v| (*x as f64, v as f64)))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// `--act-mode`: `plan`, `policy` or `auto`.
fn parse_act_mode(s: &str) -> Result<ActMode, String> {
    match s {
        "plan" => Ok(ActMode::Plan),
        "policy" => Ok(ActMode::Policy),
        "auto" => Ok(ActMode::Auto),
        _ => Err(format!("unknown mode {s:?}: plan, policy or auto")),
    }
}

/// Writes the episode returns as an SVG line plot.
fn plot_returns(
    path: &std::path::Path,
    title: &str,
    reports: &[EpisodeReport],
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let returns: Vec<f64> = reports.iter().map(|r| r.episode_return).collect();
    let (lo, hi) = returns
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &r| {
            (a.min(r), b.max(r))
        });
    let pad = ((hi - lo).abs() * 0.1).max(1.0);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(1f64..(returns.len().max(2) as f64), (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc("return")
        .draw()?;
    let pts: Vec<(f64, f64)> = returns
        .iter()
        .enumerate()
        .map(|(i, &r)| (i as f64 + 1.0, r))
        .collect();
    chart.draw_series(LineSeries::new(pts.clone(), &BLUE))?;
    chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, BLUE.filled())))?;
    root.present()?;
    Ok(())
}

fn summary(reports: &[EpisodeReport], json_out: bool) {
    let n = reports.len().max(1) as f64;
    let mean = reports.iter().map(|r| r.episode_return).sum::<f64>() / n;
    if json_out {
        println!(
            "{}",
            json!({"type": "summary", "episodes": reports.len(), "mean_return": mean})
        );
    } else {
        println!("mean return over {} episodes: {mean:.2}", reports.len());
    }
}

async fn demo(cli: &Cli, episodes: u32, seed: u64, budget: u32) -> anyhow::Result<()> {
    use foresight_server::service::{Daemon, DaemonConfig};
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let data = tempfile_dir()?;
    let mut spec = AgentSpec::for_env("pendulum", "pendulum");
    spec.planner.kind = PlannerKind::RandomShooting;
    spec.planner.budget = budget;
    spec.planner.horizon = 30;
    spec.seed = seed;
    let cfg = DaemonConfig {
        listen: vec![endpoint.clone()],
        prefix: cli.prefix.clone(),
        data_dir: data.clone(),
        agents: vec![spec],
        ..DaemonConfig::default()
    };
    let daemon = Daemon::start(cfg).await?;
    if !cli.json {
        println!("embedded foresightd on {endpoint} · agent \"pendulum\" · random shooting on the ground-truth pendulum, budget {budget}");
    }
    let ccfg = ClientConfig {
        connect: vec![endpoint],
        prefix: cli.prefix.clone(),
        timeout: Duration::from_millis(cli.timeout_ms),
        ..ClientConfig::default()
    };
    let client = Client::connect(&ccfg).await?;
    // The client's session needs a moment to learn the daemon's queryables.
    client.wait_for_daemon(Duration::from_secs(10)).await?;
    let opts = RunOptions {
        episodes,
        seed,
        ..RunOptions::default()
    };
    let result = simulate(&client, "pendulum", "pendulum", &opts, cli.json).await;
    client.close().await?;
    daemon.shutdown(Duration::from_secs(5)).await?;
    let _ = std::fs::remove_dir_all(&data);
    let reports = result?;
    summary(&reports, cli.json);
    Ok(())
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!(
        "foresight-demo-{}-{}",
        std::process::id(),
        rand::random::<u32>()
    ));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
