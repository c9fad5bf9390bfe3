//! The engine: runs the stages of one frame over the planned arena.
//!
//! A frame runs camera by camera (image → camera → radar → rvt → pool for camera 0, then
//! camera 1, …),
//! accumulating every camera's frustum columns into the BEV sum, then finishes the average.
//! This keeps only one camera's intermediate tensors alive (see [`crate::plan`]). MFA then runs
//! once on the pooled BEV, dense or sparse as the configuration's `mfa_top_k` says. The head
//! (CRN-SPEC §7) runs on a supplied `temporal.bev` and the decoder on the head's outputs (or on
//! supplied `head.*` tensors).
//!
//! With [`Stage::Temporal`] in the range, the frame is one frame of a sequence (CRN-SPEC §6,
//! §12.5, [`crate::stages::temporal`]): its ego pose comes in [`FrameInputs::ego_pose`], past
//! frames come from the engine's rings, and the stage stacks `[t, t−1, t−2, t−3]` and runs the
//! reduce conv → `temporal.bev`. A frame without a pose, with [`FrameInputs::new_sequence`], or
//! after [`Engine::reset_sequence`] starts a sequence (every stacked frame is the current one).
//!
//! Any stage can start from named tensors supplied by the caller ([`FrameInputs`]): stages
//! before [`StageRange::from`] are skipped and their outputs that later stages need are copied
//! in from the inputs; stages after [`StageRange::to`] are not run. Every stage output is
//! handed to an [`Observer`] as it is produced (per camera for per-camera tensors), which is
//! how the host dumps tensors by name and how firmware computes CRCs.

use crate::arena::Arena;
use crate::config::{ModelConfig, MAX_CAMERAS};
use crate::error::{Error, InputName, Result};
use crate::geometry::{self, CameraProjection, GeometryRule, LutStats};
use crate::input::{CameraCalib, EgoPose, RadarPoint, IDENTITY_POSE};
use crate::plan::{plan_for, BufferId};
use crate::stages::decode::{DecodeDiag, Detection, DetectionList};
use crate::stages::head::HeadOutput;
use crate::stages::mfa::MfaDiag;
use crate::stages::radar::RadarDiag;
use crate::stages::temporal::{self, TemporalDiag, TemporalMode, MAX_TEMPORAL_FRAMES, MAX_TEMPORAL_SLOTS};
use crate::stages::{camera, decode, head, image, mfa, pool, radar, rvt};
use crate::weights::blob::{Blob, Precision};
use crate::weights::ModelWeights;

/// The stages, in execution order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Stage {
    /// Image stream: raw image or `camera.image` → `camera.neck` (pre-processing, ResNet,
    /// SECONDFPN; [`crate::stages::image`]).
    Image = 0,
    /// DepthNet: `camera.neck` → `camera.context`, `camera.depth`.
    Camera,
    /// Radar stream: `radar.points` → `radar.context`, `radar.occupancy`.
    Radar,
    /// RVT: camera outputs + `radar.occupancy` → `rvt.frustum`.
    Rvt,
    /// Voxel pooling: `rvt.frustum` + `radar.context` → `pool.bev` (sparse MFA: also
    /// `camera.depth` + `radar.occupancy` → `pool.confidence`).
    Pool,
    /// Multi-modal feature aggregation: `pool.bev` (sparse: + `pool.confidence`) → `mfa.out`.
    Mfa,
    /// Temporal fusion: `mfa.out` + the past frames of the sequence → `temporal.bev`. Needs
    /// [`Stage::Mfa`] in the same range (exact mode: also [`Stage::Pool`], whose inputs are
    /// cached per frame).
    Temporal,
    /// BEV trunk, neck and CenterHead: `temporal.bev` → `head.heatmap`, `head.reg`,
    /// `head.height`, `head.dim`, `head.rot`, `head.vel`.
    Head,
    /// Box decoding and circle NMS: the `head.*` tensors → detections ([`Engine::detections`],
    /// [`Observer::detections`]).
    Decode,
}

/// Every stage, in order.
pub const STAGES: [Stage; 9] = [
    Stage::Image,
    Stage::Camera,
    Stage::Radar,
    Stage::Rvt,
    Stage::Pool,
    Stage::Mfa,
    Stage::Temporal,
    Stage::Head,
    Stage::Decode,
];

impl Stage {
    /// Name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Image => "image",
            Stage::Camera => "camera",
            Stage::Radar => "radar",
            Stage::Rvt => "rvt",
            Stage::Pool => "pool",
            Stage::Mfa => "mfa",
            Stage::Temporal => "temporal",
            Stage::Head => "head",
            Stage::Decode => "decode",
        }
    }
    /// Looks a stage up by name.
    pub fn from_name(name: &str) -> Option<Stage> {
        STAGES.iter().copied().find(|s| s.name() == name)
    }
    /// The tensors this stage produces (`pool.confidence` only when MFA is sparse;
    /// `camera.image` only when the stage pre-processed raw images).
    pub const fn outputs(self) -> &'static [TensorName] {
        match self {
            Stage::Image => &[TensorName::CameraImage, TensorName::CameraNeck],
            Stage::Camera => &[TensorName::CameraContext, TensorName::CameraDepth],
            Stage::Radar => &[TensorName::RadarContext, TensorName::RadarOccupancy],
            Stage::Rvt => &[TensorName::RvtFrustum],
            Stage::Pool => &[TensorName::PoolBev, TensorName::PoolConfidence],
            Stage::Mfa => &[TensorName::MfaOut],
            Stage::Temporal => &[TensorName::TemporalBev],
            Stage::Head => &[
                TensorName::HeadHeatmap,
                TensorName::HeadReg,
                TensorName::HeadHeight,
                TensorName::HeadDim,
                TensorName::HeadRot,
                TensorName::HeadVel,
            ],
            Stage::Decode => &[],
        }
    }
}

/// Named stage tensors (dumped by name; any of them can be an input).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum TensorName {
    /// `camera.image` (N, 3, image_h, image_w): normalised network input, channels B, G, R.
    CameraImage,
    /// `camera.neck` (N, neck_channels, H, W): SECONDFPN output, DepthNet input.
    CameraNeck,
    /// `camera.context` (N, C, H, W).
    CameraContext,
    /// `camera.depth` (N, D, H, W), softmax over D.
    CameraDepth,
    /// `radar.context` (N, C, D, W).
    RadarContext,
    /// `radar.occupancy` (N, 1, D, W), sigmoid.
    RadarOccupancy,
    /// `rvt.frustum` (N, C, D, W): ViewAggregation output I_ctx.
    RvtFrustum,
    /// `pool.bev` (2C, Y, X): [rvt.frustum | radar.context] averaged per BEV cell.
    PoolBev,
    /// `pool.confidence` (Y, X): sparse MFA's cell confidence max(P̄, Ō), 0 for empty cells.
    PoolConfidence,
    /// `mfa.out` (E, Y, X): MFA output (sparse: zero except the selected cells).
    MfaOut,
    /// `temporal.bev` (E, Y, X): reduce_conv output over `[t, t−1, t−2, t−3]`.
    TemporalBev,
    /// `head.heatmap` (classes, Y, X): class logits in global label order.
    HeadHeatmap,
    /// `head.reg` (tasks·2, Y, X): sub-cell offsets (dx, dy) per task.
    HeadReg,
    /// `head.height` (tasks, Y, X): box-centre z per task.
    HeadHeight,
    /// `head.dim` (tasks·3, Y, X): log box sizes (l, w, h) per task.
    HeadDim,
    /// `head.rot` (tasks·2, Y, X): (sin, cos) of the yaw per task.
    HeadRot,
    /// `head.vel` (tasks·2, Y, X): velocity (vx, vy) per task.
    HeadVel,
}

