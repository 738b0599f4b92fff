//! Ensemble checkpoints: the only part of [`crate::model`] that does I/O.
//!
//! Two layers: the format of one checkpoint (this module: [`save`], [`load`],
//! [`EnsembleFormat`]) and the policy of a directory of versioned checkpoints
//! ([`CheckpointDir`]: `CURRENT`, retention, quarantine, torn saves), which works with any
//! [`CheckpointFormat`] so that other learned state can reuse it.
//!
//! A checkpoint is a directory with two files, each written atomically
//! ([`crate::fsutil::write_atomic`]: temporary file, `fsync`, `rename`, `fsync` of the
//! directory):
//!
//! - `model.safetensors` — little-endian `F32` tensors (open it in Python with
//!   `safetensors.numpy.load_file("model.safetensors")`):
//!   - `layer{i}.weight`, shape `[E, in_i, out_i]`: member `k`'s layer `i` computes
//!     `y = act(x @ W[k] + b[k])` for row vectors `x` (note: transposed with respect to
//!     PyTorch's `nn.Linear.weight`); layer 0 is the input layer, the last layer is
//!     linear and outputs `[mean (D), raw log-variance (D)]` with `D = obs_dim (+1)`.
//!   - `layer{i}.bias`, shape `[E, out_i]`.
//!   - `normalizer.input_mean`, `normalizer.input_std` (`[obs_dim + act_dim]`): the
//!     network input is `(concat(obs, act) − mean) / std`.
//!   - `normalizer.target_mean`, `normalizer.target_std` (`[D]`): the network predicts
//!     `(concat(next_obs − obs, reward?) − mean) / std`; the raw log-variance is
//!     soft-clamped to `[min_logvar, max_logvar]` of the header in these normalised units.
//!
//!   Its safetensors metadata repeats the header under the key `foresight.header`.
//! - `model.json` — the [`Header`]: format version, architecture, spec, model version and
//!   the CRC-32 of the weights file (so a torn pair of files is detected on load).
//!
//! Loading reproduces the weights bit for bit, hence bit-identical predictions.
//!
//! Reproducing member `k`'s prediction in NumPy (checked against [`Ensemble::predict`]):
//!
//! ```text
//! import json, numpy as np
//! from safetensors.numpy import load_file
//! t = load_file("model.safetensors"); h = json.load(open("model.json"))
//! D, lo, hi = h["target_dim"], h["spec"]["min_logvar"], h["spec"]["max_logvar"]
//! sp = lambda v: np.logaddexp(0, v)
//! a = (np.concatenate([obs, act], 1) - t["normalizer.input_mean"]) / t["normalizer.input_std"]
//! for i, layer in enumerate(h["layers"]):
//!     a = a @ t[f"layer{i}.weight"][k] + t[f"layer{i}.bias"][k]
//!     if layer["activation"] == "silu": a = a / (1 + np.exp(-a))   # relu, tanh likewise
//! mu, lv = a[:, :D], a[:, D:]
//! lv = hi - sp(hi - lv); lv = lo + sp(lv - lo)
//! y = mu * t["normalizer.target_std"] + t["normalizer.target_mean"]
//! var = np.exp(lv) * t["normalizer.target_std"] ** 2        # [next_obs..., reward?]
//! next_obs_mean = obs + y[:, :h["obs_dim"]]                  # y[:, obs_dim] = reward
//! ```

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use foresight_proto::EnsembleSpec;
use serde::{Deserialize, Serialize};

use super::ensemble::{Ensemble, Normalizer};
use super::kernel::{Members, Mlp};
use super::ModelError;

mod dir;
pub(crate) mod tensors;

pub use dir::{checkpoint_name, CheckpointDir, CheckpointError, CheckpointFormat, CURRENT_FILE};
pub use tensors::LayerInfo;
use tensors::{open_checked, read_f32, write_pair, TensorSet};

/// Name of the weights file inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Name of the header file inside a checkpoint directory.
pub const HEADER_FILE: &str = "model.json";
/// Value of [`Header::format`].
pub const FORMAT: &str = "foresight-ensemble";
/// Current [`Header::format_version`].
pub const FORMAT_VERSION: u32 = 1;

