//! Model configurations as `const` values (CRN-SPEC §1–§4, §12.2).
//!
//! Every tensor shape and buffer size of the engine is a `const fn` of a [`ModelConfig`], so
//! firmware can size its static arena at compile time. The architecture's fixed structure
//! (SECOND strides 1,2,2; radar FPN strides 0.5,1,2; DepthNet of three BasicBlocks) is not a
//! field: the fields are the dimensions that the released configs and the range family vary.
//!
//! Consistency rules (checked by [`ModelConfig::check`] and by a `const` assertion for every
//! shipped configuration):
//! - `image_h`, `image_w` are multiples of `feature_stride`;
//! - the radar canvas (rows = depth extent / pillar depth, cols = image width / pillar width)
//!   halves to exactly the camera frustum grid (`depth_bins` × `feat_w`), because the radar FPN
//!   output must line up with the image frustum columns (§2);
//! - the BEV grid is square-celled and the depth range starts in front of the camera.

pub use crate::stages::head::HeadConfig;
pub use crate::stages::image::{Backbone, ImageConfig};

/// Dimensions of one CRN model. All lengths in metres carry `_m`, pixels `_px`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelConfig {
    /// Name used on the command line (`crn plan --config NAME`).
    pub name: &'static str,
    /// Number of cameras N (model input order FRONT_LEFT, FRONT, FRONT_RIGHT, BACK_LEFT, BACK,
    /// BACK_RIGHT for the nuScenes rig).
    pub cameras: usize,
    /// Width of the raw camera image in pixels (nuScenes: 1600).
    pub raw_image_w: usize,
    /// Height of the raw camera image in pixels (nuScenes: 900).
    pub raw_image_h: usize,
    /// Network input height after resize and crop (256).
    pub image_h: usize,
    /// Network input width after resize (704).
    pub image_w: usize,
    /// Stride of the camera neck features relative to the network input (16).
    pub feature_stride: usize,
    /// Channels of the camera neck output fed to DepthNet (256 for R18, 512 for R50).
    pub neck_channels: usize,
    /// DepthNet mid channels (256).
    pub depth_mid_channels: usize,
    /// Image context channels C (80); the radar context has the same width.
    pub context_channels: usize,
    /// Depth bins D (70 over [2, 58) m).
    pub depth_bins: usize,
    /// Lower edge of the first depth bin (2.0 m).
    pub depth_min_m: f32,
    /// Depth bin size (0.8 m).
    pub depth_step_m: f32,
    /// Radar points kept per camera after filtering (1536); later points are truncated.
    pub radar_points_per_camera: usize,
    /// Radar sweeps kept at evaluation: sweep indices `0..radar_sweeps` (6).
    pub radar_sweeps: usize,
    /// Pillar width along the image column u (8 px).
    pub pillar_width_px: usize,
    /// Pillar size along depth (0.4 m = half a depth bin).
    pub pillar_depth_m: f32,
    /// Points per pillar (8); extra points are dropped and counted.
    pub max_points_per_pillar: usize,
    /// Pillars per camera (1024 at eval); extra pillars are dropped and counted.
    pub max_pillars: usize,
    /// PillarFeatureNet output channels of its two layers (16, 64).
    pub pfn_channels: [usize; 2],
    /// SECOND stage channels (64, 128, 256).
    pub second_channels: [usize; 3],
    /// SECOND convolutions after the (strided) first conv of each stage (2, 3, 3 for R18).
    pub second_layers: [usize; 3],
    /// Radar SECONDFPN output channels per branch (64 for R18); three branches are concatenated.
    pub radar_fpn_channels: usize,
    /// Mid channels of the radar prediction heads (96).
    pub radar_head_mid_channels: usize,
    /// Radar feature normalisation: rcs_n = (rcs − mean) / std.
    pub rcs_mean: f32,
    /// See [`ModelConfig::rcs_mean`].
    pub rcs_std: f32,
    /// Radar speed normalisation: spd_n = (|(vx, vy)| − mean) / std.
    pub speed_mean: f32,
    /// See [`ModelConfig::speed_mean`].
    pub speed_std: f32,
    /// BEV cells along ego x (columns).
    pub bev_x: usize,
    /// BEV cells along ego y (rows).
    pub bev_y: usize,
    /// BEV cell size (0.8 m).
    pub bev_cell_m: f32,
    /// Ego x and y of the lower BEV edge (−51.2 m); the upper edge is `bev_min_m + bev_x·cell`.
    pub bev_min_m: f32,
    /// Lower z bound of the single BEV voxel (−5 m).
    pub z_min_m: f32,
    /// Upper z bound of the single BEV voxel (3 m).
    pub z_max_m: f32,
    /// MFA embedding width E (128): queries, values and the positional encoding (E/2 per axis).
    pub mfa_embed: usize,
    /// MFA attention heads (4 in the released code); each head owns E / heads channels.
    pub mfa_heads: usize,
    /// MFA sampling points K per head and modality (4).
    pub mfa_points: usize,
    /// MFA layers (6).
    pub mfa_layers: usize,
    /// MFA feed-forward hidden width (256).
    pub mfa_ffn: usize,
    /// MFA queries N_k (CRN-SPEC §12.1): 0 = dense (every BEV cell is a query, the reference);
    /// otherwise the N_k cells of highest confidence. Not part of the fingerprint: one weight
    /// blob serves dense and sparse runs.
    pub mfa_top_k: usize,
    /// Image stream: backbone, neck and pre-processing (CRN-SPEC §1).
    pub image: ImageConfig,
    /// BEV trunk, neck, CenterHead and decode parameters (CRN-SPEC §7).
    pub head: HeadConfig,
    /// Temporal fusion (CRN-SPEC §6, §12.5): frames, keyframe stride, exact or streaming.
    pub temporal: TemporalConfig,
}

