//! The engine's view of the model weights: one [`LayerW`] per manifest layer, slices borrowed
//! in place from the blob (or, in host tests, from any f32 storage).
//!
//! A layer's tensors are f32 or f16 ([`Wt`]), as the blob's precision says. The layer methods
//! ([`LayerW::run_conv`], [`LayerW::linear_cols`], …) run the same kernel for both, reading f16
//! weights widened to f32, and for an f16 layer round the kernel's output to f16 once
//! ([`narrow_f16`]): the f16 contract of `docs/f16-contract.md`.

use super::manifest::{layer_ids, layer_spec, LayerId, LayerKind, MAX_LAYERS};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::conv2d::{conv2d, Conv2d};
use crate::kernels::conv_transpose2d::{conv_transpose2d, ConvTranspose2d};
use crate::kernels::layernorm::{layer_norm, layer_norm_cols};
use crate::kernels::linear::{linear, linear_cols};
use crate::kernels::{narrow_f16, Activation};
use crate::weights::blob::Precision;
use half::f16;

/// One stored tensor of a layer: f32 or f16 elements, borrowed in place.
#[derive(Clone, Copy, Debug)]
pub enum Wt<'a> {
    /// f32 elements.
    F32(&'a [f32]),
    /// f16 elements (read widened to f32).
    F16(&'a [f16]),
}

impl Wt<'_> {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Wt::F32(s) => s.len(),
            Wt::F16(s) => s.len(),
        }
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The f32 elements, if the tensor is f32.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match self {
            Wt::F32(s) => Some(s),
            Wt::F16(_) => None,
        }
    }

    /// Element `i` as f32, if in range.
    #[inline]
    pub fn get(&self, i: usize) -> Option<f32> {
        match self {
            Wt::F32(s) => s.get(i).copied(),
            Wt::F16(s) => s.get(i).map(|v| v.to_f32()),
        }
    }

    /// Writes elements `start..start + out.len()` into `out` as f32 ([`Error::WeightShape`] when
    /// out of range).
    pub fn copy_to(&self, start: usize, out: &mut [f32]) -> Result<()> {
        let end = start.checked_add(out.len()).ok_or(Error::WeightShape)?;
        match self {
            Wt::F32(s) => out.copy_from_slice(s.get(start..end).ok_or(Error::WeightShape)?),
            Wt::F16(s) => {
                for (o, v) in out.iter_mut().zip(s.get(start..end).ok_or(Error::WeightShape)?) {
                    *o = v.to_f32();
                }
            }
        }
        Ok(())
    }

    /// The precision of the elements.
    pub fn precision(&self) -> Precision {
        match self {
            Wt::F32(_) => Precision::F32,
            Wt::F16(_) => Precision::F16,
        }
    }
}

/// Calls `$body` with `$w` and `$b` bound to the typed slices of a layer's weight and bias
/// (both of one precision; a mixed layer is [`Error::WeightShape`]).
macro_rules! with_wt {
    ($layer:expr, |$w:ident, $b:ident| $body:expr) => {
        match ($layer.weight, $layer.bias) {
            (Wt::F32($w), Wt::F32($b)) => $body,
            (Wt::F16($w), Wt::F16($b)) => $body,
            _ => Err(Error::WeightShape),
        }
    };
}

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
    pub weight: Wt<'a>,
    /// Folded bias, `out_ch` values (LayerNorm: β; an embedding: zeros, unused).
    pub bias: Wt<'a>,
}

impl LayerW<'_> {
    /// The layer's precision (of its weight; bias and weight agree, checked at load).
    pub fn precision(&self) -> Precision {
        self.weight.precision()
    }

    /// Rounds `out` to f16 when the layer is f16 (its output is a stored value).
    #[inline]
    pub fn narrow(&self, out: &mut [f32]) {
        if self.precision() == Precision::F16 {
            narrow_f16(out);
        }
    }

    /// `y = act(W·x + b)` for one vector ([`linear`]).
    pub fn linear(&self, x: &[f32], act: Activation, y: &mut [f32]) -> Result<()> {
        with_wt!(self, |w, b| linear(x, w, b, act, y))?;
        self.narrow(y);
        Ok(())
    }

    /// The layer on every column of a feature-major block ([`linear_cols`]).
    pub fn linear_cols(&self, x: &[f32], cols: usize, act: Activation, y: &mut [f32]) -> Result<()> {
        self.linear_cols_unrounded(x, cols, act, y)?;
        self.narrow(y);
        Ok(())
    }

    /// [`LayerW::linear_cols`] without the f16 rounding of the output: for outputs that stay
    /// f32 in an f16 model (MFA sampling offsets and attention logits, `docs/f16-contract.md`).
    pub fn linear_cols_unrounded(
        &self,
        x: &[f32],
        cols: usize,
        act: Activation,
        y: &mut [f32],
    ) -> Result<()> {
        with_wt!(self, |w, b| linear_cols(x, cols, w, b, act, y))
    }

    /// LayerNorm (γ = weight, β = bias) of one vector ([`layer_norm`]).
    pub fn layer_norm(&self, x: &[f32], eps: f32, y: &mut [f32]) -> Result<()> {
        with_wt!(self, |w, b| layer_norm(x, w, b, eps, y))?;
        self.narrow(y);
        Ok(())
    }

    /// In-place LayerNorm of every column of a feature-major block ([`layer_norm_cols`]).
    pub fn layer_norm_cols(&self, x: &mut [f32], cols: usize, eps: f32, stats: &mut [f32]) -> Result<()> {
        with_wt!(self, |w, b| layer_norm_cols(&mut *x, cols, w, b, eps, stats))?;
        self.narrow(x);
        Ok(())
    }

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
        self.run_conv_unrounded(input, in_h, in_w, act, out, out_hw)?;
        self.narrow(out);
        Ok(())
    }

    /// [`LayerW::run_conv`] without the f16 rounding of the output: for logits that a fused
    /// non-linearity consumes in f32 before its result is stored (depth softmax, occupancy
    /// sigmoid; `docs/f16-contract.md`).
    pub fn run_conv_unrounded(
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
                with_wt!(self, |w, b| conv2d(&p, input, w, b, &mut *out))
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
                with_wt!(self, |w, b| conv_transpose2d(&p, input, w, b, &mut *out))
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
        mut lookup: impl FnMut(&str, &[usize]) -> Result<Wt<'a>>,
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
            if weight.len() != spec.weight_len()
                || bias.len() != spec.out_ch
                || weight.precision() != bias.precision()
            {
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

    /// The precision of the layers (of the first; [`ModelWeights::from_lookup`] callers give
    /// one precision to all, [`crate::pipeline::Engine::new`] checks it against the blob's).
    pub fn precision(&self) -> Precision {
        self.layers.first().map_or(Precision::F32, |l| l.precision())
    }

    /// Rounds `out` to f16 when the model is f16: for stored values that no layer method writes
    /// (element-wise stages, softmax, pooling, sampling).
    #[inline]
    pub fn narrow(&self, out: &mut [f32]) {
        if self.precision() == Precision::F16 {
            narrow_f16(out);
        }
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
