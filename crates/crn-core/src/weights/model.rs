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
use crate::kernels::check_len;
use crate::kernels::conv2d::{conv2d, Conv2d};
use crate::kernels::conv2d_i8::{conv2d_i8, Conv2dI8, Conv2dI8Weights};
use crate::kernels::conv2d_i8_acc::conv2d_i8_acc;
use crate::kernels::conv_transpose2d::{conv_transpose2d, ConvTranspose2d};
use crate::kernels::conv_transpose2d_i8::{conv_transpose2d_i8, ConvTranspose2dI8};
use crate::kernels::layernorm::{layer_norm, layer_norm_cols};
use crate::kernels::linear::{linear, linear_cols};
use crate::kernels::{narrow_f16, Activation};
use crate::quant::pool::PoolQ;
use crate::quant::residual::ResidualI8;
use crate::quant::{QParams, Requant, RoundingRule};
use crate::weights::blob::{Blob, Precision, Rounding};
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

/// The int8 numbers of one layer (`docs/int8-contract.md` §14), borrowed from the blob.
#[derive(Clone, Copy, Debug)]
pub struct LayerQ<'a> {
    /// Weight in the manifest layout, symmetric per output channel.
    pub weight: &'a [i8],
    /// Bias `[out_ch]` in units of `s_x · s_w[oc]`.
    pub bias: &'a [i32],
    /// Requantization pairs `[out_ch][2]` = (M, shift), checked when used (empty for an
    /// accumulator-output layer).
    pub requant: &'a [i32],
    /// Parameters of the input activation.
    pub input: QParams,
    /// Parameters of the output activation (`None` for an accumulator-output layer).
    pub output: Option<QParams>,
    /// Accumulator-output layers (the head's task output convs, §15): the real value of one
    /// accumulator unit per output channel, `s_x · s_w[oc]` (f32); empty otherwise.
    pub acc_scale: &'a [f32],
    /// Requantization rounding (the blob's).
    pub rule: RoundingRule,
    /// The residual sum fused with this layer's accumulators (head BasicBlock conv2:
    /// `<name>.add`, §16) and the parameters of its output (`<name>.add.output`).
    pub residual: Option<(ResidualI8<'a>, QParams)>,
    /// The exponential table of the softmax that reads this layer's int8 output (DepthNet's
    /// depth logits: `<name>.exp`, i32 `[256]`, Q0.22, §6 and §17; checked when used by
    /// [`crate::quant::tables::ExpTable::from_entries`]); empty otherwise.
    pub exp: &'a [i32],
    /// `<name>.table` (i32), the layer's integer tables (MFA, `docs/int8-contract.md` §18): a
    /// LayerNorm's (frac, E, G, B); the sampling offsets' and attention logits' positional
    /// accumulator tables (and the logits' exp table); the radar occupancy output conv's
    /// Q0.15 sigmoid (`<name>.sigmoid`, §19). Empty for other layers.
    pub table: &'a [i32],
    /// `<name>.add` (i32) of an MFA LayerNorm: the residual sum that forms its input (§18).
    /// Empty for other layers.
    pub add: &'a [i32],
}

/// Words of the stack scratch the Cortex-M DSP convolution gets (16 KiB; a layer that needs
/// more runs the portable kernel, which gives the same bytes).
#[cfg(all(target_arch = "arm", feature = "dsp"))]
const DSP_SCRATCH_WORDS: usize = 4096;

/// One int8 convolution: on Arm with crn-core's `dsp` feature the DSP kernel
/// ([`crate::kernels::conv2d_i8::conv2d_i8_dsp`], byte-equal to the specification, tested on
/// the target) when its scratch fits `DSP_SCRATCH_WORDS` (16 KiB); elsewhere the portable
/// [`conv2d_i8`].
#[inline]
fn conv_i8(p: &Conv2dI8, input: &[i8], w: &Conv2dI8Weights<'_>, out: &mut [i8]) -> crate::quant::Result<()> {
    #[cfg(all(target_arch = "arm", feature = "dsp"))]
    {
        let mut scratch = [0u32; DSP_SCRATCH_WORDS];
        if p.dsp_scratch_words() <= scratch.len() {
            return crate::kernels::conv2d_i8::conv2d_i8_dsp(p, input, w, &mut scratch, out);
        }
    }
    conv2d_i8(p, input, w, out)
}

