//! A secure Foresight network made from `deploy/secure`: the development CA, certificates,
//! passwords and configs of `make-dev-certs.sh`, a router process, and clients per role.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use foresight_client::{Client, ClientConfig, ClientError};

/// A child process killed (SIGKILL) and reaped on drop, its output appended to a log file.
pub struct Proc {
    /// What it is, for messages.
    pub name: String,
    /// Its log file.
    pub log: PathBuf,
    child: Option<Child>,
}

impl Proc {
    /// Starts `cmd` with stdout and stderr appended to `log`.
    pub fn spawn(name: &str, mut cmd: Command, log: &Path) -> Self {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .expect("process log");
        cmd.stdin(Stdio::null())
            .stdout(file.try_clone().expect("log fd"))
            .stderr(file);
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Self {
            name: name.to_string(),
            log: log.to_path_buf(),
            child: Some(child),
        }
    }

    /// The process id, while it runs.
    pub fn id(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Whether it has exited.
    pub fn exited(&mut self) -> bool {
        match &mut self.child {
            Some(c) => !matches!(c.try_wait(), Ok(None)),
            None => true,
        }
    }

    /// SIGKILLs and reaps it.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Its log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The files `deploy/secure/make-dev-certs.sh` wrote into one directory.
#[derive(Debug, Clone)]
pub struct SecureFiles {
    /// The directory.
    pub dir: PathBuf,
}

impl SecureFiles {
    /// Runs the deployment's script into `dir`, the router's certificate naming `names`.
    pub fn make(dir: &Path, names: &[&str]) -> Self {
        let script =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/secure/make-dev-certs.sh");
        let out = Command::new("bash")
            .arg(&script)
            .arg(dir)
            .args(names)
            .output()
            .expect("run make-dev-certs.sh");
        assert!(
            out.status.success(),
            "make-dev-certs.sh failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self {
            dir: dir.to_path_buf(),
        }
    }

    /// A file of the directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// The password of `user` in the router's dictionary.
    pub fn password(&self, user: &str) -> String {
        let users = std::fs::read_to_string(self.path("users.txt")).expect("users.txt");
        users
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{user}:")))
            .unwrap_or_else(|| panic!("no user {user} in users.txt"))
            .to_string()
    }

    /// Writes a client Zenoh config for `user` with `password` (either may be absent) and
    /// returns its path: for sessions with the wrong, or without, credentials.
    pub fn client_config_as(&self, file: &str, login: Option<(&str, &str)>) -> PathBuf {
        let auth = match login {
            Some((u, p)) => format!(r#"auth: {{ usrpwd: {{ user: "{u}", password: "{p}" }} }},"#),
            None => String::new(),
        };
        let text = format!(
            r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}" }} }}, {auth} }} }}"#,
            self.path("ca.pem").display()
        );
        let path = self.path(file);
        std::fs::write(&path, text).expect("write client config");
        path
    }

    /// Starts `foresight router` with the deployment's router config, listening on
    /// `client_ep` (TLS + password) and `daemon_ep` (mutual TLS), e.g. `tls/127.0.0.1:PORT`.
    pub fn router(&self, cmd: Command, client_ep: &str, daemon_ep: &str, log: &Path) -> Proc {
        let mut cmd = cmd;
        cmd.arg("router")
            .arg("--zenoh-config")
            .arg(self.path("router.json5"))
            .arg("--listen")
            .arg(client_ep)
            .arg("--listen")
            .arg(format!("{daemon_ep}#enable_mtls=true"));
        Proc::spawn("router", cmd, log)
    }

    /// Client settings for `connect` with the Zenoh config `zenoh_file` (in client mode).
    pub fn client_config(&self, connect: &str, zenoh_file: &Path) -> ClientConfig {
        ClientConfig {
            connect: vec![connect.to_string()],
            mode: "client".into(),
            timeout: Duration::from_secs(3),
            recovery: Duration::ZERO,
            zenoh_config: Some(zenoh_file.to_path_buf()),
            ..ClientConfig::default()
        }
    }

    /// Connects as the role whose config `make-dev-certs.sh` wrote (`client.json5`,
    /// `admin.json5`) through the router at `connect`.
    pub async fn connect(&self, connect: &str, role_file: &str) -> Result<Client, ClientError> {
        Client::connect(&self.client_config(connect, &self.path(role_file))).await
    }
}

/// The model version a [`rogue_queryable`] claims in its forged replies; no real daemon
/// gets there in a test.
pub const FORGED_MODEL_VERSION: u64 = 999;

/// Declares on `session` what an impersonating peer would: a queryable on `foresight/**`
/// answering every query with a forged [`ActReply`](foresight_proto::ActReply) (action
/// `[123.0]`, model version [`FORGED_MODEL_VERSION`]), counting the queries it receives.
pub async fn rogue_queryable(
    session: &zenoh::Session,
    received: std::sync::Arc<std::sync::atomic::AtomicUsize>,
) -> zenoh::query::Queryable<()> {
    use foresight_proto::{encode, ActReply, Controller, PROTOCOL_VERSION};
    use zenoh::Wait;
    let forged = encode(&ActReply {
        version: PROTOCOL_VERSION,
        episode: 0,
        step: 0,
        action: vec![123.0],
        controller: Controller::Planner,
        model_version: FORGED_MODEL_VERSION,
        planning_us: 0,
        iterations: 0,
        predicted_cost: 0.0,
        aleatoric: 0.0,
        epistemic: 0.0,
        policy_version: 0,
        cwyc: None,
    });
    session
        .declare_queryable("foresight/**")
        .callback(move |query| {
            received.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let _ = query.reply(query.key_expr().clone(), forged.clone()).wait();
        })
        .await
        .expect("declare the rogue queryable")
}