/// Contents of `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`FORMAT_VERSION`] at writing time.
    pub format_version: u32,
    /// Model version (see [`Ensemble::version`]).
    pub model_version: u64,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// `obs_dim`, plus one with a reward head.
    pub target_dim: usize,
    /// Members `E`.
    pub members: usize,
    /// Layers, input first.
    pub layers: Vec<LayerInfo>,
    /// The spec the ensemble was built from.
    pub spec: EnsembleSpec,
    /// Weights file name.
    pub weights_file: String,
    /// CRC-32 of the weights file.
    pub weights_crc32: u32,
    /// Size of the weights file in bytes.
    pub weights_bytes: u64,
}

/// Serialises `model` to the bytes of `model.safetensors` and the [`Header`] of
/// `model.json` (no I/O).
pub fn to_bytes(model: &Ensemble) -> Result<(Vec<u8>, Header), ModelError> {
    let e = model.members();
    let layers = LayerInfo::of(&model.members[0]);
    let mut tensors = TensorSet::default();
    for (i, li) in layers.iter().enumerate() {
        let w: Vec<f32> = model
            .members
            .iter()
            .flat_map(|m| m.layers[i].weight.clone())
            .collect();
        let b: Vec<f32> = model
            .members
            .iter()
            .flat_map(|m| m.layers[i].bias.clone())
            .collect();
        tensors.push(
            format!("layer{i}.weight"),
            vec![e, li.in_dim, li.out_dim],
            &w,
        );
        tensors.push(format!("layer{i}.bias"), vec![e, li.out_dim], &b);
    }
    let n = &model.norm;
    for (name, v) in [
        ("normalizer.input_mean", &n.input_mean),
        ("normalizer.input_std", &n.input_std),
        ("normalizer.target_mean", &n.target_mean),
        ("normalizer.target_std", &n.target_std),
    ] {
        tensors.push(name, vec![v.len()], v);
    }
    let mut header = Header {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        model_version: model.version,
        obs_dim: model.obs_dim,
        act_dim: model.act_dim,
        target_dim: model.target_dim(),
        members: e,
        layers,
        spec: model.spec.clone(),
        weights_file: WEIGHTS_FILE.into(),
        weights_crc32: 0,
        weights_bytes: 0,
    };
    let meta_json = serde_json::to_string(&header)
        .map_err(|err| ModelError::Checkpoint(format!("header: {err}")))?;
    let meta = HashMap::from([("foresight.header".to_string(), meta_json)]);
    let bytes = tensors.serialize(meta).map_err(ModelError::Checkpoint)?;
    header.weights_crc32 = crc32fast::hash(&bytes);
    header.weights_bytes = bytes.len() as u64;
    Ok((bytes, header))
}

/// Rebuilds an ensemble from the bytes of `model.safetensors` and its [`Header`] (no I/O).
pub fn from_bytes(bytes: &[u8], header: &Header) -> Result<Ensemble, ModelError> {
    if header.format != FORMAT || header.format_version > FORMAT_VERSION {
        return Err(ModelError::Checkpoint(format!(
            "unsupported format {} v{}",
            header.format, header.format_version
        )));
    }
    let st = open_checked(bytes, header.weights_crc32, header.weights_bytes)
        .map_err(ModelError::Checkpoint)?;
    let read =
        |name: &str, shape: &[usize]| read_f32(&st, name, shape).map_err(ModelError::Checkpoint);
    let e = header.members;
    if e == 0 || header.layers.is_empty() {
        return Err(ModelError::Checkpoint("empty architecture".into()));
    }
    let mut members: Vec<Mlp> = (0..e).map(|_| Mlp { layers: vec![] }).collect();
    for (i, li) in header.layers.iter().enumerate() {
        let (din, dout) = (li.in_dim, li.out_dim);
        let w = read(&format!("layer{i}.weight"), &[e, din, dout])?;
        let b = read(&format!("layer{i}.bias"), &[e, dout])?;
        for (k, m) in members.iter_mut().enumerate() {
            m.layers.push(li.dense(
                w[k * din * dout..(k + 1) * din * dout].to_vec(),
                b[k * dout..(k + 1) * dout].to_vec(),
            ));
        }
    }
    let (ind, d) = (header.obs_dim + header.act_dim, header.target_dim);
    if !LayerInfo::chain_fits(&header.layers, ind, 2 * d)
        || d != header.obs_dim + header.spec.predict_reward as usize
    {
        return Err(ModelError::Checkpoint("inconsistent architecture".into()));
    }
    let norm = Normalizer {
        input_mean: read("normalizer.input_mean", &[ind])?,
        input_std: read("normalizer.input_std", &[ind])?,
        target_mean: read("normalizer.target_mean", &[d])?,
        target_std: read("normalizer.target_std", &[d])?,
    };
    Ok(Ensemble {
        spec: header.spec.clone(),
        obs_dim: header.obs_dim,
        act_dim: header.act_dim,
        members: Members::new(members),
        norm,
        version: header.model_version,
    })
}