/// Output channels requantized per kernel call: the (M, shift) pairs of one chunk are checked
/// into a stack array of this many [`Requant`] values (a convolution with more output channels
/// runs chunk by chunk: its weights, biases and outputs are channel-major).
pub const REQUANT_CHUNK: usize = 256;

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
    /// Folded bias, `out_ch` values (LayerNorm: β; an embedding: zeros, unused). Empty for an
    /// int8 layer.
    pub bias: Wt<'a>,
    /// The int8 numbers, for a layer stored in int8 (then `weight` and `bias` are empty).
    pub q: Option<LayerQ<'a>>,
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
    /// output of `out_h × out_w` (for transposed convs `out_h`/`out_w` may crop). The input is
    /// f32, or 2-byte f16 (the f16 plan's temporal stack), read as f32 exactly; the output is
    /// rounded once to f16 in an f16 model.
    pub fn run_conv<I: crate::kernels::Elem>(
        &self,
        input: &[I],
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
    pub fn run_conv_unrounded<I: crate::kernels::Elem>(
        &self,
        input: &[I],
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

    /// The int8 numbers ([`Error::BlobPrecision`] for a float layer).
    pub fn int8(&self) -> Result<&LayerQ<'_>> {
        self.q.as_ref().ok_or(Error::BlobPrecision)
    }

    /// The int8 output parameters ([`Error::WeightMissing`] for an accumulator-output layer).
    pub fn output_q(&self) -> Result<QParams> {
        self.int8()?.output.ok_or(Error::WeightMissing)
    }

    /// Runs an int8 conv layer to real outputs (`docs/int8-contract.md` §15): the i32
    /// accumulators ([`LayerW::run_conv_i8_acc`]) written into `out`'s bytes, then each turned
    /// in place into the f32 value `acc as f32 · acc_scale[oc]` (`out` holds
    /// `out_ch · out_h · out_w` f32 values afterwards).
    pub fn run_conv_i8_real(
        &self,
        input: &[i8],
        input_zero_point: i32,
        in_hw: (usize, usize),
        out: &mut [f32],
        out_hw: (usize, usize),
    ) -> Result<()> {
        let q = self.int8()?;
        check_len(self.out_ch, q.acc_scale.len())?;
        self.run_conv_i8_acc(input, input_zero_point, in_hw, bytemuck::cast_slice_mut(&mut *out), out_hw)?;
        let plane = out_hw.0 * out_hw.1;
        for (ch, &s) in out.chunks_exact_mut(plane.max(1)).zip(q.acc_scale) {
            for v in ch {
                *v = v.to_bits() as i32 as f32 * s;
            }
        }
        Ok(())
    }

    /// Runs an int8 conv layer to its i32 accumulators ([`conv2d_i8_acc`], bias included, no
    /// requantization). The input zero point must be the layer's ([`Error::QuantChain`]).
    pub fn run_conv_i8_acc(
        &self,
        input: &[i8],
        input_zero_point: i32,
        in_hw: (usize, usize),
        out: &mut [i32],
        out_hw: (usize, usize),
    ) -> Result<()> {
        let q = self.int8()?;
        if q.input.zero_point != input_zero_point {
            return Err(Error::QuantChain);
        }
        let LayerKind::Conv2d { k, stride, pad, mode } = self.kind else { return Err(Error::WeightShape) };
        let geom = Conv2d {
            in_ch: self.in_ch,
            in_h: in_hw.0,
            in_w: in_hw.1,
            out_ch: self.out_ch,
            k,
            stride,
            pad,
            mode,
            act: Activation::None,
        };
        if geom.out_hw() != out_hw {
            return Err(Error::ShapeMismatch { expected: geom.out_hw().0, got: out_hw.0 });
        }
        #[cfg(all(target_arch = "arm", feature = "dsp"))]
        {
            // The DSP blocks of `conv_i8` with the sums written out (byte-equal, tested).
            let mut scratch = [0u32; DSP_SCRATCH_WORDS];
            let p = Conv2dI8 { geom, input_zero_point, output_zero_point: 0, rule: q.rule };
            if p.dsp_scratch_words() <= scratch.len() {
                return Ok(crate::kernels::conv2d_i8::conv2d_i8_acc_dsp(
                    &geom,
                    input_zero_point,
                    input,
                    q.weight,
                    q.bias,
                    &mut scratch,
                    out,
                )?);
            }
        }
        Ok(conv2d_i8_acc(&geom, input_zero_point, input, q.weight, q.bias, out)?)
    }

    /// Runs an int8 conv or transposed-conv layer (`kernels::conv2d_i8`,
    /// `kernels::conv_transpose2d_i8`) on a CHW i8 input quantized with `input_zero_point`,
    /// which must be the layer's ([`Error::QuantChain`] otherwise). Output zero point: the
    /// layer's. Output channels run in chunks of [`REQUANT_CHUNK`] (a transposed conv: at most
    /// that many, [`Error::WeightShape`] otherwise).
    #[allow(clippy::too_many_arguments)]
    pub fn run_conv_i8(
        &self,
        input: &[i8],
        input_zero_point: i32,
        in_h: usize,
        in_w: usize,
        act: Activation,
        out: &mut [i8],
        out_hw: (usize, usize),
    ) -> Result<()> {
        let q = self.int8()?;
        if q.input.zero_point != input_zero_point {
            return Err(Error::QuantChain);
        }
        let plane = out_hw.0.checked_mul(out_hw.1).ok_or(Error::WeightShape)?;
        let per_oc = self.weight_per_out_channel();
        let mut rq = [Requant::ZERO; REQUANT_CHUNK];
        let mut first = 0;
        while first < self.out_ch {
            let n = (self.out_ch - first).min(REQUANT_CHUNK);
            let pairs = q.requant.get(2 * first..2 * (first + n)).ok_or(Error::WeightShape)?;
            for (r, p) in rq.iter_mut().zip(pairs.chunks_exact(2)) {
                if let [m, sh] = *p {
                    *r = Requant::new(m, sh)?;
                }
            }
            let bias = q.bias.get(first..first + n).ok_or(Error::WeightShape)?;
            let dst = out.get_mut(first * plane..(first + n) * plane).ok_or(Error::WeightShape)?;
            match self.kind {
                LayerKind::Conv2d { k, stride, pad, mode } => {
                    let geom = Conv2d { in_ch: self.in_ch, in_h, in_w, out_ch: n, k, stride, pad, mode, act };
                    if geom.out_hw() != out_hw {
                        return Err(Error::ShapeMismatch { expected: geom.out_hw().0, got: out_hw.0 });
                    }
                    let weight =
                        q.weight.get(first * per_oc..(first + n) * per_oc).ok_or(Error::WeightShape)?;
                    let w = Conv2dI8Weights { weight, bias, requant: rq.get(..n).ok_or(Error::WeightShape)? };
                    let p = Conv2dI8 {
                        geom,
                        input_zero_point,
                        output_zero_point: self.output_q()?.zero_point,
                        rule: q.rule,
                    };
                    conv_i8(&p, input, &w, dst)?;
                }
                LayerKind::ConvTranspose2d { k } => {
                    if n != self.out_ch {
                        return Err(Error::WeightShape);
                    }
                    let geom = ConvTranspose2d {
                        in_ch: self.in_ch,
                        in_h,
                        in_w,
                        out_ch: n,
                        k,
                        out_h: out_hw.0,
                        out_w: out_hw.1,
                        act,
                    };
                    let w = Conv2dI8Weights {
                        weight: q.weight,
                        bias,
                        requant: rq.get(..n).ok_or(Error::WeightShape)?,
                    };
                    let p = ConvTranspose2dI8 {
                        geom,
                        input_zero_point,
                        output_zero_point: self.output_q()?.zero_point,
                        rule: q.rule,
                    };
                    conv_transpose2d_i8(&p, input, &w, dst)?;
                }
                LayerKind::Linear | LayerKind::LayerNorm | LayerKind::Embedding => {
                    return Err(Error::WeightShape)
                }
            }
            first += n;
        }
        Ok(())
    }

    /// Weight elements per output channel (conv: `in·k²`; other kinds: `in`).
    fn weight_per_out_channel(&self) -> usize {
        match self.kind {
            LayerKind::Conv2d { k, .. } | LayerKind::ConvTranspose2d { k } => self.in_ch * k * k,
            _ => self.in_ch,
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

/// True when an int8 model of `cfg` runs the image backbone and neck in int8: both backbones
/// (ResNet-18's BasicBlocks §14/§16, ResNet-50's Bottlenecks §21).
pub const fn int8_image(cfg: &ModelConfig) -> bool {
    matches!(
        cfg.image.backbone,
        crate::stages::image::Backbone::ResNet18 | crate::stages::image::Backbone::ResNet50
    )
}

/// True for the MFA layers an int8 blob of `cfg` stores in int8: every MFA layer but the two
/// positional embeddings (folded into the offsets' and logits' tables, stored f16) in a dense
/// configuration, dense or sparse (`docs/int8-contract.md` §18, §18.1).
pub const fn int8_mfa_layer(_cfg: &ModelConfig, id: LayerId) -> bool {
    matches!(
        id,
        LayerId::MfaNormImg
            | LayerId::MfaNormPts
            | LayerId::MfaInputProj
            | LayerId::MfaOffsets { .. }
            | LayerId::MfaAttnWeights { .. }
            | LayerId::MfaValueImg { .. }
            | LayerId::MfaValuePts { .. }
            | LayerId::MfaFfn1 { .. }
            | LayerId::MfaFfn2 { .. }
            | LayerId::MfaNorm1 { .. }
            | LayerId::MfaNorm2 { .. }
    )
}

/// True for the layers an int8 blob of `cfg` stores in int8: the image backbone and neck
/// (`Img*`, both backbones, [`int8_image`]), DepthNet (every `Depth*` layer, §17), MFA, dense or
/// sparse ([`int8_mfa_layer`], §18, §18.1), the radar stream ([`int8_radar_layer`], §19),
/// temporal fusion's reduce_conv and the BEV trunk, neck and CenterHead (every `Head*` layer)
/// and RVT's ViewAggregation (§20, every configuration: its inputs come from the int8 DepthNet);
/// the other stages of an int8 model run f16 (`docs/int8-contract.md` §14).
pub const fn int8_layer(cfg: &ModelConfig, id: LayerId) -> bool {
    let image = int8_image(cfg)
        && matches!(
            id,
            LayerId::ImgStem
                | LayerId::ImgBlock { .. }
                | LayerId::ImgDownsample { .. }
                | LayerId::ImgNeck { .. }
        );
    image
        || int8_mfa_layer(cfg, id)
        || matches!(
            id,
            LayerId::HeadStem
                | LayerId::HeadBlock { .. }
                | LayerId::HeadDownsample { .. }
                | LayerId::HeadNeck { .. }
                | LayerId::HeadShared
                | LayerId::HeadTaskConv { .. }
                | LayerId::HeadTaskOut { .. }
                | LayerId::TemporalReduce
                | LayerId::DepthReduce
                | LayerId::DepthContextConv
                | LayerId::DepthContextOut
                | LayerId::DepthBlock { .. }
                | LayerId::DepthOut
                | LayerId::ViewAggReduce
                | LayerId::ViewAggConv { .. }
                | LayerId::ViewAggOut
        )
        || int8_radar_layer(id)
}

/// True for the radar stream's layers (every configuration: the radar stream does not depend
/// on the image backbone), int8 in an int8 blob (`docs/int8-contract.md` §19).
pub const fn int8_radar_layer(id: LayerId) -> bool {
    matches!(
        id,
        LayerId::Pfn { .. }
            | LayerId::Second { .. }
            | LayerId::RadarFpn { .. }
            | LayerId::RadarContextConv
            | LayerId::RadarContextOut
            | LayerId::RadarOccupancyConv
            | LayerId::RadarOccupancyOut
    )
}

/// True for the int8 layers whose outputs are real numbers computed from the i32 accumulators
/// (`<layer>.scale`, `docs/int8-contract.md` §15): the head's task output convs (read by the
/// f32 decoder), DepthNet's context output conv (`camera.context`, quantized at RVT's input),
/// the radar context output conv (`radar.context`, read by RVT and the pooling, §19) and RVT's
/// out conv (`rvt.frustum`, quantized at the pooling's input, §20).
pub const fn real_output_layer(id: LayerId) -> bool {
    matches!(
        id,
        LayerId::HeadTaskOut { .. }
            | LayerId::DepthContextOut
            | LayerId::RadarContextOut
            | LayerId::ViewAggOut
    )
}

/// The fused residual sum `<layer>.add`: i32 `[4 + out_ch]` = (identity zero point, B,
/// shift, output zero point, A[0..out_ch]), and its output parameters `<layer>.add.output`
/// (the same zero point, [`Error::QuantChain`] otherwise; `docs/int8-contract.md` §16).
fn residual<'a>(blob: &Blob<'a>, spec: &super::manifest::LayerSpec) -> Result<(ResidualI8<'a>, QParams)> {
    let out = blob.qparams(&tensor_name(spec, ".add.output")?)?;
    let data = blob.i32(&tensor_name(spec, ".add")?, &[4 + spec.out_ch])?;
    let (&[zx, b, t, zy], a) = data.split_first_chunk::<4>().ok_or(Error::WeightShape)?;
    let shift = u32::try_from(t).map_err(|_| Error::Quant(crate::quant::QuantError::RequantInvalid))?;
    let r = ResidualI8 {
        acc_multiplier: a,
        identity_zero_point: zx,
        identity_multiplier: b,
        shift,
        output_zero_point: zy,
    };
    r.check()?;
    if zy != out.zero_point {
        return Err(Error::QuantChain);
    }
    Ok((r, out))
}

/// True for the int8 layers whose i32 accumulators are not requantized to int8: the
/// real-output layers ([`real_output_layer`], `docs/int8-contract.md` §15) and the last conv of
/// each BasicBlock of the head trunk, the image backbone and DepthNet, and conv3 of each
/// Bottleneck of a ResNet-50 backbone (fused with the residual sum, §16, §21).
pub const fn acc_output_layer(cfg: &ModelConfig, id: LayerId) -> bool {
    match id {
        LayerId::HeadTaskOut { .. }
        | LayerId::HeadBlock { conv: 1, .. }
        | LayerId::DepthContextOut
        | LayerId::RadarContextOut
        | LayerId::ViewAggOut
        | LayerId::DepthBlock { conv: 1, .. } => true,
        LayerId::ImgBlock { conv, .. } => {
            int8_layer(cfg, id) && conv as usize + 1 == cfg.image.backbone.convs_per_block()
        }
        _ => false,
    }
}

/// The int8 numbers of an MFA layer (`docs/int8-contract.md` §18): a LayerNorm has
/// `.table` (frac, E, G, B), `.input`, `.output` and, for norm1 / norm2, `.add`; a linear layer
/// `.weight`, `.bias`, `.requant`, `.input`, `.output` (not the sampling offsets: Q.8 cells)
/// and, for the offsets and logits, `.table`.
fn mfa_layer_q<'a>(
    cfg: &ModelConfig,
    blob: &Blob<'a>,
    id: LayerId,
    spec: &super::manifest::LayerSpec,
    rule: RoundingRule,
) -> Result<LayerW<'a>> {
    use crate::stages::mfa_i8::{ATTN_ADD_LEN, FFN_ADD_LEN, LN_TABLE_HEAD};
    let table = |blob: &Blob<'a>, len: usize| blob.i32(&tensor_name(spec, ".table")?, &[len]);
    let pos = (cfg.bev_x + cfg.bev_y) * spec.out_ch;
    #[allow(clippy::type_complexity)] // the six fields of LayerQ that differ by kind
    let (weight, bias, requant, output, tbl, add): (&[i8], &[i32], &[i32], _, &[i32], &[i32]) =
        match spec.kind {
            LayerKind::LayerNorm => {
                let add_len = match id {
                    LayerId::MfaNorm1 { .. } if cfg.mfa_sparse() => {
                        crate::stages::mfa_sparse_i8::sparse_add_len(cfg.mfa_embed)
                    }
                    LayerId::MfaNorm1 { .. } => ATTN_ADD_LEN,
                    LayerId::MfaNorm2 { .. } => FFN_ADD_LEN,
                    _ => 0,
                };
                let add = if add_len > 0 { blob.i32(&tensor_name(spec, ".add")?, &[add_len])? } else { &[] };
                let tbl = table(blob, LN_TABLE_HEAD + 3 * spec.out_ch)?;
                (&[], &[], &[], Some(blob.qparams(&tensor_name(spec, ".output")?)?), tbl, add)
            }
            LayerKind::Linear => {
                let (shape, rank) = spec.weight_shape();
                let shape = shape.get(..rank).ok_or(Error::WeightShape)?;
                let offsets = matches!(id, LayerId::MfaOffsets { .. });
                // §18.1: a sparse value projection is applied to sums of Z samples in wide
                // integers; it has no requantization and no output grid.
                let value = cfg.mfa_sparse()
                    && matches!(id, LayerId::MfaValueImg { .. } | LayerId::MfaValuePts { .. });
                let tbl = match id {
                    LayerId::MfaOffsets { .. } => table(blob, pos)?,
                    LayerId::MfaAttnWeights { .. } => table(blob, pos + 256)?,
                    _ => &[],
                };
                (
                    blob.i8(&tensor_name(spec, ".weight")?, shape)?,
                    blob.i32(&tensor_name(spec, ".bias")?, &[spec.out_ch])?,
                    if value { &[] } else { blob.i32(&tensor_name(spec, ".requant")?, &[spec.out_ch, 2])? },
                    if offsets || value { None } else { Some(blob.qparams(&tensor_name(spec, ".output")?)?) },
                    tbl,
                    &[],
                )
            }
            _ => return Err(Error::WeightShape),
        };
    let q = LayerQ {
        weight,
        bias,
        requant,
        input: blob.qparams(&tensor_name(spec, ".input")?)?,
        output,
        acc_scale: &[],
        rule,
        residual: None,
        exp: &[],
        table: tbl,
        add,
    };
    let (w, b) = (Wt::F32(&[]), Wt::F32(&[]));
    Ok(LayerW { id, kind: spec.kind, in_ch: spec.in_ch, out_ch: spec.out_ch, weight: w, bias: b, q: Some(q) })
}

