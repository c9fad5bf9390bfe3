//! BEV trunk, neck and CenterHead (CRN-SPEC §7), f32; `temporal.bev` → `head.*` tensors.
//!
//! - Trunk (mmdet ResNet BasicBlocks, maxpool deleted, BN folded): stem Conv7×7 s2 p3
//!   (E → B0) + ReLU → `head.layer1` (Y/2 × X/2, rounded up); layer1 = 2 blocks of B0 at
//!   stride 1, layer2 = 2 blocks of 2·B0 (first at stride 2 with a 1×1 s2 downsample), layer3 =
//!   2 blocks of 4·B0 likewise. A block is `relu(conv2(relu(conv1(x))) + identity)`; the sum is
//!   one f32 addition per element (identity = x, or the downsample output).
//! - Neck (SECONDFPN): ConvTranspose k = s ∈ (1, 2, 4, 8) on [input, layer1, layer2, layer3] +
//!   BN + ReLU, `neck_channels` each, concatenated in that order → `head.neck` (4·nc × Y × X).
//!   For grids not divisible by 8 the upsampled maps are cropped to Y × X (the reference needs
//!   divisible grids; every shipped config is).
//! - CenterHead: shared_conv Conv3×3 (4·nc → shared) + BN + ReLU; per task t (in order) and
//!   output o ∈ (reg 2, height 1, dim 3, rot 2, vel 2, heatmap n_t): Conv3×3 (shared → mid) +
//!   BN + ReLU → `head.task_mid`, then Conv3×3 (mid → channels, bias) into the slice of the
//!   output tensor of o that belongs to t (tasks concatenated in task order; the heatmap in
//!   global label order).
//!
//! Every conv is `kernels::conv2d` / `kernels::conv_transpose2d` (zero padding), so each output
//! element's summation order is the kernel contract's. All activations are plan buffers.
//!
//! In an int8 model ([`run_i8`], `docs/int8-contract.md` §14) the same graph runs on int8
//! activations: `temporal.bev` is quantized once into `head.input_q`, every conv is
//! `kernels::conv2d_i8` / `conv_transpose2d_i8`, each block's conv2 is fused with its residual
//! sum (`quant::residual`), and each task's output conv writes real values made from its i32
//! accumulators (`LayerW::run_conv_i8_real`) into the f32 output buffers the decoder reads. The
//! i8 activations live in the int8 plan's i8 buffers (`plan::plan_for`).
//!
//! For calibration the f32 path hands every layer output to
//! [`Observer::layer_output`] (named [`layer_name`] / [`add_name`]) when the observer asks
//! for them ([`Observer::wants_layers`]).

use crate::arena::{cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::{check_len, Activation};
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::quant::residual::residual_relu_i8;
use crate::quant::QParams;
use crate::weights::manifest::{layer_spec, LayerId, Name};
use crate::weights::ModelWeights;

/// Number of CenterHead tasks.
pub const HEAD_TASKS: usize = 6;

/// Largest class count of one task (sizes the per-class top-K scratch).
pub const MAX_TASK_CLASSES: usize = 4;

/// nuScenes detection classes in global label order (the heatmap channel order).
pub const CLASS_NAMES: [&str; 10] = [
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
];

/// Outputs of one task head, in the reference's order (`common_heads`, then `heatmap`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum HeadOutput {
    /// Sub-cell offset (dx, dy), 2 channels.
    Reg = 0,
    /// Box-centre z, 1 channel.
    Height,
    /// log(l, w, h), 3 channels.
    Dim,
    /// (sin, cos) of the yaw, 2 channels.
    Rot,
    /// (vx, vy) m/s, 2 channels.
    Vel,
    /// Class logits, one channel per class of the task.
    Heatmap,
}

/// Every head output, in the reference's order.
pub const HEAD_OUTPUTS: [HeadOutput; 6] = [
    HeadOutput::Reg,
    HeadOutput::Height,
    HeadOutput::Dim,
    HeadOutput::Rot,
    HeadOutput::Vel,
    HeadOutput::Heatmap,
];

