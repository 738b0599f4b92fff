//! The secure deployment across emulated hosts: one network namespace per host (a router,
//! two daemons, clients), joined by veth pairs with link delay, everything over the TLS,
//! password and access-control configs of `deploy/secure`. The delay is `tc netem` on both
//! ends of each link; on kernels without `sch_netem` a delaying TCP relay on the router's
//! host adds it instead (the test says which). A cut takes the client's link down.
//!
//! The test process itself moves into the client host's namespace (its own thread first,
//! before any Zenoh session exists, so Zenoh's threads are born there too); the router and
//! the daemons run in theirs through `ip netns exec`. Needs root: where namespaces cannot
//! be made the tests say why and pass, unless `FORESIGHT_REQUIRE_NETNS=1` (CI) makes that
//! a failure.

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use foresight_client::Client;
use foresight_proto::{AgentSpec, ErrorCode, PlannerKind, PlannerSpec};
use foresight_testkit::{
    enter_netns, foresight_cli, foresightd, rogue_queryable, temp_dir, transition, Proc, Relay,
    SecureFiles, Topology, FORGED_MODEL_VERSION,
};

/// One-way delay of every link end: the client ↔ daemon round trip through the router
/// crosses two links, each delayed on both ends: 4 × 5 ms = 20 ms.
const ONE_WAY: Duration = Duration::from_millis(5);
const RTT: Duration = Duration::from_millis(20);
const CLIENT_PORT: u16 = 7447;
const DAEMON_PORT: u16 = 7448;

/// The topology, or `None` (with the reason printed) where namespaces cannot be made.
fn topology(tags: &[&str]) -> Option<Topology> {
    if let Err(why) = Topology::available() {
        assert!(
            std::env::var("FORESIGHT_REQUIRE_NETNS").as_deref() != Ok("1"),
            "FORESIGHT_REQUIRE_NETNS=1 but network namespaces cannot be made: {why}"
        );
        eprintln!("skipped: network namespaces cannot be made here ({why}); run as root");
        return None;
    }
    Some(Topology::star(tags).expect("make the emulated hosts"))
}

/// Moves the calling thread into namespace `ns`.
fn enter(ns: &str) {
    enter_netns(ns).expect("enter the namespace");
}

/// The router's own ports on its host; hosts reach it through relays on the public ports.
const ROUTER_CLIENT_PORT: u16 = 17447;
const ROUTER_DAEMON_PORT: u16 = 17448;

/// The router, the daemons and the files of one run. Processes are declared before the
/// topology so they are killed before their namespaces are removed.
struct Net {
    /// Held for their lifetime: dropping one kills its relay.
    _relays: Vec<Relay>,
    router: Proc,
    daemons: Vec<(String, Proc)>,
    files: SecureFiles,
    dir: PathBuf,
    client_ep: String,
    topo: Topology,
}