pub use crate::stages::temporal::{TemporalConfig, TemporalMode};

/// Largest camera count any configuration may use (diagnostics arrays are sized by it).
pub const MAX_CAMERAS: usize = 8;

/// Largest number of MFA layers (bounds the weight manifest).
pub const MAX_MFA_LAYERS: usize = 8;

/// MFA modalities M (image, radar).
pub const MFA_MODALITIES: usize = 2;

/// Why a configuration is inconsistent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConfigError {
    /// Zero cameras or more than [`MAX_CAMERAS`].
    CameraCount,
    /// Image size not a multiple of the feature stride, or zero.
    ImageSize,
    /// Radar canvas does not halve onto the `depth_bins × feat_w` frustum grid.
    RadarCanvas,
    /// A channel count is zero.
    Channels,
    /// BEV grid empty or cell size not positive.
    BevGrid,
    /// A capacity is zero or too large for its index type.
    Capacity,
    /// Depth range does not start in front of the camera, or a step is not positive.
    DepthRange,
    /// MFA dimensions inconsistent: zero, embed not divisible by the heads or not even, more
    /// than [`MAX_MFA_LAYERS`] layers, or more BEV cells than a `u32` index holds.
    Mfa,
    /// Image stream inconsistent: zero widths, `4 · neck_branch_channels ≠ neck_channels` or a
    /// feature stride other than 16 (from `check`); resize scale or crop different from the
    /// geometry's ida (when raw images are pre-processed, see `ImageConfig::matches_ida`).
    Image,
    /// Head dimensions or decode parameters unusable: a zero width, a task class count of 0
    /// or above `MAX_TASK_CLASSES`, classes not covering the 10 labels, top-K or post_max 0,
    /// a non-finite threshold, range or radius, or `out_size_factor · voxel_m ≠ bev_cell_m`.
    Head,
    /// Temporal settings out of range (see `TemporalConfig::is_valid`).
    Temporal,
}