impl HeadOutput {
    /// Module name in `task_heads.{t}.{name}`.
    pub const fn name(self) -> &'static str {
        match self {
            HeadOutput::Reg => "reg",
            HeadOutput::Height => "height",
            HeadOutput::Dim => "dim",
            HeadOutput::Rot => "rot",
            HeadOutput::Vel => "vel",
            HeadOutput::Heatmap => "heatmap",
        }
    }
    /// Channels per task (`classes` for the heatmap).
    pub const fn channels(self, classes: usize) -> usize {
        match self {
            HeadOutput::Reg | HeadOutput::Rot | HeadOutput::Vel => 2,
            HeadOutput::Height => 1,
            HeadOutput::Dim => 3,
            HeadOutput::Heatmap => classes,
        }
    }
    /// The plan buffer holding this output for every task.
    pub const fn buffer(self) -> BufferId {
        match self {
            HeadOutput::Reg => BufferId::HeadReg,
            HeadOutput::Height => BufferId::HeadHeight,
            HeadOutput::Dim => BufferId::HeadDim,
            HeadOutput::Rot => BufferId::HeadRot,
            HeadOutput::Vel => BufferId::HeadVel,
            HeadOutput::Heatmap => BufferId::HeadHeatmap,
        }
    }
}

/// Dimensions of the BEV trunk, neck and CenterHead, and the decode parameters (CRN-SPEC §7).
///
/// Range rule (CRN-SPEC §12.2, "head ranges scale with R"): the decode grid is the BEV grid
/// (`out_size_factor · voxel_m` must equal `bev_cell_m`), and `post_center_range` is the BEV
/// extent widened by `center_margin_m` on every side in x and y — ±(51.2 + 10) = ±61.2 m at
/// 51.2 m, ±112.4 m at 102.4 m — and ±`center_z_m` in z (on the box-centre height, before the
/// conversion to the box bottom, as the reference filters).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeadConfig {
    /// Trunk base width B0 (128 for CRN-R18, 160 for CRN-R50).
    pub trunk_channels: usize,
    /// Channels of each of the four neck branches (64).
    pub neck_channels: usize,
    /// CenterHead shared_conv output channels (64).
    pub shared_channels: usize,
    /// Mid channels of every task-head branch (64).
    pub task_mid_channels: usize,
    /// Classes per task ([1, 2, 2, 1, 2, 2]); the tasks cover [`CLASS_NAMES`] in order.
    pub task_classes: [usize; HEAD_TASKS],
    /// Cells kept per class and then per task by the decoder's top-K (500).
    pub top_k: usize,
    /// Detections need a score strictly above this (0.01).
    pub score_threshold: f32,
    /// Detections kept per task after circle NMS (200).
    pub post_max: usize,
    /// Circle-NMS suppression threshold per task on dx² + dy², square metres
    /// ([4, 12, 10, 1, 0.85, 0.175]).
    pub nms_radius_sq_m2: [f32; HEAD_TASKS],
    /// Margin of `post_center_range` beyond the BEV extent in x and y (10 m).
    pub center_margin_m: f32,
    /// `post_center_range` bound on |z| of the box centre (10 m).
    pub center_z_m: f32,
    /// Decoder `out_size_factor` (4).
    pub out_size_factor: usize,
    /// Decoder voxel size (0.2 m); `out_size_factor · voxel_m` = `bev_cell_m`.
    pub voxel_m: f32,
}

/// The CRN-R18 head (CRN-SPEC §7).
pub const HEAD_R18: HeadConfig = HeadConfig {
    trunk_channels: 128,
    neck_channels: 64,
    shared_channels: 64,
    task_mid_channels: 64,
    task_classes: [1, 2, 2, 1, 2, 2],
    top_k: 500,
    score_threshold: 0.01,
    post_max: 200,
    nms_radius_sq_m2: [4.0, 12.0, 10.0, 1.0, 0.85, 0.175],
    center_margin_m: 10.0,
    center_z_m: 10.0,
    out_size_factor: 4,
    voxel_m: 0.2,
};

/// The TINY head: every width 16, decode parameters of CRN-R18.
pub const HEAD_TINY: HeadConfig = HeadConfig {
    trunk_channels: 16,
    neck_channels: 16,
    shared_channels: 16,
    task_mid_channels: 16,
    ..HEAD_R18
};

