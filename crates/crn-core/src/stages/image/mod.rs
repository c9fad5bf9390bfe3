//! Image stream (CRN-SPEC §1): pre-processing, ResNet backbone and SECONDFPN neck →
//! `camera.neck`, the input of DepthNet ([`crate::stages::camera`]).
//!
//! Three entry points, per camera (see `docs/image-stream.md`):
//! - **raw images** (`raw_h × raw_w × 3` u8, RGB interleaved as PIL loads them):
//!   [`Step::ImgResize`](crate::plan::Step::ImgResize) resizes exactly as Pillow 10.1's BICUBIC
//!   `Image.resize` ([`resize`]) to `image_w × (image_h + crop_top)` and keeps rows
//!   `crop_top .. crop_top + image_h`; [`Step::ImgNormalize`](crate::plan::Step::ImgNormalize)
//!   writes `camera.image` (3 × image_h × image_w) in **B, G, R** channel order:
//!   `x[c] = (f32(p[2 − c]) − f32(MEAN[c])) · f32(1 / STD[c])`, MEAN = (123.675, 116.28, 103.53),
//!   STD = (58.395, 57.12, 57.375), where `p` is the RGB pixel. This is what the reference
//!   computes: PIL gives RGB, `mmcv.imnormalize(to_rgb=True)` swaps to BGR, then subtracts the
//!   mean and multiplies by 1/std, both as f32 (OpenCV converts the f64 scalars to the f32
//!   image's type), so channel 0 (blue) is normalised with the *red* statistics.
//! - **`camera.image`** (3 × image_h × image_w f32, already normalised): copied in, the backbone
//!   runs on it.
//! - **`camera.neck`** given by the caller (e.g. an accelerator ran the backbone): the image
//!   stage is skipped (`StageRange::from = Camera`) and the neck is copied into the arena.
//!
//! Backbone (mmdet `ResNet`, style pytorch, BN folded): conv1 7×7 s2 p3 + BN + ReLU; max pool
//! 3×3 s2 p1 (padding never wins); layer1..4 of [`Backbone::blocks`] blocks, the first block of
//! layers 2..4 strided (BasicBlock: on its first 3×3; Bottleneck: on its 3×3 `conv2`), with a
//! `downsample` 1×1 stride-s conv + BN when stride or width changes; outputs C2..C5.
//! Neck (mmdet3d `SECONDFPN`, BN eps 1e-3, ReLU, no bias): C2 → Conv k4 s4, C3 → Conv k2 s2,
//! C4 → ConvTranspose k1, C5 → ConvTranspose k2 s2, each `neck_branch_channels` wide,
//! concatenated in that order → `camera.neck` at stride 16. Each branch runs as soon as its
//! layer is done, into its channel slice of `camera.neck`, so C2..C4 need not stay alive. When
//! `image_w / 32` is not whole (TINY: 176 → C5 is 2 × 6), the stride-2 transposed conv output
//! (4 × 12) is cropped to the neck size (4 × 11); the reference's `torch.cat` would fail there,
//! so this is an engine rule for such reduced configurations only (exact for 256 × 704).

mod bottleneck_i8;
pub mod resize;

use crate::arena::{cast, cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::activation::add_relu_inplace;
use crate::kernels::maxpool::{maxpool2d, MaxPool2d};
use crate::kernels::Activation;
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::quant::residual::residual_relu_i8;
use crate::quant::QParams;
use crate::stages::head::{add_name, layer_name};
use crate::weights::manifest::LayerId;
use crate::weights::ModelWeights;
use bottleneck_i8::{bottleneck_i8, BlockAt};
use resize::{resize_rgb8, Resize, ResizeBuffers};

/// ResNet variant of the image backbone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backbone {
    /// ResNet-18: BasicBlock (two 3×3 convs), blocks [2, 2, 2, 2], expansion 1.
    ResNet18,
    /// ResNet-50: Bottleneck (1×1, 3×3, 1×1), blocks [3, 4, 6, 3], expansion 4.
    ResNet50,
}

