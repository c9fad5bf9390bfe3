//! Pillar voxelization, PillarFeatureNet and scatter (CRN-SPEC §2, §10;
//! `docs/front-half-rules.md` "Voxelization", "PillarFeatureNet and scatter").

use super::project::PV_FEATURES;
use super::{bump, RadarDiag};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::{check_len, Activation};
use crate::pipeline::{NoObserver, Observer};
use crate::stages::head::layer_name;
use crate::weights::manifest::LayerId;
use crate::weights::model::ModelWeights;

/// Calibration key (and observer name) of the PillarFeatureNet's 8-d input, every slot of every
/// pillar (`docs/int8-contract.md` §19: its boundary quantization).
pub const PFN_INPUT_NAME: &str = "radar.pfn_input";

/// Input features of the legacy PillarFeatureNet: `[du, dd, dz, rcs_n, spd_n, du, dd, dz]`.
pub(super) const PFN_IN: usize = 8;

/// Pillar grid indices `(ix, iy, iz)` of a perspective-view point, in f32:
/// `floor(u' / w)`, `floor((depth − depth_min) / pillar_depth)`, `floor(f2 / 2)`.
pub(super) fn cell_of(cfg: &ModelConfig, point: &[f32]) -> (f32, f32, f32) {
    let (u, depth, f2) = match point {
        [u, d, f2, ..] => (*u, *d, *f2),
        _ => (f32::NAN, f32::NAN, f32::NAN),
    };
    let ix = libm::floorf(u / cfg.pillar_width_px as f32);
    let iy = libm::floorf((depth - cfg.depth_min_m) / cfg.pillar_depth_m);
    let iz = libm::floorf(f2 / 2.0);
    (ix, iy, iz)
}

/// Hard, first-come pillar voxelization of `pv[..n]` (5 features per point).
///
/// - `pillar_points`: `pillars × max_points_per_pillar × 5`, the points as given, empty slots
///   zero; `coords`: `(row = iy, col = ix)` per pillar; `counts`: points per pillar;
///   `map`: canvas cell `iy·cols + ix` → pillar + 1 (0 = empty). All four are cleared first.
/// - A point outside `[0, cols) × [0, rows) × [0, 1)` → `voxel_range`; into a full pillar →
///   `pillar_full`; opening pillar number `max_pillars` or later (or beyond the buffers'
///   capacity) → `pillar_overflow`; otherwise it is stored in its pillar's next slot.
///
/// Returns the number of pillars (also added to `diag.pillars`).
#[allow(clippy::too_many_arguments)]
pub fn voxelize(
    cfg: &ModelConfig,
    pv: &[f32],
    n: usize,
    pillar_points: &mut [f32],
    coords: &mut [u32],
    counts: &mut [u8],
    map: &mut [u16],
    diag: &mut RadarDiag,
) -> usize {
    let slots = cfg.max_points_per_pillar;
    let pillar_len = slots * PV_FEATURES;
    let (rows, cols) = (cfg.radar_rows(), cfg.radar_cols());
    let capacity = cfg
        .max_pillars
        .min(coords.len() / 2)
        .min(counts.len())
        .min(pillar_points.len().checked_div(pillar_len).unwrap_or(0));
    pillar_points.fill(0.0);
    coords.fill(0);
    counts.fill(0);
    map.fill(0);
    let mut pillars = 0usize;
    for point in pv.chunks_exact(PV_FEATURES).take(n) {
        let (ix, iy, iz) = cell_of(cfg, point);
        // A NaN index is in no range.
        let inside =
            (0.0..cols as f32).contains(&ix) && (0.0..rows as f32).contains(&iy) && (0.0..1.0).contains(&iz);
        if !inside {
            bump(&mut diag.voxel_range);
            continue;
        }
        let (ix, iy) = (ix as usize, iy as usize);
        let Some(cell) = map.get_mut(iy * cols + ix) else {
            bump(&mut diag.voxel_range);
            continue;
        };
        let pillar = if *cell == 0 {
            let tag = u16::try_from(pillars + 1);
            let (Ok(tag), true) = (tag, pillars < capacity) else {
                bump(&mut diag.pillar_overflow);
                continue;
            };
            let (Some(c), Some(count)) =
                (coords.get_mut(2 * pillars..2 * pillars + 2), counts.get_mut(pillars))
            else {
                bump(&mut diag.pillar_overflow);
                continue;
            };
            // Both indices are below the canvas size, which `check` keeps far below u32::MAX.
            c.copy_from_slice(&[iy as u32, ix as u32]);
            *count = 0;
            *cell = tag;
            pillars += 1;
            pillars - 1
        } else {
            usize::from(*cell) - 1
        };
        let Some(count) = counts.get_mut(pillar) else {
            bump(&mut diag.pillar_overflow);
            continue;
        };
        let slot = usize::from(*count);
        let start = pillar * pillar_len + slot * PV_FEATURES;
        let (true, Ok(next), Some(dst)) =
            (slot < slots, u8::try_from(slot + 1), pillar_points.get_mut(start..start + PV_FEATURES))
        else {
            bump(&mut diag.pillar_full);
            continue;
        };
        dst.copy_from_slice(point);
        *count = next;
    }
    diag.pillars = diag.pillars.saturating_add(u32::try_from(pillars).unwrap_or(u32::MAX));
    pillars
}