impl HeadConfig {
    /// Total classes (10).
    pub const fn classes(&self) -> usize {
        let mut n = 0;
        let mut t = 0;
        while t < HEAD_TASKS {
            n += self.task_classes[t];
            t += 1;
        }
        n
    }
    /// Global label of the first class of task `t`.
    pub const fn class_offset(&self, t: usize) -> usize {
        let mut n = 0;
        let mut i = 0;
        while i < t && i < HEAD_TASKS {
            n += self.task_classes[i];
            i += 1;
        }
        n
    }
    /// Largest class count of one task.
    pub const fn max_task_classes(&self) -> usize {
        let mut m = 0;
        let mut t = 0;
        while t < HEAD_TASKS {
            if self.task_classes[t] > m {
                m = self.task_classes[t];
            }
            t += 1;
        }
        m
    }
    /// Channels of output `o` over all tasks.
    pub const fn output_channels(&self, o: HeadOutput) -> usize {
        match o {
            HeadOutput::Heatmap => self.classes(),
            _ => o.channels(0) * HEAD_TASKS,
        }
    }
    /// First channel of task `t` in output `o`.
    pub const fn output_offset(&self, o: HeadOutput, t: usize) -> usize {
        match o {
            HeadOutput::Heatmap => self.class_offset(t),
            _ => o.channels(0) * t,
        }
    }
    /// Most detections of one frame (tasks · post_max).
    pub const fn max_detections(&self) -> usize {
        HEAD_TASKS * self.post_max
    }
    /// True when the fields are usable (see [`crate::config::ConfigError::Head`]).
    pub const fn is_valid(&self, bev_cell_m: f32) -> bool {
        if self.trunk_channels == 0
            || self.neck_channels == 0
            || self.shared_channels == 0
            || self.task_mid_channels == 0
            || self.top_k == 0
            || self.post_max == 0
            || self.out_size_factor == 0
            || self.classes() != CLASS_NAMES.len()
        {
            return false;
        }
        let mut t = 0;
        while t < HEAD_TASKS {
            let r = self.nms_radius_sq_m2[t];
            if self.task_classes[t] == 0
                || self.task_classes[t] > MAX_TASK_CLASSES
                || r.is_nan()
                || r < 0.0
                || r > 1e30
            {
                return false;
            }
            t += 1;
        }
        finite(self.score_threshold)
            && finite(self.center_margin_m)
            && finite(self.center_z_m)
            && self.voxel_m > 0.0
            && self.out_size_factor as f32 * self.voxel_m == bev_cell_m
    }
}

/// `v` is a number of sane magnitude (not NaN, |v| < 1e30).
const fn finite(v: f32) -> bool {
    !v.is_nan() && v > -1e30 && v < 1e30
}

/// Spatial size (rows, cols) of trunk level `level`: 0 = the input (Y × X), 1 = stem / layer1,
/// 2 = layer2, 3 = layer3 (each stride-2 level rounds up, as the 7×7 p3 and 3×3 p1 convs do).
pub const fn trunk_hw(cfg: &ModelConfig, level: usize) -> (usize, usize) {
    let (mut h, mut w) = (cfg.bev_y, cfg.bev_x);
    let mut i = 0;
    while i < level {
        h = h.div_ceil(2);
        w = w.div_ceil(2);
        i += 1;
    }
    (h, w)
}

/// Channels of trunk level `level` (0 = E, then B0, 2·B0, 4·B0).
pub const fn trunk_channels(cfg: &ModelConfig, level: usize) -> usize {
    match level {
        0 => cfg.mfa_embed,
        1 => cfg.head.trunk_channels,
        2 => 2 * cfg.head.trunk_channels,
        _ => 4 * cfg.head.trunk_channels,
    }
}

/// Elements of the trunk scratch buffers `head.tmp_a`, `head.tmp_b` (the largest level).
pub const fn trunk_tmp_len(cfg: &ModelConfig) -> usize {
    let mut m = 0;
    let mut l = 1;
    while l <= 3 {
        let (h, w) = trunk_hw(cfg, l);
        let n = trunk_channels(cfg, l) * h * w;
        if n > m {
            m = n;
        }
        l += 1;
    }
    m
}

const fn conv_macs(out_ch: usize, in_ch: usize, k: usize, oh: usize, ow: usize) -> u64 {
    (out_ch * in_ch * k * k) as u64 * (oh * ow) as u64
}

