//! Key expressions, all under a configurable prefix (default `foresight`).
//!
//! | key | Zenoh primitive |
//! | --- | --- |
//! | `<p>/agents/<agent>/act` | queryable: [`ActRequest`](crate::ActRequest) → [`ActReply`](crate::ActReply) |
//! | `<p>/agents/<agent>/ingest` | queryable: [`TransitionBatch`](crate::TransitionBatch) → [`IngestAck`](crate::IngestAck) |
//! | `<p>/agents/<agent>/transitions` | subscriber: [`TransitionBatch`](crate::TransitionBatch), fire-and-forget |
//! | `<p>/agents/<agent>/status` | queryable: empty → [`AgentStatus`](crate::AgentStatus) |
//! | `<p>/agents/<agent>/config` | queryable: [`ConfigPatch`](crate::ConfigPatch) or empty → [`AgentSpec`](crate::AgentSpec) |
//! | `<p>/agents/<agent>/events` | publisher: [`Event`](crate::Event) |
//! | `<p>/admin/agents` | queryable: [`AgentSpec`](crate::AgentSpec) → created spec; empty → [`AgentList`](crate::AgentList) |
//! | `<p>/admin/daemons/<instance>/agents` | queryable: [`AgentSpec`](crate::AgentSpec) → created spec, on the daemon started with that `instance` |
//! | `<p>/admin/delete` | queryable: [`DeleteAgent`](crate::DeleteAgent) → [`AgentList`](crate::AgentList) of the agents left |
//!
//! The daemon answers every query under `<p>/**`: a key that names no agent leaf or admin
//! queryable gets an error reply (`decode` for an unknown key, `unknown_agent` for an
//! unknown agent) rather than silence.

use crate::codec::ProtoError;
use crate::messages::ErrorCode;

/// The default key prefix.
pub const DEFAULT_PREFIX: &str = "foresight";

/// Checks an agent name: 1–64 characters of `[A-Za-z0-9_-]`.
pub fn check_agent_name(name: &str) -> Result<(), ProtoError> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(ProtoError::new(
            ErrorCode::InvalidSpec,
            format!("agent name {name:?} must be 1-64 characters of [A-Za-z0-9_-]"),
        ))
    }
}

/// Builds key expressions under one prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Default for Keys {
    fn default() -> Self {
        Self {
            prefix: DEFAULT_PREFIX.to_string(),
        }
    }
}

impl Keys {
    /// Keys under `prefix`: one or more `/`-separated chunks without wildcards (`*`, `$`),
    /// `?` or `#`, and no leading or trailing `/`.
    pub fn new(prefix: &str) -> Result<Self, ProtoError> {
        let bad = prefix.is_empty()
            || prefix.split('/').any(|c| c.is_empty())
            || prefix.contains(['*', '$', '?', '#']);
        if bad {
            return Err(ProtoError::new(
                ErrorCode::InvalidConfig,
                format!("invalid key prefix {prefix:?}"),
            ));
        }
        Ok(Self {
            prefix: prefix.to_string(),
        })
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn agent_key(&self, agent: &str, leaf: &str) -> String {
        format!("{}/agents/{agent}/{leaf}", self.prefix)
    }

    /// `<p>/agents/<agent>/act`.
    pub fn act(&self, agent: &str) -> String {
        self.agent_key(agent, "act")
    }
    /// `<p>/agents/<agent>/ingest`.
    pub fn ingest(&self, agent: &str) -> String {
        self.agent_key(agent, "ingest")
    }
    /// `<p>/agents/<agent>/transitions`.
    pub fn transitions(&self, agent: &str) -> String {
        self.agent_key(agent, "transitions")
    }
    /// `<p>/agents/<agent>/status`.
    pub fn status(&self, agent: &str) -> String {
        self.agent_key(agent, "status")
    }
    /// `<p>/agents/<agent>/config`.
    pub fn config(&self, agent: &str) -> String {
        self.agent_key(agent, "config")
    }
    /// `<p>/agents/<agent>/events`.
    pub fn events(&self, agent: &str) -> String {
        self.agent_key(agent, "events")
    }
    /// `<p>/agents/*/<leaf>`: one leaf of every agent (the daemon subscribes to
    /// `transitions` on it).
    pub fn any_agent(&self, leaf: &str) -> String {
        self.agent_key("*", leaf)
    }
    /// `<p>/admin/agents`.
    pub fn admin_agents(&self) -> String {
        format!("{}/admin/agents", self.prefix)
    }
    /// `<p>/admin/daemons/<instance>/agents`: creation and listing on one daemon among
    /// several (the daemon's `instance` name).
    pub fn admin_daemon_agents(&self, instance: &str) -> String {
        format!("{}/admin/daemons/{instance}/agents", self.prefix)
    }
    /// `<p>/admin/delete`.
    pub fn admin_delete(&self) -> String {
        format!("{}/admin/delete", self.prefix)
    }
    /// `<p>/**`: every key under the prefix (the daemon's one queryable).
    pub fn everything(&self) -> String {
        format!("{}/**", self.prefix)
    }

    /// Splits a concrete key `<p>/agents/<agent>/<leaf>` into `(agent, leaf)`.
    pub fn parse_agent_key<'a>(&self, key: &'a str) -> Option<(&'a str, &'a str)> {
        let rest = key
            .strip_prefix(self.prefix.as_str())?
            .strip_prefix("/agents/")?;
        let (agent, leaf) = rest.split_once('/')?;
        (!agent.is_empty() && !leaf.contains('/')).then_some((agent, leaf))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_parsing() {
        let k = Keys::new("lab/robots").unwrap();
        assert_eq!(k.act("arm-1"), "lab/robots/agents/arm-1/act");
        assert_eq!(k.admin_agents(), "lab/robots/admin/agents");
        assert_eq!(k.admin_delete(), "lab/robots/admin/delete");
        assert_eq!(
            k.admin_daemon_agents("east"),
            "lab/robots/admin/daemons/east/agents"
        );
        assert_eq!(k.everything(), "lab/robots/**");
        assert_eq!(k.any_agent("status"), "lab/robots/agents/*/status");
        assert_eq!(
            k.parse_agent_key("lab/robots/agents/arm-1/act"),
            Some(("arm-1", "act"))
        );
        assert_eq!(k.parse_agent_key("other/agents/arm-1/act"), None);
        assert!(Keys::new("a/*").is_err());
        assert!(Keys::new("/a").is_err());
        assert!(Keys::new("").is_err());
        assert!(check_agent_name("pendulum_1").is_ok());
        assert!(check_agent_name("bad/name").is_err());
        assert!(check_agent_name("").is_err());
    }
}