/// The legacy 8-d feature of one stored point, given its pillar's grid indices (f32):
/// `du = u' − (ix·w + w/2)`, `dd = depth − (iy·pd + (depth_min + pd/2))`, `dz = f2 − (iz·2 + 1)`.
pub(super) fn decorate(cfg: &ModelConfig, point: &[f32], cell: (f32, f32, f32)) -> [f32; PFN_IN] {
    let [u, depth, f2, rcs_n, spd_n] = match point {
        [a, b, c, d, e] => [*a, *b, *c, *d, *e],
        _ => [0.0; PV_FEATURES],
    };
    let (ix, iy, iz) = cell;
    let w = cfg.pillar_width_px as f32;
    let pd = cfg.pillar_depth_m;
    let du = u - (ix * w + w / 2.0);
    let dd = depth - (iy * pd + (cfg.depth_min_m + pd / 2.0));
    let dz = f2 - (iz * 2.0 + 1.0);
    [du, dd, dz, rcs_n, spd_n, du, dd, dz]
}

/// Max over slots of column `c` of a row-major `slots × row` scratch, slots in increasing order
/// (`v > max` replaces, so the first of equal values is kept).
/// One pillar's slots, in order (the f32 and int8 PFN): for slot `s` its `row`-wide chunk of
/// `scratch` and its PFN input — the decorated feature of stored point `s < count` (the grid
/// cell from the first stored point), zeros for a padded slot — handed to the observer as
/// [`PFN_INPUT_NAME`] when it wants layers, then to `each`.
pub(super) fn for_each_slot<T>(
    cfg: &ModelConfig,
    points: &[f32],
    count: usize,
    scratch: &mut [T],
    row: usize,
    obs: &mut dyn Observer,
    mut each: impl FnMut(&mut [T], &[f32; PFN_IN]) -> Result<()>,
) -> Result<()> {
    let cell = cell_of(cfg, points.get(..PV_FEATURES).unwrap_or(&[]));
    let watch = obs.wants_layers();
    for (s, slot) in scratch.chunks_exact_mut(row).enumerate() {
        let f = match points.get(s * PV_FEATURES..(s + 1) * PV_FEATURES) {
            Some(point) if s < count => decorate(cfg, point, cell),
            _ => [0.0; PFN_IN],
        };
        if watch {
            obs.layer_output(PFN_INPUT_NAME, &f);
        }
        each(slot, &f)?;
    }
    Ok(())
}

fn slot_max(scratch: &[f32], row: usize, slots: usize, c: usize) -> f32 {
    let mut max = scratch[c];
    for s in 1..slots {
        let v = scratch[s * row + c];
        if v > max {
            max = v;
        }
    }
    max
}

/// Legacy PillarFeatureNet (with voxel centre, no cluster centre, no distance).
///
/// Per pillar the grid cell is recomputed from its first stored point (every point of a pillar
/// has the same cell). All `max_points_per_pillar` slots run through both layers: empty slots
/// have all-zero features, so they contribute `ReLU(bias)` (the folded `ReLU(BN(0))`) to each
/// max, as in the reference. Layer 1: `x = ReLU(W₁·f + b₁)` (pfn0), `m = max_slots x`;
/// layer 2: `ReLU(W₂·[x, m] + b₂)` (pfn1), max over slots → `features[pillar]`.
/// `scratch` holds per slot `[x (pfn0) | m (pfn0) | y (pfn1)]`.
pub fn pfn(
    cfg: &ModelConfig,
    w: &ModelWeights,
    pillar_points: &[f32],
    counts: &[u8],
    pillars: usize,
    scratch: &mut [f32],
    features: &mut [f32],
) -> Result<()> {
    pfn_observed(cfg, w, pillar_points, counts, pillars, scratch, features, &mut NoObserver)
}