impl Backbone {
    /// Blocks per layer.
    pub const fn blocks(self) -> [usize; 4] {
        match self {
            Backbone::ResNet18 => [2, 2, 2, 2],
            Backbone::ResNet50 => [3, 4, 6, 3],
        }
    }
    /// Output channels of a block over its base width.
    pub const fn expansion(self) -> usize {
        match self {
            Backbone::ResNet18 => 1,
            Backbone::ResNet50 => 4,
        }
    }
    /// Convolutions per block (2 BasicBlock, 3 Bottleneck).
    pub const fn convs_per_block(self) -> usize {
        match self {
            Backbone::ResNet18 => 2,
            Backbone::ResNet50 => 3,
        }
    }
    const fn code(self) -> usize {
        match self {
            Backbone::ResNet18 => 18,
            Backbone::ResNet50 => 50,
        }
    }
}

/// Dimensions of the image stream (one field of [`ModelConfig`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageConfig {
    /// Backbone variant.
    pub backbone: Backbone,
    /// Channels of conv1 and of layer1's 3×3 convs (64); layer l doubles it.
    pub base_width: usize,
    /// Output channels of each of the four neck branches (64 R18, 128 R50); 4 × this =
    /// `neck_channels`.
    pub neck_branch_channels: usize,
    /// Resize factor of the raw image (0.44); must equal [`ModelConfig::ida_scale`], the scale
    /// the geometry's ida uses ([`ImageConfig::matches_ida`]).
    pub resize_scale: f32,
    /// Rows cropped from the top of the resized image (140); must equal
    /// [`ModelConfig::ida_crop_top`].
    pub crop_top: usize,
}

impl ImageConfig {
    /// The released R18 image stream (256 × 704 from 1600 × 900).
    pub const R18: ImageConfig = ImageConfig {
        backbone: Backbone::ResNet18,
        base_width: 64,
        neck_branch_channels: 64,
        resize_scale: 0.44,
        crop_top: 140,
    };

    /// Numbers for [`crate::config::ModelConfig::fingerprint`].
    pub(crate) const fn fingerprint_words(&self) -> [u32; 5] {
        [
            self.backbone.code() as u32,
            self.base_width as u32,
            self.neck_branch_channels as u32,
            self.resize_scale.to_bits(),
            self.crop_top as u32,
        ]
    }

    /// Consistency with the rest of the configuration checked by [`ModelConfig::check`]:
    /// non-zero widths, `4 · neck_branch_channels = neck_channels` and a feature stride of 16.
    pub(crate) const fn consistent(&self, cfg: &ModelConfig) -> bool {
        self.base_width > 0
            && self.neck_branch_channels > 0
            && 4 * self.neck_branch_channels == cfg.neck_channels
            && cfg.feature_stride == 16
    }

    /// True when the pre-processing agrees with the geometry's ida: `resize_scale` equals
    /// [`ModelConfig::ida_scale`] (bit for bit) and `crop_top` equals
    /// [`ModelConfig::ida_crop_top`], with the resized image at least `image_h` rows. Checked
    /// for every shipped configuration at compile time and before raw images are
    /// pre-processed (not by [`ModelConfig::check`], so configurations that only run from
    /// `camera.neck` may use any raw size).
    pub const fn matches_ida(&self, cfg: &ModelConfig) -> bool {
        let resized_h = (cfg.raw_image_h as f32 * cfg.ida_scale() + 0.5) as usize;
        self.resize_scale.to_bits() == cfg.ida_scale().to_bits()
            && resized_h >= cfg.image_h
            && self.crop_top == resized_h - cfg.image_h
    }
}

const _: () = {
    let mut i = 0;
    while i < crate::config::ALL_CONFIGS.len() {
        let c = crate::config::ALL_CONFIGS[i];
        assert!(c.image.matches_ida(c));
        i += 1;
    }
};

/// Rows and columns of a conv / pool output: `(n + 2·pad − k) / stride + 1`.
const fn out_size(n: usize, k: usize, stride: usize, pad: usize) -> usize {
    (n + 2 * pad).saturating_sub(k) / stride + 1
}

/// Size (rows, cols) after the stem conv (7×7, s2, p3).
pub const fn stem_hw(cfg: &ModelConfig) -> (usize, usize) {
    (out_size(cfg.image_h, 7, 2, 3), out_size(cfg.image_w, 7, 2, 3))
}

/// Size after the max pool (3×3, s2, p1) = input of layer1.
pub const fn pool_hw(cfg: &ModelConfig) -> (usize, usize) {
    let (h, w) = stem_hw(cfg);
    (out_size(h, 3, 2, 1), out_size(w, 3, 2, 1))
}

