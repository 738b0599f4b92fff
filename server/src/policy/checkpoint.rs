//! Policy checkpoints, beside the model's: `policy/ckpt-<version>/{policy.safetensors,
//! policy.json}`, each file written atomically, managed by a
//! [`CheckpointDir`](crate::model::checkpoint::CheckpointDir) like the model's.
//!
//! `policy.safetensors` holds little-endian `F32` tensors `layer{i}.weight` (`[in, out]`,
//! `y = act(x @ W + b)` for row vectors), `layer{i}.bias` (`[out]`),
//! `normalizer.input_mean`, `normalizer.input_std` (`[obs_dim + goal_dim]`),
//! `action.centre`, `action.half` (`[act_dim]`). The last layer outputs `[u, r]`; the mean
//! action is `centre + half · tanh(u)` (see [`super`]). `policy.json` is the [`Header`]
//! with the CRC-32 of the weights file.

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use foresight_proto::PolicySpec;
use serde::{Deserialize, Serialize};

use super::{GaussianPolicy, PolicyError};
use crate::model::checkpoint::tensors::{open_checked, read_f32, write_pair, TensorSet};
use crate::model::checkpoint::CheckpointFormat;
pub use crate::model::checkpoint::LayerInfo;
use crate::model::kernel::{Members, Mlp};

/// Weights file name.
pub const WEIGHTS_FILE: &str = "policy.safetensors";
/// Header file name.
pub const HEADER_FILE: &str = "policy.json";
/// [`Header::format`].
pub const FORMAT: &str = "foresight-policy";

/// Contents of `policy.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Always [`FORMAT`].
    pub format: String,
    /// Format version (1).
    pub format_version: u32,
    /// Policy version.
    pub policy_version: u64,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Goal dimension.
    pub goal_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Layers.
    pub layers: Vec<LayerInfo>,
    /// The spec.
    pub spec: PolicySpec,
    /// CRC-32 of the weights file.
    pub weights_crc32: u32,
    /// Its size.
    pub weights_bytes: u64,
}

fn ck(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Checkpoint(e.to_string())
}

/// Writes `p` into `dir` (weights, then header).
pub fn save(p: &GaussianPolicy, dir: &Path) -> Result<(), PolicyError> {
    let net = &p.net[0];
    let mut tensors = TensorSet::default();
    for (i, l) in net.layers.iter().enumerate() {
        tensors.push(
            format!("layer{i}.weight"),
            vec![l.in_dim, l.out_dim],
            &l.weight,
        );
        tensors.push(format!("layer{i}.bias"), vec![l.out_dim], &l.bias);
    }
    for (name, v) in [
        ("normalizer.input_mean", &p.input_mean),
        ("normalizer.input_std", &p.input_std),
        ("action.centre", &p.centre),
        ("action.half", &p.half),
    ] {
        tensors.push(name, vec![v.len()], v);
    }
    let data = tensors.serialize(HashMap::new()).map_err(ck)?;
    let header = Header {
        format: FORMAT.into(),
        format_version: 1,
        policy_version: p.version,
        obs_dim: p.obs_dim,
        goal_dim: p.goal_dim,
        act_dim: p.act_dim,
        layers: LayerInfo::of(net),
        spec: p.spec.clone(),
        weights_crc32: crc32fast::hash(&data),
        weights_bytes: data.len() as u64,
    };
    write_pair(dir, WEIGHTS_FILE, &data, HEADER_FILE, &header)?;
    Ok(())
}

/// Loads the policy in `dir`.
pub fn load(dir: &Path) -> Result<GaussianPolicy, PolicyError> {
    let header: Header = serde_json::from_slice(&fs::read(dir.join(HEADER_FILE))?).map_err(ck)?;
    let data = fs::read(dir.join(WEIGHTS_FILE))?;
    if header.format != FORMAT {
        return Err(ck(format!("unsupported format {}", header.format)));
    }
    let st = open_checked(&data, header.weights_crc32, header.weights_bytes).map_err(ck)?;
    let read = |name: &str, shape: &[usize]| read_f32(&st, name, shape).map_err(ck);
    let (din, a) = (header.obs_dim + header.goal_dim, header.act_dim);
    if !LayerInfo::chain_fits(&header.layers, din, 2 * a) {
        return Err(ck("inconsistent architecture"));
    }
    let mut layers = Vec::new();
    for (i, li) in header.layers.iter().enumerate() {
        layers.push(li.dense(
            read(&format!("layer{i}.weight"), &[li.in_dim, li.out_dim])?,
            read(&format!("layer{i}.bias"), &[li.out_dim])?,
        ));
    }
    Ok(GaussianPolicy {
        net: Members::new(vec![Mlp { layers }]),
        input_mean: read("normalizer.input_mean", &[din])?,
        input_std: read("normalizer.input_std", &[din])?,
        centre: read("action.centre", &[a])?,
        half: read("action.half", &[a])?,
        obs_dim: header.obs_dim,
        goal_dim: header.goal_dim,
        act_dim: a,
        spec: header.spec,
        version: header.policy_version,
    })
}

/// The policy format for a [`CheckpointDir`](crate::model::checkpoint::CheckpointDir).
#[derive(Debug, Clone, Copy, Default)]
pub struct PolicyFormat;

impl CheckpointFormat for PolicyFormat {
    type Value = GaussianPolicy;
    type Error = PolicyError;
    fn save(&self, value: &GaussianPolicy, dir: &Path) -> Result<(), PolicyError> {
        save(value, dir)
    }
    fn load(&self, dir: &Path) -> Result<GaussianPolicy, PolicyError> {
        load(dir)
    }
}

#[cfg(test)]
mod tests {
    use foresight_proto::AgentSpec;

    use super::*;
    use crate::fsutil::write_atomic;

    #[test]
    fn save_load_is_bit_identical_and_torn_pairs_fail() {
        let mut s = AgentSpec::for_env("p", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s.policy = Some(PolicySpec {
            hidden_width: 16,
            goal_dim: 2,
            ..PolicySpec::default()
        });
        let mut p = GaussianPolicy::new(&s).unwrap();
        p.input_mean = vec![0.1, 0.2, 0.3, 0.4, 0.5];
        p.set_version(7);
        let dir = tempfile::tempdir().unwrap();
        save(&p, dir.path()).unwrap();
        let l = load(dir.path()).unwrap();
        assert_eq!(l, p);
        let x = [0.3, -0.2, 1.0, 0.5, 0.5];
        assert_eq!(l.act(&x[..3], Some(&x[3..])), p.act(&x[..3], Some(&x[3..])));
        let mut other = p.clone();
        other.net[0].layers[0].weight[0] += 1.0;
        let h = fs::read(dir.path().join(HEADER_FILE)).unwrap();
        save(&other, dir.path()).unwrap();
        write_atomic(&dir.path().join(HEADER_FILE), &h).unwrap();
        assert!(load(dir.path()).is_err());
    }
}