impl Net {
    /// Router on the hub, one daemon per `(host tag, agent)`, netem on every link.
    fn start(what: &str, topo: Topology, daemons: &[(&str, &str)]) -> Net {
        let dir = temp_dir(what);
        let mut names: Vec<&str> = topo.hosts.iter().map(|h| h.hub_ip.as_str()).collect();
        names.push("localhost");
        let files = SecureFiles::make(&dir.join("secure"), &names);
        let netem = topo.hosts.iter().all(|h| topo.delay(h, ONE_WAY).is_ok());
        let relay_delay = if netem {
            Duration::ZERO
        } else {
            eprintln!("no sch_netem in this kernel: a relay on the router's host adds the delay");
            ONE_WAY
        };
        let mut relays = Vec::new();
        for h in &topo.hosts {
            for (public, own) in [
                (CLIENT_PORT, ROUTER_CLIENT_PORT),
                (DAEMON_PORT, ROUTER_DAEMON_PORT),
            ] {
                relays.push(
                    Relay::start(
                        &topo.hub,
                        format!("{}:{public}", h.hub_ip).parse().unwrap(),
                        format!("127.0.0.1:{own}").parse().unwrap(),
                        relay_delay,
                    )
                    .expect("relay"),
                );
            }
        }
        let router = files.router(
            Topology::command(&topo.hub, foresight_cli()),
            &format!("tls/127.0.0.1:{ROUTER_CLIENT_PORT}"),
            &format!("tls/127.0.0.1:{ROUTER_DAEMON_PORT}"),
            &dir.join("router.log"),
        );
        let client_ep = format!("tls/{}:{CLIENT_PORT}", topo.host("client").hub_ip);
        let mut net = Net {
            _relays: relays,
            router,
            daemons: Vec::new(),
            files,
            dir,
            client_ep,
            topo,
        };
        // Wait for the router's listener (from the hub's side: ip netns exec).
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            let probe = Command::new("ip")
                .args(["netns", "exec", &net.topo.hub, "bash", "-c"])
                .arg(format!("exec 3<>/dev/tcp/127.0.0.1/{ROUTER_DAEMON_PORT}"))
                .output()
                .unwrap();
            if probe.status.success() {
                break;
            }
            assert!(
                Instant::now() < until,
                "router never listened: {}",
                net.router.log_text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        for (tag, agent) in daemons {
            let p = net.spawn_daemon(tag, agent);
            net.daemons.push((tag.to_string(), p));
        }
        net
    }

    /// Starts (or restarts, same data) the daemon of host `tag` hosting `agent`.
    fn spawn_daemon(&self, tag: &str, agent: &str) -> Proc {
        let host = self.topo.host(tag);
        let config = self.dir.join(format!("{tag}.toml"));
        std::fs::write(
            &config,
            format!(
                r#"
mode = "client"
listen = []
connect = ["tls/{hub}:{DAEMON_PORT}"]
instance = "{tag}"
zenoh_config = "{zc}"
compute_threads = 1
[[agents]]
name = "{agent}"
env = "pendulum"
seed = 1
planner = {{ kind = "random_shooting", budget = 100, horizon = 15 }}
"#,
                hub = host.hub_ip,
                zc = self.files.path("daemon.json5").display()
            ),
        )
        .unwrap();
        let mut cmd = Topology::command(&host.ns, foresightd());
        cmd.arg("--config")
            .arg(&config)
            .arg("--data-dir")
            .arg(self.dir.join(format!("data-{tag}")))
            .arg("--log-level")
            .arg("warn,foresight_server=info");
        Proc::spawn(tag, cmd, &self.dir.join(format!("{tag}.log")))
    }

    async fn connect(&self, role: &str) -> Client {
        self.files
            .connect(&self.client_ep, role)
            .await
            .unwrap_or_else(|e| panic!("{role}: {e}; router log:\n{}", self.router.log_text()))
    }

    /// Waits until the admin listing shows `names` (bounded).
    async fn wait_listed(&self, admin: &Client, names: &[&str]) {
        let until = Instant::now() + Duration::from_secs(60);
        loop {
            let listed = admin.list_agents().await.unwrap_or_default();
            if names.iter().all(|n| listed.iter().any(|l| l == n)) {
                return;
            }
            assert!(
                Instant::now() < until,
                "agents {names:?} never listed (have {listed:?}); logs:\n{}",
                self.daemons
                    .iter()
                    .map(|(_, p)| p.log_text())
                    .collect::<Vec<_>>()
                    .join("\n")
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

fn spec(name: &str) -> AgentSpec {
    let mut s = AgentSpec::for_env(name, "pendulum");
    s.planner = PlannerSpec {
        kind: PlannerKind::RandomShooting,
        budget: 50,
        horizon: 10,
        ..PlannerSpec::default()
    };
    s
}

fn obs(step: u32) -> Vec<f32> {
    let th = step as f32 * 0.1;
    vec![th.cos(), th.sin(), 0.0]
}

#[test]
fn access_control_holds_across_hosts() {
    let Some(topo) = topology(&["d1", "client", "rogue"]) else {
        return;
    };
    let net = Net::start("netns-acl", topo, &[("d1", "alpha")]);
    // The rogue's session lives in its own namespace, on its own thread.
    let rogue_ns = net.topo.host("rogue").ns.clone();
    let rogue_ep = format!("tls/{}:{CLIENT_PORT}", net.topo.host("rogue").hub_ip);
    let rogue_cfg = net
        .files
        .client_config(&rogue_ep, &net.files.path("client.json5"));
    let queries = Arc::new(AtomicUsize::new(0));
    let q = queries.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    let rogue = std::thread::spawn(move || {
        enter(&rogue_ns);
        rt().block_on(async move {
            let c = Client::connect(&rogue_cfg).await.expect("rogue login");
            let _qb = rogue_queryable(c.session(), q).await;
            ready_tx.send(()).unwrap();
            let _ =
                tokio::task::spawn_blocking(move || stop_rx.recv_timeout(Duration::from_secs(120)))
                    .await;
        });
    });
    ready_rx
        .recv_timeout(Duration::from_secs(60))
        .expect("rogue ready");

    enter(&net.topo.host("client").ns);
    rt().block_on(async {
        let admin = net.connect("admin.json5").await;
        net.wait_listed(&admin, &["alpha"]).await;
        // Unauthenticated: refused at the session.
        let nologin = net.files.client_config_as("nologin.json5", None);
        let e = Client::connect(&net.files.client_config(&net.client_ep, &nologin)).await;
        assert!(e.is_err(), "a session without a password opened");
        // Not an admin: creation and patches are dropped with a hint.
        let client = net.connect("client.json5").await;
        let e = client
            .create_agent_on("d1", &spec("intruder"))
            .await
            .unwrap_err();
        assert!(e.to_string().contains("access control"), "{e}");
        assert!(!admin
            .list_agents()
            .await
            .unwrap()
            .contains(&"intruder".to_string()));
        // The rogue gets no query and no forged reply through.
        for step in 0..20 {
            let r = client
                .agent("alpha")
                .act(3, step, obs(step))
                .await
                .expect("act");
            assert!(
                r.action[0].abs() <= 2.0 && r.model_version != FORGED_MODEL_VERSION,
                "forged: {r:?}"
            );
        }
        assert_eq!(
            queries.load(Ordering::SeqCst),
            0,
            "the rogue's queryable got queries"
        );
        client.close().await.unwrap();
        admin.close().await.unwrap();
    });
    let _ = stop_tx.send(());
    rogue.join().unwrap();
    let _ = std::fs::remove_dir_all(&net.dir);
}

#[test]
fn two_daemons_a_router_delay_and_a_cut_link() {
    let Some(topo) = topology(&["d1", "d2", "client"]) else {
        return;
    };
    let mut net = Net::start("netns-scale", topo, &[("d1", "alpha"), ("d2", "beta")]);
    enter(&net.topo.host("client").ns);
    let runtime = rt();
    runtime.block_on(async {
        let admin = net.connect("admin.json5").await;
        net.wait_listed(&admin, &["alpha", "beta"]).await;
        let client = net
            .connect("client.json5")
            .await
            .with_recovery(Duration::from_secs(30));

        // Each agent answers wherever it lives; the listing shows both daemons' agents.
        // Acts flow at the link round trip plus planning time.
        let mut over = Vec::new();
        for agent in ["alpha", "beta"] {
            let a = client.agent(agent);
            a.act(1, 0, obs(0)).await.expect("first act");
            for step in 1..30 {
                let t = Instant::now();
                let r = a.act(1, step, obs(step)).await.expect("act");
                let took = t.elapsed();
                assert!(
                    took >= RTT,
                    "{agent}: a round trip of {took:?} beats the emulated {RTT:?}"
                );
                over.push(took.saturating_sub(RTT + Duration::from_micros(r.planning_us)));
            }
        }
        over.sort();
        let median = over[over.len() / 2];
        eprintln!(
            "act round trip above RTT + planning: median {median:?}, max {:?}",
            over.last().unwrap()
        );
        assert!(
            median < Duration::from_millis(30),
            "median overhead {median:?} above RTT + planning"
        );

        // A creation through the shared key is refused with a pointer; through one daemon's
        // key it lands there only.
        let e = admin.create_agent(&spec("gamma")).await.unwrap_err();
        assert!(e.to_string().contains("admin/daemons/"), "{e}");
        admin
            .create_agent_on("d2", &spec("gamma"))
            .await
            .expect("create on d2");
        client
            .agent("gamma")
            .act(1, 0, obs(0))
            .await
            .expect("gamma served");

        // Daemon d2 leaves: its agents get a clear error (d1 answers unknown_agent) once
        // the client's recovery is over, the other daemon's keep working; it comes back and
        // they recover.
        let i = net.daemons.iter().position(|(t, _)| t == "d2").unwrap();
        net.daemons[i].1.kill();
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            match client
                .with_recovery(Duration::ZERO)
                .agent("beta")
                .act(2, 0, obs(0))
                .await
            {
                Err(e) if e.code() == Some(ErrorCode::UnknownAgent) => break,
                r => assert!(
                    Instant::now() < until,
                    "beta still served after d2 left: {r:?}"
                ),
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        client
            .agent("alpha")
            .act(2, 0, obs(0))
            .await
            .expect("alpha unaffected");
        // An act sent while d2 is away waits (within the client's recovery) for its return.
        let in_flight = tokio::spawn({
            let c = client.clone();
            async move { c.agent("beta").act(3, 0, obs(0)).await }
        });
        tokio::time::sleep(Duration::from_secs(1)).await;
        let p = net.spawn_daemon("d2", "beta");
        net.daemons[i].1 = p;
        in_flight
            .await
            .unwrap()
            .expect("an act in flight while d2 was away is answered once it is back");
        net.wait_listed(&admin, &["alpha", "beta", "gamma"]).await;

        // The client's link is cut for 3 s while it ingests: the ingests in flight ride
        // through on the client's recovery, and every acknowledged transition is stored.
        let a = client.agent("alpha");
        let before = a.status().await.unwrap().transitions;
        let host = net.topo.host("client").clone();
        let cutter = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(500));
            Topology::set_link(&host, false).expect("cut");
            std::thread::sleep(Duration::from_secs(3));
            Topology::set_link(&host, true).expect("restore");
        });
        let started = Instant::now();
        let mut acked = 0u64;
        let mut step = 0u32;
        let mut slowest = Duration::ZERO;
        while started.elapsed() < Duration::from_secs(6) {
            let t = Instant::now();
            let ack = a
                .ingest(&[transition(40, step)])
                .await
                .expect("ingest rides through");
            slowest = slowest.max(t.elapsed());
            acked += u64::from(ack.accepted + ack.duplicates);
            step += 1;
        }
        cutter.join().unwrap();
        assert!(
            slowest >= Duration::from_secs(2),
            "no ingest waited out the cut ({slowest:?})"
        );
        let after = a.status().await.unwrap().transitions;
        assert_eq!(after - before, u64::from(step), "stored transitions");
        assert_eq!(acked, u64::from(step));
        a.act(41, 0, obs(0))
            .await
            .expect("acts flow after the link is back");
        client.close().await.unwrap();
        admin.close().await.unwrap();
    });
    drop(runtime);
    let _ = std::fs::remove_dir_all(&net.dir);
}