/// Multiply-accumulates of one head pass (trunk, neck, shared conv, task heads; BN folded).
/// A transposed conv counts `in·out` per output pixel before cropping.
pub const fn macs(cfg: &ModelConfig) -> u64 {
    let h = &cfg.head;
    let b0 = h.trunk_channels;
    let (y1, x1) = trunk_hw(cfg, 1);
    let mut total = conv_macs(b0, cfg.mfa_embed, 7, y1, x1);
    let mut l = 1;
    while l <= 3 {
        let (oh, ow) = trunk_hw(cfg, l);
        let (cin, cout) = (if l == 1 { b0 } else { trunk_channels(cfg, l - 1) }, trunk_channels(cfg, l));
        // Block 0: conv1 (cin → cout), conv2; downsample 1×1 for layers 2, 3; block 1: 2 convs.
        total += conv_macs(cout, cin, 3, oh, ow) + 3 * conv_macs(cout, cout, 3, oh, ow);
        if l > 1 {
            total += conv_macs(cout, cin, 1, oh, ow);
        }
        l += 1;
    }
    let mut b = 0;
    while b < 4 {
        let (ih, iw) = trunk_hw(cfg, b);
        let k = 1 << b;
        total += conv_macs(h.neck_channels, trunk_channels(cfg, b), k, ih, iw);
        b += 1;
    }
    let (y, x) = (cfg.bev_y, cfg.bev_x);
    total += conv_macs(h.shared_channels, 4 * h.neck_channels, 3, y, x);
    let mut outs = 0;
    let mut o = 0;
    while o < HEAD_OUTPUTS.len() {
        outs += h.output_channels(HEAD_OUTPUTS[o]);
        o += 1;
    }
    total +=
        (HEAD_TASKS * HEAD_OUTPUTS.len()) as u64 * conv_macs(h.task_mid_channels, h.shared_channels, 3, y, x);
    total += conv_macs(outs, h.task_mid_channels, 3, y, x);
    total
}

fn short(expected: usize, got: usize) -> Error {
    Error::ShapeMismatch { expected, got }
}

/// `dst[..len]` of a scratch slice.
fn prefix(buf: &mut [f32], len: usize) -> Result<&mut [f32]> {
    let got = buf.len();
    buf.get_mut(..len).ok_or(short(len, got))
}

/// One conv layer `id` on `input` (`in_hw`) into `out` (`out_hw`).
fn conv(
    w: &ModelWeights,
    id: LayerId,
    input: &[f32],
    in_hw: (usize, usize),
    act: Activation,
    out: &mut [f32],
    out_hw: (usize, usize),
) -> Result<()> {
    w.layer(id)?.run_conv(input, in_hw.0, in_hw.1, act, out, out_hw)
}

/// The name under which a layer's output is observed and calibrated (its manifest name).
pub fn layer_name(cfg: &ModelConfig, id: LayerId) -> Name {
    layer_spec(cfg, id).name
}

/// The name of the residual sum that follows BasicBlock conv2 `conv2` (`<conv2 name>.add`):
/// the calibration key of the block's output and the blob name of its int8 add parameters.
pub fn add_name(cfg: &ModelConfig, conv2: LayerId) -> Name {
    let mut n = layer_name(cfg, conv2);
    // A manifest name is far shorter than the name buffer; a failed push only shortens the key.
    let _ = n.push_str(".add");
    n
}

/// `x = relu(x + c)` element by element (a stored value: rounded to f16 in an f16 model).
fn add_relu(w: &ModelWeights, x: &mut [f32], c: &[f32]) -> Result<()> {
    check_len(x.len(), c.len())?;
    for (v, &a) in x.iter_mut().zip(c) {
        *v = Activation::Relu.apply(*v + a);
    }
    w.narrow(x);
    Ok(())
}

/// Hands a layer output to the observer when it asks for layer outputs.
fn observe(cfg: &ModelConfig, obs: &mut dyn Observer, name: impl FnOnce(&ModelConfig) -> Name, data: &[f32]) {
    if obs.wants_layers() {
        obs.layer_output(&name(cfg), data);
    }
}

/// Hands an int8 layer output (and its parameters) to the observer when it asks for layer
/// outputs.
fn observe_i8(
    cfg: &ModelConfig,
    obs: &mut dyn Observer,
    name: impl FnOnce(&ModelConfig) -> Name,
    data: &[i8],
    q: QParams,
) {
    if obs.wants_layers() {
        obs.layer_output_i8(&name(cfg), data, q);
    }
}

/// Runs the whole head: reads `TemporalBev`, writes the six `head.*` output buffers (int8
/// layers: [`run_i8`]).
pub fn run(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    cfg.check()?;
    if w.layer(LayerId::HeadStem)?.q.is_some() {
        return run_i8(cfg, w, arena, obs);
    }
    stem(cfg, w, arena, obs)?;
    for level in 1..=3 {
        layer(cfg, w, level, arena, obs)?;
    }
    neck(cfg, w, arena, obs)?;
    shared(cfg, w, arena, obs)?;
    tasks(cfg, w, arena, obs)
}

/// [`Step::HeadStem`](crate::plan::Step::HeadStem): `head.layer1` = relu(conv1(temporal.bev)).
pub fn stem(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let [bev, l1] = arena.f32s([BufferId::TemporalBev, BufferId::HeadLayer1])?;
    conv(w, LayerId::HeadStem, bev, trunk_hw(cfg, 0), Activation::Relu, l1, trunk_hw(cfg, 1))?;
    observe(cfg, obs, |c| layer_name(c, LayerId::HeadStem), l1);
    Ok(())
}