impl ModelConfig {
    /// Camera feature rows H = image_h / stride (16).
    pub const fn feat_h(&self) -> usize {
        self.image_h / self.feature_stride
    }
    /// Camera feature columns W = image_w / stride (44).
    pub const fn feat_w(&self) -> usize {
        self.image_w / self.feature_stride
    }
    /// Pixels of one camera feature map (H·W).
    pub const fn feat_pixels(&self) -> usize {
        self.feat_h() * self.feat_w()
    }
    /// Frustum columns per camera (D·W): one pooled point per (depth bin, image column).
    pub const fn frustum_columns(&self) -> usize {
        self.depth_bins * self.feat_w()
    }
    /// Frustum points per camera (D·H·W), used by the validity mask V.
    pub const fn frustum_points(&self) -> usize {
        self.depth_bins * self.feat_h() * self.feat_w()
    }
    /// Upper edge of the depth range, exclusive (58 m for D = 70).
    pub const fn depth_max_m(&self) -> f32 {
        self.depth_min_m + self.depth_step_m * self.depth_bins as f32
    }
    /// Radar canvas rows (depth direction): depth extent / pillar depth (140).
    pub const fn radar_rows(&self) -> usize {
        // Exact for the shipped configs (0.4 m pillars, 0.8 m bins): 2·D.
        let ratio = self.depth_step_m / self.pillar_depth_m;
        let r = ratio as usize;
        if (r as f32) == ratio {
            r * self.depth_bins
        } else {
            0
        }
    }
    /// Radar canvas columns (image u direction): image width / pillar width (88).
    pub const fn radar_cols(&self) -> usize {
        self.image_w / self.pillar_width_px
    }
    /// Radar canvas cells (rows·cols).
    pub const fn radar_cells(&self) -> usize {
        self.radar_rows() * self.radar_cols()
    }
    /// Spatial size (rows, cols) of SECOND stage `k` (strides 1, 2, 2 with padding 1).
    pub const fn second_hw(&self, k: usize) -> (usize, usize) {
        let (mut h, mut w) = (self.radar_rows(), self.radar_cols());
        let mut i = 1;
        while i <= k {
            h = h.div_ceil(2);
            w = w.div_ceil(2);
            i += 1;
        }
        (h, w)
    }
    /// Channels of the concatenated radar FPN output (3 branches).
    pub const fn radar_fpn_out(&self) -> usize {
        3 * self.radar_fpn_channels
    }
    /// Channels of one pooled frustum column / BEV cell: [I_ctx (C) | C_R (C)].
    pub const fn bev_channels(&self) -> usize {
        2 * self.context_channels
    }
    /// BEV cells (X·Y).
    pub const fn bev_cells(&self) -> usize {
        self.bev_x * self.bev_y
    }
    /// Perception range (half the BEV extent along x), metres.
    pub const fn range_m(&self) -> f32 {
        -self.bev_min_m
    }
    /// Radar depth filter of the online transform: keep points with depth below this.
    pub const fn radar_max_depth_m(&self) -> f32 {
        self.depth_max_m()
    }
    /// Depth of the dummy point inserted for a camera without radar points (max depth − 1).
    pub const fn radar_dummy_depth_m(&self) -> f32 {
        self.depth_max_m() - 1.0
    }
    /// Resize factor applied to raw images (704 / 1600 = 0.44).
    pub const fn ida_scale(&self) -> f32 {
        self.image_w as f32 / self.raw_image_w as f32
    }
    /// Rows cropped from the top after resizing (396 − 256 = 140).
    pub const fn ida_crop_top(&self) -> f32 {
        let resized_h = (self.raw_image_h as f32 * self.ida_scale() + 0.5) as usize;
        (resized_h - self.image_h) as f32
    }

    /// Channels per MFA head (E / heads = 32).
    pub const fn mfa_head_dim(&self) -> usize {
        self.mfa_embed / self.mfa_heads
    }
    /// Sampling offsets per query: heads · M · K · 2 (64), order (head, modality, point, xy).
    pub const fn mfa_offsets(&self) -> usize {
        self.mfa_heads * MFA_MODALITIES * self.mfa_points * 2
    }
    /// Attention logits per query: heads · M · K (32), order (head, modality, point).
    pub const fn mfa_logits(&self) -> usize {
        self.mfa_heads * MFA_MODALITIES * self.mfa_points
    }
    /// True when MFA runs on the top-k cells only (CRN-SPEC §12.1).
    pub const fn mfa_sparse(&self) -> bool {
        self.mfa_top_k > 0
    }
    /// Number of MFA queries: every cell when dense, else min(N_k, cells) (N_k at or above the
    /// cell count selects every cell).
    pub const fn mfa_queries(&self) -> usize {
        if self.mfa_top_k == 0 || self.mfa_top_k > self.bev_cells() {
            self.bev_cells()
        } else {
            self.mfa_top_k
        }
    }