/// Every stage tensor, in production order.
pub const TENSORS: [TensorName; 17] = [
    TensorName::CameraImage,
    TensorName::CameraNeck,
    TensorName::CameraContext,
    TensorName::CameraDepth,
    TensorName::RadarContext,
    TensorName::RadarOccupancy,
    TensorName::RvtFrustum,
    TensorName::PoolBev,
    TensorName::PoolConfidence,
    TensorName::MfaOut,
    TensorName::TemporalBev,
    TensorName::HeadHeatmap,
    TensorName::HeadReg,
    TensorName::HeadHeight,
    TensorName::HeadDim,
    TensorName::HeadRot,
    TensorName::HeadVel,
];

impl TensorName {
    /// Dotted name (`camera.depth`, …).
    pub const fn name(self) -> &'static str {
        match self {
            TensorName::CameraImage => "camera.image",
            TensorName::CameraNeck => "camera.neck",
            TensorName::CameraContext => "camera.context",
            TensorName::CameraDepth => "camera.depth",
            TensorName::RadarContext => "radar.context",
            TensorName::RadarOccupancy => "radar.occupancy",
            TensorName::RvtFrustum => "rvt.frustum",
            TensorName::PoolBev => "pool.bev",
            TensorName::PoolConfidence => "pool.confidence",
            TensorName::MfaOut => "mfa.out",
            TensorName::TemporalBev => "temporal.bev",
            TensorName::HeadHeatmap => "head.heatmap",
            TensorName::HeadReg => "head.reg",
            TensorName::HeadHeight => "head.height",
            TensorName::HeadDim => "head.dim",
            TensorName::HeadRot => "head.rot",
            TensorName::HeadVel => "head.vel",
        }
    }
    /// Looks a tensor up by name.
    pub fn from_name(name: &str) -> Option<TensorName> {
        TENSORS.iter().copied().find(|t| t.name() == name)
    }
    /// The stage producing it.
    pub const fn producer(self) -> Stage {
        match self {
            TensorName::CameraImage | TensorName::CameraNeck => Stage::Image,
            TensorName::CameraContext | TensorName::CameraDepth => Stage::Camera,
            TensorName::RadarContext | TensorName::RadarOccupancy => Stage::Radar,
            TensorName::RvtFrustum => Stage::Rvt,
            TensorName::PoolBev | TensorName::PoolConfidence => Stage::Pool,
            TensorName::MfaOut => Stage::Mfa,
            TensorName::TemporalBev => Stage::Temporal,
            TensorName::HeadHeatmap
            | TensorName::HeadReg
            | TensorName::HeadHeight
            | TensorName::HeadDim
            | TensorName::HeadRot
            | TensorName::HeadVel => Stage::Head,
        }
    }
    /// True for tensors with a leading camera dimension.
    pub const fn per_camera(self) -> bool {
        matches!(
            self,
            TensorName::CameraImage
                | TensorName::CameraNeck
                | TensorName::CameraContext
                | TensorName::CameraDepth
                | TensorName::RadarContext
                | TensorName::RadarOccupancy
                | TensorName::RvtFrustum
        )
    }
    /// Full shape including the camera dimension; rank in `.1`.
    pub const fn shape(self, cfg: &ModelConfig) -> ([usize; 4], usize) {
        let (n, c, d, h, w) = (cfg.cameras, cfg.context_channels, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
        match self {
            TensorName::CameraImage => ([n, 3, cfg.image_h, cfg.image_w], 4),
            TensorName::CameraNeck => ([n, cfg.neck_channels, h, w], 4),
            TensorName::CameraContext => ([n, c, h, w], 4),
            TensorName::CameraDepth => ([n, d, h, w], 4),
            TensorName::RadarContext | TensorName::RvtFrustum => ([n, c, d, w], 4),
            TensorName::RadarOccupancy => ([n, 1, d, w], 4),
            TensorName::PoolBev => ([cfg.bev_channels(), cfg.bev_y, cfg.bev_x, 1], 3),
            TensorName::PoolConfidence => ([cfg.bev_y, cfg.bev_x, 1, 1], 2),
            TensorName::MfaOut | TensorName::TemporalBev => ([cfg.mfa_embed, cfg.bev_y, cfg.bev_x, 1], 3),
            TensorName::HeadHeatmap
            | TensorName::HeadReg
            | TensorName::HeadHeight
            | TensorName::HeadDim
            | TensorName::HeadRot
            | TensorName::HeadVel => {
                let ch = match self.head_output() {
                    Some(o) => cfg.head.output_channels(o),
                    None => 0,
                };
                ([ch, cfg.bev_y, cfg.bev_x, 1], 3)
            }
        }
    }
    /// The head output this tensor holds, if it is one.
    pub const fn head_output(self) -> Option<HeadOutput> {
        match self {
            TensorName::HeadHeatmap => Some(HeadOutput::Heatmap),
            TensorName::HeadReg => Some(HeadOutput::Reg),
            TensorName::HeadHeight => Some(HeadOutput::Height),
            TensorName::HeadDim => Some(HeadOutput::Dim),
            TensorName::HeadRot => Some(HeadOutput::Rot),
            TensorName::HeadVel => Some(HeadOutput::Vel),
            _ => None,
        }
    }
    /// Elements of the full tensor.
    pub const fn len(self, cfg: &ModelConfig) -> usize {
        let (s, r) = self.shape(cfg);
        let mut n = 1;
        let mut i = 0;
        while i < r {
            n *= s[i];
            i += 1;
        }
        n
    }
    /// Elements of one camera's slice (the whole tensor when not per camera).
    pub const fn per_camera_len(self, cfg: &ModelConfig) -> usize {
        if self.per_camera() {
            self.len(cfg) / cfg.cameras
        } else {
            self.len(cfg)
        }
    }
    const fn buffer(self) -> BufferId {
        match self {
            TensorName::CameraImage => BufferId::CameraImage,
            TensorName::CameraNeck => BufferId::CameraNeck,
            TensorName::CameraContext => BufferId::CameraContext,
            TensorName::CameraDepth => BufferId::CameraDepth,
            TensorName::RadarContext => BufferId::RadarContext,
            TensorName::RadarOccupancy => BufferId::RadarOccupancy,
            TensorName::RvtFrustum => BufferId::RvtFrustum,
            TensorName::PoolBev => BufferId::Bev,
            TensorName::PoolConfidence => BufferId::PoolConfidence,
            TensorName::MfaOut => BufferId::MfaOut,
            TensorName::TemporalBev => BufferId::TemporalBev,
            TensorName::HeadHeatmap => BufferId::HeadHeatmap,
            TensorName::HeadReg => BufferId::HeadReg,
            TensorName::HeadHeight => BufferId::HeadHeight,
            TensorName::HeadDim => BufferId::HeadDim,
            TensorName::HeadRot => BufferId::HeadRot,
            TensorName::HeadVel => BufferId::HeadVel,
        }
    }
    const fn input_name(self) -> InputName {
        match self {
            TensorName::CameraNeck => InputName::CameraNeck,
            t => InputName::Tensor(t),
        }
    }
}

/// Which stages to run, inclusive on both ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageRange {
    /// First stage run.
    pub from: Stage,
    /// Last stage run.
    pub to: Stage,
}

