//! The memory plan: every buffer of the pipeline placed in one arena by lifetime.
//!
//! The engine runs a frame camera by camera ([`Step::ImgResize`] … [`Step::Pool`] repeat for
//! each camera, accumulating into the BEV sum) and then finishes the average
//! ([`Step::PoolFinish`]). A buffer is alive from its first to its last step, inclusive;
//! buffers whose lifetimes do not overlap may share bytes. Lookup tables are alive for the whole
//! run (they persist across frames); the BEV accumulator is alive across the camera loop.
//!
//! Placement is greedy by size (largest first, each at the lowest offset that does not collide
//! with an already placed buffer alive at the same time), all in `const fn`, so firmware writes
//! `static ARENA: [u8; plan(&CFG).arena_bytes]`. The lower bound is the largest total of
//! buffers alive at one step; `arena_bytes / lower_bound` is published by `crn plan` and a test
//! keeps it at or below 1.10 for every shipped configuration.
//!
//! After the camera loop, MFA ([`Step::MfaSelect`] … [`Step::MfaAttend`]) runs once; its value
//! maps ([`Step::MfaValue`]) and its query pass ([`Step::MfaAttend`]) repeat per layer (dense).
//! Dense and sparse plans of the same model differ: the dense plan has the two value maps
//! (cells × E each), the sparse plan the confidence maps and the top-k list instead; a buffer
//! a mode does not use has zero bytes.
//!
//! Inputs owned by the caller (raw images, radar points, weights) are not in the arena; a
//! `camera.image` or `camera.neck` supplied by the caller is copied into its buffer.

use crate::config::ModelConfig;
use crate::stages::image;
use crate::weights::blob::Precision;

/// Alignment of the arena start and of every buffer in it, bytes.
pub const ALIGN: usize = 64;

/// Element type of a buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 32-bit signed integer.
    I32,
    /// 32-bit unsigned integer (also packed bit masks).
    U32,
    /// 16-bit unsigned integer.
    U16,
    /// 8-bit unsigned integer.
    U8,
    /// 8-bit signed integer (int8 activations).
    I8,
}

impl DType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::U16 => 2,
            DType::U8 | DType::I8 => 1,
        }
    }
    /// Name as printed by `crn plan`.
    pub const fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::I32 => "i32",
            DType::U32 => "u32",
            DType::U16 => "u16",
            DType::U8 => "u8",
            DType::I8 => "i8",
        }
    }
}

/// Steps of one frame, in execution order. Steps `ImgResize..=Pool` run once per camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
#[repr(u8)]
pub enum Step {
    /// Lookup tables built from the calibration (once, persists across frames).
    Lut = 0,
    /// Image stream: Pillow bicubic resize of the raw image (coefficients, horizontal pass,
    /// vertical pass of the kept rows).
    ImgResize,
    /// Channel swap and normalisation → `camera.image`.
    ImgNormalize,
    /// Backbone conv1 + BN + ReLU.
    ImgStem,
    /// Backbone max pool 3×3 s2.
    ImgMaxPool,
    /// Backbone layer1..4, each followed by its neck branch → `camera.neck`.
    ImgLayers,
    /// DepthNet reduce_conv.
    CamReduce,
    /// DepthNet context branch → `camera.context`.
    CamContext,
    /// DepthNet depth branch and softmax → `camera.depth`.
    CamDepth,
    /// Radar points projected into the camera → perspective-view points.
    RadarProject,
    /// Pillar voxelization.
    RadarVoxelize,
    /// PillarFeatureNet.
    RadarPfn,
    /// Scatter onto the radar canvas.
    RadarScatter,
    /// SECOND stage 0.
    Second0,
    /// Radar FPN branch 0.
    Fpn0,
    /// SECOND stage 1.
    Second1,
    /// Radar FPN branch 1.
    Fpn1,
    /// SECOND stage 2.
    Second2,
    /// Radar FPN branch 2.
    Fpn2,
    /// pred_context → `radar.context`.
    RadarContextHead,
    /// pred_occupancy → `radar.occupancy`.
    RadarOccupancyHead,
    /// RVT depth and radar paths → ViewAggregation input.
    RvtBuild,
    /// ViewAggregation → `rvt.frustum`.
    ViewAgg,
    /// Accumulate the camera's frustum columns into the BEV sum.
    Pool,
    /// Divide the BEV sums by the cell counts → `pool.bev` (sparse: and `pool.confidence`).
    PoolFinish,
    /// Sparse MFA: top-k cells of `pool.confidence` → `mfa.topk`.
    MfaSelect,
    /// MFA input LayerNorms → `mfa.z`; dense: input projection of every cell → `mfa.out`.
    MfaNorm,
    /// Dense MFA: value maps of one layer (repeats per layer).
    MfaValue,
    /// MFA queries: one layer for every cell (dense, repeats per layer) or every layer for the
    /// selected cells (sparse), in tiles of [`MFA_TILE`] queries → `mfa.out`.
    MfaAttend,
    /// Temporal, exact mode: pooling table of a past frame in the current ego frame (repeats
    /// per past frame, then `TemporalPool` and the MFA steps again).
    TemporalLut,
    /// Temporal, exact mode: re-pool a cached past frame → `pool.bev` (sparse: and
    /// `pool.confidence`).
    TemporalPool,
    /// Temporal: an MFA output (exact) or a warped cached one (streaming) → the stack.
    TemporalStack,
    /// Temporal: reduce_conv on the stack → `temporal.bev`.
    TemporalReduce,
    /// Head trunk stem: `temporal.bev` → `head.layer1` (Conv7×7 s2).
    HeadStem,
    /// Trunk layer1 (two BasicBlocks, in place in `head.layer1`).
    HeadLayer1,
    /// Trunk layer2 → `head.layer2`.
    HeadLayer2,
    /// Trunk layer3 → `head.layer3`.
    HeadLayer3,
    /// SECONDFPN neck: `temporal.bev` and the three trunk levels → `head.neck`.
    HeadNeck,
    /// CenterHead shared_conv → `head.shared`.
    HeadShared,
    /// Task heads → `head.heatmap`, `head.reg`, `head.height`, `head.dim`, `head.rot`,
    /// `head.vel` (repeats per task and output through `head.task_mid`).
    HeadTasks,
    /// Decode of one task: per-class top-K, cross-class top-K, box decoding and filtering →
    /// `decode.candidates` (repeats per task with [`Step::DecodeNms`]).
    DecodeTopK,
    /// Circle NMS of one task → `decode.detections`.
    DecodeNms,
}

/// Number of steps.
pub const STEP_COUNT: usize = Step::DecodeNms as usize + 1;

/// The last step of a frame: buffers that persist across frames (lookup tables) live to here.
pub const LAST_STEP: Step = Step::DecodeNms;

/// Queries processed together by the MFA tile kernels (the width of every `mfa.tile_*` buffer).
pub const MFA_TILE: usize = 64;

/// Sparse MFA: consecutive cells (by index) whose input LayerNorm is evaluated together, on
/// first touch (16 f32 = one 64-byte line of each `pool.bev` channel plane).
pub const MFA_Z_BLOCK: usize = 16;

/// Blocks of [`MFA_Z_BLOCK`] cells covering the BEV.
pub const fn mfa_z_blocks(cfg: &ModelConfig) -> usize {
    cfg.bev_cells().div_ceil(MFA_Z_BLOCK)
}

