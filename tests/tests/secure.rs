//! The secure deployment of `deploy/secure` on loopback, as `make-dev-certs.sh` writes it: a
//! router with TLS, passwords and access control, a daemon on mutual TLS behind it, clients
//! in the `client` and `admin` roles, and attackers: sessions without or with wrong
//! credentials, and a rogue holding a valid login that tries to answer, publish and listen
//! under the prefix.

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foresight_client::{Client, ClientError};
use foresight_proto::{
    decode, encode, AgentSpec, ConfigPatch, Event, EventKind, PlannerKind, PlannerSpec,
    PROTOCOL_VERSION,
};
use foresight_testkit::{
    foresight_cli, foresightd, free_port, rogue_queryable, temp_dir, transition, Proc, SecureFiles,
    FORGED_MODEL_VERSION,
};

/// A running secure network on loopback.
struct Net {
    files: SecureFiles,
    dir: PathBuf,
    /// Where clients connect (`tls/localhost:PORT`: the certificate names localhost).
    client_ep: String,
    client_port: u16,
    _router: Proc,
    _daemon: Proc,
}

/// Waits until something listens on 127.0.0.1:`port` (bounded).
fn wait_listening(port: u16, what: &str) {
    let until = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < until, "{what} never listened on {port}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn start(what: &str) -> Net {
    let dir = temp_dir(what);
    let files = SecureFiles::make(&dir.join("secure"), &["localhost", "127.0.0.1"]);
    let (client_port, daemon_port) = (free_port(), free_port());
    let router = files.router(
        Command::new(foresight_cli()),
        &format!("tls/127.0.0.1:{client_port}"),
        &format!("tls/127.0.0.1:{daemon_port}"),
        &dir.join("router.log"),
    );
    wait_listening(client_port, "the router");
    wait_listening(daemon_port, "the router");
    let mut cmd = Command::new(foresightd());
    cmd.arg("--config")
        .arg(files.path("foresightd.toml"))
        .arg("--connect")
        .arg(format!("tls/localhost:{daemon_port}"))
        .arg("--data-dir")
        .arg(dir.join("data"))
        .arg("--compute-threads")
        .arg("1")
        .arg("--log-level")
        .arg("warn,foresight_server=info");
    let daemon = Proc::spawn("foresightd", cmd, &dir.join("foresightd.log"));
    Net {
        files,
        client_ep: format!("tls/localhost:{client_port}"),
        client_port,
        dir,
        _router: router,
        _daemon: daemon,
    }
}

impl Net {
    async fn connect(&self, role_file: &str) -> Client {
        self.files
            .connect(&self.client_ep, role_file)
            .await
            .unwrap_or_else(|e| panic!("{role_file} cannot connect: {e}"))
    }