impl StageRange {
    /// The front half, camera through pool (what the front-half tests and benches run).
    pub const FRONT_HALF: StageRange = StageRange { from: Stage::Camera, to: Stage::Pool };
    /// Camera through MFA (single-frame fusion, no temporal stage or head).
    pub const TO_MFA: StageRange = StageRange { from: Stage::Camera, to: Stage::Mfa };
    /// Every stage after the image stream, camera through decode, from a caller-supplied
    /// `camera.neck` (what the firmware runs): one frame to detections.
    pub const ALL: StageRange = StageRange { from: Stage::Camera, to: Stage::Decode };
    /// Every stage, image through decode (with [`Engine::run_with_images`]).
    pub const FROM_IMAGE: StageRange = StageRange { from: Stage::Image, to: Stage::Decode };
    /// Head and decode from a supplied `temporal.bev`.
    pub const HEAD: StageRange = StageRange { from: Stage::Head, to: Stage::Decode };
    /// Camera through temporal fusion (one frame of a sequence).
    pub const WITH_TEMPORAL: StageRange = StageRange { from: Stage::Camera, to: Stage::Temporal };

    /// A range; [`Error::StageRange`] when `from` comes after `to`.
    pub fn new(from: Stage, to: Stage) -> Result<Self> {
        if from > to {
            Err(Error::StageRange)
        } else {
            Ok(StageRange { from, to })
        }
    }
    /// True when `s` runs.
    pub fn runs(&self, s: Stage) -> bool {
        self.from <= s && s <= self.to
    }
    /// True when a stage at or after `s` runs (so `s`'s outputs are needed).
    fn needs_after(&self, s: Stage) -> bool {
        self.to > s && self.from <= self.to
    }
}

/// The caller's inputs for one frame. Per-camera tensors cover all cameras, camera-major.
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameInputs<'i> {
    /// `radar.points` (P, 7), ego frame. `Some(&[])` is a frame without radar.
    pub radar_points: Option<&'i [RadarPoint]>,
    /// `camera.neck` (N, neck_channels, H, W), when starting at [`Stage::Camera`] (e.g. from an
    /// accelerator that ran the backbone). Images for [`Stage::Image`] go to
    /// [`Engine::run_with_images`] as an [`ImageInput`].
    pub camera_neck: Option<&'i [f32]>,
    /// `camera.context` (when starting after the camera stage).
    pub camera_context: Option<&'i [f32]>,
    /// `camera.depth`.
    pub camera_depth: Option<&'i [f32]>,
    /// `radar.context`.
    pub radar_context: Option<&'i [f32]>,
    /// `radar.occupancy`.
    pub radar_occupancy: Option<&'i [f32]>,
    /// `rvt.frustum`.
    pub rvt_frustum: Option<&'i [f32]>,
    /// `pool.bev` (when starting at MFA).
    pub pool_bev: Option<&'i [f32]>,
    /// `pool.confidence` (when starting at a sparse MFA).
    pub pool_confidence: Option<&'i [f32]>,
    /// `temporal.bev` (E, Y, X): input of the head.
    pub temporal_bev: Option<&'i [f32]>,
    /// `head.heatmap` (when starting at the decoder).
    pub head_heatmap: Option<&'i [f32]>,
    /// `head.reg` (when starting at the decoder).
    pub head_reg: Option<&'i [f32]>,
    /// `head.height` (when starting at the decoder).
    pub head_height: Option<&'i [f32]>,
    /// `head.dim` (when starting at the decoder).
    pub head_dim: Option<&'i [f32]>,
    /// `head.rot` (when starting at the decoder).
    pub head_rot: Option<&'i [f32]>,
    /// `head.vel` (when starting at the decoder).
    pub head_vel: Option<&'i [f32]>,
    /// Ego pose of this frame (ego → global). `None`: the frame starts a sequence with the
    /// identity pose (single-frame use).
    pub ego_pose: Option<EgoPose>,
    /// Per-camera capture poses (ego → global at the instant each camera fired, camera order;
    /// `ego.pose_cam`), for cameras that do not fire together (nuScenes: up to ~40 ms apart).
    /// Used as the reference uses them (CRN-SPEC §2, §4): the radar points (in this frame's ego
    /// frame, [`FrameInputs::ego_pose`], which is then required) are projected into camera n
    /// through its own capture pose, and in exact temporal fusion camera n of a past frame is
    /// placed by `capture_now[n]⁻¹ · capture_past[n]`. The current frame's frustum stays in its
    /// cameras' own capture frames (`cam_to_ego`), as the reference's key frame. A frame without
    /// them has every camera at its ego pose (what happens without this field).
    pub camera_poses: Option<&'i [EgoPose]>,
    /// This frame starts a new sequence (past frames are forgotten).
    pub new_sequence: bool,
}

impl<'i> FrameInputs<'i> {
    /// These inputs with stage tensor `t` supplied (so a caller holding tensors by name, such
    /// as a dump, fills the inputs without matching on every field).
    pub fn with_tensor(mut self, t: TensorName, data: &'i [f32]) -> Self {
        let slot = match t {
            TensorName::CameraNeck => &mut self.camera_neck,
            TensorName::CameraContext => &mut self.camera_context,
            TensorName::CameraDepth => &mut self.camera_depth,
            TensorName::RadarContext => &mut self.radar_context,
            TensorName::RadarOccupancy => &mut self.radar_occupancy,
            TensorName::RvtFrustum => &mut self.rvt_frustum,
            TensorName::PoolBev => &mut self.pool_bev,
            TensorName::PoolConfidence => &mut self.pool_confidence,
            TensorName::TemporalBev => &mut self.temporal_bev,
            TensorName::HeadHeatmap => &mut self.head_heatmap,
            TensorName::HeadReg => &mut self.head_reg,
            TensorName::HeadHeight => &mut self.head_height,
            TensorName::HeadDim => &mut self.head_dim,
            TensorName::HeadRot => &mut self.head_rot,
            TensorName::HeadVel => &mut self.head_vel,
            TensorName::CameraImage | TensorName::MfaOut => return self,
        };
        *slot = Some(data);
        self
    }

    fn tensor(&self, t: TensorName) -> Option<&'i [f32]> {
        match t {
            TensorName::CameraImage => None,
            TensorName::CameraNeck => self.camera_neck,
            TensorName::CameraContext => self.camera_context,
            TensorName::CameraDepth => self.camera_depth,
            TensorName::RadarContext => self.radar_context,
            TensorName::RadarOccupancy => self.radar_occupancy,
            TensorName::RvtFrustum => self.rvt_frustum,
            TensorName::PoolBev => self.pool_bev,
            TensorName::PoolConfidence => self.pool_confidence,
            TensorName::MfaOut => None,
            TensorName::TemporalBev => self.temporal_bev,
            TensorName::HeadHeatmap => self.head_heatmap,
            TensorName::HeadReg => self.head_reg,
            TensorName::HeadHeight => self.head_height,
            TensorName::HeadDim => self.head_dim,
            TensorName::HeadRot => self.head_rot,
            TensorName::HeadVel => self.head_vel,
        }
    }
}