/// Sparse MFA: block slots of the lazily filled `mfa.z` cache: [`MFA_Z_SLOTS_PER_QUERY`] per
/// selected query, at least [`MFA_Z_MIN_SLOTS`], at most every block of the map.
pub const fn mfa_z_slots(cfg: &ModelConfig) -> usize {
    let blocks = mfa_z_blocks(cfg);
    let mut cap = cfg.mfa_queries().saturating_mul(MFA_Z_SLOTS_PER_QUERY);
    if cap < MFA_Z_MIN_SLOTS {
        cap = MFA_Z_MIN_SLOTS;
    }
    if cap < blocks {
        cap
    } else {
        blocks
    }
}

/// Sparse MFA: `mfa.z` cache slots per selected query (see [`mfa_z_slots`]). A real frame at
/// 204.8 m with 4096 queries touches ≈ 4,900 blocks (one cache flush).
pub const MFA_Z_SLOTS_PER_QUERY: usize = 1;

/// Sparse MFA: the smallest `mfa.z` cache (blocks), enough for the samples of one query
/// (L·heads·M·K ≤ 4·[`MFA_TILE`] corners' blocks at the shipped sizes) and ≥ 4 (one sample).
pub const MFA_Z_MIN_SLOTS: usize = 4 * MFA_TILE;

/// Every buffer of the plan. The discriminant is the index into [`Plan::buffers`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum BufferId {
    /// BEV cell index (y·X + x) of each frustum column (N·D·W), −1 when outside the grid.
    LutCell = 0,
    /// Validity mask V (frustum point z inside the voxel), bits packed in u32, per camera D·H·W.
    LutVMask,
    /// Column mask A[h, w] = max_d V, bits packed in u32, per camera H·W.
    LutAMask,
    /// Frustum columns landing in each BEV cell (all cameras).
    LutCount,
    /// 1 / max(count, 1) per BEV cell.
    LutRecip,
    /// BEV sum / average `pool.bev` (2C × Y × X).
    Bev,
    /// Pillow horizontal resize coefficients, `image_w × (2 + taps)` i32.
    ImgCoeffH,
    /// Pillow vertical resize coefficients of the kept rows, `image_h × (2 + taps)` i32.
    ImgCoeffV,
    /// Ring of horizontally resized source rows (vertical taps × image_w × 3), u8.
    ImgResizeTmp,
    /// Resized and cropped RGB image, image_h × image_w × 3, u8.
    ImgResized,
    /// `camera.image` of one camera (3 × image_h × image_w), B, G, R normalised; kept alive
    /// through the backbone so the observer sees it after the stage.
    CameraImage,
    /// int8 model: `camera.image` quantized with the stem's input parameters (3 × H × W i8;
    /// empty in the f32 and f16 plans).
    ImgInputQ,
    /// Backbone conv1 output (base × H/2 × W/2).
    ImgStem,
    /// Backbone block buffers (largest block tensor), four rotating buffers.
    ImgA,
    /// See [`BufferId::ImgA`].
    ImgB,
    /// See [`BufferId::ImgA`].
    ImgC,
    /// See [`BufferId::ImgA`].
    ImgD,
    /// `camera.neck` of one camera (neck_channels × H × W).
    CameraNeck,
    /// Perspective-view radar points of one camera (points × 5: u, d, 1, rcs_n, spd_n).
    RadarPv,
    /// Pillar point slots (pillars × points-per-pillar × 5).
    PillarPoints,
    /// Pillar canvas coordinates (row, col) as u32 pairs.
    PillarCoords,
    /// Points per pillar.
    PillarCounts,
    /// Canvas cell → pillar index + 1 (0 = empty).
    PillarMap,
    /// PillarFeatureNet output per pillar.
    PillarFeatures,
    /// PillarFeatureNet per-pillar scratch (slots × (2·pfn0 + pfn1)).
    PfnScratch,
    /// Scattered radar canvas (pfn1 × rows × cols).
    RadarCanvas,
    /// SECOND stage 0 output.
    Second0Out,
    /// SECOND stage 0 ping-pong partner.
    Second0Tmp,
    /// SECOND stage 1 output.
    Second1Out,
    /// SECOND stage 1 ping-pong partner.
    Second1Tmp,
    /// SECOND stage 2 output.
    Second2Out,
    /// SECOND stage 2 ping-pong partner.
    Second2Tmp,
    /// Concatenated radar FPN output (3·fpn × D × W).
    RadarFpn,
    /// Radar head trunk output (mid × D × W).
    RadarHeadMid,
    /// `radar.context` of one camera (C × D × W).
    RadarContext,
    /// `radar.occupancy` of one camera (D × W).
    RadarOccupancy,
    /// DepthNet activations (mid × H × W), three rotating buffers.
    CamA,
    /// See [`BufferId::CamA`].
    CamB,
    /// See [`BufferId::CamA`].
    CamC,
    /// `camera.context` of one camera (C × H × W).
    CameraContext,
    /// `camera.depth` of one camera (D × H × W).
    CameraDepth,
    /// ViewAggregation input / ping buffer (2C × W × D: rows = w, cols = d).
    RvtIn,
    /// ViewAggregation pong buffer (2C × W × D).
    RvtTmp,
    /// `rvt.frustum` of one camera (C × D × W).
    RvtFrustum,
    /// Sparse: per-cell sum of the image confidence p_img = max_h V·P (Y × X).
    PoolConfImg,
    /// Sparse: per-cell sum of the radar confidence O_R (Y × X).
    PoolConfRad,
    /// Sparse: `pool.confidence` c = max(P̄, Ō), 0 for empty cells (Y × X).
    PoolConfidence,
    /// Sparse: selected cells in ascending index (min(N_k, cells) u32).
    MfaTopK,
    /// LayerNorm-ed BEV, cell-major: `[Z_img (C) | Z_rad (C)]` per cell (cells × 2C). Sparse:
    /// a cache of [`mfa_z_slots`] blocks of [`MFA_Z_BLOCK`] cells, filled on first touch.
    MfaZ,
    /// Sparse: per block of [`MFA_Z_BLOCK`] cells, its slot in `mfa.z` (`u32::MAX`: not yet
    /// normalised this frame) ([`mfa_z_blocks`] u32).
    MfaZSlot,
    /// Sparse: feature-major staging of one block's LayerNorm (2C × [`MFA_Z_BLOCK`]), then its
    /// statistics (2 × [`MFA_Z_BLOCK`]).
    MfaZBlock,
    /// Dense: image value map of the current layer, cell-major (cells × E).
    MfaValueImg,
    /// Dense: radar value map of the current layer, cell-major (cells × E).
    MfaValueRad,
    /// `mfa.out`: query state x, then the output (E × Y × X); sparse: zero except the selected
    /// cells.
    MfaOut,
    /// Tile staging of LayerNorm / projection inputs, feature-major (2C × tile).
    MfaTileIn,
    /// Tile query state x (E × tile).
    MfaTileX,
    /// Tile x + pos (E × tile).
    MfaTileQp,
    /// Tile sampling offsets (heads·M·K·2 × tile).
    MfaTileOffsets,
    /// Tile attention logits (heads·M·K × tile).
    MfaTileLogits,
    /// Tile attention output, then FFN output (E × tile).
    MfaTileAttn,
    /// Tile FFN hidden layer (F × tile).
    MfaTileHidden,
    /// Tile LayerNorm statistics (2 × tile).
    MfaTileStats,
    /// Per-query scratch: head accumulator (E) and, sparse, the sampled sum S of one modality (C).
    MfaQueryScratch,
    /// Sparse: the current layer's value projections transposed, `[m][c][o]` (2 × C × E), and a
    /// head's partial sums (E/heads), so the per-head projection reads contiguous weights.
    MfaProjT,
    /// Exact temporal mode: per ring frame and camera `[rvt.frustum | radar.context]`
    /// (2C × D × W); `stride·(S−1) + 1` frames, persists across frames. i8 in an int8 model:
    /// the columns quantized with the pooling's input parameters (§9).
    TemporalRingFeatures,
    /// Exact temporal mode, sparse MFA: per ring frame and camera the column confidences
    /// `[p_img | O_R]` (2 × D × W).
    TemporalRingConf,
    /// Streaming temporal mode: `mfa.out` of the last `stride·(S−1)` frames (E × Y × X each).
    TemporalRingMfa,
    /// Exact mode: BEV cell of each past-frame frustum column in the current ego frame (N·D·W).
    TemporalLutCell,
    /// Exact mode: past-frame columns per BEV cell.
    TemporalLutCount,
    /// Exact mode: 1 / max(count, 1) of the past-frame table.
    TemporalLutRecip,
    /// The stacked MFA outputs `[t, t−1, …]` (S·E × Y × X), the reduce_conv input. i8 in an
    /// int8 model: quantized with the reduce_conv's input parameters as each entry is stacked.
    TemporalStack,
    /// `temporal.bev` (E × Y × X): the temporal reduce_conv output, input of the head.
    TemporalBev,
    /// int8 model: `temporal.bev` quantized with the head's input parameters (E × Y × X i8),
    /// read by the stem and neck branch 0 (`docs/int8-contract.md` §14). Sized in every plan
    /// (the plan is not specialised per precision yet).
    HeadInputQ,
    /// Stem output and trunk layer1 (B0 × Y/2 × X/2).
    HeadLayer1,
    /// Trunk layer2 (2·B0 × Y/4 × X/4).
    HeadLayer2,
    /// Trunk layer3 (4·B0 × Y/8 × X/8).
    HeadLayer3,
    /// Trunk BasicBlock scratch (conv1 output), sized for the largest level.
    HeadTmpA,
    /// Trunk BasicBlock scratch (conv2 output), sized for the largest level.
    HeadTmpB,
    /// Neck output, the four branches concatenated (4·neck × Y × X).
    HeadNeck,
    /// shared_conv output (shared × Y × X).
    HeadShared,
    /// Mid activation of one task-head branch (mid × Y × X).
    HeadTaskMid,
    /// `head.heatmap` (classes × Y × X), logits in global label order.
    HeadHeatmap,
    /// `head.reg` (tasks·2 × Y × X).
    HeadReg,
    /// `head.height` (tasks × Y × X).
    HeadHeight,
    /// `head.dim` (tasks·3 × Y × X).
    HeadDim,
    /// `head.rot` (tasks·2 × Y × X).
    HeadRot,
    /// `head.vel` (tasks·2 × Y × X).
    HeadVel,
    /// Per-class top-K lists of one task as (score bits, cell) pairs (max classes × K × 2).
    DecodeTopK,
    /// Candidate records of one task (K × 11 f32, `stages::decode::RECORD_LEN`).
    DecodeCandidates,
    /// Circle-NMS suppression flags of one task (K).
    DecodeSuppressed,
    /// Detection records of the frame (tasks · post_max × 11 f32); read after the run.
    DecodeDetections,
}

