//! The safetensors layer shared by the ensemble's and the policy's checkpoints: named
//! little-endian `F32` tensors, the layer shapes of an MLP as the headers record them, the
//! weights-file check against its header, and the write order of a checkpoint's two files.
//! Errors are plain messages; each format wraps them in its own error type.

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use foresight_proto::Activation;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::fsutil::write_atomic;
use crate::model::kernel::{Dense, Mlp};

/// One layer's shape in a checkpoint header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerInfo {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Activation after the affine map.
    pub activation: Activation,
}

impl LayerInfo {
    /// The shapes of `mlp`'s layers, input first.
    pub(crate) fn of(mlp: &Mlp) -> Vec<LayerInfo> {
        mlp.layers
            .iter()
            .map(|l| LayerInfo {
                in_dim: l.in_dim,
                out_dim: l.out_dim,
                activation: l.activation,
            })
            .collect()
    }

    /// Whether `layers` is a non-empty chain from `in_dim` inputs to `out_dim` outputs.
    pub(crate) fn chain_fits(layers: &[LayerInfo], in_dim: usize, out_dim: usize) -> bool {
        layers.first().map(|l| l.in_dim) == Some(in_dim)
            && layers.last().map(|l| l.out_dim) == Some(out_dim)
            && layers.windows(2).all(|w| w[0].out_dim == w[1].in_dim)
    }

    /// An empty layer of this shape, to be filled with weights.
    pub(crate) fn dense(&self, weight: Vec<f32>, bias: Vec<f32>) -> Dense {
        Dense {
            in_dim: self.in_dim,
            out_dim: self.out_dim,
            activation: self.activation,
            weight,
            bias,
        }
    }
}

/// Tensors collected for one weights file, in insertion order.
#[derive(Debug, Default)]
pub(crate) struct TensorSet(Vec<(String, Vec<usize>, Vec<u8>)>);

impl TensorSet {
    /// Adds `values` (row-major, `shape`) as tensor `name`.
    pub(crate) fn push(&mut self, name: impl Into<String>, shape: Vec<usize>, values: &[f32]) {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        let bytes = values.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.0.push((name.into(), shape, bytes));
    }

    /// The safetensors bytes, with `metadata`.
    pub(crate) fn serialize(&self, metadata: HashMap<String, String>) -> Result<Vec<u8>, String> {
        let views = self
            .0
            .iter()
            .map(|(n, s, d)| TensorView::new(Dtype::F32, s.clone(), d).map(|v| (n.clone(), v)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| format!("tensor: {e}"))?;
        safetensors::serialize(views, Some(metadata)).map_err(|e| format!("safetensors: {e}"))
    }
}

/// Tensor `name` of `st`, which must be `F32` of exactly `shape`.
pub(crate) fn read_f32(
    st: &SafeTensors<'_>,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>, String> {
    let t = st.tensor(name).map_err(|e| format!("tensor {name}: {e}"))?;
    if t.dtype() != Dtype::F32 || t.shape() != shape {
        return Err(format!(
            "tensor {name}: {:?} {:?}, want F32 {shape:?}",
            t.dtype(),
            t.shape()
        ));
    }
    Ok(t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Parses a weights file after checking it against the CRC-32 and size its header
/// recorded (a torn or foreign pair of files fails here).
pub(crate) fn open_checked(bytes: &[u8], crc32: u32, len: u64) -> Result<SafeTensors<'_>, String> {
    if crc32fast::hash(bytes) != crc32 || bytes.len() as u64 != len {
        return Err("weights file does not match its header (torn or foreign checkpoint)".into());
    }
    SafeTensors::deserialize(bytes).map_err(|e| format!("safetensors: {e}"))
}

/// Writes a checkpoint's weights file, then its JSON header, each atomically, into `dir`
/// (created if missing): a reader sees the old pair, the new pair, or a mismatched pair
/// that [`open_checked`] rejects.
pub(crate) fn write_pair(
    dir: &Path,
    weights_file: &str,
    weights: &[u8],
    header_file: &str,
    header: &impl Serialize,
) -> std::io::Result<()> {
    let json = serde_json::to_vec_pretty(header).map_err(std::io::Error::other)?;
    fs::create_dir_all(dir)?;
    write_atomic(&dir.join(weights_file), weights)?;
    write_atomic(&dir.join(header_file), &json)
}