/// The image input of a run that starts at [`Stage::Image`] (all cameras, camera-major).
#[derive(Clone, Copy, Debug)]
pub enum ImageInput<'i> {
    /// Raw camera images, N × raw_h × raw_w × 3 u8, RGB interleaved (as PIL loads them):
    /// resized, cropped and normalised by the engine (`camera.image` is then observed).
    Raw(&'i [u8]),
    /// `camera.image` (N, 3, image_h, image_w) f32, already normalised network input
    /// (channels B, G, R, see [`crate::stages::image`]).
    Normalised(&'i [f32]),
}

/// A stage tensor as the engine stores it, handed to [`Observer::stage_output`]: real values,
/// or the int8 codes of an int8 buffer with their parameters (`mfa.out` of the int8 dense MFA,
/// `docs/int8-contract.md` §14), so an int8 plan needs no f32 copy of the tensor.
#[derive(Clone, Copy, Debug)]
pub enum TensorData<'a> {
    /// Real values.
    F32(&'a [f32]),
    /// int8 codes; value `i` is `(codes[i] − q.zero_point) as f32 · q.scale`, in f32 (the rule
    /// of [`crate::quant::dequantize_in_place`]).
    I8(&'a [i8], crate::quant::QParams),
    /// f16 values in two bytes (the f16 plan's temporal stack), widened exactly.
    F16(&'a [half::f16]),
}

impl<'a> From<&'a [f32]> for TensorData<'a> {
    fn from(data: &'a [f32]) -> Self {
        TensorData::F32(data)
    }
}

impl<'a> From<&'a mut [f32]> for TensorData<'a> {
    fn from(data: &'a mut [f32]) -> Self {
        TensorData::F32(data)
    }
}

impl<'a> TensorData<'a> {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            TensorData::F32(d) => d.len(),
            TensorData::I8(d, _) => d.len(),
            TensorData::F16(d) => d.len(),
        }
    }

    /// True when the tensor holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The real values, in order.
    pub fn iter(&self) -> impl Iterator<Item = f32> + 'a {
        // All but one of the three parts are empty.
        let unit = crate::quant::QParams { scale: 1.0, zero_point: 0 };
        let (real, codes, q, halves): (&'a [f32], &'a [i8], _, &'a [half::f16]) = match *self {
            TensorData::F32(d) => (d, &[], unit, &[]),
            TensorData::I8(c, q) => (&[], c, q, &[]),
            TensorData::F16(h) => (&[], &[], unit, h),
        };
        let dequantized = codes.iter().map(move |&c| (i32::from(c) - q.zero_point) as f32 * q.scale);
        real.iter().copied().chain(dequantized).chain(halves.iter().map(|h| h.to_f32()))
    }

    /// Writes the real values into `dst` (same length; [`Error::ShapeMismatch`] otherwise).
    pub fn copy_to(&self, dst: &mut [f32]) -> Result<()> {
        if dst.len() != self.len() {
            return Err(Error::ShapeMismatch { expected: self.len(), got: dst.len() });
        }
        for (d, v) in dst.iter_mut().zip(self.iter()) {
            *d = v;
        }
        Ok(())
    }
}

/// Receives every stage output as it is produced.
pub trait Observer {
    /// `camera` is `Some(n)` for per-camera tensors (`data` is camera n's slice) and `None`
    /// for the BEV tensors (`pool.bev`, `pool.confidence`, `mfa.out`). `data` is the tensor as
    /// stored: f32, or int8 codes with their parameters ([`TensorData`]).
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>);
    /// Called right before the engine computes `stage` for `camera` (`None`: the pool's final
    /// average, and MFA). With [`Observer::stage_end`] it brackets exactly the stage's own work, so
    /// firmware can read a cycle or instruction counter per stage.
    fn stage_begin(&mut self, _stage: Stage, _camera: Option<usize>) {}
    /// Called right after the engine computed `stage` for `camera`, before its outputs are
    /// handed to [`Observer::stage_output`].
    fn stage_end(&mut self, _stage: Stage, _camera: Option<usize>) {}
    /// The detections of the decode stage, in output order. Called after
    /// [`Stage::Decode`] ends, one or more times per frame with consecutive chunks of at most
    /// [`DETECTION_CHUNK`] detections (once with an empty slice when there are none): an
    /// observer that needs the whole list concatenates them, or reads
    /// [`Engine::detections`] after the run.
    fn detections(&mut self, _dets: &[Detection]) {}
    /// True when the observer wants the outputs of individual layers inside a stage
    /// ([`Observer::layer_output`]; default false, so the engine does not name them).
    fn wants_layers(&self) -> bool {
        false
    }
    /// The output of one layer inside a stage (f32 path; today the head's layers and residual
    /// sums, named by `stages::head::layer_name` / `add_name`): what int8 calibration needs
    /// beyond the stage tensors. Only called when [`Observer::wants_layers`] is true.
    fn layer_output(&mut self, _name: &str, _data: &[f32]) {}
    /// The int8 output of one layer inside a stage (int8 path; names as
    /// [`Observer::layer_output`]) with its parameters, `real = scale · (q − zero_point)`
    /// (host diagnostics). Only called when [`Observer::wants_layers`] is true.
    fn layer_output_i8(&mut self, _name: &str, _data: &[i8], _q: crate::quant::QParams) {}
}

/// Largest chunk handed to [`Observer::detections`] (the chunk lives on the stack).
pub const DETECTION_CHUNK: usize = 32;

/// An observer that ignores everything.
pub struct NoObserver;

impl Observer for NoObserver {
    fn stage_output(&mut self, _: TensorName, _: Option<usize>, _: TensorData<'_>) {}
}

/// CRC32 (IEEE, as [`crate::weights::blob::crc32`]) of every stage tensor, over its
/// little-endian f32 bytes in full-tensor order (camera 0's slice first), and of the
/// detections over [`Detection::crc_bytes`] of each in output order (41 bytes each: label
/// byte, then score, center_m, size_m, yaw_rad, velocity_mps as little-endian f32). Firmware
/// prints these and the host computes the same, so "same bytes on every target" is one
/// comparison.
pub struct CrcObserver {
    digests: [Option<crc::Digest<'static, u32>>; TENSORS.len()],
    detections: Option<crc::Digest<'static, u32>>,
}

const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

impl Default for CrcObserver {
    fn default() -> Self {
        CrcObserver { digests: [const { None }; TENSORS.len()], detections: None }
    }
}

impl CrcObserver {
    /// A fresh observer (no tensor seen).
    pub fn new() -> Self {
        Self::default()
    }
    /// The CRC32 of tensor `t`, if it was produced.
    pub fn crc(&self, t: TensorName) -> Option<u32> {
        let i = TENSORS.iter().position(|&x| x == t)?;
        self.digests.get(i)?.as_ref().map(|d| d.clone().finalize())
    }
    /// The CRC32 of the detections, if the decode stage ran.
    pub fn detections_crc(&self) -> Option<u32> {
        self.detections.as_ref().map(|d| d.clone().finalize())
    }
    /// `(tensor, crc)` for every tensor produced, in production order.
    pub fn all(&self) -> impl Iterator<Item = (TensorName, u32)> + '_ {
        TENSORS.iter().filter_map(move |&t| self.crc(t).map(|c| (t, c)))
    }
}

impl Observer for CrcObserver {
    fn stage_output(&mut self, name: TensorName, _camera: Option<usize>, data: TensorData<'_>) {
        let Some(i) = TENSORS.iter().position(|&x| x == name) else { return };
        if let Some(slot) = self.digests.get_mut(i) {
            let d = slot.get_or_insert_with(|| CRC32.digest());
            for v in data.iter() {
                d.update(&v.to_le_bytes());
            }
        }
    }
    fn detections(&mut self, dets: &[Detection]) {
        let d = self.detections.get_or_insert_with(|| CRC32.digest());
        for det in dets {
            d.update(&det.crc_bytes());
        }
    }
}

/// What happened to the inputs of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameDiagnostics {
    /// Radar counters summed over cameras (frame-level counters counted once).
    pub radar: RadarDiag,
    /// Radar counters per camera (first `cfg.cameras` entries used).
    pub radar_per_camera: [RadarDiag; MAX_CAMERAS],
    /// Stages that ran, as a bit set over `Stage as u16`.
    pub stages_run: u16,
    /// MFA counters (zero when MFA did not run).
    pub mfa: MfaDiag,
    /// Decoder counters (zero when the decoder did not run).
    pub decode: DecodeDiag,
    /// Which sequence frames were stacked (zero when the temporal stage did not run).
    pub temporal: TemporalDiag,
}