/// `<layer name><suffix>` ([`Error::WeightMissing`] when it does not fit the name buffer).
fn tensor_name(spec: &super::manifest::LayerSpec, suffix: &str) -> Result<heapless::String<128>> {
    let mut name = heapless::String::new();
    name.push_str(&spec.name).map_err(|_| Error::WeightMissing)?;
    name.push_str(suffix).map_err(|_| Error::WeightMissing)?;
    Ok(name)
}

/// All layers of a configuration, in manifest order.
#[derive(Clone, Debug)]
pub struct ModelWeights<'a> {
    ids: heapless::Vec<LayerId, MAX_LAYERS>,
    layers: heapless::Vec<LayerW<'a>, MAX_LAYERS>,
    /// The int8 pooling parameters (an int8 blob; `docs/int8-contract.md` §9).
    pool: Option<PoolQ>,
    /// The int8 RVT's F parameters and (M, shift) pairs (§20).
    rvt: Option<crate::stages::rvt_i8::RvtQ>,
}

/// Blob entries of the int8 pooling (§9): per half (image, radar) the column and `pool.bev`
/// parameters, and `pool.requant` i32 `[2, 2]` = (M, shift) of `s_in / s_out` per half.
pub const POOL_INPUT: [&str; 2] = ["pool.img.input", "pool.rad.input"];
/// See [`POOL_INPUT`].
pub const POOL_OUTPUT: [&str; 2] = ["pool.img.output", "pool.rad.output"];
/// See [`POOL_INPUT`].
pub const POOL_REQUANT: &str = "pool.requant";