/// Number of buffers.
pub const BUFFER_COUNT: usize = BufferId::DecodeDetections as usize + 1;

/// One buffer: what it holds and when it is alive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufferSpec {
    /// Which buffer.
    pub id: BufferId,
    /// Name printed by `crn plan`.
    pub name: &'static str,
    /// Element type.
    pub dtype: DType,
    /// Shape (unused trailing dims are 1), rank in `rank`.
    pub shape: [usize; 4],
    /// Rank of `shape`.
    pub rank: usize,
    /// First step at which it is written.
    pub first: Step,
    /// Last step at which it is read.
    pub last: Step,
}

impl BufferSpec {
    /// Number of elements.
    pub const fn elements(&self) -> usize {
        self.shape[0] * self.shape[1] * self.shape[2] * self.shape[3]
    }
    /// Bytes of the data (before alignment padding).
    pub const fn bytes(&self) -> usize {
        self.elements() * self.dtype.size()
    }
    /// True when the two lifetimes share a step.
    pub const fn overlaps(&self, other: &BufferSpec) -> bool {
        (self.first as u8) <= (other.last as u8) && (other.first as u8) <= (self.last as u8)
    }
}

/// A placed buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Placement {
    /// What the buffer is.
    pub spec: BufferSpec,
    /// Offset in the arena, a multiple of [`ALIGN`].
    pub offset: usize,
    /// Bytes reserved (data rounded up to [`ALIGN`]).
    pub bytes: usize,
}

/// The arena layout of a configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    /// Every buffer, indexed by `BufferId as usize`.
    pub buffers: [Placement; BUFFER_COUNT],
    /// Arena size in bytes.
    pub arena_bytes: usize,
    /// Largest total of (aligned) buffers alive at one step.
    pub lower_bound: usize,
}

impl Plan {
    /// The placement of one buffer.
    pub const fn get(&self, id: BufferId) -> &Placement {
        &self.buffers[id as usize]
    }
    /// `arena_bytes / lower_bound` in thousandths (1000 = optimal).
    pub const fn ratio_milli(&self) -> usize {
        if self.lower_bound == 0 {
            1000
        } else {
            (self.arena_bytes * 1000).div_ceil(self.lower_bound)
        }
    }
}

const fn align_up(n: usize) -> usize {
    n.div_ceil(ALIGN) * ALIGN
}

const fn spec(
    id: BufferId,
    name: &'static str,
    dtype: DType,
    shape: [usize; 4],
    rank: usize,
    first: Step,
    last: Step,
) -> BufferSpec {
    BufferSpec { id, name, dtype, shape, rank, first, last }
}

/// Number of u32 words holding `bits` bits.
pub const fn mask_words(bits: usize) -> usize {
    bits.div_ceil(32)
}

/// Shape of trunk level `l` of the head (channels, rows, cols, 1).
const fn level_shape(cfg: &ModelConfig, l: usize) -> [usize; 4] {
    let (h, w) = crate::stages::head::trunk_hw(cfg, l);
    [crate::stages::head::trunk_channels(cfg, l), h, w, 1]
}