    /// Checks the consistency rules listed in the module documentation.
    pub const fn check(&self) -> Result<(), ConfigError> {
        if self.cameras == 0 || self.cameras > MAX_CAMERAS {
            return Err(ConfigError::CameraCount);
        }
        if self.feature_stride == 0
            || self.image_h == 0
            || self.image_w == 0
            || self.image_h % self.feature_stride != 0
            || self.image_w % self.feature_stride != 0
            || self.raw_image_w == 0
            || self.raw_image_h == 0
        {
            return Err(ConfigError::ImageSize);
        }
        if !positive(self.depth_min_m)
            || !positive(self.depth_step_m)
            || !positive(self.pillar_depth_m)
            || self.depth_bins == 0
        {
            return Err(ConfigError::DepthRange);
        }
        if self.pillar_width_px == 0 || self.image_w % self.pillar_width_px != 0 || self.radar_rows() == 0 {
            return Err(ConfigError::RadarCanvas);
        }
        // The stride-2 deblock of SECOND stage 2 doubles its input; for an odd stage-1 size
        // (D = 105 at 76.8 m) that is one row more than D and the extra row is cropped.
        let (h1, w1) = self.second_hw(1);
        let (h2, w2) = self.second_hw(2);
        if h1 != self.depth_bins
            || w1 != self.feat_w()
            || 2 * h2 < h1
            || 2 * h2 - h1 > 1
            || 2 * w2 < w1
            || 2 * w2 - w1 > 1
        {
            return Err(ConfigError::RadarCanvas);
        }
        if self.neck_channels == 0
            || self.depth_mid_channels == 0
            || self.context_channels == 0
            || self.pfn_channels[0] == 0
            || self.pfn_channels[1] == 0
            || self.second_channels[0] == 0
            || self.second_channels[1] == 0
            || self.second_channels[2] == 0
            || self.radar_fpn_channels == 0
            || self.radar_head_mid_channels == 0
        {
            return Err(ConfigError::Channels);
        }
        if self.bev_x == 0 || self.bev_y == 0 || self.bev_cell_m.is_nan() || self.bev_cell_m <= 0.0 {
            return Err(ConfigError::BevGrid);
        }
        if self.radar_points_per_camera == 0
            || self.max_points_per_pillar == 0
            || self.max_points_per_pillar > 255
            || self.max_pillars == 0
            || self.max_pillars >= u16::MAX as usize
            || self.radar_sweeps == 0
        {
            return Err(ConfigError::Capacity);
        }
        if self.mfa_embed == 0
            || self.mfa_heads == 0
            || self.mfa_points == 0
            || self.mfa_layers == 0
            || self.mfa_ffn == 0
            || self.mfa_embed % self.mfa_heads != 0
            || self.mfa_embed % 2 != 0
            || self.mfa_layers > MAX_MFA_LAYERS
            || self.bev_cells() > u32::MAX as usize
        {
            return Err(ConfigError::Mfa);
        }
        if !self.image.consistent(self) {
            return Err(ConfigError::Image);
        }
        if !self.head.is_valid(self.bev_cell_m) {
            return Err(ConfigError::Head);
        }
        if !self.temporal.is_valid() {
            return Err(ConfigError::Temporal);
        }
        Ok(())
    }

    /// True when [`ModelConfig::check`] passes (usable in `const` assertions).
    pub const fn is_consistent(&self) -> bool {
        self.check().is_ok()
    }

    /// Fingerprint of every dimension (FNV-1a, 64 bit). A weight blob records the fingerprint
    /// of the configuration it was converted for; the engine refuses any other. `mfa_top_k`,
    /// the temporal mode, the head's decode parameters and the name are excluded: the weights
    /// do not depend on them.
    pub const fn fingerprint(&self) -> u64 {
        let mut h = Fnv::new();
        h = h.usize(self.cameras).usize(self.raw_image_w).usize(self.raw_image_h);
        h = h.usize(self.image_h).usize(self.image_w).usize(self.feature_stride);
        h = h.usize(self.neck_channels).usize(self.depth_mid_channels);
        h = h.usize(self.context_channels).usize(self.depth_bins);
        h = h.f32(self.depth_min_m).f32(self.depth_step_m);
        h = h.usize(self.radar_points_per_camera).usize(self.radar_sweeps);
        h = h.usize(self.pillar_width_px).f32(self.pillar_depth_m);
        h = h.usize(self.max_points_per_pillar).usize(self.max_pillars);
        h = h.usize(self.pfn_channels[0]).usize(self.pfn_channels[1]);
        let mut k = 0;
        while k < 3 {
            h = h.usize(self.second_channels[k]).usize(self.second_layers[k]);
            k += 1;
        }
        h = h.usize(self.radar_fpn_channels).usize(self.radar_head_mid_channels);
        h = h.f32(self.rcs_mean).f32(self.rcs_std).f32(self.speed_mean).f32(self.speed_std);
        h = h.usize(self.bev_x).usize(self.bev_y).f32(self.bev_cell_m).f32(self.bev_min_m);
        h = h.f32(self.z_min_m).f32(self.z_max_m);
        h = h.usize(self.mfa_embed).usize(self.mfa_heads).usize(self.mfa_points);
        h = h.usize(self.mfa_layers).usize(self.mfa_ffn);
        let words = self.image.fingerprint_words();
        let mut i = 0;
        while i < words.len() {
            h = h.u32(words[i]);
            i += 1;
        }
        // Head: the fields that shape weights (decode parameters, like `mfa_top_k`, do not).
        let hd = &self.head;
        h = h.usize(hd.trunk_channels).usize(hd.neck_channels);
        h = h.usize(hd.shared_channels).usize(hd.task_mid_channels);
        let mut t = 0;
        while t < crate::stages::head::HEAD_TASKS {
            h = h.usize(hd.task_classes[t]);
            t += 1;
        }
        h = h.usize(self.temporal.frames).usize(self.temporal.keyframe_stride);
        h.0
    }
}