/// The int8 pooling parameters of a blob.
fn pool_q(blob: &Blob<'_>, rule: RoundingRule) -> Result<PoolQ> {
    let rq = blob.i32(POOL_REQUANT, &[2, 2])?;
    let pair = |h: usize| -> Result<Requant> {
        let (m, s) = (rq.get(2 * h).copied().unwrap_or(0), rq.get(2 * h + 1).copied().unwrap_or(0));
        Ok(Requant::new(m, s)?)
    };
    Ok(PoolQ::new(
        [blob.qparams(POOL_INPUT[0])?, blob.qparams(POOL_INPUT[1])?],
        [blob.qparams(POOL_OUTPUT[0])?, blob.qparams(POOL_OUTPUT[1])?],
        [pair(0)?, pair(1)?],
        rule,
    ))
}

impl<'a> ModelWeights<'a> {
    /// Builds the layer table, asking `lookup(name_of_weight_or_bias, expected_len)` for each
    /// tensor. `lookup` returns `Err(WeightMissing)` / `Err(WeightShape)` as appropriate.
    pub fn from_lookup(
        cfg: &ModelConfig,
        mut lookup: impl FnMut(&str, &[usize]) -> Result<Wt<'a>>,
    ) -> Result<Self> {
        Self::build(cfg, |id, spec| {
            let (shape, rank) = spec.weight_shape();
            let shape = shape.get(..rank).ok_or(Error::WeightShape)?;
            let weight = lookup(&tensor_name(spec, ".weight")?, shape)?;
            let bias = lookup(&tensor_name(spec, ".bias")?, &[spec.out_ch])?;
            if weight.len() != spec.weight_len()
                || bias.len() != spec.out_ch
                || weight.precision() != bias.precision()
            {
                return Err(Error::WeightShape);
            }
            Ok(LayerW { id, kind: spec.kind, in_ch: spec.in_ch, out_ch: spec.out_ch, weight, bias, q: None })
        })
    }