/// [`Step::HeadLayer1`](crate::plan::Step::HeadLayer1) … `HeadLayer3`: the two BasicBlocks of
/// trunk layer `level` (1..=3), in place in `head.layer{level}`.
pub fn layer(
    cfg: &ModelConfig,
    w: &ModelWeights,
    level: usize,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    let l8 = level as u8;
    let hw = trunk_hw(cfg, level);
    let n = trunk_channels(cfg, level) * hw.0 * hw.1;
    let id = |block: u8, conv: u8| LayerId::HeadBlock { layer: l8, block, conv };
    match level {
        1 => {
            let [x, a, b] = arena.f32s([BufferId::HeadLayer1, BufferId::HeadTmpA, BufferId::HeadTmpB])?;
            let (a, b) = (prefix(a, n)?, prefix(b, n)?);
            block_in_place(cfg, w, [id(0, 0), id(0, 1)], hw, x, a, b, obs)?;
            block_in_place(cfg, w, [id(1, 0), id(1, 1)], hw, x, a, b, obs)
        }
        2 | 3 => {
            let (src, dst) = if level == 2 {
                (BufferId::HeadLayer1, BufferId::HeadLayer2)
            } else {
                (BufferId::HeadLayer2, BufferId::HeadLayer3)
            };
            let in_hw = trunk_hw(cfg, level - 1);
            let [input, x, a, b] = arena.f32s([src, dst, BufferId::HeadTmpA, BufferId::HeadTmpB])?;
            let (a, b) = (prefix(a, n)?, prefix(b, n)?);
            // Block 0: identity = downsample(input) into the layer's buffer, then the convs.
            let down = LayerId::HeadDownsample { layer: l8 };
            conv(w, down, input, in_hw, Activation::None, x, hw)?;
            observe(cfg, obs, |c| layer_name(c, down), x);
            conv(w, id(0, 0), input, in_hw, Activation::Relu, a, hw)?;
            observe(cfg, obs, |c| layer_name(c, id(0, 0)), a);
            conv(w, id(0, 1), a, hw, Activation::None, b, hw)?;
            observe(cfg, obs, |c| layer_name(c, id(0, 1)), b);
            add_relu(w, x, b)?;
            observe(cfg, obs, |c| add_name(c, id(0, 1)), x);
            block_in_place(cfg, w, [id(1, 0), id(1, 1)], hw, x, a, b, obs)
        }
        _ => Err(short(3, level)),
    }
}

/// A stride-1 BasicBlock without downsample on `x` in place (`a`, `b`: scratch of x's size).
#[allow(clippy::too_many_arguments)]
fn block_in_place(
    cfg: &ModelConfig,
    w: &ModelWeights,
    ids: [LayerId; 2],
    hw: (usize, usize),
    x: &mut [f32],
    a: &mut [f32],
    b: &mut [f32],
    obs: &mut dyn Observer,
) -> Result<()> {
    conv(w, ids[0], x, hw, Activation::Relu, a, hw)?;
    observe(cfg, obs, |c| layer_name(c, ids[0]), a);
    conv(w, ids[1], a, hw, Activation::None, b, hw)?;
    observe(cfg, obs, |c| layer_name(c, ids[1]), b);
    add_relu(w, x, b)?;
    observe(cfg, obs, |c| add_name(c, ids[1]), x);
    Ok(())
}

/// [`Step::HeadNeck`](crate::plan::Step::HeadNeck): the four upsampling branches into
/// `head.neck`.
pub fn neck(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let plane = cfg.bev_cells();
    let nc = cfg.head.neck_channels;
    let out_hw = trunk_hw(cfg, 0);
    let [bev, l1, l2, l3, out] = arena.f32s([
        BufferId::TemporalBev,
        BufferId::HeadLayer1,
        BufferId::HeadLayer2,
        BufferId::HeadLayer3,
        BufferId::HeadNeck,
    ])?;
    check_len(4 * nc * plane, out.len())?;
    let inputs: [&[f32]; 4] = [bev, l1, l2, l3];
    for (b, (input, dst)) in inputs.iter().zip(out.chunks_exact_mut(nc * plane)).enumerate() {
        let id = LayerId::HeadNeck { branch: b as u8 };
        conv(w, id, input, trunk_hw(cfg, b), Activation::Relu, dst, out_hw)?;
        observe(cfg, obs, |c| layer_name(c, id), dst);
    }
    Ok(())
}

