//! Geometry: calibration inversion and the frustum → BEV lookup tables (CRN-SPEC §4,
//! docs/front-half-rules.md). All geometry is computed once, in f64, from the f32 calibration.

use crate::arena::{cast_mut, Arena};
use crate::config::{ModelConfig, MAX_CAMERAS};
use crate::error::{Error, Result};
use crate::input::CameraCalib;
use crate::kernels::check_len;
use crate::plan::{mask_words, BufferId};

/// Determinant magnitude below which a matrix is treated as singular.
pub const SINGULAR_EPS: f64 = 1e-12;

/// Inverse of a 4×4 f64 matrix by Gauss–Jordan elimination with partial pivoting; `None` when
/// singular (|pivot product| < [`SINGULAR_EPS`]) or not finite.
pub fn invert4(m: &[[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    let mut a = *m;
    let mut inv = [[0.0f64; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let mut det = 1.0f64;
    for col in 0..4 {
        let mut piv = col;
        for r in col + 1..4 {
            if a[r][col].abs() > a[piv][col].abs() {
                piv = r;
            }
        }
        // Written as a negated comparison so that a NaN pivot also returns `None`.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(a[piv][col].abs() > 0.0) {
            return None;
        }
        if piv != col {
            a.swap(piv, col);
            inv.swap(piv, col);
            det = -det;
        }
        let p = a[col][col];
        det *= p;
        for c in 0..4 {
            a[col][c] /= p;
            inv[col][c] /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                if f != 0.0 {
                    for c in 0..4 {
                        a[r][c] -= f * a[col][c];
                        inv[r][c] -= f * inv[col][c];
                    }
                }
            }
        }
    }
    let finite = inv.iter().flatten().all(|v| v.is_finite());
    (det.abs() >= SINGULAR_EPS && finite).then_some(inv)
}

/// Widens a 4×4 f32 matrix.
pub fn widen4(m: &[[f32; 4]; 4]) -> [[f64; 4]; 4] {
    let mut o = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            o[r][c] = m[r][c] as f64;
        }
    }
    o
}

/// Intrinsics padded to 4×4 (K₄).
pub fn pad_intrinsics(k: &[[f32; 3]; 3]) -> [[f64; 4]; 4] {
    let mut o = [[0.0; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            o[r][c] = k[r][c] as f64;
        }
    }
    o[3][3] = 1.0;
    o
}

/// 4×4 · 4-vector in f64.
pub fn mul4v(m: &[[f64; 4]; 4], v: [f64; 4]) -> [f64; 4] {
    let mut o = [0.0; 4];
    for (r, out) in o.iter_mut().enumerate() {
        *out = m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2] + m[r][3] * v[3];
    }
    o
}

/// 4×4 · 4×4 in f64.
pub fn mul4(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut o = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            o[r][c] = a[r][0] * b[0][c] + a[r][1] * b[1][c] + a[r][2] * b[2][c] + a[r][3] * b[3][c];
        }
    }
    o
}

/// What the radar projection of one camera needs, derived once from its calibration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraProjection {
    /// Ego → camera (inverse of `cam_to_ego`), f64.
    pub ego_to_cam: [[f64; 4]; 4],
    /// Intrinsics K, f64.
    pub intrinsics: [[f64; 3]; 3],
    /// The ida matrix as given (applied in f32, step by step).
    pub ida: [[f32; 4]; 4],
}

impl CameraProjection {
    /// Validates and inverts one camera's calibration.
    pub fn new(calib: &CameraCalib, camera: usize) -> Result<Self> {
        let cam = camera as u8;
        if !calib.is_finite() {
            return Err(Error::CalibrationNonFinite { camera: cam });
        }
        let ego_to_cam =
            invert4(&widen4(&calib.cam_to_ego)).ok_or(Error::CalibrationSingular { camera: cam })?;
        invert4(&pad_intrinsics(&calib.intrinsics)).ok_or(Error::CalibrationSingular { camera: cam })?;
        invert4(&widen4(&calib.ida)).ok_or(Error::CalibrationSingular { camera: cam })?;
        let mut k = [[0.0; 3]; 3];
        for (row, src) in k.iter_mut().zip(&calib.intrinsics) {
            for (v, &s) in row.iter_mut().zip(src) {
                *v = s as f64;
            }
        }
        Ok(CameraProjection { ego_to_cam, intrinsics: k, ida: calib.ida })
    }
}

/// Per-camera frustum geometry in f64: the inverse ida and `cam_to_ego · K₄⁻¹`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct FrustumGeometry {
    ida_inv: [[f64; 4]; 4],
    /// `cam_to_ego · K₄⁻¹`, multiplied once (the reference's `combine` matrix).
    cam_ray_to_ego: [[f64; 4]; 4],
}

impl FrustumGeometry {
    /// Validates one camera's calibration (errors name `camera`) and derives the matrices.
    fn new(calib: &CameraCalib, camera: usize) -> Result<Self> {
        // Same validation as the radar projection: non-finite first, then each inverse.
        CameraProjection::new(calib, camera)?;
        let singular = Error::CalibrationSingular { camera: camera as u8 };
        let ida_inv = invert4(&widen4(&calib.ida)).ok_or(singular)?;
        let k_inv = invert4(&pad_intrinsics(&calib.intrinsics)).ok_or(singular)?;
        let cam_ray_to_ego = mul4(&widen4(&calib.cam_to_ego), &k_inv);
        if !cam_ray_to_ego.iter().flatten().all(|v| v.is_finite()) {
            return Err(singular);
        }
        Ok(FrustumGeometry { ida_inv, cam_ray_to_ego })
    }