/// Sequence state of the temporal stage (poses of the ring frames).
#[derive(Clone, Copy, Debug)]
struct Sequence {
    /// Index of the next frame in the current sequence.
    next: usize,
    /// The next frame starts a sequence.
    reset: bool,
    /// Pose (ego → global) and its inverse of sequence frame j at `j % exact_slots`.
    poses: [(EgoPose, EgoPose); MAX_TEMPORAL_SLOTS],
    /// Per-camera capture poses of sequence frame j at `j % exact_slots` (the frame pose for
    /// every camera when the frame came without [`FrameInputs::camera_poses`]).
    camera_poses: [[EgoPose; MAX_CAMERAS]; MAX_TEMPORAL_SLOTS],
    /// The last run stacked MFA outputs (`mfa.out` then lives in stack entry 0).
    stacked: bool,
}

impl Sequence {
    const fn new() -> Self {
        Sequence {
            next: 0,
            reset: true,
            poses: [(IDENTITY_POSE, IDENTITY_POSE); MAX_TEMPORAL_SLOTS],
            camera_poses: [[IDENTITY_POSE; MAX_CAMERAS]; MAX_TEMPORAL_SLOTS],
            stacked: false,
        }
    }
}

/// The inference engine for one configuration: weights borrowed in place, one arena.
pub struct Engine<'w, 'a> {
    cfg: ModelConfig,
    weights: ModelWeights<'w>,
    arena: Arena<'a>,
    projections: heapless::Vec<CameraProjection, MAX_CAMERAS>,
    calib: heapless::Vec<CameraCalib, MAX_CAMERAS>,
    lut: Option<LutStats>,
    /// How the lookup tables round the frustum points.
    geometry_rule: GeometryRule,
    /// Detections of the last run that decoded (None: no decode since the last run began).
    detections: Option<usize>,
    seq: Sequence,
}

impl<'w, 'a> Engine<'w, 'a> {
    /// An engine over a weight blob (parsed and validated in place) and an arena of at least
    /// `plan(cfg).arena_bytes` bytes aligned to 64.
    pub fn new(cfg: &ModelConfig, blob: &'w [u8], arena: &'a mut [u8]) -> Result<Self> {
        let blob = Blob::parse(blob, cfg)?;
        let weights = ModelWeights::from_blob(cfg, &blob)?;
        Self::with_weights(cfg, weights, arena)
    }

