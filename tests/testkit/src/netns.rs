//! Emulated hosts: Linux network namespaces joined to a hub namespace by veth pairs, with
//! `tc netem` on the links. Needs root (`ip netns`); everything made is removed on drop,
//! and names carry the process id, so parallel test processes do not collide and a
//! crashed run's leftovers are recognised and removed by the next.

use std::process::{Command, Output};
use std::time::Duration;

/// Prefix of every namespace this module makes (`fsn<pid>x<n>-<tag>`).
const PREFIX: &str = "fsn";

fn run(args: &[&str]) -> Result<Output, String> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("{}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(out)
    } else {
        Err(format!(
            "`{}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// One emulated host: a namespace with one link to the hub.
#[derive(Debug, Clone)]
pub struct Host {
    /// Namespace name.
    pub ns: String,
    /// Its address on the link (`10.77.<i>.2`).
    pub ip: String,
    /// The hub's address on this host's link (`10.77.<i>.1`): where the host reaches the hub.
    pub hub_ip: String,
    /// The host side of the veth pair (inside `ns`).
    pub dev: String,
    /// The hub side of the veth pair (inside the hub namespace).
    pub hub_dev: String,
}

/// A star of namespaces: one hub (e.g. the router's host) and hosts linked to it. Removed
/// on drop (namespaces, and with them their veths and qdiscs).
pub struct Topology {
    /// The hub namespace.
    pub hub: String,
    /// The hosts, in the order added.
    pub hosts: Vec<Host>,
    made: Vec<String>,
}

impl Topology {
    /// Whether namespaces can be made here; `Err` says why not (not root, no `ip`, …).
    pub fn available() -> Result<(), String> {
        let probe = format!("{PREFIX}{}-probe", std::process::id());
        run(&["ip", "netns", "add", &probe])?;
        let _ = run(&["ip", "netns", "del", &probe]);
        Ok(())
    }

    /// Removes namespaces left by test processes that no longer run.
    fn sweep_stale() {
        let Ok(out) = run(&["ip", "netns", "list"]) else {
            return;
        };
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            let name = line.split_whitespace().next().unwrap_or("");
            let Some(rest) = name.strip_prefix(PREFIX) else {
                continue;
            };
            let pid: String = rest.chars().take_while(char::is_ascii_digit).collect();
            if !pid.is_empty() && !std::path::Path::new(&format!("/proc/{pid}")).exists() {
                let _ = run(&["ip", "netns", "del", name]);
            }
        }
    }

    /// A hub namespace and one host namespace per `tags` entry, each linked to the hub by
    /// its own veth pair on `10.77.<i>.0/24` (hosts `.2`, hub `.1`), loopback up everywhere.
    pub fn star(tags: &[&str]) -> Result<Self, String> {
        Self::sweep_stale();
        static COUNT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = COUNT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let pid = std::process::id();
        let base = format!("{PREFIX}{pid}x{n}");
        let mut t = Topology {
            hub: format!("{base}-hub"),
            hosts: Vec::new(),
            made: Vec::new(),
        };
        run(&["ip", "netns", "add", &t.hub])?;
        t.made.push(t.hub.clone());
        run(&["ip", "-n", &t.hub, "link", "set", "lo", "up"])?;
        for (i, tag) in tags.iter().enumerate() {
            let i = i + 1;
            let ns = format!("{base}-{tag}");
            run(&["ip", "netns", "add", &ns])?;
            t.made.push(ns.clone());
            run(&["ip", "-n", &ns, "link", "set", "lo", "up"])?;
            // Device names are per namespace, and these namespaces are ours alone.
            let dev = "eth0".to_string();
            let hub_dev = format!("to-{i}");
            run(&[
                "ip", "-n", &ns, "link", "add", &dev, "type", "veth", "peer", "name", &hub_dev,
                "netns", &t.hub,
            ])?;
            let ip = format!("10.77.{i}.2");
            let hub_ip = format!("10.77.{i}.1");
            run(&[
                "ip",
                "-n",
                &ns,
                "addr",
                "add",
                &format!("{ip}/24"),
                "dev",
                &dev,
            ])?;
            run(&[
                "ip",
                "-n",
                &t.hub,
                "addr",
                "add",
                &format!("{hub_ip}/24"),
                "dev",
                &hub_dev,
            ])?;
            run(&["ip", "-n", &ns, "link", "set", &dev, "up"])?;
            run(&["ip", "-n", &t.hub, "link", "set", &hub_dev, "up"])?;
            t.hosts.push(Host {
                ns,
                ip,
                hub_ip,
                dev,
                hub_dev,
            });
        }
        Ok(t)
    }

    /// The host added with `tag`.
    pub fn host(&self, tag: &str) -> &Host {
        self.hosts
            .iter()
            .find(|h| h.ns.ends_with(&format!("-{tag}")))
            .unwrap_or_else(|| panic!("no host {tag}"))
    }

    /// Delays every packet on `host`'s link by `one_way` in each direction (netem on both
    /// ends: the round trip to the hub grows by twice `one_way`).
    pub fn delay(&self, host: &Host, one_way: Duration) -> Result<(), String> {
        Self::shape(&self.hub, host, one_way, false)
    }

    /// Sets `host`'s link (to the hub namespace `hub`) to `one_way` delay each way, and if
    /// `cut`, drops every packet both ways: a pulled cable without a carrier change, so the
    /// sockets only see silence. Callable from any thread, without the `Topology`.
    pub fn shape(hub: &str, host: &Host, one_way: Duration, cut: bool) -> Result<(), String> {
        let d = format!("{}us", one_way.as_micros());
        for (ns, dev) in [(host.ns.as_str(), &host.dev), (hub, &host.hub_dev)] {
            let mut args = vec![
                "ip", "netns", "exec", ns, "tc", "qdisc", "replace", "dev", dev,
            ];
            args.extend(["root", "netem", "delay", &d]);
            if cut {
                args.extend(["loss", "100%"]);
            }
            run(&args)?;
        }
        Ok(())
    }

    /// Takes `host`'s link down (packets to and from it are dropped; its sockets see
    /// silence, not resets) or up again.
    pub fn set_link(host: &Host, up: bool) -> Result<(), String> {
        let state = if up { "up" } else { "down" };
        run(&["ip", "-n", &host.ns, "link", "set", &host.dev, state])?;
        Ok(())
    }

    /// A command that runs `program` inside namespace `ns` (`ip netns exec` execs it, so
    /// the child's pid is the program's).
    pub fn command(ns: &str, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(program);
        c
    }
}

impl Drop for Topology {
    fn drop(&mut self) {
        for ns in self.made.iter().rev() {
            let _ = run(&["ip", "netns", "del", ns]);
        }
    }
}