/// `v > 0` (false for NaN).
const fn positive(v: f32) -> bool {
    v > 0.0
}

/// FNV-1a 64 in `const fn` form.
#[derive(Clone, Copy)]
struct Fnv(u64);

impl Fnv {
    const fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    const fn u32(self, v: u32) -> Self {
        let mut h = self.0;
        let bytes = v.to_le_bytes();
        let mut i = 0;
        while i < 4 {
            h ^= bytes[i] as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
            i += 1;
        }
        Fnv(h)
    }
    const fn usize(self, v: usize) -> Self {
        self.u32(v as u32)
    }
    const fn f32(self, v: f32) -> Self {
        self.u32(v.to_bits())
    }
}

/// CRN-R18 (CRN-SPEC §1–§4): 6 cameras, 256×704 input, 16×44 features, C = 80, D = 70 over
/// [2, 58) m, radar canvas 140×88, 128×128 BEV at 0.8 m (±51.2 m).
pub const CRN_R18: ModelConfig = ModelConfig {
    name: "crn-r18",
    cameras: 6,
    raw_image_w: 1600,
    raw_image_h: 900,
    image_h: 256,
    image_w: 704,
    feature_stride: 16,
    neck_channels: 256,
    depth_mid_channels: 256,
    context_channels: 80,
    depth_bins: 70,
    depth_min_m: 2.0,
    depth_step_m: 0.8,
    radar_points_per_camera: 1536,
    radar_sweeps: 6,
    pillar_width_px: 8,
    pillar_depth_m: 0.4,
    max_points_per_pillar: 8,
    max_pillars: 1024,
    pfn_channels: [16, 64],
    second_channels: [64, 128, 256],
    second_layers: [2, 3, 3],
    radar_fpn_channels: 64,
    radar_head_mid_channels: 96,
    rcs_mean: 4.783,
    rcs_std: 7.576,
    speed_mean: 0.677,
    speed_std: 1.976,
    bev_x: 128,
    bev_y: 128,
    bev_cell_m: 0.8,
    bev_min_m: -51.2,
    z_min_m: -5.0,
    z_max_m: 3.0,
    mfa_embed: 128,
    mfa_heads: 4,
    mfa_points: 4,
    mfa_layers: 6,
    mfa_ffn: 256,
    mfa_top_k: 0,
    image: ImageConfig::R18,
    head: crate::stages::head::HEAD_R18,
    temporal: crate::stages::temporal::TEMPORAL_R18,
};

/// `cfg` with temporal fusion in `mode`. The fingerprint is unchanged (the mode does not
/// change the weights).
pub const fn with_temporal_mode(cfg: &ModelConfig, mode: TemporalMode) -> ModelConfig {
    let mut c = *cfg;
    c.temporal.mode = mode;
    c
}

/// `cfg` with MFA on the `top_k` cells of highest confidence (0 = dense). The fingerprint is
/// unchanged, so the same weight blob serves every choice.
pub const fn with_top_k(cfg: &ModelConfig, top_k: usize) -> ModelConfig {
    ModelConfig { mfa_top_k: top_k, ..*cfg }
}

/// Top-k of the paper's long-range experiment (CRN-SPEC §11, §12.1).
pub const SPARSE_TOP_K: usize = 4096;

/// The range family of CRN-SPEC §12.2: cell size 0.8 m, X = Y = 2R / 0.8, D = round(70·R/51.2),
/// radar canvas rows 2·D.
pub const fn range_config(name: &'static str, range_m: f32) -> ModelConfig {
    let cells = (2.0 * range_m / 0.8 + 0.5) as usize;
    let depth_bins = (70.0 * range_m / 51.2 + 0.5) as usize;
    ModelConfig { name, depth_bins, bev_x: cells, bev_y: cells, bev_min_m: -range_m, ..CRN_R18 }
}

/// 51.2 m: identical dimensions to [`CRN_R18`] (128×128, D = 70).
pub const CRN_R18_RANGE_51: ModelConfig = range_config("crn-r18-51m", 51.2);
/// 76.8 m: 192×192 BEV, D = 105, radar canvas 210×88.
pub const CRN_R18_RANGE_77: ModelConfig = range_config("crn-r18-77m", 76.8);
/// 102.4 m: 256×256 BEV, D = 140, radar canvas 280×88.
pub const CRN_R18_RANGE_102: ModelConfig = range_config("crn-r18-102m", 102.4);
/// 153.6 m: 384×384 BEV, D = 210, radar canvas 420×88.
pub const CRN_R18_RANGE_154: ModelConfig = range_config("crn-r18-154m", 153.6);
/// 204.8 m: 512×512 BEV, D = 280, radar canvas 560×88.
pub const CRN_R18_RANGE_205: ModelConfig = range_config("crn-r18-205m", 204.8);