    /// An engine over already resolved weights.
    pub fn with_weights(cfg: &ModelConfig, weights: ModelWeights<'w>, arena: &'a mut [u8]) -> Result<Self> {
        cfg.check()?;
        // An int8 model's head buffers hold int8 values ([`crate::plan::buffers_for`]).
        let precision = if weights.has_int8() { Precision::Int8 } else { weights.precision() };
        let arena = Arena::new(arena, plan_for(cfg, precision))?;
        Ok(Engine {
            cfg: *cfg,
            weights,
            arena,
            projections: heapless::Vec::new(),
            calib: heapless::Vec::new(),
            lut: None,
            geometry_rule: GeometryRule::Exact,
            detections: None,
            seq: Sequence::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Validates the calibration and builds the lookup tables (once per calibration). Also
    /// starts a new sequence (cached past frames used the old calibration).
    pub fn set_calibration(&mut self, calib: &[CameraCalib]) -> Result<LutStats> {
        self.lut = None;
        self.projections.clear();
        self.calib.clear();
        self.seq.reset = true;
        if calib.len() != self.cfg.cameras {
            return Err(Error::ShapeMismatch { expected: self.cfg.cameras, got: calib.len() });
        }
        let mut projections = heapless::Vec::new();
        for (n, c) in calib.iter().enumerate() {
            let p = CameraProjection::new(c, n)?;
            projections.push(p).map_err(|_| Error::ShapeMismatch { expected: MAX_CAMERAS, got: n })?;
        }
        let stats = geometry::build_luts_with(&self.cfg, calib, self.geometry_rule, &mut self.arena)?;
        self.projections = projections;
        for c in calib {
            self.calib
                .push(*c)
                .map_err(|_| Error::ShapeMismatch { expected: MAX_CAMERAS, got: calib.len() })?;
        }
        self.lut = Some(stats);
        Ok(stats)
    }

    /// Selects the [`GeometryRule`] of the lookup tables (default [`GeometryRule::Exact`]);
    /// [`GeometryRule::ReferenceFp16`] runs a network trained with the reference code on the
    /// tables it saw. Rebuilds the tables of a calibration already set (and so starts a new
    /// sequence); errors as [`Engine::set_calibration`].
    pub fn set_geometry_rule(&mut self, rule: GeometryRule) -> Result<()> {
        self.geometry_rule = rule;
        if self.lut.is_some() {
            let calib = self.calib.clone();
            self.set_calibration(&calib)?;
        }
        Ok(())
    }

    /// The [`GeometryRule`] in use.
    pub fn geometry_rule(&self) -> GeometryRule {
        self.geometry_rule
    }

    /// The next frame starts a new sequence: its past frames are all the frame itself.
    pub fn reset_sequence(&mut self) {
        self.seq.reset = true;
    }

    /// Index of the next frame in the current sequence (0 after a reset).
    pub fn sequence_frame(&self) -> usize {
        if self.seq.reset {
            0
        } else {
            self.seq.next
        }
    }

    /// Lookup-table statistics of the current calibration.
    pub fn lut_stats(&self) -> Option<LutStats> {
        self.lut
    }

    /// Runs the stages of `range` for one frame. A range starting at [`Stage::Image`] needs
    /// images: use [`Engine::run_with_images`].
    pub fn run(
        &mut self,
        inputs: &FrameInputs<'_>,
        range: StageRange,
        obs: &mut dyn Observer,
    ) -> Result<FrameDiagnostics> {
        self.run_with_images(inputs, None, range, obs)
    }

    /// Runs the stages of `range` for one frame; `images` feeds [`Stage::Image`] (raw images or
    /// `camera.image`; ignored when the image stage does not run).
    pub fn run_with_images(
        &mut self,
        inputs: &FrameInputs<'_>,
        images: Option<ImageInput<'_>>,
        range: StageRange,
        obs: &mut dyn Observer,
    ) -> Result<FrameDiagnostics> {
        let cfg = self.cfg;
        let mut diag = FrameDiagnostics::default();
        self.detections = None;
        if range.from > range.to {
            return Err(Error::StageRange);
        }
        let temporal_on = range.runs(Stage::Temporal);
        let exact = matches!(cfg.temporal.mode, TemporalMode::Exact);
        if temporal_on && (!range.runs(Stage::Mfa) || (exact && !range.runs(Stage::Pool))) {
            return Err(Error::StageRange);
        }
        // The frame's place in the sequence (validated before anything runs).
        let pose = inputs.ego_pose.unwrap_or(IDENTITY_POSE);
        let pose_inv = if temporal_on { temporal::check_pose(&pose)? } else { IDENTITY_POSE };
        let starts = inputs.ego_pose.is_none() || inputs.new_sequence || self.seq.reset;
        // Per-camera capture poses (validated, with their inverses), else the frame pose.
        let mut capture = [(pose, IDENTITY_POSE); MAX_CAMERAS];
        if let Some(cams) = inputs.camera_poses {
            if inputs.ego_pose.is_none() {
                return Err(Error::MissingInput(InputName::EgoPose));
            }
            temporal::check_pose(&pose)?;
            if cams.len() != cfg.cameras {
                return Err(Error::ShapeMismatch { expected: cfg.cameras, got: cams.len() });
            }
            for (slot, p) in capture.iter_mut().zip(cams) {
                *slot = (*p, temporal::check_pose(p)?);
            }
        } else if temporal_on {
            for slot in capture.iter_mut() {
                slot.1 = pose_inv;
            }
        }
        let frame = if starts { 0 } else { self.seq.next };
        let exact_slots = cfg.temporal.exact_slots();
        let needs_lut = range.runs(Stage::Radar) || range.runs(Stage::Rvt) || range.runs(Stage::Pool);
        if needs_lut && self.lut.is_none() {
            return Err(Error::LutMissing);
        }
        // Check every supplied tensor once, up front.
        if range.runs(Stage::Image) {
            match images {
                None => return Err(Error::MissingInput(InputName::Tensor(TensorName::CameraImage))),
                Some(ImageInput::Raw(raw)) => check(raw.len(), image::raw_image_len(&cfg) * cfg.cameras)?,
                Some(ImageInput::Normalised(x)) => check(x.len(), TensorName::CameraImage.len(&cfg))?,
            }
        }
        if range.runs(Stage::Radar) && inputs.radar_points.is_none() {
            return Err(Error::MissingInput(InputName::RadarPoints));
        }
        let sparse = cfg.mfa_sparse();
        let in_place_bev = sparse && self.weights.precision() == Precision::F32;
        for t in TENSORS {
            if !range.runs(t.producer()) && range.from > t.producer() && needed(t, range, sparse) {
                let data = inputs.tensor(t).ok_or(Error::MissingInput(t.input_name()))?;
                check(data.len(), t.len(&cfg))?;
            }
        }
        if range.runs(Stage::Head) && !range.runs(Stage::Temporal) {
            let bev = inputs.temporal_bev.ok_or(Error::MissingInput(TensorName::TemporalBev.input_name()))?;
            check(bev.len(), TensorName::TemporalBev.len(&cfg))?;
        }
        if range.runs(Stage::Pool) {
            pool::clear(&cfg, &mut self.arena)?;
            if sparse {
                pool::clear_confidence(&mut self.arena)?;
            }
        }
        for n in 0..cfg.cameras {
            // Image stream.
            if range.runs(Stage::Image) {
                obs.stage_begin(Stage::Image, Some(n));
                let preprocessed = self.image_input(images, n)?;
                image::run(&cfg, &self.weights, &mut self.arena, obs)?;
                obs.stage_end(Stage::Image, Some(n));
                if preprocessed {
                    let buf = self.arena.f32(BufferId::CameraImage)?;
                    obs.stage_output(TensorName::CameraImage, Some(n), buf.into());
                }
                let buf = self.arena.f32(BufferId::CameraNeck)?;
                obs.stage_output(TensorName::CameraNeck, Some(n), buf.into());
            } else {
                self.load(inputs, Stage::Image, n, range)?;
            }
            // Camera stream.
            if range.runs(Stage::Camera) {
                obs.stage_begin(Stage::Camera, Some(n));
                camera::run(&cfg, &self.weights, &mut self.arena, obs)?;
                obs.stage_end(Stage::Camera, Some(n));
                self.observe(obs, Stage::Camera, n)?;
            } else {
                self.load(inputs, Stage::Camera, n, range)?;
            }
            // Radar stream.
            if range.runs(Stage::Radar) {
                let points = inputs.radar_points.unwrap_or(&[]);
                let mut proj = *self.projections.get(n).ok_or(Error::LutMissing)?;
                if inputs.camera_poses.is_some() {
                    // ego → camera = (camera → ego)⁻¹ · capture⁻¹ · ego pose of the points.
                    let inv = capture.get(n).ok_or(Error::ShapeMismatch { expected: MAX_CAMERAS, got: n })?.1;
                    let frame_to_capture = geometry::mul4(&inv, &pose);
                    proj.ego_to_cam = geometry::mul4(&proj.ego_to_cam, &frame_to_capture);
                }
                let d = &mut diag.radar_per_camera[n];
                obs.stage_begin(Stage::Radar, Some(n));
                radar::run(&cfg, &self.weights, &proj, points, n == 0, &mut self.arena, d, obs)?;
                obs.stage_end(Stage::Radar, Some(n));
                self.observe(obs, Stage::Radar, n)?;
            } else {
                self.load(inputs, Stage::Radar, n, range)?;
            }
            // Radar-assisted view transformation.
            if range.runs(Stage::Rvt) {
                obs.stage_begin(Stage::Rvt, Some(n));
                rvt::run(&cfg, &self.weights, n, &mut self.arena, obs)?;
                obs.stage_end(Stage::Rvt, Some(n));
                self.observe(obs, Stage::Rvt, n)?;
            } else {
                self.load(inputs, Stage::Rvt, n, range)?;
            }
            // Exact temporal mode: cache the camera's pre-pooling features for later frames.
            if temporal_on && exact {
                temporal::store_features(
                    &cfg,
                    self.weights.pool_q(),
                    frame % exact_slots,
                    n,
                    &mut self.arena,
                )?;
            }
            if range.runs(Stage::Pool) {
                obs.stage_begin(Stage::Pool, Some(n));
                match self.weights.pool_q() {
                    Some(q) => pool::accumulate_i8(&cfg, n, q, &mut self.arena)?,
                    None => pool::accumulate(&cfg, n, &mut self.arena)?,
                }
                if sparse {
                    pool::accumulate_confidence(&cfg, n, &mut self.arena)?;
                }
                obs.stage_end(Stage::Pool, Some(n));
            }
        }
        if range.runs(Stage::Pool) {
            obs.stage_begin(Stage::Pool, None);
            match self.weights.pool_q() {
                // int8: the averages are written as exact grid values (not rounded to f16).
                Some(q) => pool::finish_i8(&cfg, q, &mut self.arena)?,
                None => {
                    pool::finish(&cfg, &mut self.arena)?;
                    self.weights.narrow(self.arena.f32(BufferId::Bev)?);
                }
            }
            if sparse {
                pool::finish_confidence(&cfg, &mut self.arena)?;
                self.weights.narrow(self.arena.f32(BufferId::PoolConfidence)?);
            }
            obs.stage_end(Stage::Pool, None);
            let bev = self.arena.f32(BufferId::Bev)?;
            obs.stage_output(TensorName::PoolBev, None, bev.into());
            if obs.wants_layers() {
                // The two halves' ranges, for the int8 pooling's output parameters (§9).
                let (img, rad) = bev.split_at(bev.len() / 2);
                obs.layer_output(pool::BEV_HALF_NAMES[0], img);
                obs.layer_output(pool::BEV_HALF_NAMES[1], rad);
            }
            if sparse {
                let conf = self.arena.f32(BufferId::PoolConfidence)?;
                obs.stage_output(TensorName::PoolConfidence, None, conf.into());
            }
        } else if range.runs(Stage::Mfa) {
            for t in [TensorName::PoolBev, TensorName::PoolConfidence] {
                // Sparse f32 MFA reads a supplied pool.bev in place (no copy of the map); an f16
                // model stores (rounds) it first.
                if needed(t, range, sparse) && !(in_place_bev && t == TensorName::PoolBev) {
                    let src = inputs.tensor(t).ok_or(Error::MissingInput(t.input_name()))?;
                    let dst = self.arena.f32(t.buffer())?;
                    check(src.len(), dst.len())?;
                    dst.copy_from_slice(src);
                    self.weights.narrow(dst);
                }
            }
        }
        if range.runs(Stage::Mfa) {
            let supplied = if in_place_bev && !range.runs(Stage::Pool) { inputs.pool_bev } else { None };
            obs.stage_begin(Stage::Mfa, None);
            mfa::run_with_bev(&cfg, &self.weights, &mut self.arena, supplied, &mut diag.mfa, obs)?;
            obs.stage_end(Stage::Mfa, None);
            self.seq.stacked = false;
            let out = self.mfa_out()?;
            obs.stage_output(TensorName::MfaOut, None, out);
        }
        if temporal_on {
            obs.stage_begin(Stage::Temporal, None);
            diag.temporal = self.temporal(frame, &pose, &capture, obs)?;
            obs.stage_end(Stage::Temporal, None);
            self.seq.poses[frame % exact_slots] = (pose, pose_inv);
            for (slot, c) in self.seq.camera_poses[frame % exact_slots].iter_mut().zip(&capture) {
                *slot = c.0;
            }
            self.seq.next = frame + 1;
            self.seq.reset = false;
            self.seq.stacked = true;
            let out = self.arena.f32(BufferId::TemporalBev)?;
            obs.stage_output(TensorName::TemporalBev, None, out.into());
        }
        if range.runs(Stage::Head) {
            if !range.runs(Stage::Temporal) {
                self.copy_in(inputs, TensorName::TemporalBev)?;
            }
            obs.stage_begin(Stage::Head, None);
            head::run(&cfg, &self.weights, &mut self.arena, obs)?;
            obs.stage_end(Stage::Head, None);
            for &t in Stage::Head.outputs() {
                let buf = self.arena.f32(t.buffer())?;
                obs.stage_output(t, None, buf.into());
            }
        } else if range.runs(Stage::Decode) {
            for &t in Stage::Head.outputs() {
                self.copy_in(inputs, t)?;
            }
        }
        if range.runs(Stage::Decode) {
            obs.stage_begin(Stage::Decode, None);
            let n = decode::run(&cfg, &mut self.arena, &mut diag.decode)?;
            obs.stage_end(Stage::Decode, None);
            self.detections = Some(n);
            let list = self.detections()?;
            let mut chunk: heapless::Vec<Detection, DETECTION_CHUNK> = heapless::Vec::new();
            let mut any = false;
            for d in list.iter() {
                if chunk.push(d).is_err() {
                    obs.detections(&chunk);
                    any = true;
                    chunk.clear();
                    let _ = chunk.push(d);
                }
            }
            if !chunk.is_empty() || !any {
                obs.detections(&chunk);
            }
        }
        for s in STAGES {
            if range.runs(s) {
                diag.stages_run |= 1u16 << s as u16;
            }
        }
        for d in &diag.radar_per_camera[..cfg.cameras] {
            add_diag(&mut diag.radar, d);
        }
        Ok(diag)
    }

    /// `pool.bev` of the last run that included the pool stage (valid until the next run; not
    /// after a run that included the temporal stage, whose buffers reuse its bytes).
    pub fn bev(&mut self) -> Result<&[f32]> {
        let b = self.arena.f32(BufferId::Bev)?;
        Ok(b)
    }

    /// The model's weights (the blob's layers, their precision and quantization parameters).
    pub fn weights(&self) -> &ModelWeights<'w> {
        &self.weights
    }

    /// `mfa.out` of the last run that included MFA (the current frame's, also after an
    /// exact-mode temporal stage, which reruns MFA for past frames: then read from the stack's
    /// first entry). int8 codes with their parameters when the int8 MFA produced it, or when
    /// read from an int8 model's stack (the int8 MFA's codes, dense or sparse, are the stack's,
    /// `docs/int8-contract.md` §14); f16 values in two bytes when read from an f16 model's stack.
    pub fn mfa_out(&mut self) -> Result<TensorData<'_>> {
        let len = TensorName::MfaOut.len(&self.cfg);
        let (id, q) = if self.seq.stacked {
            (BufferId::TemporalStack, temporal::stack_q(&self.weights)?)
        } else if crate::stages::mfa_i8::is_int8(&self.weights) {
            (BufferId::MfaOut, Some(crate::stages::mfa_i8::output_q(&self.cfg, &self.weights)?))
        } else {
            (BufferId::MfaOut, None)
        };
        let short = |got| Error::ShapeMismatch { expected: len, got };
        if q.is_none() && self.arena.plan().get(id).spec.dtype == crate::plan::DType::U16 {
            // The f16 plan's stack: f16 values in two bytes.
            let [b] = self.arena.views([id])?;
            let halves: &[half::f16] = crate::arena::cast(b)?;
            return Ok(TensorData::F16(halves.get(..len).ok_or(short(halves.len()))?));
        }
        Ok(match q {
            Some(q) => {
                let [b] = self.arena.views([id])?;
                let codes: &[i8] = crate::arena::cast(b)?;
                TensorData::I8(codes.get(..len).ok_or(short(codes.len()))?, q)
            }
            None => {
                let b = self.arena.f32(id)?;
                let n = b.len();
                TensorData::F32(b.get(..len).ok_or(short(n))?)
            }
        })
    }

    /// Puts camera `cam`'s `camera.image` into its buffer: pre-processes the raw image (true)
    /// or copies the caller's normalised image (false).
    fn image_input(&mut self, images: Option<ImageInput<'_>>, cam: usize) -> Result<bool> {
        let missing = Error::MissingInput(InputName::Tensor(TensorName::CameraImage));
        match images.ok_or(missing)? {
            ImageInput::Raw(raw) => {
                let len = image::raw_image_len(&self.cfg);
                let src = raw
                    .get(cam * len..(cam + 1) * len)
                    .ok_or(Error::ShapeMismatch { expected: len * self.cfg.cameras, got: raw.len() })?;
                image::preprocess(&self.cfg, src, &mut self.arena)?;
                self.weights.narrow(self.arena.f32(BufferId::CameraImage)?);
                Ok(true)
            }
            ImageInput::Normalised(x) => {
                let len = image::image_len(&self.cfg);
                let src = x
                    .get(cam * len..(cam + 1) * len)
                    .ok_or(Error::ShapeMismatch { expected: len * self.cfg.cameras, got: x.len() })?;
                let dst = self.arena.f32(BufferId::CameraImage)?;
                check(dst.len(), len)?;
                dst.copy_from_slice(src);
                self.weights.narrow(dst);
                Ok(false)
            }
        }
    }

    /// The detections of the last run that included [`Stage::Decode`] (empty when the last run
    /// did not decode; valid until the next run). Stored as records in the plan buffer
    /// `decode.detections` (capacity tasks · post_max); see [`crate::stages::decode`].
    pub fn detections(&mut self) -> Result<DetectionList<'_>> {
        let Some(n) = self.detections else { return Ok(DetectionList::empty()) };
        let records = self.arena.f32(BufferId::DecodeDetections)?;
        Ok(DetectionList::new(records, n))
    }