/// The buffers of a configuration, indexed by `BufferId as usize`.
pub const fn buffers(cfg: &ModelConfig) -> [BufferSpec; BUFFER_COUNT] {
    use BufferId as B;
    use DType::*;
    use Step as S;
    let n = cfg.cameras;
    let (d, h, w) = (cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let c = cfg.context_channels;
    let c2 = cfg.bev_channels();
    let mid = cfg.depth_mid_channels;
    let (rr, rc) = (cfg.radar_rows(), cfg.radar_cols());
    let p = cfg.max_pillars;
    let slots = cfg.max_points_per_pillar;
    let (pf0, pf1) = (cfg.pfn_channels[0], cfg.pfn_channels[1]);
    let sc = cfg.second_channels;
    let (h0, w0) = cfg.second_hw(0);
    let (h1, w1) = cfg.second_hw(1);
    let (h2, w2) = cfg.second_hw(2);
    let (by, bx) = (cfg.bev_y, cfg.bev_x);
    let cells = cfg.bev_cells();
    let sparse = cfg.mfa_sparse();
    // Sizes of the mode-specific buffers (0 = not used by this mode).
    let conf = if sparse { cells } else { 0 };
    let topk = if sparse { cfg.mfa_queries() } else { 0 };
    let values = if sparse { 0 } else { cells };
    let e = cfg.mfa_embed;
    let tile = if cells < MFA_TILE { cells } else { MFA_TILE };
    let sums = if sparse { c } else { 0 };
    let proj_t = if sparse { 2 * c * e + cfg.mfa_head_dim() } else { 0 };
    // Sparse: Z is a cache of blocks filled on first touch (so pool.bev lives to the attend step).
    let z_rows = if sparse { mfa_z_slots(cfg) * MFA_Z_BLOCK } else { cells };
    let z_slot = if sparse { mfa_z_blocks(cfg) } else { 0 };
    let z_block = if sparse { MFA_Z_BLOCK } else { 0 };
    let bev_last = if sparse { S::MfaAttend } else { S::MfaNorm };
    // Sparse confidence pooling reads camera.depth and radar.occupancy at the pool step.
    let conf_last = if sparse { S::Pool } else { S::RvtBuild };
    let last = LAST_STEP;
    let rz = image::resize_geometry(cfg);
    let (sh, sw) = image::stem_hw(cfg);
    let blk = image::block_buffer_len(cfg);
    let (ih, iw) = (cfg.image_h, cfg.image_w);
    let hd = &cfg.head;
    use crate::stages::head::HeadOutput as O;
    let k = crate::stages::decode::top_k(cfg);
    let rec = crate::stages::decode::RECORD_LEN;
    // Temporal: the exact mode re-pools past frames into `pool.bev` (and the sparse confidence
    // maps) after the current frame's MFA, so those stay alive through `TemporalPool`.
    let t = cfg.temporal;
    let exact = matches!(t.mode, crate::stages::temporal::TemporalMode::Exact);
    // pool.bev: through the (lazy, sparse) LayerNorm of MFA, and in exact temporal mode through
    // the re-pooling of the past frames (whose MFA passes read it again).
    let pooled_last = if exact { S::TemporalPool } else { bev_last };
    let conf_sums_last = if exact { S::TemporalPool } else { S::PoolFinish };
    let confidence_last = if exact { S::TemporalPool } else { S::MfaSelect };
    let ring_features = if exact { t.exact_slots() * n * c2 } else { 0 };
    let ring_conf = if exact && sparse { t.exact_slots() * n * 2 } else { 0 };
    let ring_mfa = if exact { 0 } else { t.streaming_slots() * e };
    let past_lut = if exact { 1 } else { 0 };
    [
        spec(B::LutCell, "lut.cell", I32, [n, d, w, 1], 3, S::Lut, last),
        spec(B::LutVMask, "lut.v_mask", U32, [n, mask_words(d * h * w), 1, 1], 2, S::Lut, last),
        spec(B::LutAMask, "lut.a_mask", U32, [n, mask_words(h * w), 1, 1], 2, S::Lut, last),
        spec(B::LutCount, "lut.count", U32, [by, bx, 1, 1], 2, S::Lut, last),
        spec(B::LutRecip, "lut.recip", F32, [by, bx, 1, 1], 2, S::Lut, last),
        spec(B::Bev, "pool.bev", F32, [c2, by, bx, 1], 3, S::ImgResize, pooled_last),
        spec(B::ImgCoeffH, "image.coeff_h", I32, [rz.coeff_h_len(), 1, 1, 1], 1, S::ImgResize, S::ImgResize),
        spec(B::ImgCoeffV, "image.coeff_v", I32, [rz.coeff_v_len(), 1, 1, 1], 1, S::ImgResize, S::ImgResize),
        spec(
            B::ImgResizeTmp,
            "image.resize_ring",
            U8,
            [rz.tmp_len(), 1, 1, 1],
            1,
            S::ImgResize,
            S::ImgResize,
        ),
        spec(B::ImgResized, "image.resized", U8, [ih, iw, 3, 1], 3, S::ImgResize, S::ImgNormalize),
        spec(B::CameraImage, "camera.image", F32, [3, ih, iw, 1], 3, S::ImgNormalize, S::ImgLayers),
        spec(B::ImgInputQ, "image.input_q", I8, [3, ih, iw, 1], 3, S::ImgStem, S::ImgStem),
        spec(B::ImgStem, "image.stem", F32, [cfg.image.base_width, sh, sw, 1], 3, S::ImgStem, S::ImgMaxPool),
        spec(B::ImgA, "image.act_a", F32, [blk, 1, 1, 1], 1, S::ImgMaxPool, S::ImgLayers),
        spec(B::ImgB, "image.act_b", F32, [blk, 1, 1, 1], 1, S::ImgLayers, S::ImgLayers),
        spec(B::ImgC, "image.act_c", F32, [blk, 1, 1, 1], 1, S::ImgLayers, S::ImgLayers),
        spec(B::ImgD, "image.act_d", F32, [blk, 1, 1, 1], 1, S::ImgLayers, S::ImgLayers),
        spec(B::CameraNeck, "camera.neck", F32, [cfg.neck_channels, h, w, 1], 3, S::ImgLayers, S::CamReduce),
        spec(
            B::RadarPv,
            "radar.pv",
            F32,
            [cfg.radar_points_per_camera, 5, 1, 1],
            2,
            S::RadarProject,
            S::RadarVoxelize,
        ),
        spec(B::PillarPoints, "radar.pillar_points", F32, [p, slots, 5, 1], 3, S::RadarVoxelize, S::RadarPfn),
        spec(B::PillarCoords, "radar.pillar_coords", U32, [p, 2, 1, 1], 2, S::RadarVoxelize, S::RadarScatter),
        spec(B::PillarCounts, "radar.pillar_counts", U8, [p, 1, 1, 1], 1, S::RadarVoxelize, S::RadarPfn),
        spec(B::PillarMap, "radar.pillar_map", U16, [rr, rc, 1, 1], 2, S::RadarVoxelize, S::RadarVoxelize),
        spec(
            B::PillarFeatures,
            "radar.pillar_features",
            F32,
            [p, pf1, 1, 1],
            2,
            S::RadarPfn,
            S::RadarScatter,
        ),
        spec(
            B::PfnScratch,
            "radar.pfn_scratch",
            F32,
            [slots, 2 * pf0 + pf1, 1, 1],
            2,
            S::RadarPfn,
            S::RadarPfn,
        ),
        spec(B::RadarCanvas, "radar.canvas", F32, [pf1, rr, rc, 1], 3, S::RadarScatter, S::Second0),
        spec(B::Second0Out, "radar.second0", F32, [sc[0], h0, w0, 1], 3, S::Second0, S::Second1),
        spec(B::Second0Tmp, "radar.second0_tmp", F32, [sc[0], h0, w0, 1], 3, S::Second0, S::Second0),
        spec(B::Second1Out, "radar.second1", F32, [sc[1], h1, w1, 1], 3, S::Second1, S::Second2),
        spec(B::Second1Tmp, "radar.second1_tmp", F32, [sc[1], h1, w1, 1], 3, S::Second1, S::Second1),
        spec(B::Second2Out, "radar.second2", F32, [sc[2], h2, w2, 1], 3, S::Second2, S::Fpn2),
        spec(B::Second2Tmp, "radar.second2_tmp", F32, [sc[2], h2, w2, 1], 3, S::Second2, S::Second2),
        spec(
            B::RadarFpn,
            "radar.fpn",
            F32,
            [cfg.radar_fpn_out(), d, w, 1],
            3,
            S::Fpn0,
            S::RadarOccupancyHead,
        ),
        spec(
            B::RadarHeadMid,
            "radar.head_mid",
            F32,
            [cfg.radar_head_mid_channels, d, w, 1],
            3,
            S::RadarContextHead,
            S::RadarOccupancyHead,
        ),
        spec(B::RadarContext, "radar.context", F32, [c, d, w, 1], 3, S::RadarContextHead, S::Pool),
        spec(B::RadarOccupancy, "radar.occupancy", F32, [1, d, w, 1], 3, S::RadarOccupancyHead, conf_last),
        spec(B::CamA, "camera.act_a", F32, [mid, h, w, 1], 3, S::CamReduce, S::CamDepth),
        spec(B::CamB, "camera.act_b", F32, [mid, h, w, 1], 3, S::CamContext, S::CamDepth),
        spec(B::CamC, "camera.act_c", F32, [mid, h, w, 1], 3, S::CamDepth, S::CamDepth),
        spec(B::CameraContext, "camera.context", F32, [c, h, w, 1], 3, S::CamContext, S::RvtBuild),
        spec(B::CameraDepth, "camera.depth", F32, [d, h, w, 1], 3, S::CamDepth, conf_last),
        spec(B::RvtIn, "rvt.agg_in", F32, [c2, w, d, 1], 3, S::RvtBuild, S::ViewAgg),
        spec(B::RvtTmp, "rvt.agg_tmp", F32, [c2, w, d, 1], 3, S::ViewAgg, S::ViewAgg),
        spec(B::RvtFrustum, "rvt.frustum", F32, [c, d, w, 1], 3, S::ViewAgg, S::Pool),
        spec(B::PoolConfImg, "pool.conf_img", F32, [conf, 1, 1, 1], 1, S::ImgResize, conf_sums_last),
        spec(B::PoolConfRad, "pool.conf_rad", F32, [conf, 1, 1, 1], 1, S::ImgResize, conf_sums_last),
        spec(B::PoolConfidence, "pool.confidence", F32, [conf, 1, 1, 1], 1, S::PoolFinish, confidence_last),
        spec(B::MfaTopK, "mfa.topk", U32, [topk, 1, 1, 1], 1, S::MfaSelect, S::MfaAttend),
        spec(B::MfaZ, "mfa.z", F32, [z_rows, c2, 1, 1], 2, S::MfaNorm, S::MfaAttend),
        spec(B::MfaZSlot, "mfa.z_slot", U32, [z_slot, 1, 1, 1], 1, S::MfaNorm, S::MfaAttend),
        spec(B::MfaZBlock, "mfa.z_block", F32, [c2 + 2, z_block, 1, 1], 2, S::MfaNorm, S::MfaAttend),
        spec(B::MfaValueImg, "mfa.value_img", F32, [values, e, 1, 1], 2, S::MfaValue, S::MfaAttend),
        spec(B::MfaValueRad, "mfa.value_rad", F32, [values, e, 1, 1], 2, S::MfaValue, S::MfaAttend),
        spec(B::MfaOut, "mfa.out", F32, [e, by, bx, 1], 3, S::MfaNorm, S::TemporalStack),
        spec(B::MfaTileIn, "mfa.tile_in", F32, [c2, tile, 1, 1], 2, S::MfaNorm, S::MfaAttend),
        spec(B::MfaTileX, "mfa.tile_x", F32, [e, tile, 1, 1], 2, S::MfaNorm, S::MfaAttend),
        spec(B::MfaTileQp, "mfa.tile_qp", F32, [e, tile, 1, 1], 2, S::MfaAttend, S::MfaAttend),
        spec(
            B::MfaTileOffsets,
            "mfa.tile_offsets",
            F32,
            [cfg.mfa_offsets(), tile, 1, 1],
            2,
            S::MfaAttend,
            S::MfaAttend,
        ),
        spec(
            B::MfaTileLogits,
            "mfa.tile_logits",
            F32,
            [cfg.mfa_logits(), tile, 1, 1],
            2,
            S::MfaAttend,
            S::MfaAttend,
        ),
        spec(B::MfaTileAttn, "mfa.tile_attn", F32, [e, tile, 1, 1], 2, S::MfaNorm, S::MfaAttend),
        spec(
            B::MfaTileHidden,
            "mfa.tile_hidden",
            F32,
            [cfg.mfa_ffn, tile, 1, 1],
            2,
            S::MfaAttend,
            S::MfaAttend,
        ),
        spec(B::MfaTileStats, "mfa.tile_stats", F32, [2, tile, 1, 1], 2, S::MfaNorm, S::MfaAttend),
        spec(
            B::MfaQueryScratch,
            "mfa.query_scratch",
            F32,
            [e + sums, 1, 1, 1],
            1,
            S::MfaAttend,
            S::MfaAttend,
        ),
        spec(B::MfaProjT, "mfa.value_proj_t", F32, [proj_t, 1, 1, 1], 1, S::MfaAttend, S::MfaAttend),
        spec(
            B::TemporalRingFeatures,
            "temporal.ring_features",
            F32,
            [ring_features, d * w, 1, 1],
            2,
            S::Lut,
            last,
        ),
        spec(B::TemporalRingConf, "temporal.ring_conf", F32, [ring_conf, d * w, 1, 1], 2, S::Lut, last),
        spec(B::TemporalRingMfa, "temporal.ring_mfa", F32, [ring_mfa, by, bx, 1], 3, S::Lut, last),
        spec(
            B::TemporalLutCell,
            "temporal.lut_cell",
            I32,
            [past_lut * n, d, w, 1],
            3,
            S::TemporalLut,
            S::TemporalPool,
        ),
        spec(
            B::TemporalLutCount,
            "temporal.lut_count",
            U32,
            [past_lut * by, bx, 1, 1],
            2,
            S::TemporalLut,
            S::TemporalPool,
        ),
        spec(
            B::TemporalLutRecip,
            "temporal.lut_recip",
            F32,
            [past_lut * by, bx, 1, 1],
            2,
            S::TemporalLut,
            S::TemporalPool,
        ),
        spec(
            B::TemporalStack,
            "temporal.stack",
            F32,
            [t.frames * e, by, bx, 1],
            3,
            S::MfaSelect,
            S::TemporalReduce,
        ),
        spec(B::TemporalBev, "temporal.bev", F32, [e, by, bx, 1], 3, S::TemporalReduce, S::HeadNeck),
        spec(B::HeadInputQ, "head.input_q", I8, [e, by, bx, 1], 3, S::HeadStem, S::HeadNeck),
        spec(B::HeadLayer1, "head.layer1", F32, level_shape(cfg, 1), 3, S::HeadStem, S::HeadNeck),
        spec(B::HeadLayer2, "head.layer2", F32, level_shape(cfg, 2), 3, S::HeadLayer2, S::HeadNeck),
        spec(B::HeadLayer3, "head.layer3", F32, level_shape(cfg, 3), 3, S::HeadLayer3, S::HeadNeck),
        spec(
            B::HeadTmpA,
            "head.tmp_a",
            F32,
            [crate::stages::head::trunk_tmp_len(cfg), 1, 1, 1],
            1,
            S::HeadLayer1,
            S::HeadLayer3,
        ),
        spec(
            B::HeadTmpB,
            "head.tmp_b",
            F32,
            [crate::stages::head::trunk_tmp_len(cfg), 1, 1, 1],
            1,
            S::HeadLayer1,
            S::HeadLayer3,
        ),
        spec(B::HeadNeck, "head.neck", F32, [4 * hd.neck_channels, by, bx, 1], 3, S::HeadNeck, S::HeadShared),
        spec(
            B::HeadShared,
            "head.shared",
            F32,
            [hd.shared_channels, by, bx, 1],
            3,
            S::HeadShared,
            S::HeadTasks,
        ),
        spec(
            B::HeadTaskMid,
            "head.task_mid",
            F32,
            [hd.task_mid_channels, by, bx, 1],
            3,
            S::HeadTasks,
            S::HeadTasks,
        ),
        spec(
            B::HeadHeatmap,
            "head.heatmap",
            F32,
            [hd.output_channels(O::Heatmap), by, bx, 1],
            3,
            S::HeadTasks,
            S::DecodeNms,
        ),
        spec(
            B::HeadReg,
            "head.reg",
            F32,
            [hd.output_channels(O::Reg), by, bx, 1],
            3,
            S::HeadTasks,
            S::DecodeNms,
        ),
        spec(
            B::HeadHeight,
            "head.height",
            F32,
            [hd.output_channels(O::Height), by, bx, 1],
            3,
            S::HeadTasks,
            S::DecodeNms,
        ),
        spec(
            B::HeadDim,
            "head.dim",
            F32,
            [hd.output_channels(O::Dim), by, bx, 1],
            3,
            S::HeadTasks,
            S::DecodeNms,
        ),
        spec(
            B::HeadRot,
            "head.rot",
            F32,
            [hd.output_channels(O::Rot), by, bx, 1],
            3,
            S::HeadTasks,
            S::DecodeNms,
        ),
        spec(
            B::HeadVel,
            "head.vel",
            F32,
            [hd.output_channels(O::Vel), by, bx, 1],
            3,
            S::HeadTasks,
            S::DecodeNms,
        ),
        spec(
            B::DecodeTopK,
            "decode.topk",
            U32,
            [hd.max_task_classes(), k, 2, 1],
            3,
            S::DecodeTopK,
            S::DecodeNms,
        ),
        spec(B::DecodeCandidates, "decode.candidates", F32, [k, rec, 1, 1], 2, S::DecodeTopK, S::DecodeNms),
        spec(B::DecodeSuppressed, "decode.suppressed", U8, [k, 1, 1, 1], 1, S::DecodeTopK, S::DecodeNms),
        spec(
            B::DecodeDetections,
            "decode.detections",
            F32,
            [hd.max_detections(), rec, 1, 1],
            2,
            S::DecodeTopK,
            S::DecodeNms,
        ),
    ]
}

/// The head's buffers that hold one int8 value per element in an int8 model
/// (`stages::head::run_i8`); `head.tmp_b` holds conv2's i32 accumulators there.
pub const INT8_HEAD_BUFFERS: [BufferId; 7] = [
    BufferId::HeadLayer1,
    BufferId::HeadLayer2,
    BufferId::HeadLayer3,
    BufferId::HeadTmpA,
    BufferId::HeadNeck,
    BufferId::HeadShared,
    BufferId::HeadTaskMid,
];

/// Dense MFA's buffers that hold one int8 value per element in an int8 model
/// (`stages::mfa_i8`, `docs/int8-contract.md` §18): Z and the two value maps, cell-major, and
/// `mfa.out`, the query state, which ends on the temporal stack's grid (observers receive its
/// codes with their parameters, [`crate::pipeline::TensorData`]). Sparse int8 MFA (§18.1)
/// uses the same: `mfa.z` is its i8 block cache, the value maps are empty.
pub const INT8_MFA_BUFFERS: [BufferId; 4] =
    [BufferId::MfaZ, BufferId::MfaValueImg, BufferId::MfaValueRad, BufferId::MfaOut];

/// The f32 MFA tile buffers, empty in the int8 plan (the int8 MFA, dense or sparse, runs one
/// query at a time on stack arrays; `mfa.z_block` is empty there too).
pub const F32_MFA_TILE_BUFFERS: [BufferId; 10] = [
    BufferId::MfaTileIn,
    BufferId::MfaTileX,
    BufferId::MfaTileQp,
    BufferId::MfaTileOffsets,
    BufferId::MfaTileLogits,
    BufferId::MfaTileAttn,
    BufferId::MfaTileHidden,
    BufferId::MfaTileStats,
    BufferId::MfaQueryScratch,
    BufferId::MfaProjT,
];

/// The image backbone's buffers that hold one int8 value per element in an int8 model
/// (`stages::image::run_i8`, both backbones); `image.act_c` holds the i32 accumulators of each
/// block's last conv there.
pub const INT8_IMAGE_BUFFERS: [BufferId; 4] =
    [BufferId::ImgStem, BufferId::ImgA, BufferId::ImgB, BufferId::ImgD];

/// DepthNet's buffers that hold one int8 value per element in an int8 model
/// (`stages::camera::run_i8`: the block input and output, conv1's output); `camera.act_c`
/// holds the quantized `camera.neck`, then conv2's i32 accumulators, then the int8 depth logits
/// there, so it lives from `CamReduce` on.
pub const INT8_CAMERA_BUFFERS: [BufferId; 2] = [BufferId::CamA, BufferId::CamB];

/// The radar stream's buffers that hold one int8 value per element in an int8 model
/// (`stages::radar::int8`, `docs/int8-contract.md` §19): the PFN scratch and features, the
/// canvas, SECOND's outputs, the FPN (which also holds the occupancy logits) and the head
/// trunk output. `radar.context` and `radar.occupancy` stay f32.
pub const INT8_RADAR_BUFFERS: [BufferId; 11] = [
    BufferId::PfnScratch,
    BufferId::PillarFeatures,
    BufferId::RadarCanvas,
    BufferId::Second0Out,
    BufferId::Second0Tmp,
    BufferId::Second1Out,
    BufferId::Second1Tmp,
    BufferId::Second2Out,
    BufferId::Second2Tmp,
    BufferId::RadarFpn,
    BufferId::RadarHeadMid,
];
/// RVT's ViewAggregation activations, one int8 value per element in an int8 model
/// (`stages::rvt_i8`, `docs/int8-contract.md` §20); `rvt.agg_tmp` holds the quantized context
/// during `RvtBuild`, so it lives from there. `rvt.frustum` stays f32.
pub const INT8_RVT_BUFFERS: [BufferId; 2] = [BufferId::RvtIn, BufferId::RvtTmp];

/// Sets the element type of every buffer of `ids` (a [`buffers_for`] step).
const fn set_dtype(specs: &mut [BufferSpec; BUFFER_COUNT], ids: &[BufferId], dtype: DType) {
    let mut i = 0;
    while i < ids.len() {
        specs[ids[i] as usize].dtype = dtype;
        i += 1;
    }
}

/// Gives every buffer of `ids` zero bytes (a [`buffers_for`] step: unused in that precision).
const fn set_empty(specs: &mut [BufferSpec; BUFFER_COUNT], ids: &[BufferId]) {
    let mut i = 0;
    while i < ids.len() {
        specs[ids[i] as usize].shape = [0, 1, 1, 1];
        i += 1;
    }
}

/// The buffers of `cfg` with the element types a weight blob of `precision` runs with:
/// - int8: the head's activations ([`INT8_HEAD_BUFFERS`]) are i8 and `head.tmp_b` i32
///   (`docs/int8-contract.md` §14); DepthNet's ([`INT8_CAMERA_BUFFERS`]) i8 and `camera.act_c`
///   i32 (§17); the exact-mode feature ring, the streaming output ring and the temporal
///   stack are i8 (§9, §14); a
///   image backbone's activations ([`INT8_IMAGE_BUFFERS`]) are i8 and `image.act_c`
///   i32; RVT's ViewAggregation activations ([`INT8_RVT_BUFFERS`]) are i8, `rvt.agg_tmp` from
///   `RvtBuild` (§20); every other buffer as in f32 (those stages run f16 in an int8 model,
///   their values in f32 slots);
/// - f32 and f16: `head.input_q` and `image.input_q` are empty (f16 values still occupy f32
///   slots, so the f16 buffers are the f32 ones).
pub const fn buffers_for(cfg: &ModelConfig, precision: Precision) -> [BufferSpec; BUFFER_COUNT] {
    let mut specs = buffers(cfg);
    match precision {
        Precision::Int8 => {
            set_dtype(&mut specs, &INT8_HEAD_BUFFERS, DType::I8);
            specs[BufferId::HeadTmpB as usize].dtype = DType::I32;
            let temporal =
                [BufferId::TemporalRingFeatures, BufferId::TemporalRingMfa, BufferId::TemporalStack];
            set_dtype(&mut specs, &temporal, DType::I8);
            set_dtype(&mut specs, &INT8_CAMERA_BUFFERS, DType::I8);
            specs[BufferId::CamC as usize].dtype = DType::I32;
            specs[BufferId::CamC as usize].first = Step::CamReduce;
            set_dtype(&mut specs, &INT8_RADAR_BUFFERS, DType::I8);
            set_dtype(&mut specs, &INT8_RVT_BUFFERS, DType::I8);
            specs[BufferId::RvtTmp as usize].first = Step::RvtBuild;
            // Dense (§18) and sparse (§18.1) int8 MFA: i8 Z (sparse: the block cache), value
            // maps (empty when sparse) and `mfa.out`; one query at a time on stack arrays.
            set_dtype(&mut specs, &INT8_MFA_BUFFERS, DType::I8);
            set_empty(&mut specs, &F32_MFA_TILE_BUFFERS);
            set_empty(&mut specs, &[BufferId::MfaZBlock]);
            if crate::weights::model::int8_image(cfg) {
                set_dtype(&mut specs, &INT8_IMAGE_BUFFERS, DType::I8);
                specs[BufferId::ImgC as usize].dtype = DType::I32;
            } else {
                set_empty(&mut specs, &[BufferId::ImgInputQ]);
            }
        }
        Precision::F32 => {
            set_empty(&mut specs, &[BufferId::HeadInputQ, BufferId::ImgInputQ]);
        }
        Precision::F16 => {
            set_empty(&mut specs, &[BufferId::HeadInputQ, BufferId::ImgInputQ]);
            // The exact-mode feature ring holds f16 values in two bytes each
            // (`stages::temporal::store_features` / `pool_past`); every other f16 value except
            // the stack's still sits in an f32 slot.
            specs[BufferId::TemporalRingFeatures as usize].dtype = DType::U16;
            // The temporal stack too (`stages::temporal::stack_mfa` / `warp` write it, the
            // reduce_conv reads it through `LayerW::run_conv`).
            specs[BufferId::TemporalStack as usize].dtype = DType::U16;
        }
    }
    specs
}

/// Places every buffer of `cfg` for an f32 model ([`plan_for`] with f32).
pub const fn plan(cfg: &ModelConfig) -> Plan {
    plan_for(cfg, Precision::F32)
}

/// Places every buffer of `cfg` with the element types of `precision` ([`buffers_for`]),
/// greedy by size over lifetimes, and computes the lower bound.
pub const fn plan_for(cfg: &ModelConfig, precision: Precision) -> Plan {
    let specs = buffers_for(cfg, precision);
    let empty = Placement { spec: specs[0], offset: 0, bytes: 0 };
    let mut placed = [empty; BUFFER_COUNT];
    let mut i = 0;
    while i < BUFFER_COUNT {
        placed[i] = Placement { spec: specs[i], offset: 0, bytes: align_up(specs[i].bytes()) };
        i += 1;
    }
    // Order: largest first, ties by id (deterministic).
    let mut order = [0usize; BUFFER_COUNT];
    i = 0;
    while i < BUFFER_COUNT {
        order[i] = i;
        i += 1;
    }
    i = 1;
    while i < BUFFER_COUNT {
        let mut j = i;
        while j > 0 && placed[order[j - 1]].bytes < placed[order[j]].bytes {
            let t = order[j - 1];
            order[j - 1] = order[j];
            order[j] = t;
            j -= 1;
        }
        i += 1;
    }
    let mut done = [false; BUFFER_COUNT];
    let mut arena = 0;
    let mut k = 0;
    while k < BUFFER_COUNT {
        let me = order[k];
        let size = placed[me].bytes;
        // Candidate offsets: 0 and the end of every conflicting placed buffer.
        let mut best = usize::MAX;
        let mut cand_i = 0;
        while cand_i <= BUFFER_COUNT {
            let cand = if cand_i == BUFFER_COUNT {
                0
            } else if done[cand_i] && placed[cand_i].spec.overlaps(&placed[me].spec) {
                placed[cand_i].offset + placed[cand_i].bytes
            } else {
                usize::MAX
            };
            if cand < best {
                let mut ok = true;
                let mut o = 0;
                while o < BUFFER_COUNT {
                    if done[o]
                        && size > 0
                        && placed[o].bytes > 0
                        && placed[o].spec.overlaps(&placed[me].spec)
                        && cand < placed[o].offset + placed[o].bytes
                        && placed[o].offset < cand + size
                    {
                        ok = false;
                    }
                    o += 1;
                }
                if ok {
                    best = cand;
                }
            }
            cand_i += 1;
        }
        placed[me].offset = best;
        done[me] = true;
        if best + size > arena {
            arena = best + size;
        }
        k += 1;
    }
    // Lower bound: the largest total alive at one step.
    let mut lower = 0;
    let mut s = 0;
    while s < STEP_COUNT {
        let mut total = 0;
        let mut b = 0;
        while b < BUFFER_COUNT {
            let sp = &placed[b].spec;
            if (sp.first as usize) <= s && s <= (sp.last as usize) {
                total += placed[b].bytes;
            }
            b += 1;
        }
        if total > lower {
            lower = total;
        }
        s += 1;
    }
    Plan { buffers: placed, arena_bytes: arena, lower_bound: lower }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ALL_CONFIGS, CRN_R18, TINY};

    #[test]
    fn ids_index_their_specs() {
        let specs = buffers(&CRN_R18);
        for (i, s) in specs.iter().enumerate() {
            assert_eq!(s.id as usize, i, "{}", s.name);
            assert!(s.first <= s.last, "{}", s.name);
        }
    }

    const PRECISIONS: [Precision; 3] = [Precision::F32, Precision::F16, Precision::Int8];

    #[test]
    fn no_two_live_buffers_share_bytes() {
        for (cfg, precision) in ALL_CONFIGS.iter().flat_map(|c| PRECISIONS.map(|p| (c, p))) {
            let p = plan_for(cfg, precision);
            for a in &p.buffers {
                assert_eq!(a.offset % ALIGN, 0);
                assert!(a.offset + a.bytes <= p.arena_bytes);
                for b in &p.buffers {
                    if a.spec.id == b.spec.id || !a.spec.overlaps(&b.spec) {
                        continue;
                    }
                    let disjoint = a.offset + a.bytes <= b.offset || b.offset + b.bytes <= a.offset;
                    assert!(disjoint, "{}: {} and {} overlap", cfg.name, a.spec.name, b.spec.name);
                }
            }
        }
    }

    /// The int8 plan's head buffers hold one byte per element (i32 for the accumulators), the
    /// f32 plan's four; `head.input_q` only exists in the int8 plan; no arena is larger than the
    /// f32 one (callers may size every arena by [`plan`]).
    #[test]
    fn element_sizes_follow_the_precision() {
        for cfg in ALL_CONFIGS {
            let (f, q) = (plan(cfg), plan_for(cfg, Precision::Int8));
            // f16: the feature ring in two bytes per value, every other buffer as in f32.
            let h = plan_for(cfg, Precision::F16);
            for (a, b) in f.buffers.iter().zip(&h.buffers).map(|(a, b)| (a.spec, b.spec)) {
                if [BufferId::TemporalRingFeatures, BufferId::TemporalStack].contains(&a.id) {
                    assert_eq!((a.dtype, b.dtype), (DType::F32, DType::U16), "{}", cfg.name);
                    assert_eq!(a.bytes(), 2 * b.bytes(), "{}", cfg.name);
                } else {
                    assert_eq!(a, b, "{} {}", cfg.name, a.name);
                }
            }
            assert!(h.arena_bytes <= f.arena_bytes, "{}", cfg.name);
            for id in INT8_HEAD_BUFFERS {
                let (a, b) = (f.get(id).spec, q.get(id).spec);
                assert_eq!((a.dtype, b.dtype), (DType::F32, DType::I8), "{}", a.name);
                assert_eq!(a.bytes(), 4 * b.bytes(), "{}", a.name);
            }
            assert_eq!(q.get(BufferId::HeadTmpB).spec.dtype, DType::I32);
            // DepthNet (§17): i8 activations, i32 accumulators in camera.act_c, which also holds
            // the quantized neck from the reduce_conv on.
            for id in INT8_CAMERA_BUFFERS {
                let (a, b) = (f.get(id).spec, q.get(id).spec);
                assert_eq!(
                    (a.dtype, b.dtype, a.bytes()),
                    (DType::F32, DType::I8, 4 * b.bytes()),
                    "{}",
                    a.name
                );
            }
            let c = q.get(BufferId::CamC).spec;
            assert_eq!((c.dtype, c.first), (DType::I32, Step::CamReduce));
            assert!(
                cfg.neck_channels <= 4 * cfg.depth_mid_channels
                    && cfg.depth_bins <= 4 * cfg.depth_mid_channels,
                "{}",
                cfg.name
            );
            assert_eq!(f.get(BufferId::HeadInputQ).spec.bytes(), 0);
            assert_eq!(q.get(BufferId::HeadInputQ).spec.bytes(), cfg.mfa_embed * cfg.bev_cells());
            assert!(
                q.arena_bytes <= f.arena_bytes,
                "{}: int8 {} > f32 {}",
                cfg.name,
                q.arena_bytes,
                f.arena_bytes
            );
        }
    }

    #[test]
    fn plan_is_within_ten_percent_of_the_lower_bound() {
        for (cfg, precision) in ALL_CONFIGS.iter().flat_map(|c| PRECISIONS.map(|p| (c, p))) {
            let p = plan_for(cfg, precision);
            assert!(p.arena_bytes >= p.lower_bound);
            assert!(
                p.ratio_milli() <= 1100,
                "{} {precision:?}: arena {} / lower bound {} = {}",
                cfg.name,
                p.arena_bytes,
                p.lower_bound,
                p.ratio_milli()
            );
        }
    }

    #[test]
    fn plan_is_usable_in_const_context() {
        const P: Plan = plan(&TINY);
        static ARENA: [u8; P.arena_bytes] = [0; P.arena_bytes];
        assert_eq!(ARENA.len(), P.arena_bytes);
        let bytes = std::hint::black_box(P.arena_bytes);
        // With the temporal stage (exact mode, S = 4, stride 1: a ring of 4 frames of frustum
        // features and the 4·E × Y × X stack) TINY needs 1.66 MiB, TINY_SPARSE 1.45 MiB;
        // both fit the 4 MiB RAM of the Cortex-M7 target.
        assert!(bytes < 2 * 1024 * 1024, "tiny arena {bytes}");
        let q = std::hint::black_box(plan(&crate::config::TINY_SPARSE));
        assert!(q.arena_bytes < 1536 * 1024, "tiny-sparse arena {}", q.arena_bytes);
    }

    #[test]
    fn dense_and_sparse_plans_differ_only_in_mode_buffers() {
        use crate::config::{CRN_R18_RANGE_102, CRN_R18_RANGE_102_SPARSE};
        let (d, s) = (plan(&CRN_R18_RANGE_102), plan(&CRN_R18_RANGE_102_SPARSE));
        let bytes = |p: &Plan, id: BufferId| p.get(id).spec.bytes();
        assert_eq!(bytes(&d, BufferId::MfaValueImg), 65_536 * 128 * 4);
        assert_eq!(bytes(&s, BufferId::MfaValueImg), 0);
        assert_eq!(bytes(&d, BufferId::MfaTopK), 0);
        assert_eq!(bytes(&s, BufferId::MfaTopK), 4096 * 4);
        assert_eq!(bytes(&s, BufferId::PoolConfidence), 65_536 * 4);
        assert_eq!(bytes(&d, BufferId::MfaOut), bytes(&s, BufferId::MfaOut));
        assert!(s.arena_bytes < d.arena_bytes);
        // Sparse Z: a cache of one block of 16 cells per selected query (here the whole map).
        assert_eq!(bytes(&d, BufferId::MfaZ), 65_536 * 160 * 4);
        assert_eq!(bytes(&s, BufferId::MfaZ), 4096 * 16 * 160 * 4);
        assert_eq!(bytes(&s, BufferId::MfaZSlot), 4096 * 4);
        assert_eq!(bytes(&d, BufferId::MfaZSlot) + bytes(&d, BufferId::MfaZBlock), 0);
    }

    #[test]
    fn sparse_z_cache_is_bounded_by_the_queries_not_the_map() {
        use crate::config::{with_top_k, CRN_R18_RANGE_205, CRN_R18_RANGE_205_SPARSE};
        let (d, s) = (plan(&CRN_R18_RANGE_205), plan(&CRN_R18_RANGE_205_SPARSE));
        let bytes = |p: &Plan, id: BufferId| p.get(id).spec.bytes();
        assert_eq!(mfa_z_blocks(&CRN_R18_RANGE_205_SPARSE), 16_384);
        assert_eq!(mfa_z_slots(&CRN_R18_RANGE_205_SPARSE), 4096);
        assert_eq!(bytes(&s, BufferId::MfaZ) * 4, bytes(&d, BufferId::MfaZ));
        // At least MFA_Z_MIN_SLOTS blocks, at most the map.
        assert_eq!(mfa_z_slots(&with_top_k(&TINY, 1)), mfa_z_blocks(&TINY));
        assert_eq!(mfa_z_slots(&with_top_k(&CRN_R18_RANGE_205, 1)), MFA_Z_MIN_SLOTS);
        assert_eq!(mfa_z_slots(&with_top_k(&CRN_R18_RANGE_205, 100_000)), 16_384);
    }
}