/// A configuration small enough for a microcontroller, with every stage of CRN-R18 at reduced
/// width: 6 cameras, 64×176 input (4×11 features at stride 16), neck 32 ch, DepthNet mid 32,
/// C = 16, D = 14 over [2, 13.2) m, radar canvas 28×22, 128 points and 128 pillars per camera,
/// PFN 8/16, SECOND 16/32/64 with one extra conv per stage, radar FPN 8 per branch, head mid 24,
/// BEV 32×32 at 0.8 m (±12.8 m); MFA embed 32 (4 heads of 8 channels), K = 4, 2 layers, FFN 64,
/// dense ([`TINY_SPARSE`]: top-k 256 of the 1024 cells); image stream ResNet-18 of base width 8
/// with 8-channel neck branches, raw 1600×900 resized by 0.11 to 176×99, rows 35..99 kept.
/// dense ([`TINY_SPARSE`]: top-k 256 of the 1024 cells); head trunk B0 = 16, neck 16 per
/// branch, shared and task-head mid 16, decode parameters of CRN-R18.
pub const TINY: ModelConfig = ModelConfig {
    name: "tiny",
    cameras: 6,
    raw_image_w: 1600,
    raw_image_h: 900,
    image_h: 64,
    image_w: 176,
    feature_stride: 16,
    neck_channels: 32,
    depth_mid_channels: 32,
    context_channels: 16,
    depth_bins: 14,
    depth_min_m: 2.0,
    depth_step_m: 0.8,
    radar_points_per_camera: 128,
    radar_sweeps: 6,
    pillar_width_px: 8,
    pillar_depth_m: 0.4,
    max_points_per_pillar: 8,
    max_pillars: 128,
    pfn_channels: [8, 16],
    second_channels: [16, 32, 64],
    second_layers: [1, 1, 1],
    radar_fpn_channels: 8,
    radar_head_mid_channels: 24,
    rcs_mean: 4.783,
    rcs_std: 7.576,
    speed_mean: 0.677,
    speed_std: 1.976,
    bev_x: 32,
    bev_y: 32,
    bev_cell_m: 0.8,
    bev_min_m: -12.8,
    z_min_m: -5.0,
    z_max_m: 3.0,
    mfa_embed: 32,
    mfa_heads: 4,
    mfa_points: 4,
    mfa_layers: 2,
    mfa_ffn: 64,
    mfa_top_k: 0,
    image: ImageConfig {
        backbone: Backbone::ResNet18,
        base_width: 8,
        neck_branch_channels: 8,
        resize_scale: 0.11,
        crop_top: 35,
    },
    head: crate::stages::head::HEAD_TINY,
    temporal: crate::stages::temporal::TEMPORAL_TINY,
};

/// CRN-R18 with a single camera (FRONT_LEFT): every stage at full size per camera, one camera's
/// work per frame. Used for full-size checks that must stay fast (the f64 reference, firmware
/// under emulation).
///
/// Temporal fusion is reduced to the current frame (S = 1: reduce_conv E → E, no past-frame
/// rings beyond one frame), because the four-frame stack and the seven-frame feature ring
/// (47 MB) would push the aarch64 firmware image past QEMU's 128 MiB.
pub const CRN_R18_ONE_CAMERA: ModelConfig = ModelConfig {
    name: "crn-r18-1cam",
    cameras: 1,
    temporal: TemporalConfig { frames: 1, keyframe_stride: 1, mode: TemporalMode::Exact },
    ..CRN_R18
};

/// [`CRN_R18_ONE_CAMERA`] with sparse MFA on 4096 cells: what the AArch64 firmware runs at full
/// size under emulation (dense MFA alone costs ≈ 78 G instructions there).
pub const CRN_R18_ONE_CAMERA_SPARSE: ModelConfig =
    sparse("crn-r18-1cam-sparse", &CRN_R18_ONE_CAMERA, SPARSE_TOP_K);

/// Sparse variant of `cfg` under another name.
const fn sparse(name: &'static str, cfg: &ModelConfig, top_k: usize) -> ModelConfig {
    ModelConfig { name, ..with_top_k(cfg, top_k) }
}