    /// Copies a whole (not per-camera) tensor from the inputs into its buffer.
    fn copy_in(&mut self, inputs: &FrameInputs<'_>, t: TensorName) -> Result<()> {
        let src = inputs.tensor(t).ok_or(Error::MissingInput(t.input_name()))?;
        let dst = self.arena.f32(t.buffer())?;
        check(src.len(), dst.len())?;
        dst.copy_from_slice(src);
        self.weights.narrow(dst);
        Ok(())
    }

    /// `temporal.bev` of the last run that included the temporal stage.
    pub fn temporal_bev(&mut self) -> Result<&[f32]> {
        let b = self.arena.f32(BufferId::TemporalBev)?;
        Ok(b)
    }

    /// The temporal stage of sequence frame `frame` (current `mfa.out` in the arena).
    fn temporal(
        &mut self,
        frame: usize,
        pose: &EgoPose,
        capture: &[(EgoPose, EgoPose); MAX_CAMERAS],
        obs: &mut dyn Observer,
    ) -> Result<TemporalDiag> {
        let cfg = self.cfg;
        let t = cfg.temporal;
        let frames = t.frames.min(MAX_TEMPORAL_FRAMES);
        let mut diag = TemporalDiag { sequence_frame: frame as u32, ..TemporalDiag::default() };
        diag.stacked[0] = frame as u32;
        let mut indices = [frame; MAX_TEMPORAL_FRAMES];
        temporal::stack_mfa(&cfg, &self.weights, 0, &mut self.arena)?;
        for k in 1..frames {
            let j = temporal::past_index(&cfg, frame, k);
            indices[k] = j;
            diag.stacked[k] = j as u32;
            if let Some(prev) = (0..k).find(|&q| indices[q] == j) {
                temporal::copy_stack(&cfg, prev, k, &mut self.arena)?;
                continue;
            }
            let past_inv = self.seq.poses[j % t.exact_slots()].1;
            match t.mode {
                TemporalMode::Exact => {
                    // Camera n of the past frame into camera n's current capture frame.
                    let past_cams = &self.seq.camera_poses[j % t.exact_slots()];
                    let mut rel = [IDENTITY_POSE; MAX_CAMERAS];
                    for ((r, now), past) in rel.iter_mut().zip(capture).zip(past_cams) {
                        *r = temporal::past_to_now(&now.1, past);
                    }
                    let rel = rel
                        .get(..cfg.cameras)
                        .ok_or(Error::ShapeMismatch { expected: MAX_CAMERAS, got: cfg.cameras })?;
                    let rule = self.geometry_rule;
                    temporal::build_past_lut(&cfg, &self.calib, rel, rule, &mut self.arena)?;
                    let pool_q = self.weights.pool_q();
                    temporal::pool_past(&cfg, pool_q, j % t.exact_slots(), &mut self.arena)?;
                    if pool_q.is_none() {
                        self.weights.narrow(self.arena.f32(BufferId::Bev)?);
                    }
                    if cfg.mfa_sparse() {
                        self.weights.narrow(self.arena.f32(BufferId::PoolConfidence)?);
                    }
                    let mut d = MfaDiag::default();
                    mfa::run(&cfg, &self.weights, &mut self.arena, &mut d)?;
                    temporal::stack_mfa(&cfg, &self.weights, k, &mut self.arena)?;
                }
                TemporalMode::Streaming => {
                    let now_to_past = temporal::past_to_now(&past_inv, pose);
                    let slot = j % t.streaming_slots().max(1);
                    temporal::warp(&cfg, &self.weights, slot, &now_to_past, k, &mut self.arena)?;
                }
            }
            diag.recomputed += 1;
        }
        // Streaming: cache this frame's output while `mfa.out` is alive (its plan lifetime ends
        // at the stacking step; after the reduce_conv its bytes may belong to other buffers).
        // The slot it takes held the oldest past frame, already warped above.
        if t.mode == TemporalMode::Streaming && t.streaming_slots() > 0 {
            temporal::store_mfa(&cfg, &self.weights, frame % t.streaming_slots(), &mut self.arena)?;
        }
        temporal::reduce(&cfg, &self.weights, &mut self.arena, obs)?;
        Ok(diag)
    }