/// Size of layer `l`'s output (C_{l+2}); layers 2..4 halve with a 3×3 s2 p1 conv.
pub const fn layer_hw(cfg: &ModelConfig, l: usize) -> (usize, usize) {
    let (mut h, mut w) = pool_hw(cfg);
    let mut i = 1;
    while i <= l {
        h = out_size(h, 3, 2, 1);
        w = out_size(w, 3, 2, 1);
        i += 1;
    }
    (h, w)
}

/// Base (mid) width of layer `l`: base · 2^l.
pub const fn layer_mid(cfg: &ModelConfig, l: usize) -> usize {
    cfg.image.base_width << l
}

/// Output channels of layer `l` (C_{l+2}): mid · expansion.
pub const fn layer_out(cfg: &ModelConfig, l: usize) -> usize {
    layer_mid(cfg, l) * cfg.image.backbone.expansion()
}

/// Input channels of layer `l`'s first block.
pub const fn layer_in(cfg: &ModelConfig, l: usize) -> usize {
    if l == 0 {
        cfg.image.base_width
    } else {
        layer_out(cfg, l - 1)
    }
}

/// Stride of layer `l`'s first block.
pub const fn layer_stride(l: usize) -> usize {
    if l == 0 {
        1
    } else {
        2
    }
}

/// True when layer `l`'s first block has a downsample (stride or width changes).
pub const fn has_downsample(cfg: &ModelConfig, l: usize) -> bool {
    layer_stride(l) != 1 || layer_in(cfg, l) != layer_out(cfg, l)
}

/// Elements of each of the four rotating block buffers: the largest block input, mid or output
/// tensor over all layers.
pub const fn block_buffer_len(cfg: &ModelConfig) -> usize {
    let mut best = 0;
    let mut l = 0;
    while l < 4 {
        let (ih, iw) = if l == 0 { pool_hw(cfg) } else { layer_hw(cfg, l - 1) };
        let (h, w) = layer_hw(cfg, l);
        // The Bottleneck's first 1×1 runs at the block input's resolution; a BasicBlock's mid
        // tensor is already strided.
        let mid_px = match cfg.image.backbone {
            Backbone::ResNet18 => h * w,
            Backbone::ResNet50 => ih * iw,
        };
        let cands = [layer_in(cfg, l) * ih * iw, layer_mid(cfg, l) * mid_px, layer_out(cfg, l) * h * w];
        let mut i = 0;
        while i < 3 {
            if cands[i] > best {
                best = cands[i];
            }
            i += 1;
        }
        l += 1;
    }
    best
}

/// The resize of one camera (raw → `image_w × (image_h + crop_top)`, rows
/// `crop_top .. crop_top + image_h`).
pub const fn resize_geometry(cfg: &ModelConfig) -> Resize {
    Resize {
        src_w: cfg.raw_image_w,
        src_h: cfg.raw_image_h,
        dst_w: cfg.image_w,
        dst_h: cfg.image_h + cfg.image.crop_top,
        row0: cfg.image.crop_top,
        rows: cfg.image_h,
    }
}

/// Elements of one raw camera image (`raw_h · raw_w · 3`).
pub const fn raw_image_len(cfg: &ModelConfig) -> usize {
    cfg.raw_image_h * cfg.raw_image_w * 3
}

/// Elements of one camera's `camera.image` (3 · image_h · image_w).
pub const fn image_len(cfg: &ModelConfig) -> usize {
    3 * cfg.image_h * cfg.image_w
}

const fn conv_macs(in_ch: usize, out_ch: usize, k: usize, oh: usize, ow: usize) -> u64 {
    (in_ch * out_ch * k * k) as u64 * (oh * ow) as u64
}

