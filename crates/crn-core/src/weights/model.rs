//! The engine's view of the model weights: one [`LayerW`] per manifest layer, slices borrowed
//! in place from the blob (or, in host tests, from any f32 storage).

use super::manifest::{layer_ids, layer_spec, LayerId, LayerKind, MAX_LAYERS};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::conv2d::{conv2d, Conv2d};
use crate::kernels::conv_transpose2d::{conv_transpose2d, ConvTranspose2d};
use crate::kernels::Activation;

/// One folded layer: kind, channels and its weight and bias.
#[derive(Clone, Copy, Debug)]
pub struct LayerW<'a> {
    /// Which layer.
    pub id: LayerId,
    /// Kind and geometry.
    pub kind: LayerKind,
    /// Input channels.
    pub in_ch: usize,
    /// Output channels.
    pub out_ch: usize,
    /// Folded weight (manifest layout).
    pub weight: &'a [f32],
    /// Folded bias, `out_ch` values (LayerNorm: β; an embedding: zeros, unused).
    pub bias: &'a [f32],
}

impl LayerW<'_> {
    /// Runs a conv or transposed-conv layer on a CHW input of `in_h × in_w`, writing a CHW
    /// output of `out_h × out_w` (for transposed convs `out_h`/`out_w` may crop).
    pub fn run_conv(
        &self,
        input: &[f32],
        in_h: usize,
        in_w: usize,
        act: Activation,
        out: &mut [f32],
        out_hw: (usize, usize),
    ) -> Result<()> {
        match self.kind {
            LayerKind::Conv2d { k, stride, pad, mode } => {
                let p =
                    Conv2d { in_ch: self.in_ch, in_h, in_w, out_ch: self.out_ch, k, stride, pad, mode, act };
                if p.out_hw() != out_hw {
                    return Err(Error::ShapeMismatch { expected: p.out_hw().0, got: out_hw.0 });
                }
                conv2d(&p, input, self.weight, self.bias, out)
            }
            LayerKind::ConvTranspose2d { k } => {
                let p = ConvTranspose2d {
                    in_ch: self.in_ch,
                    in_h,
                    in_w,
                    out_ch: self.out_ch,
                    k,
                    out_h: out_hw.0,
                    out_w: out_hw.1,
                    act,
                };
                conv_transpose2d(&p, input, self.weight, self.bias, out)
            }
            LayerKind::Linear | LayerKind::LayerNorm | LayerKind::Embedding => Err(Error::WeightShape),
        }
    }

    /// Output size of a conv layer on `in_h × in_w` (transposed: `k·in`).
    pub fn out_hw(&self, in_h: usize, in_w: usize) -> (usize, usize) {
        match self.kind {
            LayerKind::Conv2d { k, stride, pad, mode } => Conv2d {
                in_ch: self.in_ch,
                in_h,
                in_w,
                out_ch: self.out_ch,
                k,
                stride,
                pad,
                mode,
                act: Activation::None,
            }
            .out_hw(),
            LayerKind::ConvTranspose2d { k } => (in_h * k, in_w * k),
            LayerKind::Linear | LayerKind::LayerNorm | LayerKind::Embedding => (1, 1),
        }
    }
}

/// All layers of a configuration, in manifest order.
#[derive(Clone, Debug)]
pub struct ModelWeights<'a> {
    ids: heapless::Vec<LayerId, MAX_LAYERS>,
    layers: heapless::Vec<LayerW<'a>, MAX_LAYERS>,
}

impl<'a> ModelWeights<'a> {
    /// Builds the layer table, asking `lookup(name_of_weight_or_bias, expected_len)` for each
    /// tensor. `lookup` returns `Err(WeightMissing)` / `Err(WeightShape)` as appropriate.
    pub fn from_lookup(
        cfg: &ModelConfig,
        mut lookup: impl FnMut(&str, &[usize]) -> Result<&'a [f32]>,
    ) -> Result<Self> {
        let ids = layer_ids(cfg);
        let mut layers = heapless::Vec::new();
        for &id in &ids {
            let spec = layer_spec(cfg, id);
            let mut name = spec.name.clone();
            let (shape, rank) = spec.weight_shape();
            name.push_str(".weight").map_err(|_| Error::WeightMissing)?;
            let weight = lookup(&name, &shape[..rank])?;
            let mut name = spec.name.clone();
            name.push_str(".bias").map_err(|_| Error::WeightMissing)?;
            let bias = lookup(&name, &[spec.out_ch])?;
            if weight.len() != spec.weight_len() || bias.len() != spec.out_ch {
                return Err(Error::WeightShape);
            }
            let l = LayerW { id, kind: spec.kind, in_ch: spec.in_ch, out_ch: spec.out_ch, weight, bias };
            layers.push(l).map_err(|_| Error::WeightShape)?;
        }
        Ok(ModelWeights { ids, layers })
    }

    /// The layer `id`.
    pub fn layer(&self, id: LayerId) -> Result<&LayerW<'a>> {
        self.ids.iter().position(|&l| l == id).and_then(|i| self.layers.get(i)).ok_or(Error::WeightMissing)
    }

    /// Number of layers.
    pub fn len(&self) -> usize {
        self.layers.len()
    }

    /// True when there are no layers.
    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }
}