/// [`Step::HeadShared`](crate::plan::Step::HeadShared): `head.shared` = shared_conv(neck).
pub fn shared(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let hw = trunk_hw(cfg, 0);
    let [neck, out] = arena.f32s([BufferId::HeadNeck, BufferId::HeadShared])?;
    conv(w, LayerId::HeadShared, neck, hw, Activation::Relu, out, hw)?;
    observe(cfg, obs, |c| layer_name(c, LayerId::HeadShared), out);
    Ok(())
}

/// One task branch's output: task and output (as the layer ids number them), its channels
/// and its first channel in the output tensor.
struct TaskOutput {
    t8: u8,
    o8: u8,
    o: HeadOutput,
    ch: usize,
    first: usize,
}

/// Every task branch in execution order (task by task, outputs in the reference's order).
fn task_outputs(cfg: &ModelConfig) -> impl Iterator<Item = TaskOutput> + '_ {
    (0..HEAD_TASKS).flat_map(move |t| {
        HEAD_OUTPUTS.into_iter().map(move |o| TaskOutput {
            t8: t as u8,
            o8: o as u8,
            o,
            ch: o.channels(cfg.head.task_classes.get(t).copied().unwrap_or(1)),
            first: cfg.head.output_offset(o, t),
        })
    })
}

/// [`Step::HeadTasks`](crate::plan::Step::HeadTasks): every task branch into the output
/// tensors.
pub fn tasks(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let hw = trunk_hw(cfg, 0);
    let plane = cfg.bev_cells();
    for TaskOutput { t8, o8, o, ch, first } in task_outputs(cfg) {
        {
            let [shared, mid, out] = arena.f32s([BufferId::HeadShared, BufferId::HeadTaskMid, o.buffer()])?;
            let mid_id = LayerId::HeadTaskConv { task: t8, out: o8 };
            conv(w, mid_id, shared, hw, Activation::Relu, mid, hw)?;
            observe(cfg, obs, |c| layer_name(c, mid_id), mid);
            let got = out.len();
            let dst =
                out.get_mut(first * plane..(first + ch) * plane).ok_or(short((first + ch) * plane, got))?;
            let out_id = LayerId::HeadTaskOut { task: t8, out: o8 };
            conv(w, out_id, mid, hw, Activation::None, dst, hw)?;
            observe(cfg, obs, |c| layer_name(c, out_id), dst);
        }
    }
    Ok(())
}

/// `buf[..len]` of an arena buffer's bytes viewed as i8.
fn i8_prefix(buf: &mut [u8], len: usize) -> Result<&mut [i8]> {
    let got = buf.len();
    cast_mut::<i8>(buf.get_mut(..len).ok_or(short(len, got))?)
}

/// `buf[..len]` of an arena buffer's bytes.
fn bytes_prefix(buf: &mut [u8], len: usize) -> Result<&mut [u8]> {
    let got = buf.len();
    buf.get_mut(..len).ok_or(short(len, got))
}

/// Values from which [`quantize_into`] builds a threshold table on 32-bit Arm (its ~1 500
/// f64 evaluations are repaid by the soft-float divisions it saves).
#[cfg(target_arch = "arm")]
const THRESHOLD_TABLE_MIN: usize = 4096;

/// Boundary of the int8 head: `q = clamp(⌊x / s + ½⌋ + z, −128, 127)` (f64 division, the
/// host's [`QParams::quantize`], so every target gives the same bytes). On 32-bit Arm (soft
/// f64) a tensor of at least 4096 values goes through a [`crate::quant::QuantThresholds`] table built for
/// the call: the same bytes, without a division per value.
pub fn quantize_into(x: &[f32], q: QParams, out: &mut [i8]) -> Result<()> {
    check_len(x.len(), out.len())?;
    #[cfg(target_arch = "arm")]
    if x.len() >= THRESHOLD_TABLE_MIN {
        let t = crate::quant::QuantThresholds::new(q);
        for (o, &v) in out.iter_mut().zip(x) {
            *o = t.quantize(v);
        }
        return Ok(());
    }
    for (o, &v) in out.iter_mut().zip(x) {
        *o = q.quantize(v);
    }
    Ok(())
}