    /// Ego point of the network-input pixel `(u, v)` at depth `depth` (docs/front-half-rules.md):
    /// `(u0, v0) = ida⁻¹·(u, v, depth, 1)`, `p = (u0·depth, v0·depth, depth, 1)`,
    /// `X = (cam_to_ego·K₄⁻¹)·p`.
    fn point(&self, u: f32, v: f32, depth: f32) -> [f64; 3] {
        let d = depth as f64;
        let raw = mul4v(&self.ida_inv, [u as f64, v as f64, d, 1.0]);
        let x = mul4v(&self.cam_ray_to_ego, [raw[0] * d, raw[1] * d, d, 1.0]);
        [x[0], x[1], x[2]]
    }
}

/// Frustum column coordinate `u_w = f32(w·(image_w − 1)/(W − 1))` (computed in f64, rounded
/// once to f32; `0` when W = 1).
pub fn frustum_u(cfg: &ModelConfig, w: usize) -> f32 {
    linspace_f32(w, cfg.image_w, cfg.feat_w())
}

/// Frustum row coordinate `v_h = f32(h·(image_h − 1)/(H − 1))` (f64, rounded once to f32).
pub fn frustum_v(cfg: &ModelConfig, h: usize) -> f32 {
    linspace_f32(h, cfg.image_h, cfg.feat_h())
}

/// Depth of bin `k`: `d_k = f32(depth_min + depth_step·k)`, with the config's f32 values
/// widened to f64 and one rounding to f32 at the end.
pub fn depth_bin(cfg: &ModelConfig, k: usize) -> f32 {
    (cfg.depth_min_m as f64 + cfg.depth_step_m as f64 * k as f64) as f32
}

fn linspace_f32(i: usize, pixels: usize, steps: usize) -> f32 {
    if steps <= 1 {
        return 0.0;
    }
    ((i as f64 * (pixels as f64 - 1.0)) / (steps as f64 - 1.0)) as f32
}

/// The validity test of V: `z_min < z < z_max`, strict on both sides, bounds widened from f32.
pub fn z_inside(cfg: &ModelConfig, z: f64) -> bool {
    z > cfg.z_min_m as f64 && z < cfg.z_max_m as f64
}

/// Ego-frame point of frustum point (depth bin `d`, row `h`, column `w`) of one camera, in f64
/// (for tests and reports). Errors: invalid calibration (reported as camera 0), or an index out
/// of range ([`Error::ShapeMismatch`] naming the bound and the index).
pub fn frustum_point(
    cfg: &ModelConfig,
    calib: &CameraCalib,
    d: usize,
    h: usize,
    w: usize,
) -> Result<[f64; 3]> {
    for (index, bound) in [(d, cfg.depth_bins), (h, cfg.feat_h()), (w, cfg.feat_w())] {
        if index >= bound {
            return Err(Error::ShapeMismatch { expected: bound, got: index });
        }
    }
    let g = FrustumGeometry::new(calib, 0)?;
    Ok(g.point(frustum_u(cfg, w), frustum_v(cfg, h), depth_bin(cfg, d)))
}

/// BEV cell `(iy, ix)` of an ego point: `ix = trunc((x − bev_min)/cell)`, likewise `iy`, with
/// `bev_min`, `cell` the config's f32 values widened. Truncation toward zero means
/// `x ∈ (bev_min − cell, bev_min)` lands in cell 0; `None` when outside `[0, X) × [0, Y)` or
/// not finite.
pub fn bev_cell(cfg: &ModelConfig, x: f64, y: f64) -> Option<(usize, usize)> {
    let min = cfg.bev_min_m as f64;
    let cell = cfg.bev_cell_m as f64;
    let ix = truncated_index((x - min) / cell, cfg.bev_x)?;
    let iy = truncated_index((y - min) / cell, cfg.bev_y)?;
    Some((iy, ix))
}

/// `trunc(f)` when it lies in `[0, n)`, i.e. `f ∈ (−1, n)`; NaN fails both comparisons.
fn truncated_index(f: f64, n: usize) -> Option<usize> {
    if f > -1.0 && f < n as f64 {
        // In (−1, n): the cast truncates toward zero (−0.5 → 0) and cannot saturate.
        Some(f as usize)
    } else {
        None
    }
}

/// How the frustum points are rounded before the validity mask V and the BEV cells are taken
/// from them (docs/front-half-rules.md, "Geometry rule").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GeometryRule {
    /// The points in f64 and the cell index `trunc((x − bev_min)/cell)` in f64 (the default).
    #[default]
    Exact,
    /// The reference implementation's rule (CRN-SPEC §13), which a network trained with the
    /// reference code saw: every ego-frame point rounded to f16 (via f32, as PyTorch's
    /// `.half()` of a double tensor rounds), V from the rounded z, and the cell index in f32:
    /// `trunc(f32(f32(x₁₆) − o) / f32(cell))` with `o = f32(f32(bev_min + cell/2) − f32(cell)/2)`
    /// (the reference's `voxel_coord − voxel_size/2`).
    ReferenceFp16,
}