/// [`pfn`], handing to [`Observer::layer_output`] (when it wants layers) what int8
/// calibration needs (`docs/int8-contract.md` §19): the 8-d input of every slot, padded slots
/// included ([`PFN_INPUT_NAME`], `slots × 8` per pillar), and per pillar the max over slots of
/// each layer's ReLU output (under each layer's name; every slot's output lies in `[0, max]`,
/// so the range widened to 0 is the slots' range).
#[allow(clippy::too_many_arguments)]
pub fn pfn_observed(
    cfg: &ModelConfig,
    w: &ModelWeights,
    pillar_points: &[f32],
    counts: &[u8],
    pillars: usize,
    scratch: &mut [f32],
    features: &mut [f32],
    obs: &mut dyn Observer,
) -> Result<()> {
    let watch = obs.wants_layers();
    let slots = cfg.max_points_per_pillar;
    let (c0, c1) = (cfg.pfn_channels[0], cfg.pfn_channels[1]);
    let l0 = w.layer(LayerId::Pfn { i: 0 })?;
    let l1 = w.layer(LayerId::Pfn { i: 1 })?;
    if (l0.in_ch, l0.out_ch, l1.in_ch, l1.out_ch) != (PFN_IN, c0, 2 * c0, c1) {
        return Err(Error::WeightShape);
    }
    let row = 2 * c0 + c1;
    let pillar_len = slots * PV_FEATURES;
    if slots == 0 || c0 == 0 || c1 == 0 {
        return Err(Error::ShapeMismatch { expected: 1, got: 0 });
    }
    check_len(slots * row, scratch.len())?;
    let need = |n: usize, got: usize| {
        if got < n {
            Err(Error::ShapeMismatch { expected: n, got })
        } else {
            Ok(())
        }
    };
    need(pillars * c1, features.len())?;
    need(pillars * pillar_len, pillar_points.len())?;
    need(pillars, counts.len())?;
    for (p, feature) in features.chunks_exact_mut(c1).take(pillars).enumerate() {
        let points = &pillar_points[p * pillar_len..(p + 1) * pillar_len];
        let count = usize::from(counts[p]).min(slots);
        for_each_slot(cfg, points, count, scratch, row, obs, |slot, f| {
            l0.linear(f, Activation::Relu, &mut slot[..c0])
        })?;
        for c in 0..c0 {
            let m = slot_max(scratch, row, slots, c);
            for slot in scratch.chunks_exact_mut(row) {
                slot[c0 + c] = m;
            }
        }
        if watch {
            if let Some(first) = scratch.get(c0..2 * c0) {
                obs.layer_output(&layer_name(cfg, LayerId::Pfn { i: 0 }), first);
            }
        }
        for slot in scratch.chunks_exact_mut(row) {
            let (xm, y) = slot.split_at_mut(2 * c0);
            l1.linear(xm, Activation::Relu, y)?;
        }
        for (c, v) in feature.iter_mut().enumerate() {
            *v = slot_max(scratch, row, slots, 2 * c0 + c);
        }
        if watch {
            obs.layer_output(&layer_name(cfg, LayerId::Pfn { i: 1 }), feature);
        }
    }
    Ok(())
}

/// PointPillarsScatter: `canvas[c][row][col] = features[pillar][c]` (canvas `pfn1 × rows ×
/// cols`, zero elsewhere). A coordinate outside the canvas is an error.
pub fn scatter(
    cfg: &ModelConfig,
    features: &[f32],
    coords: &[u32],
    pillars: usize,
    canvas: &mut [f32],
) -> Result<()> {
    scatter_into(cfg, features, coords, pillars, 0.0, canvas)
}

/// [`scatter`] for any element type: cells without a pillar hold `empty` (the f32 canvas: 0;
/// the int8 canvas: the real-0 code of the PFN output grid, `docs/int8-contract.md` §19).
pub fn scatter_into<T: Copy>(
    cfg: &ModelConfig,
    features: &[T],
    coords: &[u32],
    pillars: usize,
    empty: T,
    canvas: &mut [T],
) -> Result<()> {
    let c1 = cfg.pfn_channels[1];
    let (rows, cols) = (cfg.radar_rows(), cfg.radar_cols());
    let cells = rows * cols;
    if c1 == 0 {
        return Err(Error::ShapeMismatch { expected: 1, got: 0 });
    }
    check_len(c1 * cells, canvas.len())?;
    if features.len() < pillars * c1 || coords.len() < 2 * pillars {
        return Err(Error::ShapeMismatch {
            expected: pillars * c1,
            got: features.len().min(coords.len() / 2 * c1),
        });
    }
    canvas.fill(empty);
    for (feature, rc) in features.chunks_exact(c1).zip(coords.chunks_exact(2)).take(pillars) {
        let (row, col) = (rc[0] as usize, rc[1] as usize);
        if row >= rows || col >= cols {
            return Err(Error::ShapeMismatch {
                expected: cells,
                got: row.saturating_mul(cols).saturating_add(col),
            });
        }
        let cell = row * cols + col;
        for (c, &v) in feature.iter().enumerate() {
            canvas[c * cells + cell] = v;
        }
    }
    Ok(())
}