/// The int8 head (`docs/int8-contract.md` §14): the graph of [`run`] on int8 activations, one
/// zero point per tensor checked along the chain ([`Error::QuantChain`]).
pub fn run_i8(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, obs: &mut dyn Observer) -> Result<()> {
    let plane = cfg.bev_cells();
    let e = cfg.mfa_embed;
    // Quantize the input once; the stem and neck branch 0 read it.
    let stem = w.layer(LayerId::HeadStem)?;
    let input_q = stem.int8()?.input;
    {
        let [bev, q] = arena.views([BufferId::TemporalBev, BufferId::HeadInputQ])?;
        let bev = crate::arena::cast::<f32>(bev)?;
        let n = e * plane;
        quantize_into(bev.get(..n).ok_or(short(n, bev.len()))?, input_q, i8_prefix(q, n)?)?;
    }
    let mut zp = [0i32; 4];
    zp[0] = input_q.zero_point;
    // Stem.
    {
        let (h1, w1) = trunk_hw(cfg, 1);
        let [q, l1] = arena.views([BufferId::HeadInputQ, BufferId::HeadLayer1])?;
        let out = i8_prefix(l1, trunk_channels(cfg, 1) * h1 * w1)?;
        stem.run_conv_i8(
            i8_prefix(q, e * plane)?,
            zp[0],
            cfg.bev_y,
            cfg.bev_x,
            Activation::Relu,
            out,
            (h1, w1),
        )?;
        zp[1] = stem.output_q()?.zero_point;
        observe_i8(cfg, obs, |c| layer_name(c, LayerId::HeadStem), out, stem.output_q()?);
    }
    // Trunk.
    for level in 1..=3usize {
        let l8 = level as u8;
        let hw = trunk_hw(cfg, level);
        let n = trunk_channels(cfg, level) * hw.0 * hw.1;
        let id = |block: u8, conv: u8| LayerId::HeadBlock { layer: l8, block, conv };
        if level == 1 {
            let [x, a, b] = arena.views([BufferId::HeadLayer1, BufferId::HeadTmpA, BufferId::HeadTmpB])?;
            let (x, a, b) = (i8_prefix(x, n)?, i8_prefix(a, n)?, bytes_prefix(b, 4 * n)?);
            zp[1] = block_i8(cfg, obs, w, [id(0, 0), id(0, 1)], hw, None, x, zp[1], a, b)?;
            zp[1] = block_i8(cfg, obs, w, [id(1, 0), id(1, 1)], hw, None, x, zp[1], a, b)?;
        } else {
            let (src, dst) = if level == 2 {
                (BufferId::HeadLayer1, BufferId::HeadLayer2)
            } else {
                (BufferId::HeadLayer2, BufferId::HeadLayer3)
            };
            let (ih, iw) = trunk_hw(cfg, level - 1);
            let m = trunk_channels(cfg, level - 1) * ih * iw;
            let [input, x, a, b] = arena.views([src, dst, BufferId::HeadTmpA, BufferId::HeadTmpB])?;
            let (input, x, a, b) =
                (i8_prefix(input, m)?, i8_prefix(x, n)?, i8_prefix(a, n)?, bytes_prefix(b, 4 * n)?);
            let down = LayerId::HeadDownsample { layer: l8 };
            let source = Some((down, &*input, (ih, iw)));
            zp[level] = block_i8(cfg, obs, w, [id(0, 0), id(0, 1)], hw, source, x, zp[level - 1], a, b)?;
            zp[level] = block_i8(cfg, obs, w, [id(1, 0), id(1, 1)], hw, None, x, zp[level], a, b)?;
        }
    }
    // Neck: four branches into one tensor of one zero point.
    let nc = cfg.head.neck_channels;
    let out_hw = trunk_hw(cfg, 0);
    let mut neck_zp = None;
    {
        let [q, l1, l2, l3, out] = arena.views([
            BufferId::HeadInputQ,
            BufferId::HeadLayer1,
            BufferId::HeadLayer2,
            BufferId::HeadLayer3,
            BufferId::HeadNeck,
        ])?;
        let out = i8_prefix(out, 4 * nc * plane)?;
        let mut inputs: [&mut [u8]; 4] = [q, l1, l2, l3];
        for (b, (input, dst)) in inputs.iter_mut().zip(out.chunks_exact_mut(nc * plane)).enumerate() {
            let layer = w.layer(LayerId::HeadNeck { branch: b as u8 })?;
            let (ih, iw) = trunk_hw(cfg, b);
            let x = i8_prefix(input, trunk_channels(cfg, b) * ih * iw)?;
            layer.run_conv_i8(x, zp[b], ih, iw, Activation::Relu, dst, out_hw)?;
            observe_i8(
                cfg,
                obs,
                |c| layer_name(c, LayerId::HeadNeck { branch: b as u8 }),
                dst,
                layer.output_q()?,
            );
            let z = layer.output_q()?.zero_point;
            if neck_zp.is_some_and(|n| n != z) {
                return Err(Error::QuantChain);
            }
            neck_zp = Some(z);
        }
    }
    // Shared conv.
    let shared = w.layer(LayerId::HeadShared)?;
    let shared_ch = cfg.head.shared_channels;
    {
        let [neck, out] = arena.views([BufferId::HeadNeck, BufferId::HeadShared])?;
        let x = i8_prefix(neck, 4 * nc * plane)?;
        let out = i8_prefix(out, shared_ch * plane)?;
        shared.run_conv_i8(x, neck_zp.unwrap_or(0), out_hw.0, out_hw.1, Activation::Relu, out, out_hw)?;
        observe_i8(cfg, obs, |c| layer_name(c, LayerId::HeadShared), out, shared.output_q()?);
    }
    let shared_zp = shared.output_q()?.zero_point;
    // Task branches; each output conv writes real values into its slice of the f32 buffer.
    let mid_ch = cfg.head.task_mid_channels;
    for TaskOutput { t8, o8, o, ch, first } in task_outputs(cfg) {
        {
            let [sh, mid, out] = arena.views([BufferId::HeadShared, BufferId::HeadTaskMid, o.buffer()])?;
            let mid_layer = w.layer(LayerId::HeadTaskConv { task: t8, out: o8 })?;
            let mid = i8_prefix(mid, mid_ch * plane)?;
            let x = i8_prefix(sh, shared_ch * plane)?;
            mid_layer.run_conv_i8(x, shared_zp, out_hw.0, out_hw.1, Activation::Relu, mid, out_hw)?;
            let mid_id = LayerId::HeadTaskConv { task: t8, out: o8 };
            observe_i8(cfg, obs, |c| layer_name(c, mid_id), mid, mid_layer.output_q()?);
            let out_layer = w.layer(LayerId::HeadTaskOut { task: t8, out: o8 })?;
            let out = crate::arena::cast_mut::<f32>(out)?;
            let got = out.len();
            let dst =
                out.get_mut(first * plane..(first + ch) * plane).ok_or(short((first + ch) * plane, got))?;
            let mid_zp = mid_layer.output_q()?.zero_point;
            out_layer.run_conv_i8_real(mid, mid_zp, out_hw, dst, out_hw)?;
            observe(cfg, obs, |c| layer_name(c, LayerId::HeadTaskOut { task: t8, out: o8 }), dst);
        }
    }
    Ok(())
}