/// Multiply-adds of backbone + neck per frame, all cameras (BN is folded, so none for it).
pub const fn macs(cfg: &ModelConfig) -> u64 {
    let (sh, sw) = stem_hw(cfg);
    let mut m = conv_macs(3, cfg.image.base_width, 7, sh, sw);
    let blocks = cfg.image.backbone.blocks();
    let (fh, fw) = (cfg.feat_h(), cfg.feat_w());
    let mut l = 0;
    while l < 4 {
        let (h, w) = layer_hw(cfg, l);
        let (ih, iw) = if l == 0 { pool_hw(cfg) } else { layer_hw(cfg, l - 1) };
        let (mid, out) = (layer_mid(cfg, l), layer_out(cfg, l));
        let mut b = 0;
        while b < blocks[l] {
            let cin = if b == 0 { layer_in(cfg, l) } else { out };
            m += match cfg.image.backbone {
                Backbone::ResNet18 => conv_macs(cin, mid, 3, h, w) + conv_macs(mid, mid, 3, h, w),
                Backbone::ResNet50 => {
                    let (th, tw) = if b == 0 { (ih, iw) } else { (h, w) };
                    conv_macs(cin, mid, 1, th, tw)
                        + conv_macs(mid, mid, 3, h, w)
                        + conv_macs(mid, out, 1, h, w)
                }
            };
            b += 1;
        }
        if has_downsample(cfg, l) {
            m += conv_macs(layer_in(cfg, l), out, 1, h, w);
        }
        // Neck branch: every output pixel of a k×k-stride-k conv sees k² taps per input
        // channel; a k = stride transposed conv gives each output pixel one tap per channel.
        let nb = cfg.image.neck_branch_channels;
        m += match l {
            0 => conv_macs(out, nb, 4, fh, fw),
            1 => conv_macs(out, nb, 2, fh, fw),
            _ => conv_macs(out, nb, 1, fh, fw),
        };
        l += 1;
    }
    m * cfg.cameras as u64
}

/// Mean of the normalisation, applied to network channels 0, 1, 2 (= B, G, R).
pub const NORM_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
/// Std of the normalisation (channels 0, 1, 2).
pub const NORM_STD: [f64; 3] = [58.395, 57.12, 57.375];
/// `f32(1 / std)` in f64 first, as mmcv computes `stdinv` before OpenCV narrows it.
pub const NORM_STD_INV: [f32; 3] =
    [(1.0 / NORM_STD[0]) as f32, (1.0 / NORM_STD[1]) as f32, (1.0 / NORM_STD[2]) as f32];

/// Normalises one resized, cropped RGB image (`h × w × 3` u8) into CHW `camera.image` in
/// B, G, R order (module docs).
pub fn normalize(rgb: &[u8], h: usize, w: usize, out: &mut [f32]) -> Result<()> {
    let plane = h * w;
    if rgb.len() != plane * 3 || out.len() != plane * 3 {
        return Err(Error::ShapeMismatch { expected: plane * 3, got: rgb.len().min(out.len()) });
    }
    for (c, dst) in out.chunks_exact_mut(plane).enumerate() {
        let src_c = 2 - c;
        let (mean, inv) = (NORM_MEAN[c], NORM_STD_INV[c]);
        for (o, px) in dst.iter_mut().zip(rgb.chunks_exact(3)) {
            let v = px.get(src_c).copied().unwrap_or(0);
            *o = (f32::from(v) - mean) * inv;
        }
    }
    Ok(())
}

/// [`Step::ImgResize`](crate::plan::Step::ImgResize) and
/// [`Step::ImgNormalize`](crate::plan::Step::ImgNormalize): one raw camera image
/// ([`raw_image_len`] bytes) → `CameraImage`.
pub fn preprocess(cfg: &ModelConfig, raw: &[u8], arena: &mut Arena) -> Result<()> {
    if !cfg.image.matches_ida(cfg) {
        return Err(Error::Config(crate::config::ConfigError::Image));
    }
    let g = resize_geometry(cfg);
    {
        let [ch, cv, tmp, resized] = arena.views([
            BufferId::ImgCoeffH,
            BufferId::ImgCoeffV,
            BufferId::ImgResizeTmp,
            BufferId::ImgResized,
        ])?;
        let bufs = ResizeBuffers { coeff_h: cast_mut(ch)?, coeff_v: cast_mut(cv)?, tmp };
        resize_rgb8(&g, raw, bufs, resized)?;
    }
    let [resized, image] = arena.views([BufferId::ImgResized, BufferId::CameraImage])?;
    normalize(resized, cfg.image_h, cfg.image_w, cast_mut(image)?)
}

/// Hands a layer output (or, with `sum`, the residual sum after it) to the observer when it
/// asks for layer outputs (calibration). Shared with `stages::camera`.
pub(crate) fn observe(cfg: &ModelConfig, obs: &mut dyn Observer, id: LayerId, sum: bool, data: &[f32]) {
    if obs.wants_layers() {
        let name = if sum { add_name(cfg, id) } else { layer_name(cfg, id) };
        obs.layer_output(&name, data);
    }
}