impl GeometryRule {
    /// The name used on the command line (`exact`, `reference-fp16`).
    pub const fn name(self) -> &'static str {
        match self {
            GeometryRule::Exact => "exact",
            GeometryRule::ReferenceFp16 => "reference-fp16",
        }
    }

    /// The rule of a command-line name.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "exact" => Some(GeometryRule::Exact),
            "reference-fp16" => Some(GeometryRule::ReferenceFp16),
            _ => None,
        }
    }

    /// The point the rule uses: unchanged, or each coordinate rounded to f16 (through f32).
    pub fn round(self, p: [f64; 3]) -> [f64; 3] {
        match self {
            GeometryRule::Exact => p,
            GeometryRule::ReferenceFp16 => p.map(|v| half::f16::from_f32(v as f32).to_f64()),
        }
    }

    /// BEV cell `(iy, ix)` of a point already [`GeometryRule::round`]ed.
    pub fn cell(self, cfg: &ModelConfig, x: f64, y: f64) -> Option<(usize, usize)> {
        match self {
            GeometryRule::Exact => bev_cell(cfg, x, y),
            GeometryRule::ReferenceFp16 => {
                let size = cfg.bev_cell_m;
                let centre = (cfg.bev_min_m as f64 + size as f64 / 2.0) as f32;
                let origin = centre - size / 2.0;
                let ix = truncated_index(((x as f32 - origin) / size) as f64, cfg.bev_x)?;
                let iy = truncated_index(((y as f32 - origin) / size) as f64, cfg.bev_y)?;
                Some((iy, ix))
            }
        }
    }
}

/// Bit `index` of a packed mask (bit `i` is bit `i % 32` of word `i / 32`); false when the
/// index lies beyond the mask.
#[inline]
pub fn v_bit(mask_words: &[u32], index: usize) -> bool {
    mask_words.get(index / 32).is_some_and(|w| (w >> (index % 32)) & 1 == 1)
}

#[inline]
fn set_bit(mask_words: &mut [u32], index: usize) {
    if let Some(w) = mask_words.get_mut(index / 32) {
        *w |= 1 << (index % 32);
    }
}

/// Summary of one lookup-table build (all cameras).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LutStats {
    /// Frustum columns (n, d, w) whose cell lies inside the BEV grid.
    pub columns_in_grid: u32,
    /// Frustum columns outside the grid (never pooled).
    pub columns_dropped: u32,
    /// Frustum points (n, d, h, w) with V = 1.
    pub valid_points: u32,
    /// BEV cells with a non-zero count.
    pub cells_hit: u32,
}

/// [`Step::Lut`](crate::plan::Step::Lut): builds every lookup table from the calibration
/// (CRN-SPEC §4, docs/front-half-rules.md), in f64.
///
/// Layout of the tables (all in the arena, alive for the whole run):
/// - `LutCell` (i32, `[n][d][w]`): BEV cell `iy·X + ix` of column (n, d, w) from its h = 0
///   point, −1 when the column is outside the grid;
/// - `LutVMask` (u32, per camera `mask_words(D·H·W)` words): bit `(d·H + h)·W + w` is V;
/// - `LutAMask` (u32, per camera `mask_words(H·W)` words): bit `h·W + w` is A = any_d V;
/// - `LutCount` (u32, `[Y][X]`): columns of all cameras mapped to each cell;
/// - `LutRecip` (f32, `[Y][X]`): `1 / max(count, 1)` as one correctly rounded f32 division.
///
/// Every camera's calibration is validated before any table is written; errors:
/// [`Error::ShapeMismatch`] when `calib.len() != cfg.cameras`,
/// [`Error::CalibrationNonFinite`] / [`Error::CalibrationSingular`] naming the camera.
pub fn build_luts(cfg: &ModelConfig, calib: &[CameraCalib], arena: &mut Arena) -> Result<LutStats> {
    build_luts_with(cfg, calib, GeometryRule::Exact, arena)
}