/// One int8 BasicBlock: `x = relu(conv2(relu(conv1(src))) ⊕ identity)` where `src` and the
/// identity are `x` itself (`source = None`), or the level's input and its downsample; `a` is
/// conv1's output, `b` the bytes of conv2's i32 accumulators. Returns the zero point of the new
/// `x`.
#[allow(clippy::too_many_arguments)]
fn block_i8(
    cfg: &ModelConfig,
    obs: &mut dyn Observer,
    w: &ModelWeights,
    ids: [LayerId; 2],
    hw: (usize, usize),
    source: Option<(LayerId, &[i8], (usize, usize))>,
    x: &mut [i8],
    x_zp: i32,
    a: &mut [i8],
    b: &mut [u8],
) -> Result<i32> {
    let (c1, c2) = (w.layer(ids[0])?, w.layer(ids[1])?);
    let identity_zp = match source {
        Some((down, input, (ih, iw))) => {
            let d = w.layer(down)?;
            let down: LayerId = down;
            d.run_conv_i8(input, x_zp, ih, iw, Activation::None, x, hw)?;
            observe_i8(cfg, obs, |c| layer_name(c, down), x, d.output_q()?);
            c1.run_conv_i8(input, x_zp, ih, iw, Activation::Relu, a, hw)?;
            d.output_q()?.zero_point
        }
        None => {
            c1.run_conv_i8(x, x_zp, hw.0, hw.1, Activation::Relu, a, hw)?;
            x_zp
        }
    };
    observe_i8(cfg, obs, |c| layer_name(c, ids[0]), a, c1.output_q()?);
    // conv2's accumulators, fused with the identity in one rounding (§16).
    let acc = cast_mut::<i32>(b)?;
    c2.run_conv_i8_acc(a, c1.output_q()?.zero_point, hw, acc, hw)?;
    let (res, res_q) = c2.int8()?.residual.ok_or(Error::WeightMissing)?;
    if res.identity_zero_point != identity_zp {
        return Err(Error::QuantChain);
    }
    residual_relu_i8(&res, acc, x, hw.0 * hw.1)?;
    observe_i8(cfg, obs, |c| add_name(c, ids[1]), x, res_q);
    Ok(res.output_zero_point)
}