/// [`CRN_R18`] with sparse MFA on the 4096 most confident cells (of 16,384).
pub const CRN_R18_SPARSE: ModelConfig = sparse("crn-r18-sparse", &CRN_R18, SPARSE_TOP_K);
/// [`CRN_R18_RANGE_77`], sparse MFA on 4096 of 36,864 cells.
pub const CRN_R18_RANGE_77_SPARSE: ModelConfig =
    sparse("crn-r18-77m-sparse", &CRN_R18_RANGE_77, SPARSE_TOP_K);
/// [`CRN_R18_RANGE_102`], sparse MFA on 4096 of 65,536 cells (the paper's setting).
pub const CRN_R18_RANGE_102_SPARSE: ModelConfig =
    sparse("crn-r18-102m-sparse", &CRN_R18_RANGE_102, SPARSE_TOP_K);
/// [`CRN_R18_RANGE_154`], sparse MFA on 4096 of 147,456 cells.
pub const CRN_R18_RANGE_154_SPARSE: ModelConfig =
    sparse("crn-r18-154m-sparse", &CRN_R18_RANGE_154, SPARSE_TOP_K);
/// [`CRN_R18_RANGE_205`], sparse MFA on 4096 of 262,144 cells.
pub const CRN_R18_RANGE_205_SPARSE: ModelConfig =
    sparse("crn-r18-205m-sparse", &CRN_R18_RANGE_205, SPARSE_TOP_K);
/// [`TINY`] with sparse MFA on 256 of its 1024 cells.
pub const TINY_SPARSE: ModelConfig = sparse("tiny-sparse", &TINY, 256);

/// CRN-R50 (CRN-SPEC §1, §2, §7): ResNet-50 image backbone with 128-channel neck branches
/// (neck 512), SECOND layer_nums 3, 5, 5 with 128-channel radar FPN branches (384), head
/// trunk B0 = 160; everything else as [`CRN_R18`]. The radar prediction heads use 192 mid
/// channels (half their 384 inputs, as R18's 96 of 192): the spec does not list them, and this
/// choice is the one that reproduces the released model's 61.4 M parameters (CRN-SPEC §8;
/// 96 would give 60.8 M) — tested in `weights::manifest`.
pub const CRN_R50: ModelConfig = ModelConfig {
    name: "crn-r50",
    neck_channels: 512,
    second_layers: [3, 5, 5],
    radar_fpn_channels: 128,
    radar_head_mid_channels: 192,
    image: crate::stages::image::ImageConfig {
        backbone: Backbone::ResNet50,
        neck_branch_channels: 128,
        ..crate::stages::image::ImageConfig::R18
    },
    head: HeadConfig { trunk_channels: 160, ..crate::stages::head::HEAD_R18 },
    ..CRN_R18
};

/// Every shipped configuration, in the order `crn plan` lists them.
pub const ALL_CONFIGS: [&ModelConfig; 16] = [
    &CRN_R18,
    &CRN_R50,
    &CRN_R18_ONE_CAMERA,
    &CRN_R18_RANGE_51,
    &CRN_R18_RANGE_77,
    &CRN_R18_RANGE_102,
    &CRN_R18_RANGE_154,
    &CRN_R18_RANGE_205,
    &TINY,
    &CRN_R18_SPARSE,
    &CRN_R18_RANGE_77_SPARSE,
    &CRN_R18_RANGE_102_SPARSE,
    &CRN_R18_RANGE_154_SPARSE,
    &CRN_R18_RANGE_205_SPARSE,
    &TINY_SPARSE,
    &CRN_R18_ONE_CAMERA_SPARSE,
];

/// [`TINY`] with a ResNet-50 image backbone (Bottleneck blocks of base width 8: layer outputs
/// 32, 64, 128, 256): the small ResNet-50 configuration of the tests and of
/// `crn report fidelity --config tiny-r50`. Not a shipped configuration (not in
/// [`ALL_CONFIGS`]); [`by_name`] finds it ([`TEST_CONFIGS`]).
pub const TINY_R50: ModelConfig = ModelConfig {
    name: "tiny-r50",
    image: ImageConfig { backbone: Backbone::ResNet50, ..TINY.image },
    ..TINY
};

/// Configurations for tests and reports only, found by [`by_name`] after [`ALL_CONFIGS`].
pub const TEST_CONFIGS: [&ModelConfig; 1] = [&TINY_R50];

/// Looks a shipped (or test, [`TEST_CONFIGS`]) configuration up by its name.
pub fn by_name(name: &str) -> Option<&'static ModelConfig> {
    ALL_CONFIGS.iter().chain(TEST_CONFIGS.iter()).copied().find(|c| c.name == name)
}