/// Saves `model` into the directory `dir` (created if missing): first the weights, then
/// the header, each atomically. A reader sees either the old or the new checkpoint, or a
/// mismatched pair that [`load`] rejects.
pub fn save(model: &Ensemble, dir: &Path) -> Result<Header, ModelError> {
    let (bytes, header) = to_bytes(model)?;
    write_pair(dir, WEIGHTS_FILE, &bytes, HEADER_FILE, &header)?;
    Ok(header)
}

/// Loads the checkpoint in directory `dir`.
pub fn load(dir: &Path) -> Result<Ensemble, ModelError> {
    let json = fs::read(dir.join(HEADER_FILE))?;
    let header: Header = serde_json::from_slice(&json)
        .map_err(|err| ModelError::Checkpoint(format!("{HEADER_FILE}: {err}")))?;
    let bytes = fs::read(dir.join(&header.weights_file))?;
    from_bytes(&bytes, &header)
}

/// The ensemble checkpoint format ([`save`], [`load`]) for a [`CheckpointDir`].
#[derive(Debug, Clone, Copy, Default)]
pub struct EnsembleFormat;

impl CheckpointFormat for EnsembleFormat {
    type Value = Ensemble;
    type Error = ModelError;
    fn save(&self, value: &Ensemble, dir: &Path) -> Result<(), ModelError> {
        save(value, dir).map(|_| ())
    }
    fn load(&self, dir: &Path) -> Result<Ensemble, ModelError> {
        load(dir)
    }
}

#[cfg(test)]
mod tests {
    use safetensors::SafeTensors;

    use super::*;
    use crate::fsutil::write_atomic;

    #[test]
    fn save_load_predict_is_bit_identical() {
        let spec = EnsembleSpec {
            members: 3,
            hidden_layers: 2,
            hidden_width: 16,
            predict_reward: true,
            ..Default::default()
        };
        let mut m = Ensemble::new(&spec, 3, 1, 5).unwrap();
        // Non-trivial normaliser and weights: train briefly.
        let n = 200;
        let obs: Vec<f32> = (0..n * 3)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let act: Vec<f32> = (0..n)
            .map(|i| ((i * 13 % 29) as f32 / 14.0) - 1.0)
            .collect();
        let next: Vec<f32> = obs.iter().map(|x| x * 0.9 + 0.1).collect();
        let rew: Vec<f32> = (0..n).map(|i| obs[3 * i] * act[i]).collect();
        let data = Transitions {
            obs: &obs,
            act: &act,
            next_obs: &next,
            reward: Some(&rew),
        };
        let cfg = TrainConfig {
            max_epochs: 3,
            ..Default::default()
        };
        m.fit(&data, &cfg).unwrap();
        m.set_version(42);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt");
        save(&m, &path).unwrap();
        let l = load(&path).unwrap();
        assert_eq!(l, m);
        assert_eq!(l.version(), 42);
        let a = m.predict(&obs, &act).unwrap();
        let b = l.predict(&obs, &act).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.mean), bits(&b.mean));
        assert_eq!(bits(&a.var), bits(&b.var));
        // The weights file is plain safetensors with the documented names and shapes.
        let bytes = fs::read(path.join(WEIGHTS_FILE)).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("layer0.weight").unwrap().shape(), &[3, 4, 16]);
        assert_eq!(st.tensor("layer2.bias").unwrap().shape(), &[3, 8]);
        assert_eq!(st.tensor("normalizer.target_std").unwrap().shape(), &[4]);
        // A torn pair is rejected.
        let mut other = m.clone();
        other.members[0].layers[0].weight[0] += 1.0;
        let (bytes2, _) = to_bytes(&other).unwrap();
        write_atomic(&path.join(WEIGHTS_FILE), &bytes2).unwrap();
        assert!(matches!(load(&path), Err(ModelError::Checkpoint(_))));
    }

    use super::super::{TrainConfig, Transitions};
}