    /// The layer table of a parsed blob: float layers ([`Blob::float`]) and, in an int8 blob,
    /// the layers [`int8_layer`] names read as int8 (`docs/int8-contract.md` §14:
    /// `<layer>.weight` i8, `.bias` i32, `.requant` i32 `[out, 2]`, `.input` / `.output`
    /// activation parameters).
    pub fn from_blob(cfg: &ModelConfig, blob: &Blob<'a>) -> Result<Self> {
        let rule = match blob.rounding() {
            Rounding::SingleTiesUp => RoundingRule::SingleRoundHalfUp,
            Rounding::Double => RoundingRule::DoubleRounding,
        };
        let int8 = blob.precision() == Precision::Int8;
        let pool = if int8 { Some(pool_q(blob, rule)?) } else { None };
        let rvt = if int8 && int8_layer(cfg, LayerId::ViewAggReduce) {
            Some(crate::stages::rvt_i8::rvt_q(blob, rule)?)
        } else {
            None
        };
        let mut w = Self::build(cfg, |id, spec| {
            let (shape, rank) = spec.weight_shape();
            let shape = shape.get(..rank).ok_or(Error::WeightShape)?;
            if int8 && int8_mfa_layer(cfg, id) {
                return mfa_layer_q(cfg, blob, id, spec, rule);
            }
            if int8 && int8_layer(cfg, id) {
                let acc = acc_output_layer(cfg, id);
                let real = real_output_layer(id);
                let q = LayerQ {
                    weight: blob.i8(&tensor_name(spec, ".weight")?, shape)?,
                    bias: blob.i32(&tensor_name(spec, ".bias")?, &[spec.out_ch])?,
                    requant: if acc {
                        &[]
                    } else {
                        blob.i32(&tensor_name(spec, ".requant")?, &[spec.out_ch, 2])?
                    },
                    input: blob.qparams(&tensor_name(spec, ".input")?)?,
                    output: if acc { None } else { Some(blob.qparams(&tensor_name(spec, ".output")?)?) },
                    acc_scale: if real {
                        blob.f32(&tensor_name(spec, ".scale")?, &[spec.out_ch])?
                    } else {
                        &[]
                    },
                    rule,
                    residual: if acc && !real { Some(residual(blob, spec)?) } else { None },
                    exp: if id == LayerId::DepthOut {
                        blob.i32(&tensor_name(spec, ".exp")?, &[256])?
                    } else {
                        &[]
                    },
                    // §19: the occupancy sigmoid, checked when used.
                    table: if id == LayerId::RadarOccupancyOut {
                        blob.i32(&tensor_name(spec, ".sigmoid")?, &[256])?
                    } else {
                        &[]
                    },
                    add: &[],
                };
                let (weight, bias) = (Wt::F32(&[]), Wt::F32(&[]));
                return Ok(LayerW {
                    id,
                    kind: spec.kind,
                    in_ch: spec.in_ch,
                    out_ch: spec.out_ch,
                    weight,
                    bias,
                    q: Some(q),
                });
            }
            let weight = blob.float(&tensor_name(spec, ".weight")?, shape)?;
            let bias = blob.float(&tensor_name(spec, ".bias")?, &[spec.out_ch])?;
            if weight.len() != spec.weight_len() || bias.len() != spec.out_ch {
                return Err(Error::WeightShape);
            }
            Ok(LayerW { id, kind: spec.kind, in_ch: spec.in_ch, out_ch: spec.out_ch, weight, bias, q: None })
        })?;
        w.pool = pool;
        w.rvt = rvt;
        Ok(w)
    }