const _: () = {
    let mut i = 0;
    while i < ALL_CONFIGS.len() {
        assert!(ALL_CONFIGS[i].is_consistent());
        i += 1;
    }
    assert!(TINY_R50.is_consistent());
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn r18_shapes_match_the_spec() {
        let c = &CRN_R18;
        assert_eq!((c.feat_h(), c.feat_w()), (16, 44));
        assert_eq!((c.radar_rows(), c.radar_cols()), (140, 88));
        assert_eq!(c.second_hw(1), (70, 44));
        assert_eq!(c.second_hw(2), (35, 22));
        assert_eq!(c.bev_channels(), 160);
        assert_eq!(c.frustum_columns(), 3080);
        assert!((c.depth_max_m() - 58.0).abs() < 1e-4);
        assert!((c.ida_scale() - 0.44).abs() < 1e-7);
        assert_eq!(c.ida_crop_top(), 140.0);
    }

    #[test]
    fn range_family_follows_section_12_2() {
        let expect = [(128, 70), (192, 105), (256, 140), (384, 210), (512, 280)];
        let got = [
            &CRN_R18_RANGE_51,
            &CRN_R18_RANGE_77,
            &CRN_R18_RANGE_102,
            &CRN_R18_RANGE_154,
            &CRN_R18_RANGE_205,
        ];
        for (c, (cells, d)) in got.iter().zip(expect) {
            assert_eq!((c.bev_x, c.bev_y, c.depth_bins), (cells, cells, d), "{}", c.name);
            assert_eq!(c.radar_rows(), 2 * d);
            assert!(c.check().is_ok());
        }
        assert_eq!(CRN_R18_RANGE_51.fingerprint(), CRN_R18.fingerprint());
        assert_ne!(CRN_R18_RANGE_77.fingerprint(), CRN_R18.fingerprint());
    }

    #[test]
    fn inconsistent_configs_are_rejected() {
        let bad = ModelConfig { depth_bins: 71, ..CRN_R18 };
        assert!(bad.check().is_ok(), "odd D: the deblock output is cropped by one row");
        let bad = ModelConfig { image_w: 700, ..CRN_R18 };
        assert_eq!(bad.check(), Err(ConfigError::ImageSize));
        let bad = ModelConfig { cameras: 0, ..CRN_R18 };
        assert_eq!(bad.check(), Err(ConfigError::CameraCount));
        let bad = ModelConfig { pillar_width_px: 16, ..CRN_R18 };
        assert_eq!(bad.check(), Err(ConfigError::RadarCanvas));
        let bad = ModelConfig { max_pillars: 70_000, ..CRN_R18 };
        assert_eq!(bad.check(), Err(ConfigError::Capacity));
    }

    #[test]
    fn top_k_is_not_in_the_fingerprint_but_mfa_dims_are() {
        assert_eq!(CRN_R18_SPARSE.fingerprint(), CRN_R18.fingerprint());
        assert_eq!(with_top_k(&CRN_R18_RANGE_102, 1024).fingerprint(), CRN_R18_RANGE_102.fingerprint());
        assert_eq!(TINY_SPARSE.fingerprint(), TINY.fingerprint());
        assert_ne!(ModelConfig { mfa_layers: 5, ..CRN_R18 }.fingerprint(), CRN_R18.fingerprint());
        assert_ne!(ModelConfig { mfa_ffn: 128, ..CRN_R18 }.fingerprint(), CRN_R18.fingerprint());
        assert_eq!((CRN_R18.mfa_head_dim(), CRN_R18.mfa_offsets(), CRN_R18.mfa_logits()), (32, 64, 32));
        assert_eq!((CRN_R18.mfa_queries(), CRN_R18_SPARSE.mfa_queries()), (16_384, 4096));
        assert_eq!(with_top_k(&TINY, 5000).mfa_queries(), 1024);
        assert!(!CRN_R18.mfa_sparse() && CRN_R18_SPARSE.mfa_sparse());
        assert_eq!(ModelConfig { mfa_embed: 30, ..CRN_R18 }.check(), Err(ConfigError::Mfa));
        assert_eq!(ModelConfig { mfa_layers: 9, ..CRN_R18 }.check(), Err(ConfigError::Mfa));
        assert_eq!(ModelConfig { mfa_heads: 0, ..CRN_R18 }.check(), Err(ConfigError::Mfa));
    }

    #[test]
    fn tiny_is_consistent_and_small() {
        assert!(TINY.check().is_ok());
        assert_eq!((TINY.feat_h(), TINY.feat_w()), (4, 11));
        assert_eq!((TINY.radar_rows(), TINY.radar_cols()), (28, 22));
        assert_eq!(by_name("tiny"), Some(&TINY));
    }
}