/// Hands an int8 layer output and its parameters to the observer when it asks for layer
/// outputs.
pub(crate) fn observe_i8(
    cfg: &ModelConfig,
    obs: &mut dyn Observer,
    id: LayerId,
    sum: bool,
    data: &[i8],
    q: QParams,
) {
    if obs.wants_layers() {
        let name = if sum { add_name(cfg, id) } else { layer_name(cfg, id) };
        obs.layer_output_i8(&name, data, q);
    }
}

/// Stem, max pool, the four layers and the neck on `CameraImage` → `CameraNeck`
/// ([`Step::ImgStem`](crate::plan::Step::ImgStem) .. [`Step::ImgLayers`](crate::plan::Step::ImgLayers)).
/// In an int8 model: [`run_i8`]. For calibration, the layer outputs go to
/// [`Observer::layer_output`] (names as the head's: `stages::head::layer_name`, `add_name`).
pub fn run(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    if w.layer(LayerId::ImgStem)?.q.is_some() {
        return run_i8(cfg, w, arena, obs);
    }
    let (ih, iw) = (cfg.image_h, cfg.image_w);
    let stem = stem_hw(cfg);
    let pooled = pool_hw(cfg);
    let base = cfg.image.base_width;
    {
        let [image, s] = arena.f32s([BufferId::CameraImage, BufferId::ImgStem])?;
        w.layer(LayerId::ImgStem)?.run_conv(image, ih, iw, Activation::Relu, s, stem)?;
        observe(cfg, obs, LayerId::ImgStem, false, s);
    }
    // Rotating buffers: x (block input), t, u, d (downsample / identity).
    let mut ids = [BufferId::ImgA, BufferId::ImgB, BufferId::ImgC, BufferId::ImgD];
    {
        let [s, x] = arena.f32s([BufferId::ImgStem, ids[0]])?;
        let p = MaxPool2d { ch: base, in_h: stem.0, in_w: stem.1, k: 3, stride: 2, pad: 1 };
        let n = base * pooled.0 * pooled.1;
        maxpool2d(&p, s, sub(x, n)?)?;
    }
    let (fh, fw) = (cfg.feat_h(), cfg.feat_w());
    let nb = cfg.image.neck_branch_channels;
    let blocks = cfg.image.backbone.blocks();
    let mut hw = pooled;
    for (l, &n_blocks) in blocks.iter().enumerate() {
        for b in 0..n_blocks {
            let cin = if b == 0 { layer_in(cfg, l) } else { layer_out(cfg, l) };
            let out_hw = layer_hw(cfg, l);
            let id = |conv: u8| LayerId::ImgBlock { layer: l as u8, block: b as u8, conv };
            let [x, t, u, d] = arena.f32s(ids)?;
            let x: &[f32] = sub(x, cin * hw.0 * hw.1)?;
            let out_len = layer_out(cfg, l) * out_hw.0 * out_hw.1;
            // Identity branch.
            let identity: &[f32] = if b == 0 && has_downsample(cfg, l) {
                let d = sub(d, out_len)?;
                w.layer(LayerId::ImgDownsample { layer: l as u8 })?.run_conv(
                    x,
                    hw.0,
                    hw.1,
                    Activation::None,
                    d,
                    out_hw,
                )?;
                observe(cfg, obs, LayerId::ImgDownsample { layer: l as u8 }, false, d);
                d
            } else {
                x
            };
            let mid = layer_mid(cfg, l);
            let y = match cfg.image.backbone {
                Backbone::ResNet18 => {
                    let t = sub(t, mid * out_hw.0 * out_hw.1)?;
                    w.layer(id(0))?.run_conv(x, hw.0, hw.1, Activation::Relu, t, out_hw)?;
                    observe(cfg, obs, id(0), false, t);
                    let y = sub(u, out_len)?;
                    w.layer(id(1))?.run_conv(t, out_hw.0, out_hw.1, Activation::None, y, out_hw)?;
                    observe(cfg, obs, id(1), false, y);
                    y
                }
                Backbone::ResNet50 => {
                    let t1 = sub(t, mid * hw.0 * hw.1)?;
                    w.layer(id(0))?.run_conv(x, hw.0, hw.1, Activation::Relu, t1, hw)?;
                    observe(cfg, obs, id(0), false, t1);
                    let t2 = sub(u, mid * out_hw.0 * out_hw.1)?;
                    w.layer(id(1))?.run_conv(t1, hw.0, hw.1, Activation::Relu, t2, out_hw)?;
                    observe(cfg, obs, id(1), false, t2);
                    let y = sub(t, out_len)?;
                    w.layer(id(2))?.run_conv(t2, out_hw.0, out_hw.1, Activation::None, y, out_hw)?;
                    observe(cfg, obs, id(2), false, y);
                    y
                }
            };
            add_relu_inplace(y, identity)?;
            w.narrow(y);
            observe(cfg, obs, id(cfg.image.backbone.convs_per_block() as u8 - 1), true, y);
            // The block output becomes the next input.
            let out_slot = match cfg.image.backbone {
                Backbone::ResNet18 => 2,
                Backbone::ResNet50 => 1,
            };
            ids.swap(0, out_slot);
            hw = out_hw;
        }
        // Neck branch l on C_{l+2}, into its channel slice of camera.neck.
        let [x, neck] = arena.f32s([ids[0], BufferId::CameraNeck])?;
        let x = sub(x, layer_out(cfg, l) * hw.0 * hw.1)?;
        let slice = fh * fw * nb;
        let total = neck.len();
        let dst = neck
            .get_mut(l * slice..(l + 1) * slice)
            .ok_or(Error::ShapeMismatch { expected: 4 * slice, got: total })?;
        w.layer(LayerId::ImgNeck { branch: l as u8 })?.run_conv(
            x,
            hw.0,
            hw.1,
            Activation::Relu,
            dst,
            (fh, fw),
        )?;
        observe(cfg, obs, LayerId::ImgNeck { branch: l as u8 }, false, dst);
    }
    Ok(())
}

