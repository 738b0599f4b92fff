//! # foresight-testkit
//!
//! The helpers every test that runs the real `foresightd` shares (the client's, the CLI's
//! and the end-to-end tests): where the workspace binaries are ([`foresightd`],
//! [`foresight_cli`]), a [`free_port`], a daemon child process ([`Daemon`]: start,
//! restart on the same port and data, SIGTERM, SIGKILL), a [`Client`](foresight_client::Client)
//! connected to it, a raw Zenoh [`Peer`] with its [`Events`], and deterministic
//! [`transition`]s, and a secure network from `deploy/secure` ([`SecureFiles`], child
//! processes killed on drop: [`Proc`]).
//!
//! The binaries are not built by the tests that use them: build them first
//! (`cargo build --release --bins`, as `tests/run.sh` does) or name them with the
//! `FORESIGHTD` and `FORESIGHT_CLI` environment variables. `FORESIGHT_TEST_LOG` overrides
//! the daemons' log filter.

#![warn(missing_docs)]

mod bins;
mod daemon;
mod fixtures;
mod netns;
mod peer;
mod relay;
mod secure;

pub use bins::{binary, foresight_cli, foresightd};
pub use daemon::{connect_client, Daemon};
pub use fixtures::{batch, copy_dir, kill_seed, pendulum_config, temp_dir, transition, xorshift};
pub use netns::{Host, Topology};
pub use peer::{Events, Peer};
pub use relay::{enter_netns, Relay};
pub use secure::{rogue_queryable, Proc, SecureFiles, FORGED_MODEL_VERSION};

/// A free TCP port on 127.0.0.1 (free when asked: a test binds it soon after).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("free port")
}