    fn observe(&mut self, obs: &mut dyn Observer, stage: Stage, cam: usize) -> Result<()> {
        for &t in stage.outputs() {
            let buf = self.arena.f32(t.buffer())?;
            obs.stage_output(t, Some(cam), buf.into());
        }
        Ok(())
    }

    /// Copies camera `cam`'s slice of the outputs of a skipped `stage` from the inputs, for
    /// those outputs a later running stage reads.
    fn load(&mut self, inputs: &FrameInputs<'_>, stage: Stage, cam: usize, range: StageRange) -> Result<()> {
        if !range.needs_after(stage) || range.from <= stage {
            return Ok(());
        }
        let cfg = self.cfg;
        for &t in stage.outputs() {
            if !needed(t, range, cfg.mfa_sparse()) {
                continue;
            }
            let len = t.per_camera_len(&cfg);
            let src = inputs.tensor(t).ok_or(Error::MissingInput(t.input_name()))?;
            let src = src
                .get(cam * len..(cam + 1) * len)
                .ok_or(Error::ShapeMismatch { expected: t.len(&cfg), got: src.len() })?;
            let dst = self.arena.f32(t.buffer())?;
            check(dst.len(), len)?;
            dst.copy_from_slice(src);
            self.weights.narrow(dst);
        }
        Ok(())
    }
}

/// True when a stage in `range` reads tensor `t` (`sparse`: MFA on the top-k cells, whose
/// confidence pooling reads `camera.depth` and `radar.occupancy`).
fn needed(t: TensorName, range: StageRange, sparse: bool) -> bool {
    match t {
        TensorName::CameraImage => false,
        TensorName::CameraNeck => range.runs(Stage::Camera),
        TensorName::CameraContext => range.runs(Stage::Rvt),
        TensorName::CameraDepth | TensorName::RadarOccupancy => {
            range.runs(Stage::Rvt) || (sparse && range.runs(Stage::Pool))
        }
        TensorName::RadarContext | TensorName::RvtFrustum => range.runs(Stage::Pool),
        TensorName::PoolBev => range.runs(Stage::Mfa),
        TensorName::PoolConfidence => sparse && range.runs(Stage::Mfa),
        TensorName::MfaOut => false,
        TensorName::TemporalBev => range.runs(Stage::Head),
        TensorName::HeadHeatmap
        | TensorName::HeadReg
        | TensorName::HeadHeight
        | TensorName::HeadDim
        | TensorName::HeadRot
        | TensorName::HeadVel => range.runs(Stage::Decode),
    }
}

/// Sums per-camera radar counters (frame-level counters are only set for camera 0).
fn add_diag(total: &mut RadarDiag, d: &RadarDiag) {
    total.nonfinite += d.nonfinite;
    total.sweep += d.sweep;
    total.behind += d.behind;
    total.beyond += d.beyond;
    total.outside_image += d.outside_image;
    total.truncated += d.truncated;
    total.voxel_range += d.voxel_range;
    total.pillar_full += d.pillar_full;
    total.pillar_overflow += d.pillar_overflow;
    total.dummy += d.dummy;
    total.kept += d.kept;
    total.pillars += d.pillars;
}

fn check(got: usize, expected: usize) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(Error::ShapeMismatch { expected, got })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quant::{dequantize_in_place, QParams};

    #[test]
    fn int8_tensor_data_reads_as_dequantize_in_place_writes() {
        let q = QParams { scale: 0.037, zero_point: -5 };
        let codes: [i8; 6] = [-128, -5, 0, 1, 127, -6];
        // dequantize_in_place: the codes in the first bytes, f32 little-endian after.
        let mut buf = [0u8; 24];
        for (b, &c) in buf.iter_mut().zip(&codes) {
            *b = c as u8;
        }
        dequantize_in_place(&mut buf, codes.len(), q).unwrap();
        let want: [f32; 6] =
            core::array::from_fn(|i| f32::from_le_bytes(buf[4 * i..4 * i + 4].try_into().unwrap()));
        let data = TensorData::I8(&codes, q);
        assert_eq!(data.len(), 6);
        let mut got = [f32::NAN; 6];
        data.copy_to(&mut got).unwrap();
        assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits));
        // Hand-worked: (−128 + 5)·0.037, and the zero point is exactly 0.
        assert_eq!(got[0], -123.0 * 0.037f32);
        assert_eq!(got[1].to_bits(), 0.0f32.to_bits());
        assert!(data.copy_to(&mut got[..5]).is_err());
    }

    #[test]
    fn f32_tensor_data_passes_values_through() {
        let x = [1.5f32, -0.0, f32::INFINITY];
        let data = TensorData::from(&x[..]);
        let mut y = [0.0f32; 3];
        data.copy_to(&mut y).unwrap();
        assert_eq!(x.map(f32::to_bits), y.map(f32::to_bits));
        assert!(TensorData::F32(&[]).is_empty());
    }
}