/// The int8 backbone and neck (`docs/int8-contract.md` §14; ResNet-50's Bottleneck blocks §21,
/// `bottleneck_i8`):
/// `camera.image` quantized once into `image.input_q` with the stem's input parameters, the
/// stem `conv2d_i8`, the i8 max pool (the input's parameters), each BasicBlock's conv1
/// requantized and conv2 fused with its residual sum (§16: accumulators in `image.act_c`, the
/// sum written over the identity), each neck branch requantized with its own output parameters
/// into the first bytes of its slice of `camera.neck` and rewritten there as the f32 values
/// `(q − z)·s` (the stage output stays f32; the int8 DepthNet, `docs/int8-contract.md` §17,
/// quantizes each branch's slice with that branch's parameters again). Fixed buffer roles:
/// `act_a` the block input, `act_b` conv1's output, `act_c` the accumulators, `act_d` the
/// downsample (after a downsampled block the roles of `act_a` and `act_d` swap). A Bottleneck's
/// roles are in the `bottleneck_i8` module (§21).
pub fn run_i8(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let (ih, iw) = (cfg.image_h, cfg.image_w);
    let stem_out = stem_hw(cfg);
    let pooled = pool_hw(cfg);
    let base = cfg.image.base_width;
    let stem = w.layer(LayerId::ImgStem)?;
    let stem_in = stem.int8()?.input;
    let stem_q = stem.output_q()?;
    {
        let [image, q, s] = arena.views([BufferId::CameraImage, BufferId::ImgInputQ, BufferId::ImgStem])?;
        let image = cast::<f32>(image)?;
        let q = i8s(q, 3 * ih * iw)?;
        crate::stages::head::quantize_into(image, stem_in, q)?;
        let s = i8s(s, base * stem_out.0 * stem_out.1)?;
        stem.run_conv_i8(q, stem_in.zero_point, ih, iw, Activation::Relu, s, stem_out)?;
        observe_i8(cfg, obs, LayerId::ImgStem, false, s, stem_q);
    }
    let mut ids = [BufferId::ImgA, BufferId::ImgB, BufferId::ImgC, BufferId::ImgD];
    {
        let [s, x] = arena.views([BufferId::ImgStem, ids[0]])?;
        let p = MaxPool2d { ch: base, in_h: stem_out.0, in_w: stem_out.1, k: 3, stride: 2, pad: 1 };
        let s = i8s(s, base * stem_out.0 * stem_out.1)?;
        maxpool2d(&p, s, i8s(x, base * pooled.0 * pooled.1)?)?;
    }
    let mut x_zp = stem_q.zero_point;
    let (fh, fw) = (cfg.feat_h(), cfg.feat_w());
    let nb = cfg.image.neck_branch_channels;
    let mut hw = pooled;
    for (l, &n_blocks) in cfg.image.backbone.blocks().iter().enumerate() {
        for b in 0..n_blocks {
            if cfg.image.backbone == Backbone::ResNet50 {
                let at = BlockAt { layer: l, block: b, in_hw: hw, input_zero_point: x_zp };
                x_zp = bottleneck_i8(cfg, w, arena, obs, &mut ids, at)?;
                hw = layer_hw(cfg, l);
                continue;
            }
            let cin = if b == 0 { layer_in(cfg, l) } else { layer_out(cfg, l) };
            let out_hw = layer_hw(cfg, l);
            let id = |conv: u8| LayerId::ImgBlock { layer: l as u8, block: b as u8, conv };
            let plane = out_hw.0 * out_hw.1;
            let out_len = layer_out(cfg, l) * plane;
            let [x, t, acc, d] = arena.views(ids)?;
            let x = i8s(x, cin * hw.0 * hw.1)?;
            let down = b == 0 && has_downsample(cfg, l);
            let identity_zp = if down {
                let dl = w.layer(LayerId::ImgDownsample { layer: l as u8 })?;
                let d = i8s(d, out_len)?;
                dl.run_conv_i8(x, x_zp, hw.0, hw.1, Activation::None, d, out_hw)?;
                observe_i8(cfg, obs, LayerId::ImgDownsample { layer: l as u8 }, false, d, dl.output_q()?);
                dl.output_q()?.zero_point
            } else {
                x_zp
            };
            let (c0, c1) = (w.layer(id(0))?, w.layer(id(1))?);
            let t = i8s(t, layer_mid(cfg, l) * plane)?;
            c0.run_conv_i8(x, x_zp, hw.0, hw.1, Activation::Relu, t, out_hw)?;
            observe_i8(cfg, obs, id(0), false, t, c0.output_q()?);
            let got = acc.len();
            let acc = cast_mut::<i32>(
                acc.get_mut(..4 * out_len).ok_or(Error::ShapeMismatch { expected: 4 * out_len, got })?,
            )?;
            c1.run_conv_i8_acc(t, c0.output_q()?.zero_point, out_hw, acc, out_hw)?;
            let (res, res_q) = c1.int8()?.residual.ok_or(Error::WeightMissing)?;
            if res.identity_zero_point != identity_zp {
                return Err(Error::QuantChain);
            }
            let identity = if down { i8s(d, out_len)? } else { x };
            residual_relu_i8(&res, acc, identity, plane)?;
            observe_i8(cfg, obs, id(1), true, identity, res_q);
            x_zp = res.output_zero_point;
            if down {
                ids.swap(0, 3);
            }
            hw = out_hw;
        }
        // Neck branch l on C_{l+2}: int8, then real values in its slice of camera.neck.
        let branch = w.layer(LayerId::ImgNeck { branch: l as u8 })?;
        let [x, neck] = arena.views([ids[0], BufferId::CameraNeck])?;
        let x = i8s(x, layer_out(cfg, l) * hw.0 * hw.1)?;
        let slice = fh * fw * nb;
        let total = neck.len();
        let bytes = neck
            .get_mut(4 * l * slice..4 * (l + 1) * slice)
            .ok_or(Error::ShapeMismatch { expected: 16 * slice, got: total })?;
        let dst = i8s(bytes, slice)?;
        branch.run_conv_i8(x, x_zp, hw.0, hw.1, Activation::Relu, dst, (fh, fw))?;
        observe_i8(cfg, obs, LayerId::ImgNeck { branch: l as u8 }, false, dst, branch.output_q()?);
        crate::quant::dequantize_in_place(bytes, slice, branch.output_q()?)?;
    }
    Ok(())
}

/// The first `n` bytes of a planned buffer as i8.
fn i8s(buf: &mut [u8], n: usize) -> Result<&mut [i8]> {
    let len = buf.len();
    cast_mut::<i8>(buf.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got: len })?)
}

/// The first `n` elements of a planned buffer.
fn sub(buf: &mut [f32], n: usize) -> Result<&mut [f32]> {
    let len = buf.len();
    buf.get_mut(..n).ok_or(Error::ShapeMismatch { expected: n, got: len })
}

#[cfg(test)]
mod tests;
