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

use foresight_proto::{Activation, PolicySpec};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::{GaussianPolicy, PolicyError};
use crate::fsutil::write_atomic;
use crate::model::checkpoint::CheckpointFormat;
use crate::model::kernel::{Dense, Members, Mlp};

/// Weights file name.
pub const WEIGHTS_FILE: &str = "policy.safetensors";
/// Header file name.
pub const HEADER_FILE: &str = "policy.json";
/// [`Header::format`].
pub const FORMAT: &str = "foresight-policy";

/// One layer's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerInfo {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Activation.
    pub activation: Activation,
}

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

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn ck(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Checkpoint(e.to_string())
}

/// Writes `p` into `dir` (weights, then header).
pub fn save(p: &GaussianPolicy, dir: &Path) -> Result<(), PolicyError> {
    let net = &p.net[0];
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, l) in net.layers.iter().enumerate() {
        tensors.push((
            format!("layer{i}.weight"),
            vec![l.in_dim, l.out_dim],
            bytes(&l.weight),
        ));
        tensors.push((format!("layer{i}.bias"), vec![l.out_dim], bytes(&l.bias)));
    }
    for (name, v) in [
        ("normalizer.input_mean", &p.input_mean),
        ("normalizer.input_std", &p.input_std),
        ("action.centre", &p.centre),
        ("action.half", &p.half),
    ] {
        tensors.push((name.into(), vec![v.len()], bytes(v)));
    }
    let views = tensors
        .iter()
        .map(|(n, s, d)| TensorView::new(Dtype::F32, s.clone(), d).map(|v| (n.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(ck)?;
    let data = safetensors::serialize(views, Some(HashMap::new())).map_err(ck)?;
    let header = Header {
        format: FORMAT.into(),
        format_version: 1,
        policy_version: p.version,
        obs_dim: p.obs_dim,
        goal_dim: p.goal_dim,
        act_dim: p.act_dim,
        layers: net
            .layers
            .iter()
            .map(|l| LayerInfo {
                in_dim: l.in_dim,
                out_dim: l.out_dim,
                activation: l.activation,
            })
            .collect(),
        spec: p.spec.clone(),
        weights_crc32: crc32fast::hash(&data),
        weights_bytes: data.len() as u64,
    };
    fs::create_dir_all(dir)?;
    write_atomic(&dir.join(WEIGHTS_FILE), &data)?;
    write_atomic(
        &dir.join(HEADER_FILE),
        &serde_json::to_vec_pretty(&header).map_err(ck)?,
    )?;
    Ok(())
}

fn read(st: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Vec<f32>, PolicyError> {
    let t = st.tensor(name).map_err(ck)?;
    if t.dtype() != Dtype::F32 || t.shape() != shape {
        return Err(ck(format!("tensor {name} has the wrong type or shape")));
    }
    Ok(t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Loads the policy in `dir`.
pub fn load(dir: &Path) -> Result<GaussianPolicy, PolicyError> {
    let header: Header = serde_json::from_slice(&fs::read(dir.join(HEADER_FILE))?).map_err(ck)?;
    let data = fs::read(dir.join(WEIGHTS_FILE))?;
    if header.format != FORMAT
        || crc32fast::hash(&data) != header.weights_crc32
        || data.len() as u64 != header.weights_bytes
    {
        return Err(ck("weights file does not match its header"));
    }
    let st = SafeTensors::deserialize(&data).map_err(ck)?;
    let mut layers = Vec::new();
    for (i, li) in header.layers.iter().enumerate() {
        layers.push(Dense {
            in_dim: li.in_dim,
            out_dim: li.out_dim,
            activation: li.activation,
            weight: read(&st, &format!("layer{i}.weight"), &[li.in_dim, li.out_dim])?,
            bias: read(&st, &format!("layer{i}.bias"), &[li.out_dim])?,
        });
    }
    let (din, a) = (header.obs_dim + header.goal_dim, header.act_dim);
    if layers.first().map(|l| l.in_dim) != Some(din)
        || layers.last().map(|l| l.out_dim) != Some(2 * a)
        || layers.windows(2).any(|w| w[0].out_dim != w[1].in_dim)
    {
        return Err(ck("inconsistent architecture"));
    }
    Ok(GaussianPolicy {
        net: Members::new(vec![Mlp { layers }]),
        input_mean: read(&st, "normalizer.input_mean", &[din])?,
        input_std: read(&st, "normalizer.input_std", &[din])?,
        centre: read(&st, "action.centre", &[a])?,
        half: read(&st, "action.half", &[a])?,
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
