//! The Zenoh configuration of a router (`foresight router`, `bench router`).

use std::path::Path;

/// `file` (or Zenoh's defaults), in router mode; a non-empty `listen` replaces the file's
/// listen endpoints.
pub fn config(file: Option<&Path>, listen: &[String]) -> anyhow::Result<zenoh::Config> {
    let mut zc = match file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| anyhow::anyhow!("zenoh config file {}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    let mut set = |k: &str, v: String| {
        zc.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set("mode", "\"router\"".to_string())?;
    if !listen.is_empty() {
        set("listen/endpoints", serde_json::to_string(listen)?)?;
    }
    Ok(zc)
}