    /// The int8 pooling parameters (`None` in an f32 or f16 model).
    pub fn pool_q(&self) -> Option<&PoolQ> {
        self.pool.as_ref()
    }

    /// The int8 RVT parameters (`None` in an f32 or f16 model).
    pub fn rvt_q(&self) -> Option<&crate::stages::rvt_i8::RvtQ> {
        self.rvt.as_ref()
    }

    fn build(
        cfg: &ModelConfig,
        mut layer: impl FnMut(LayerId, &super::manifest::LayerSpec) -> Result<LayerW<'a>>,
    ) -> Result<Self> {
        let ids = layer_ids(cfg);
        let mut layers = heapless::Vec::new();
        for &id in &ids {
            let spec = layer_spec(cfg, id);
            layers.push(layer(id, &spec)?).map_err(|_| Error::WeightShape)?;
        }
        Ok(ModelWeights { ids, layers, pool: None, rvt: None })
    }

    /// The layer `id`.
    pub fn layer(&self, id: LayerId) -> Result<&LayerW<'a>> {
        self.ids.iter().position(|&l| l == id).and_then(|i| self.layers.get(i)).ok_or(Error::WeightMissing)
    }

    /// The precision of the float layers (of the first that is not int8; every float layer of
    /// a blob has the same: f32 in an f32 blob, f16 in an f16 or int8 blob). It decides whether
    /// [`ModelWeights::narrow`] rounds.
    pub fn precision(&self) -> Precision {
        self.layers.iter().find(|l| l.q.is_none()).map_or(Precision::F32, |l| l.precision())
    }

    /// True when any layer is stored in int8 (an int8 blob).
    pub fn has_int8(&self) -> bool {
        self.layers.iter().any(|l| l.q.is_some())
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