    /// An admin session, once the daemon's pendulum agent is listed through the router.
    async fn admin(&self) -> Client {
        let admin = self.connect("admin.json5").await;
        let until = Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(names) = admin.list_agents().await {
                if names.iter().any(|n| n == "pendulum") {
                    return admin;
                }
            }
            assert!(
                Instant::now() < until,
                "the daemon never served through the router; daemon log:\n{}",
                std::fs::read_to_string(self.dir.join("foresightd.log")).unwrap_or_default()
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

fn no_reply_hint(e: &ClientError) {
    assert!(
        matches!(e, ClientError::NoReply { .. }) && e.to_string().contains("access control"),
        "expected a refusal that names access control, got {e}"
    );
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

#[test]
fn clients_act_and_admins_administer() {
    let net = start("secure-roles");
    rt().block_on(async {
        let admin = net.admin().await;
        let client = net.connect("client.json5").await;

        // A client acts, ingests and reads status.
        let agent = client.agent("pendulum");
        let reply = agent
            .act(1, 0, vec![1.0, 0.0, 0.0])
            .await
            .expect("client act");
        assert_eq!(reply.action.len(), 1);
        let ack = agent
            .ingest(&[transition(1, 0), transition(1, 1)])
            .await
            .expect("client ingest");
        assert_eq!(ack.accepted, 2);
        assert!(agent.status().await.expect("client status").transitions >= 2);

        // ... but cannot create, list, patch or read the config: the router drops the query.
        no_reply_hint(&client.create_agent(&spec("intruder")).await.unwrap_err());
        no_reply_hint(&client.list_agents().await.unwrap_err());
        let patch = ConfigPatch {
            training_enabled: Some(false),
            budget: Some(7),
            ..ConfigPatch::default()
        };
        no_reply_hint(&agent.configure(&patch).await.unwrap_err());
        no_reply_hint(&agent.spec().await.unwrap_err());
        assert!(!admin
            .list_agents()
            .await
            .unwrap()
            .contains(&"intruder".to_string()));
        assert_ne!(
            admin.agent("pendulum").spec().await.unwrap().planner.budget,
            7
        );

        // The admin can.
        admin
            .create_agent(&spec("made-by-admin"))
            .await
            .expect("admin create");
        assert!(admin
            .list_agents()
            .await
            .unwrap()
            .contains(&"made-by-admin".to_string()));
        let patched = admin
            .agent("pendulum")
            .configure(&ConfigPatch {
                budget: Some(64),
                ..ConfigPatch::default()
            })
            .await
            .expect("admin patch");
        assert_eq!(patched.planner.budget, 64);
        client.close().await.unwrap();
        admin.close().await.unwrap();
    });

    // The CLI with the same files: act works, create is refused with the hint.
    let cli = |role: &str, args: &[&str]| {
        Command::new(foresight_cli())
            .args([
                "--mode",
                "client",
                "--connect",
                &net.client_ep,
                "--timeout-ms",
                "3000",
            ])
            .arg("--zenoh-config")
            .arg(net.files.path(role))
            .args(args)
            .output()
            .unwrap()
    };
    let out = cli(
        "client.json5",
        &["act", "--agent", "pendulum", "--obs", "1,0,0"],
    );
    assert!(
        out.status.success(),
        "cli act: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let spec_file = net.dir.join("spec.json");
    std::fs::write(
        &spec_file,
        serde_json::to_string(&spec("cli-made")).unwrap(),
    )
    .unwrap();
    let out = cli("client.json5", &["create", spec_file.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("access control"));
    let out = cli("admin.json5", &["create", spec_file.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "cli admin create: {}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The Python client with the same files, where its venv exists (tests/run.sh makes it).
    let py = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    if py.exists() {
        let script = format!(
            r#"
from foresight_client import Client, NoReplyError
c = Client.connect(["{ep}"], mode="client", timeout=3.0, recovery=0.0, zenoh_config="{cfg}")
a = c.agent("pendulum").act_full([1.0, 0.0, 0.0], episode=5, step=0)
assert len(a.action) == 1
try:
    c.list_agents()
    raise SystemExit("a client listed the agents")
except NoReplyError:
    pass
print("python ok")
"#,
            ep = net.client_ep,
            cfg = net.files.path("client.json5").display()
        );
        let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../client/python");
        let out = Command::new(&py)
            .env("PYTHONPATH", src)
            .arg("-c")
            .arg(script)
            .output()
            .unwrap();
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("python ok"),
            "python client: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    } else {
        eprintln!("no .venv: the Python part of this test is skipped (tests/run.sh makes it)");
    }
    let _ = std::fs::remove_dir_all(&net.dir);
}

#[test]
fn sessions_without_valid_credentials_are_refused() {
    let net = start("secure-unauth");
    rt().block_on(async {
        let _admin = net.admin().await;
        let f = &net.files;
        let refused = |cfg: foresight_client::ClientConfig, what: &'static str| async move {
            match Client::connect(&cfg).await {
                Err(e) => eprintln!("{what}: refused: {e}"),
                Ok(c) => {
                    // A session that opened must not reach anything either.
                    let r = c.agent("pendulum").act(1, 0, vec![1.0, 0.0, 0.0]).await;
                    panic!("{what}: a session opened ({r:?})");
                }
            }
        };
        let no_login = f.client_config_as("nologin.json5", None);
        refused(f.client_config(&net.client_ep, &no_login), "no password").await;
        let wrong = f.client_config_as("wrong.json5", Some(("client", "not-the-password")));
        refused(f.client_config(&net.client_ep, &wrong), "wrong password").await;
        let unknown = f.client_config_as("unknown.json5", Some(("mallory", "x")));
        refused(f.client_config(&net.client_ep, &unknown), "unknown user").await;
        // The right password in clear text: nothing listens without TLS.
        let plain = format!("tcp/127.0.0.1:{}", net.client_port);
        refused(f.client_config(&plain, &f.path("client.json5")), "plain TCP").await;
        // The right password, but the router's certificate is not trusted.
        let pw = f.password("client");
        let untrusted = f.path("untrusted.json5");
        std::fs::write(
            &untrusted,
            format!(r#"{{ transport: {{ auth: {{ usrpwd: {{ user: "client", password: "{pw}" }} }} }} }}"#),
        )
        .unwrap();
        refused(f.client_config(&net.client_ep, &untrusted), "untrusted CA").await;
    });
    let _ = std::fs::remove_dir_all(&net.dir);
}

#[test]
fn a_rogue_with_a_login_cannot_answer_publish_or_listen() {
    let net = start("secure-rogue");
    rt().block_on(async {
        let admin = net.admin().await;
        let client = net.connect("client.json5").await;
        // Two rogues: the daemon's own password without its certificate, and a client login.
        let daemon_pw = net.files.password("foresightd");
        let as_daemon = net
            .files
            .client_config_as("rogue-daemon.json5", Some(("foresightd", &daemon_pw)));
        let queries = Arc::new(AtomicUsize::new(0));
        let overheard = Arc::new(AtomicUsize::new(0));
        let mut rogues = Vec::new();
        let mut keep = Vec::new();
        for file in [as_daemon, net.files.path("client.json5")] {
            let rogue = Client::connect(&net.files.client_config(&net.client_ep, &file))
                .await
                .expect("a rogue with a valid login connects");
            let s = rogue.session().clone();
            let queryable = rogue_queryable(&s, queries.clone()).await;
            let o = overheard.clone();
            let sub = s
                .declare_subscriber("foresight/agents/*/transitions")
                .callback(move |_| {
                    o.fetch_add(1, Ordering::SeqCst);
                })
                .await
                .expect("subscribe");
            keep.push((queryable, sub));
            rogues.push(rogue);
        }
        // A legitimate subscriber to the agent's events.
        let events = Arc::new(Mutex::new(Vec::<Event>::new()));
        let ev = events.clone();
        let _events_sub = client
            .session()
            .declare_subscriber(client.keys().events("pendulum"))
            .callback(move |sample| {
                if let Ok(e) = decode::<Event>(&sample.payload().to_bytes()) {
                    ev.lock().unwrap().push(e);
                }
            })
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_secs(1)).await;

        // Every act reaches the daemon only; no forged reply gets through.
        let agent = client.agent("pendulum");
        for step in 0..40 {
            let r = agent
                .act(
                    7,
                    step,
                    vec![(step as f32 * 0.1).cos(), (step as f32 * 0.1).sin(), 0.0],
                )
                .await
                .expect("act");
            assert!(
                r.action[0].abs() <= 2.0 && r.model_version != FORGED_MODEL_VERSION,
                "forged reply: {r:?}"
            );
        }
        agent.ingest(&[transition(7, 0)]).await.expect("ingest");
        agent.publish(&[transition(7, 1)]).await.expect("stream");
        // The rogues forge events on the agent's key.
        for rogue in &rogues {
            let forged = Event {
                version: PROTOCOL_VERSION,
                agent: "pendulum".into(),
                seq: 424242,
                unix_ms: 0,
                kind: EventKind::ModelUpdated,
                model_version: 999,
                message: "forged".into(),
            };
            rogue
                .session()
                .put(client.keys().events("pendulum"), encode(&forged))
                .await
                .unwrap();
        }
        // A real event (the admin's patch) arrives: the subscription works through the router.
        admin
            .agent("pendulum")
            .configure(&ConfigPatch {
                budget: Some(60),
                ..ConfigPatch::default()
            })
            .await
            .unwrap();
        let until = Instant::now() + Duration::from_secs(10);
        while !events
            .lock()
            .unwrap()
            .iter()
            .any(|e| e.kind == EventKind::ConfigChanged)
        {
            assert!(Instant::now() < until, "the daemon's event never arrived");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert_eq!(
            queries.load(Ordering::SeqCst),
            0,
            "a rogue queryable got queries"
        );
        assert_eq!(
            overheard.load(Ordering::SeqCst),
            0,
            "a rogue heard transitions"
        );
        let forged: Vec<_> = events
            .lock()
            .unwrap()
            .iter()
            .filter(|e| e.message == "forged")
            .cloned()
            .collect();
        assert!(
            forged.is_empty(),
            "forged events reached a client: {forged:?}"
        );
        drop(keep);
        for r in rogues {
            r.close().await.unwrap();
        }
    });
    let _ = std::fs::remove_dir_all(&net.dir);
}