/// [`build_luts`] under a [`GeometryRule`].
pub fn build_luts_with(
    cfg: &ModelConfig,
    calib: &[CameraCalib],
    rule: GeometryRule,
    arena: &mut Arena,
) -> Result<LutStats> {
    cfg.check()?;
    check_len(cfg.cameras, calib.len())?;
    let mut geometry = [None; MAX_CAMERAS];
    for (cam, (slot, c)) in geometry.iter_mut().zip(calib).enumerate() {
        *slot = Some(FrustumGeometry::new(c, cam)?);
    }
    let (n, dn, hn, wn) = (cfg.cameras, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let v_words = mask_words(dn * hn * wn);
    let a_words = mask_words(hn * wn);
    let [cell_b, v_b, a_b, count_b, recip_b] = arena.views([
        BufferId::LutCell,
        BufferId::LutVMask,
        BufferId::LutAMask,
        BufferId::LutCount,
        BufferId::LutRecip,
    ])?;
    let cells: &mut [i32] = cast_mut(cell_b)?;
    let v_mask: &mut [u32] = cast_mut(v_b)?;
    let a_mask: &mut [u32] = cast_mut(a_b)?;
    let count: &mut [u32] = cast_mut(count_b)?;
    let recip: &mut [f32] = cast_mut(recip_b)?;
    check_len(n * dn * wn, cells.len())?;
    check_len(n * v_words, v_mask.len())?;
    check_len(n * a_words, a_mask.len())?;
    check_len(cfg.bev_cells(), count.len())?;
    check_len(cfg.bev_cells(), recip.len())?;
    v_mask.fill(0);
    a_mask.fill(0);
    count.fill(0);

    let mut stats = LutStats::default();
    let per_cam = cells
        .chunks_exact_mut(dn * wn)
        .zip(v_mask.chunks_exact_mut(v_words))
        .zip(a_mask.chunks_exact_mut(a_words))
        .zip(geometry.iter());
    for (((cam_cells, cam_v), cam_a), g) in per_cam {
        let Some(g) = g else {
            return Err(Error::ShapeMismatch { expected: n, got: calib.len() });
        };
        for d in 0..dn {
            let depth = depth_bin(cfg, d);
            for h in 0..hn {
                let v = frustum_v(cfg, h);
                for w in 0..wn {
                    let p = rule.round(g.point(frustum_u(cfg, w), v, depth));
                    if z_inside(cfg, p[2]) {
                        set_bit(cam_v, (d * hn + h) * wn + w);
                        set_bit(cam_a, h * wn + w);
                        stats.valid_points += 1;
                    }
                    if h == 0 {
                        let slot = cam_cells.get_mut(d * wn + w);
                        match (rule.cell(cfg, p[0], p[1]), slot) {
                            (Some((iy, ix)), Some(slot)) => {
                                let index = iy * cfg.bev_x + ix;
                                *slot = index as i32;
                                if let Some(c) = count.get_mut(index) {
                                    *c = c.saturating_add(1);
                                }
                                stats.columns_in_grid += 1;
                            }
                            (None, Some(slot)) => {
                                *slot = -1;
                                stats.columns_dropped += 1;
                            }
                            (_, None) => {}
                        }
                    }
                }
            }
        }
    }
    for (r, &c) in recip.iter_mut().zip(count.iter()) {
        *r = 1.0 / (c.max(1) as f32);
        if c > 0 {
            stats.cells_hit += 1;
        }
    }
    Ok(stats)
}

/// Temporal fusion (CRN-SPEC §6): the pooling table of a past frame, whose cameras are placed
/// in the *current* ego frame by `past_to_now[n]` (f64, one per camera): global→ego_now ·
/// ego_past→global for a frame with one ego pose, or, with per-camera capture poses, camera
/// n's key capture pose inverted times its past capture pose (the reference's per-camera
/// sensor2keyego, CRN-SPEC §4).
///
/// For camera n the frustum geometry is that of [`build_luts`] with `cam_to_ego` replaced by
/// `past_to_now[n] · cam_to_ego` (multiplied in that order, then times K₄⁻¹); only the h = 0
/// point of each column is used (the cell), exactly as for the current frame, under the same
/// [`GeometryRule`]. Writes `cells` (`[n][d][w]`, −1 outside), `count` and `recip`
/// (`1 / max(count, 1)`, one f32 division) and returns the statistics (`valid_points` is not
/// computed: the masks of a past frame are not rebuilt, see docs/temporal.md).
///
/// Errors as [`build_luts`] (also when `past_to_now` does not hold one matrix per camera),
/// plus [`Error::EgoPoseInvalid`] when a transform is not finite.
pub fn build_past_cells(
    cfg: &ModelConfig,
    calib: &[CameraCalib],
    past_to_now: &[[[f64; 4]; 4]],
    rule: GeometryRule,
    cells: &mut [i32],
    count: &mut [u32],
    recip: &mut [f32],
) -> Result<LutStats> {
    cfg.check()?;
    check_len(cfg.cameras, calib.len())?;
    check_len(cfg.cameras, past_to_now.len())?;
    if !past_to_now.iter().flatten().flatten().all(|v| v.is_finite()) {
        return Err(Error::EgoPoseInvalid);
    }
    let (dn, wn) = (cfg.depth_bins, cfg.feat_w());
    check_len(cfg.cameras * dn * wn, cells.len())?;
    check_len(cfg.bev_cells(), count.len())?;
    check_len(cfg.bev_cells(), recip.len())?;
    let mut geometry = [None; MAX_CAMERAS];
    for (cam, ((slot, c), rel)) in geometry.iter_mut().zip(calib).zip(past_to_now).enumerate() {
        let mut g = FrustumGeometry::new(c, cam)?;
        let singular = Error::CalibrationSingular { camera: cam as u8 };
        let k_inv = invert4(&pad_intrinsics(&c.intrinsics)).ok_or(singular)?;
        let cam_to_now = mul4(rel, &widen4(&c.cam_to_ego));
        g.cam_ray_to_ego = mul4(&cam_to_now, &k_inv);
        if !g.cam_ray_to_ego.iter().flatten().all(|v| v.is_finite()) {
            return Err(Error::EgoPoseInvalid);
        }
        *slot = Some(g);
    }
    count.fill(0);
    let mut stats = LutStats::default();
    let v0 = frustum_v(cfg, 0);
    for (cam_cells, g) in cells.chunks_exact_mut(dn * wn).zip(geometry.iter()) {
        let Some(g) = g else {
            return Err(Error::ShapeMismatch { expected: cfg.cameras, got: calib.len() });
        };
        for (d, row) in cam_cells.chunks_exact_mut(wn).enumerate() {
            let depth = depth_bin(cfg, d);
            for (w, slot) in row.iter_mut().enumerate() {
                let p = rule.round(g.point(frustum_u(cfg, w), v0, depth));
                match rule.cell(cfg, p[0], p[1]) {
                    Some((iy, ix)) => {
                        let index = iy * cfg.bev_x + ix;
                        *slot = index as i32;
                        if let Some(c) = count.get_mut(index) {
                            *c = c.saturating_add(1);
                        }
                        stats.columns_in_grid += 1;
                    }
                    None => {
                        *slot = -1;
                        stats.columns_dropped += 1;
                    }
                }
            }
        }
    }
    for (r, &c) in recip.iter_mut().zip(count.iter()) {
        *r = 1.0 / (c.max(1) as f32);
        if c > 0 {
            stats.cells_hit += 1;
        }
    }
    Ok(stats)
}

#[cfg(test)]
pub(crate) mod test_support {
    //! Shared by the geometry, camera, rvt and pool tests: aligned arenas, a deterministic
    //! LCG, pseudo-random folded weights, a level test camera and a very small config.
    use super::*;
    use crate::config::TINY;
    use crate::plan::{plan, ALIGN};
    use crate::weights::manifest::{layer_ids, layer_spec};
    use crate::weights::ModelWeights;
    use std::vec::Vec;

    /// 64-byte aligned, zero-initialised bytes on the heap.
    pub struct AlignedBytes {
        storage: Vec<u8>,
        offset: usize,
        len: usize,
    }

    impl AlignedBytes {
        pub fn new(len: usize) -> Self {
            let storage = std::vec![0u8; len + ALIGN];
            let offset = (ALIGN - storage.as_ptr() as usize % ALIGN) % ALIGN;
            AlignedBytes { storage, offset, len }
        }
        pub fn for_config(cfg: &ModelConfig) -> Self {
            Self::new(plan(cfg).arena_bytes)
        }
        pub fn bytes_mut(&mut self) -> &mut [u8] {
            &mut self.storage[self.offset..self.offset + self.len]
        }
        pub fn arena(&mut self, cfg: &ModelConfig) -> Arena<'_> {
            Arena::new(&mut self.storage[self.offset..self.offset + self.len], plan(cfg)).unwrap()
        }
    }

    /// Deterministic values in [−1, 1).
    pub struct Lcg(pub u64);

    impl Lcg {
        pub fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
        pub fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
            (0..n).map(|_| self.next() * scale).collect()
        }
    }

    /// Storage for every layer of `cfg` in `ModelWeights::from_lookup` order (weight, bias per
    /// layer), weights scaled by `sqrt(3 / fan_in)` so activations stay O(1).
    pub fn weight_storage(cfg: &ModelConfig, seed: u64) -> Vec<f32> {
        let mut rng = Lcg(seed);
        let mut out = Vec::new();
        for id in layer_ids(cfg) {
            let spec = layer_spec(cfg, id);
            let fan_in = (spec.weight_len() / spec.out_ch).max(1);
            let scale = (3.0 / fan_in as f32).sqrt();
            out.extend(rng.vec(spec.weight_len(), scale));
            out.extend(rng.vec(spec.out_ch, 0.1));
        }
        out
    }

    /// The weights view over [`weight_storage`].
    pub fn weights<'a>(cfg: &ModelConfig, storage: &'a [f32]) -> ModelWeights<'a> {
        let mut offset = 0usize;
        ModelWeights::from_lookup(cfg, |_, shape| {
            let n: usize = shape.iter().product();
            let s = &storage[offset..offset + n];
            offset += n;
            Ok(crate::weights::model::Wt::F32(s))
        })
        .unwrap()
    }

    /// A level camera: K = [[128, 0, cx], [0, 128, cy], [0, 0, 1]]; ida = scale 0.5 then crop
    /// 10 rows (u' = 0.5·u, v' = 0.5·v − 10); cam_to_ego maps camera z → ego x, camera x → ego
    /// −y, camera y → ego −z, then translates by t. Every constant is a dyadic rational, so the
    /// frustum points below are exact in f64.
    pub fn level_camera(cx: f32, cy: f32, t: [f32; 3]) -> CameraCalib {
        CameraCalib {
            intrinsics: [[128.0, 0.0, cx], [0.0, 128.0, cy], [0.0, 0.0, 1.0]],
            cam_to_ego: [
                [0.0, 0.0, 1.0, t[0]],
                [-1.0, 0.0, 0.0, t[1]],
                [0.0, -1.0, 0.0, t[2]],
                [0.0, 0.0, 0.0, 1.0],
            ],
            ida: [[0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, -10.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        }
    }

    /// Two cameras, 32×48 input (H = 2, W = 3 features), D = 2 bins (2.0, 2.8 m), C = 3,
    /// BEV 4×4 cells of 0.8 m over [−1.6, 1.6). Passes `ModelConfig::check`.
    pub const MICRO: ModelConfig = ModelConfig {
        name: "micro",
        cameras: 2,
        image_h: 32,
        image_w: 48,
        neck_channels: 4,
        depth_mid_channels: 4,
        context_channels: 3,
        depth_bins: 2,
        bev_x: 4,
        bev_y: 4,
        bev_min_m: -1.6,
        image: crate::config::ImageConfig { neck_branch_channels: 1, ..TINY.image },
        ..TINY
    };

    /// MICRO's two cameras (cx = 47 puts the optical axis on column w = 1, cy = 51 between
    /// the rows). Camera 0 at t = (−1, 0, 2.4), camera 1 at t = (−3, 0, 2.6); see
    /// `geometry::tests::micro_tables_by_hand` for the tables they give.
    pub fn micro_calib() -> [CameraCalib; 2] {
        [level_camera(47.0, 51.0, [-1.0, 0.0, 2.4]), level_camera(47.0, 51.0, [-3.0, 0.0, 2.6])]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::test_support::*;
    use crate::config::{CRN_R18, TINY};

    fn assert_point(got: [f64; 3], want: [f64; 3]) {
        for k in 0..3 {
            assert!((got[k] - want[k]).abs() < 1e-12, "got {got:?}, want {want:?}");
        }
    }

    #[test]
    fn frustum_constants() {
        // TINY: W = 11 over 176 px → u_w = 17.5·w; H = 4 over 64 px → v_h = 21·h.
        assert_eq!(frustum_u(&TINY, 10), 175.0);
        assert_eq!(frustum_u(&TINY, 3), 52.5);
        assert_eq!(frustum_v(&TINY, 3), 63.0);
        // R18: u_w = w·703/43 rounded once to f32; v_h = 17·h.
        assert_eq!(frustum_u(&CRN_R18, 1), (703.0f64 / 43.0) as f32);
        assert_eq!(frustum_v(&CRN_R18, 15), 255.0);
        // d_k = f32(2 + f64(0.8f32)·k).
        assert_eq!(depth_bin(&CRN_R18, 0), 2.0);
        assert_eq!(depth_bin(&CRN_R18, 5), 6.0);
        assert_eq!(depth_bin(&CRN_R18, 69), (2.0 + 0.8f32 as f64 * 69.0) as f32);
    }

    #[test]
    fn frustum_points_by_hand() {
        // Camera: cx = 175, cy = 83, t = (1.5, 0, 1). Derivation for input pixel (u', v') at
        // depth d: ida⁻¹ gives u0 = 2u', v0 = 2(v' + 10); p = (u0·d, v0·d, d);
        // K⁻¹p = ((u0 − 175)·d/128, (v0 − 83)·d/128, d); the extrinsic gives
        // X = (d + 1.5, −(u0 − 175)·d/128, −(v0 − 83)·d/128 + 1).
        let calib = level_camera(175.0, 83.0, [1.5, 0.0, 1.0]);
        // (d, h, w) = (0, 0, 0): u' = 0, v' = 0, d = 2 → u0 = 0, v0 = 20:
        // X = (3.5, 175·2/128, 63·2/128 + 1) = (3.5, 2.734375, 1.984375).
        let p = frustum_point(&TINY, &calib, 0, 0, 0).unwrap();
        assert_point(p, [3.5, 2.734375, 1.984375]);
        // (5, 3, 10): u' = 175, v' = 63, d = 6 → u0 = 350, v0 = 146:
        // X = (7.5, −175·6/128, −63·6/128 + 1) = (7.5, −8.203125, −1.953125).
        let p = frustum_point(&TINY, &calib, 5, 3, 10).unwrap();
        assert_point(p, [7.5, -8.203125, -1.953125]);
        // (10, 1, 4): u' = 70, v' = 21, d = 10 → u0 = 140, v0 = 62:
        // X = (11.5, 35·10/128, 21·10/128 + 1) = (11.5, 2.734375, 2.640625).
        let p = frustum_point(&TINY, &calib, 10, 1, 4).unwrap();
        assert_point(p, [11.5, 2.734375, 2.640625]);
        // Cells (TINY: bev_min = f32(−12.8), cell = f32(0.8)):
        // (3.5 + 12.8)/0.8 = 20.375 → ix 20; (2.734375 + 12.8)/0.8 = 19.418 → iy 19.
        assert_eq!(bev_cell(&TINY, 3.5, 2.734375), Some((19, 20)));
        // (7.5 + 12.8)/0.8 = 25.375 → 25; (−8.203125 + 12.8)/0.8 = 5.746 → 5.
        assert_eq!(bev_cell(&TINY, 7.5, -8.203125), Some((5, 25)));
        assert!(frustum_point(&TINY, &calib, 14, 0, 0).is_err());
        assert!(frustum_point(&TINY, &calib, 0, 4, 0).is_err());
        assert!(frustum_point(&TINY, &calib, 0, 0, 11).is_err());
    }

    #[test]
    fn truncation_toward_zero_at_the_grid_edges() {
        let c = &CRN_R18;
        // The edges are the config's f32 values widened: bev_min = −51.200000762939453,
        // cell = 0.800000011920929, upper edge bev_min + 128·cell = +51.200000762939453.
        let min = c.bev_min_m as f64;
        let cell = c.bev_cell_m as f64;
        // (−51.6 + 51.2)/0.8 = −0.5 → trunc 0: column 0, not dropped.
        assert_eq!(bev_cell(c, -51.6, 0.0), Some((64, 0)));
        assert_eq!(bev_cell(c, -51.9, -51.9), Some((0, 0)));
        // Just inside the lower band (bev_min − cell, bev_min).
        assert_eq!(bev_cell(c, min - cell + 1e-9, 0.0), Some((64, 0)));
        // x ≤ bev_min − cell (= −52.00000077): (x − min)/cell ≤ −1 → dropped.
        assert_eq!(bev_cell(c, min - cell, 0.0), None);
        assert_eq!(bev_cell(c, -52.1, 0.0), None);
        // x = −52.0 exactly gives −0.99999906: inside the band, column 0 (f32-widened edges).
        assert_eq!(bev_cell(c, -52.0, 0.0), Some((64, 0)));
        // Upper edge strict: x = f32(51.2) widened = min + 128·cell exactly → 128 → dropped.
        assert_eq!(bev_cell(c, 51.2f32 as f64, 0.0), None);
        assert_eq!(bev_cell(c, 0.0, 51.2f32 as f64), None);
        // The f64 literal 51.2 lies 7.6e-7 below that edge: column 127.
        assert_eq!(bev_cell(c, 51.2, 0.0), Some((64, 127)));
        assert_eq!(bev_cell(c, 51.19, 51.19), Some((127, 127)));
        // Centre: (0 + 51.2)/0.8 = 64.
        assert_eq!(bev_cell(c, 0.0, 0.0), Some((64, 64)));
        assert_eq!(bev_cell(c, f64::NAN, 0.0), None);
        assert_eq!(bev_cell(c, 0.0, f64::INFINITY), None);
    }

    #[test]
    fn z_mask_is_strict() {
        assert!(!z_inside(&TINY, 3.0));
        assert!(z_inside(&TINY, 2.999_999_9));
        assert!(!z_inside(&TINY, -5.0));
        assert!(z_inside(&TINY, -4.999_999_9));
        assert!(!z_inside(&TINY, f64::NAN));
        // Through the tables: cy = 20 puts row h = 0 at v0 = 20 = cy, so its points have
        // z = t_z exactly (ego z = −(v0 − cy)·d/128 + t_z).
        let strict = [(3.0f32, false), (2.999_999_8, true), (-5.0, false), (-4.999_999_5, true)];
        for (tz, inside) in strict {
            let calib = [level_camera(87.5, 20.0, [0.0, 0.0, tz]); 6];
            for d in [0, 7, 13] {
                let p = frustum_point(&TINY, &calib[0], d, 0, 3).unwrap();
                assert_eq!(p[2], tz as f64);
            }
            let mut mem = AlignedBytes::for_config(&TINY);
            let mut arena = mem.arena(&TINY);
            build_luts(&TINY, &calib, &mut arena).unwrap();
            let [vb, ab] = arena.views([BufferId::LutVMask, BufferId::LutAMask]).unwrap();
            let (v, a): (&mut [u32], &mut [u32]) = (cast_mut(vb).unwrap(), cast_mut(ab).unwrap());
            let (h, w) = (TINY.feat_h(), TINY.feat_w());
            for d in 0..TINY.depth_bins {
                for x in 0..w {
                    assert_eq!(v_bit(v, (d * h) * w + x), inside, "tz {tz} d {d}");
                }
            }
            for x in 0..w {
                // Camera 5's A bit of row 0.
                let words = mask_words(h * w);
                assert_eq!(v_bit(&a[5 * words..6 * words], x), inside);
            }
        }
    }

    #[test]
    fn tiny_masks_by_hand() {
        // Camera of `frustum_points_by_hand`: z(h) = −(v0(h) − 83)·d/128 + 1 with
        // v0 = 20, 62, 104, 146 for h = 0..3, d_k = 2 + 0.8k, k = 0..13:
        // h0: z = 63d/128 + 1 < 3 ⇔ d < 4.06 → k = 0, 1, 2 (3 bins);
        // h1: z = 21d/128 + 1 < 3 ⇔ d < 12.19 → k ≤ 12 (13 bins);
        // h2: z = −21d/128 + 1 > −5 ⇔ d < 36.6 → all 14;
        // h3: z = −63d/128 + 1 > −5 ⇔ d < 12.19 → k ≤ 12 (13 bins).
        let calib = [level_camera(175.0, 83.0, [1.5, 0.0, 1.0]); 6];
        let mut mem = AlignedBytes::for_config(&TINY);
        let mut arena = mem.arena(&TINY);
        let stats = build_luts(&TINY, &calib, &mut arena).unwrap();
        assert_eq!(stats.valid_points, 6 * 11 * (3 + 13 + 14 + 13));
        let [vb] = arena.views([BufferId::LutVMask]).unwrap();
        let v: &mut [u32] = cast_mut(vb).unwrap();
        let (h, w) = (TINY.feat_h(), TINY.feat_w());
        let valid_bins = [3, 13, 14, 13];
        for (row, &bins) in valid_bins.iter().enumerate() {
            for d in 0..TINY.depth_bins {
                assert_eq!(v_bit(v, (d * h + row) * w + 7), d < bins, "h {row} d {d}");
            }
        }
        // Column cells: x = d + 1.5, y = −(35w − 175)·d/128, grid [−12.8, 12.8).
        // x ≥ 12.8 ⇔ d ≥ 11.3 → k = 12, 13 dropped in every column (x = 13.1, 13.9).
        // |y| = 175d/128 at w = 0, 10: ≥ 13.6 for d = 10, 10.8 (k = 10, 11) → dropped
        // (−13.67 m gives (−13.67 + 12.8)/0.8 = −1.09 < −1); 12.58 m at k = 9 stays.
        // w = 1, 9: |y| = 140d/128 = 11.8 at k = 11 stays. Per camera 11·12 − 4 = 128 columns.
        assert_eq!(stats.columns_in_grid, 6 * 128);
        assert_eq!(stats.columns_dropped, 6 * (11 * 14 - 128));
    }

    #[test]
    fn micro_tables_by_hand() {
        // MICRO: u_w = 23.5w, v_h = 31h, d ∈ {2.0, f32(2.8)}; u0 = 47w, v0 = 62h + 20.
        // X = (d + tx, −(w − 1)·47d/128, −(v0 − 51)·d/128 + tz). Grid x, y ∈ [−1.6, 1.6),
        // cell = trunc((x + 1.6)/0.8).
        // y: d = 2: w = 0, 1, 2 → 0.734, 0, −0.734 → iy 2, 2, 1;
        //    d = 2.8: ±1.028, 0 → iy 3, 2, 0.
        // Camera 0 (tx = −1): x = 1.0 → ix 3 (d = 2); x = 1.8 → dropped (d = 2.8).
        // Camera 1 (tx = −3): x = −1.0 → ix 0; x = −0.2 → ix 1.
        let cfg = &MICRO;
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        let stats = build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        assert_eq!((stats.columns_in_grid, stats.columns_dropped, stats.cells_hit), (9, 3, 7));
        let [cb, vb, ab, nb, rb] = arena
            .views([
                BufferId::LutCell,
                BufferId::LutVMask,
                BufferId::LutAMask,
                BufferId::LutCount,
                BufferId::LutRecip,
            ])
            .unwrap();
        let cells: &mut [i32] = cast_mut(cb).unwrap();
        // [cam][d][w], cell = iy·4 + ix.
        assert_eq!(cells, &[11, 11, 7, -1, -1, -1, 8, 8, 4, 13, 9, 1]);
        let count: &mut [u32] = cast_mut(nb).unwrap();
        let mut want = [0u32; 16];
        for (cell, n) in [(11, 2), (7, 1), (8, 2), (4, 1), (13, 1), (9, 1), (1, 1)] {
            want[cell] = n;
        }
        assert_eq!(count, &want);
        let recip: &mut [f32] = cast_mut(rb).unwrap();
        for (r, &n) in recip.iter().zip(&want) {
            assert_eq!(*r, if n == 2 { 0.5 } else { 1.0 });
        }
        // V: z(h = 0) = 31d/128 + tz, z(h = 1) = −31d/128 + tz.
        // Camera 0 (tz = 2.4): h0: 2.884 (d = 2) in, 3.078 (d = 2.8) out; h1 all in.
        // Camera 1 (tz = 2.6): h0: 3.084, 3.278 out; h1 all in. So A(cam 1, h0) = 0.
        let v: &mut [u32] = cast_mut(vb).unwrap();
        let a: &mut [u32] = cast_mut(ab).unwrap();
        // One word per camera for V (12 bits) and A (6 bits); bit (d·2 + h)·3 + w.
        // Groups of three bits from the low end: (d0 h0), (d0 h1), (d1 h0), (d1 h1).
        assert_eq!(v, &[0b111_000_111_111, 0b111_000_111_000]);
        assert_eq!(a, &[0b111_111, 0b111_000]);
        assert_eq!(stats.valid_points, 9 + 6);
    }

    #[test]
    fn bad_calibrations_name_the_camera() {
        let good = level_camera(175.0, 83.0, [1.5, 0.0, 1.0]);
        let mut mem = AlignedBytes::for_config(&TINY);
        let mut arena = mem.arena(&TINY);
        let mut calib = [good; 6];
        calib[4].intrinsics[0][2] = f32::NAN;
        assert_eq!(build_luts(&TINY, &calib, &mut arena), Err(Error::CalibrationNonFinite { camera: 4 }));
        let mut calib = [good; 6];
        calib[2].cam_to_ego[3][2] = f32::INFINITY;
        assert_eq!(build_luts(&TINY, &calib, &mut arena), Err(Error::CalibrationNonFinite { camera: 2 }));
        let mut calib = [good; 6];
        calib[3].intrinsics[1] = [0.0; 3];
        assert_eq!(build_luts(&TINY, &calib, &mut arena), Err(Error::CalibrationSingular { camera: 3 }));
        let mut calib = [good; 6];
        calib[1].ida[0][0] = 0.0;
        assert_eq!(build_luts(&TINY, &calib, &mut arena), Err(Error::CalibrationSingular { camera: 1 }));
        let mut calib = [good; 6];
        calib[5].cam_to_ego[0] = [0.0; 4];
        assert_eq!(build_luts(&TINY, &calib, &mut arena), Err(Error::CalibrationSingular { camera: 5 }));
        // A near-singular matrix (|det| < 1e-12) is singular too.
        let mut calib = [good; 6];
        calib[0].ida[0][0] = 1e-13;
        assert_eq!(build_luts(&TINY, &calib, &mut arena), Err(Error::CalibrationSingular { camera: 0 }));
        assert_eq!(
            build_luts(&TINY, &[good; 5], &mut arena),
            Err(Error::ShapeMismatch { expected: 6, got: 5 })
        );
        assert!(build_luts(&TINY, &[good; 6], &mut arena).is_ok());
    }

    #[test]
    fn bit_helpers() {
        let mut m = [0u32; 2];
        set_bit(&mut m, 0);
        set_bit(&mut m, 33);
        set_bit(&mut m, 64); // beyond the mask: ignored
        assert_eq!(m, [1, 2]);
        assert!(v_bit(&m, 0) && v_bit(&m, 33) && !v_bit(&m, 1) && !v_bit(&m, 64));
    }

    #[test]
    fn inverse_of_a_rigid_transform() {
        // Rotation of 90° about z plus a translation: inverse is Rᵀ, −Rᵀt.
        let m = [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]];
        let inv = invert4(&m).unwrap();
        let expect =
            [[0.0, 1.0, 0.0, -2.0], [-1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, -3.0], [0.0, 0.0, 0.0, 1.0]];
        for r in 0..4 {
            for c in 0..4 {
                assert!((inv[r][c] - expect[r][c]).abs() < 1e-15);
            }
        }
        let mut s = m;
        s[2] = [0.0; 4];
        assert!(invert4(&s).is_none());
        let mut n = m;
        n[0][0] = f64::NAN;
        assert!(invert4(&n).is_none());
    }
}
