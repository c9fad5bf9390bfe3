//! Voxel pooling to BEV (CRN-SPEC §4, docs/front-half-rules.md "Pooling"), f32.
//!
//! `pool.bev` (`Bev`, 2C × Y × X) holds the per-cell sums while the cameras run and the
//! averages after [`finish`]. Each frustum column (n, d, w) whose `LutCell` entry is a cell adds
//! its 2C channels `[rvt.frustum[·][d][w] | radar.context[·][d][w]]` to that cell. Every BEV
//! value therefore receives its terms in the order camera 0..N, then d, then w. (The loop runs
//! channel by channel for locality; channels are independent sums, so this does not change any
//! result bit.) Columns with
//! entry −1 (outside the grid) are skipped; they were counted as dropped when the tables were
//! built. The average is the sum times the stored f32 reciprocal `1 / max(count, 1)`, so an
//! empty cell stays 0.
//!
//! Sparse MFA (CRN-SPEC §12.1) also needs a confidence per cell. [`accumulate_confidence`]
//! runs at the same step, while the camera's `camera.depth` and `radar.occupancy` are alive:
//! per column (d, w) `p_img = max_h (V[d][h][w] ? P[d][h][w] : 0)` (from +0.0, increasing h)
//! and `p_rad = O_R[d][w]` are added to `pool.conf_img` / `pool.conf_rad` through the same
//! table and in the same order as the features; [`finish_confidence`] writes
//! `pool.confidence = max(sum_img·recip, sum_rad·recip)` for cells with count > 0 and +0.0
//! for empty cells (`max(a, b)` = `if a >= b { a } else { b }`).
//!
//! An int8 model pools in integers (`docs/int8-contract.md` §9, [`crate::quant::pool`]):
//! [`accumulate_i8`] quantizes each column value with its half's input parameters and adds
//! `q − z_in` to i32 sums held in the `pool.bev` buffer (same size as f32), in the same table
//! order; [`finish_i8`] requantizes each sum with the cell's count folded in and writes the
//! exact grid value `(q − z_out) · s_out` as f32, which the f16 MFA reads (so `pool.bev` is
//! not rounded to f16 there). The confidence maps of sparse MFA stay f32.

use crate::arena::{cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::geometry::v_bit;
use crate::kernels::check_len;
use crate::plan::{mask_words, BufferId};
use crate::quant::pool::{count_requant, PoolQ};

/// Calibration keys of `pool.bev`'s two halves (image channels, radar channels), handed to
/// [`crate::pipeline::Observer::layer_output`] by the pipeline: the int8 pooling's output
/// parameters come from their ranges.
pub const BEV_HALF_NAMES: [&str; 2] = ["pool.bev.img", "pool.bev.rad"];

/// Zeroes the BEV sums (start of a frame).
pub fn clear(cfg: &ModelConfig, arena: &mut Arena) -> Result<()> {
    let bev = arena.f32(BufferId::Bev)?;
    check_len(cfg.bev_channels() * cfg.bev_cells(), bev.len())?;
    bev.fill(0.0);
    Ok(())
}

/// [`Step::Pool`](crate::plan::Step::Pool): adds camera `cam`'s columns `[RvtFrustum |
/// RadarContext]` (both C × D × W) to the BEV sums through `LutCell`.
///
/// Errors: `cam ≥ cameras` ([`Error::ShapeMismatch`]); a `LutCell` entry that is neither −1
/// nor a cell index ([`Error::LutMissing`]: the tables were not built into this arena). The
/// entries are validated before any sum is touched.
pub fn accumulate(cfg: &ModelConfig, cam: usize, arena: &mut Arena) -> Result<()> {
    if cam >= cfg.cameras {
        return Err(Error::ShapeMismatch { expected: cfg.cameras, got: cam });
    }
    let (cn, dn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_w());
    let columns = dn * wn;
    let cells = cfg.bev_cells();
    let [bev_b, cell_b, frustum_b, radar_b] =
        arena.views([BufferId::Bev, BufferId::LutCell, BufferId::RvtFrustum, BufferId::RadarContext])?;
    let bev: &mut [f32] = cast_mut(bev_b)?;
    let cell_all: &[i32] = cast_mut(cell_b)?;
    let frustum: &[f32] = cast_mut(frustum_b)?;
    let radar: &[f32] = cast_mut(radar_b)?;
    check_len(2 * cn * cells, bev.len())?;
    check_len(cn * columns, frustum.len())?;
    check_len(cn * columns, radar.len())?;
    let lut = cell_all.get(cam * columns..(cam + 1) * columns).ok_or(Error::LutMissing)?;
    if lut.iter().any(|&c| c < -1 || c >= cells as i32) {
        return Err(Error::LutMissing);
    }
    // Channel by channel (one BEV plane and one feature plane at a time, for locality); within
    // a channel the columns run in table order d·W + w, which is the order every cell sees.
    let planes =
        bev.chunks_exact_mut(cells).zip(frustum.chunks_exact(columns).chain(radar.chunks_exact(columns)));
    for (bev_plane, features) in planes {
        for (&entry, &value) in lut.iter().zip(features) {
            if let Ok(cell) = usize::try_from(entry) {
                if let Some(sum) = bev_plane.get_mut(cell) {
                    *sum += value;
                }
            }
        }
    }
    Ok(())
}

/// Zeroes the confidence sums (start of a sparse frame).
pub fn clear_confidence(arena: &mut Arena) -> Result<()> {
    let [a, b] = arena.f32s([BufferId::PoolConfImg, BufferId::PoolConfRad])?;
    a.fill(0.0);
    b.fill(0.0);
    Ok(())
}

/// [`Step::Pool`](crate::plan::Step::Pool), sparse: adds camera `cam`'s column confidences
/// (module docs) to `PoolConfImg` and `PoolConfRad`. Reads `CameraDepth`, `RadarOccupancy`,
/// `LutVMask`, `LutCell`.
pub fn accumulate_confidence(cfg: &ModelConfig, cam: usize, arena: &mut Arena) -> Result<()> {
    if cam >= cfg.cameras {
        return Err(Error::ShapeMismatch { expected: cfg.cameras, got: cam });
    }
    let (dn, hn, wn) = (cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let columns = dn * wn;
    let cells = cfg.bev_cells();
    let [ci_b, cr_b, cell_b, v_b, depth_b, occ_b] = arena.views([
        BufferId::PoolConfImg,
        BufferId::PoolConfRad,
        BufferId::LutCell,
        BufferId::LutVMask,
        BufferId::CameraDepth,
        BufferId::RadarOccupancy,
    ])?;
    let conf_img: &mut [f32] = cast_mut(ci_b)?;
    let conf_rad: &mut [f32] = cast_mut(cr_b)?;
    let cell_all: &[i32] = cast_mut(cell_b)?;
    let v_all: &[u32] = cast_mut(v_b)?;
    let depth: &[f32] = cast_mut(depth_b)?;
    let occupancy: &[f32] = cast_mut(occ_b)?;
    check_len(cells, conf_img.len())?;
    check_len(cells, conf_rad.len())?;
    check_len(dn * hn * wn, depth.len())?;
    check_len(columns, occupancy.len())?;
    let vw = mask_words(dn * hn * wn);
    let v_mask = v_all.get(cam * vw..(cam + 1) * vw).ok_or(Error::LutMissing)?;
    let lut = cell_all.get(cam * columns..(cam + 1) * columns).ok_or(Error::LutMissing)?;
    if lut.iter().any(|&c| c < -1 || c >= cells as i32) {
        return Err(Error::LutMissing);
    }
    for d in 0..dn {
        for w in 0..wn {
            let Ok(cell) = usize::try_from(lut[d * wn + w]) else { continue };
            let mut p_img = 0.0f32;
            for h in 0..hn {
                let point = (d * hn + h) * wn + w;
                if v_bit(v_mask, point) && depth[point] > p_img {
                    p_img = depth[point];
                }
            }
            conf_img[cell] += p_img;
            conf_rad[cell] += occupancy[d * wn + w];
        }
    }
    Ok(())
}

/// [`Step::PoolFinish`](crate::plan::Step::PoolFinish), sparse: `PoolConfidence` from the sums
/// (module docs).
pub fn finish_confidence(cfg: &ModelConfig, arena: &mut Arena) -> Result<()> {
    let cells = cfg.bev_cells();
    let [ci_b, cr_b, count_b, recip_b, out_b] = arena.views([
        BufferId::PoolConfImg,
        BufferId::PoolConfRad,
        BufferId::LutCount,
        BufferId::LutRecip,
        BufferId::PoolConfidence,
    ])?;
    let conf_img: &[f32] = cast_mut(ci_b)?;
    let conf_rad: &[f32] = cast_mut(cr_b)?;
    let count: &[u32] = cast_mut(count_b)?;
    let recip: &[f32] = cast_mut(recip_b)?;
    let out: &mut [f32] = cast_mut(out_b)?;
    for v in [conf_img.len(), conf_rad.len(), count.len(), recip.len(), out.len()] {
        check_len(cells, v)?;
    }
    confidence_from_sums(conf_img, conf_rad, count, recip, out);
    Ok(())
}

/// `out[cell] = max(P̄, Ō)` with `P̄ = conf_img·recip`, `Ō = conf_rad·recip`, 0 for cells no
/// frustum column reached (CRN-SPEC §12.1); all slices have one entry per cell (the shortest
/// bounds the loop). Shared by the current frame's pooling and the temporal stage's re-pooling.
pub fn confidence_from_sums(
    conf_img: &[f32],
    conf_rad: &[f32],
    count: &[u32],
    recip: &[f32],
    out: &mut [f32],
) {
    let sums = conf_img.iter().zip(conf_rad).zip(count).zip(recip);
    for (o, (((&ci, &cr), &n), &r)) in out.iter_mut().zip(sums) {
        *o = if n == 0 {
            0.0
        } else {
            let (a, b) = (ci * r, cr * r);
            if a >= b {
                a
            } else {
                b
            }
        };
    }
}

/// [`Step::PoolFinish`](crate::plan::Step::PoolFinish): `Bev[c][cell] *= LutRecip[cell]`.
pub fn finish(cfg: &ModelConfig, arena: &mut Arena) -> Result<()> {
    let cells = cfg.bev_cells();
    let [bev, recip] = arena.f32s([BufferId::Bev, BufferId::LutRecip])?;
    check_len(cfg.bev_channels() * cells, bev.len())?;
    check_len(cells, recip.len())?;
    for plane in bev.chunks_exact_mut(cells) {
        for (v, &r) in plane.iter_mut().zip(recip.iter()) {
            *v *= r;
        }
    }
    Ok(())
}

/// The table of camera `cam` (validated: every entry −1 or a cell; [`Error::LutMissing`]).
fn camera_table(lut_all: &[i32], cam: usize, columns: usize, cells: usize) -> Result<&[i32]> {
    let lut = lut_all.get(cam * columns..(cam + 1) * columns).ok_or(Error::LutMissing)?;
    if lut.iter().any(|&c| c < -1 || c >= cells as i32) {
        return Err(Error::LutMissing);
    }
    Ok(lut)
}

/// [`Step::Pool`](crate::plan::Step::Pool), int8 model: adds camera `cam`'s columns, quantized
/// with `q` (module docs), to the i32 sums in `Bev`. Errors as [`accumulate`].
pub fn accumulate_i8(cfg: &ModelConfig, cam: usize, q: &PoolQ, arena: &mut Arena) -> Result<()> {
    if cam >= cfg.cameras {
        return Err(Error::ShapeMismatch { expected: cfg.cameras, got: cam });
    }
    let (cn, columns, cells) = (cfg.context_channels, cfg.frustum_columns(), cfg.bev_cells());
    let [bev_b, cell_b, frustum_b, radar_b] =
        arena.views([BufferId::Bev, BufferId::LutCell, BufferId::RvtFrustum, BufferId::RadarContext])?;
    let sums: &mut [i32] = cast_mut(bev_b)?;
    let frustum: &[f32] = cast_mut(frustum_b)?;
    let radar: &[f32] = cast_mut(radar_b)?;
    check_len(2 * cn * cells, sums.len())?;
    check_len(cn * columns, frustum.len())?;
    check_len(cn * columns, radar.len())?;
    let lut = camera_table(cast_mut(cell_b)?, cam, columns, cells)?;
    let planes =
        frustum.chunks_exact(columns).map(|p| (0, p)).chain(radar.chunks_exact(columns).map(|p| (1, p)));
    for (plane, (h, features)) in sums.chunks_exact_mut(cells).zip(planes) {
        for (&entry, &value) in lut.iter().zip(features) {
            if let Ok(cell) = usize::try_from(entry) {
                if let Some(sum) = plane.get_mut(cell) {
                    *sum = sum.wrapping_add(q.term(h, value));
                }
            }
        }
    }
    Ok(())
}

/// Adds one frame of quantized columns (`[frustum | radar]` per camera, 2C × columns i8 each,
/// as the exact-mode ring stores them) to the i32 sums through the per-camera tables.
pub fn accumulate_frame_i8(
    cfg: &ModelConfig,
    q: &PoolQ,
    lut_all: &[i32],
    frame: &[i8],
    sums: &mut [i32],
) -> Result<()> {
    let (cn, columns, cells) = (cfg.context_channels, cfg.frustum_columns(), cfg.bev_cells());
    check_len(2 * cn * cells, sums.len())?;
    check_len(cfg.cameras * 2 * cn * columns, frame.len())?;
    // Every table is validated before any sum changes.
    for cam in 0..cfg.cameras {
        camera_table(lut_all, cam, columns, cells)?;
    }
    for (cam, features) in frame.chunks_exact(2 * cn * columns).enumerate() {
        let lut = camera_table(lut_all, cam, columns, cells)?;
        for (ch, (plane, col)) in sums.chunks_exact_mut(cells).zip(features.chunks_exact(columns)).enumerate()
        {
            let z = q.input[PoolQ::half(ch, cn)].zero_point;
            for (&entry, &v) in lut.iter().zip(col) {
                if let Ok(cell) = usize::try_from(entry) {
                    if let Some(sum) = plane.get_mut(cell) {
                        *sum = sum.wrapping_add(v as i32 - z);
                    }
                }
            }
        }
    }
    Ok(())
}

/// Quantizes camera columns `[frustum | radar]` (f32, C × columns each) into `dst` (2C ×
/// columns i8) with `q`'s input parameters: what [`accumulate_i8`] adds.
pub fn quantize_columns(q: &PoolQ, frustum: &[f32], radar: &[f32], dst: &mut [i8]) -> Result<()> {
    check_len(frustum.len() + radar.len(), dst.len())?;
    let (a, b) = dst.split_at_mut(frustum.len());
    for (o, &x) in a.iter_mut().zip(frustum) {
        *o = q.quantize_input(0, x);
    }
    for (o, &x) in b.iter_mut().zip(radar) {
        *o = q.quantize_input(1, x);
    }
    Ok(())
}

/// The averages of the i32 sums in `bev` (2C × cells) over `count` (per cell), in place: each
/// sum becomes the f32 grid value of `q.average` (module docs).
pub fn finish_sums_i8(cfg: &ModelConfig, q: &PoolQ, count: &[u32], bev: &mut [i32]) -> Result<()> {
    let (cn, cells) = (cfg.context_channels, cfg.bev_cells());
    check_len(2 * cn * cells, bev.len())?;
    check_len(cells, count.len())?;
    for h in 0..2 {
        let planes = bev.get_mut(h * cn * cells..(h + 1) * cn * cells).ok_or(Error::WeightShape)?;
        for (cell, &n) in count.iter().enumerate() {
            let rq = count_requant(q.requant[h], n);
            for plane in planes.chunks_exact_mut(cells) {
                if let Some(v) = plane.get_mut(cell) {
                    *v = q.grid_value(h, q.average(h, *v, rq)).to_bits() as i32;
                }
            }
        }
    }
    Ok(())
}

/// [`Step::PoolFinish`](crate::plan::Step::PoolFinish), int8 model: `Bev` from the i32 sums
/// and `LutCount` (module docs).
pub fn finish_i8(cfg: &ModelConfig, q: &PoolQ, arena: &mut Arena) -> Result<()> {
    let [bev_b, count_b] = arena.views([BufferId::Bev, BufferId::LutCount])?;
    finish_sums_i8(cfg, q, cast_mut(count_b)?, cast_mut(bev_b)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::build_luts;
    use crate::geometry::test_support::*;
    use std::vec::Vec;

    /// A frustum column (cam, d, w).
    type Column = (usize, usize, usize);

    /// The MICRO tables' hit cells (`geometry::tests::micro_tables_by_hand`, cell = iy·4 + ix):
    /// camera 0: d0 → 11, 11, 7; d1 → dropped ×3. camera 1: d0 → 8, 8, 4; d1 → 13, 9, 1.
    const MICRO_HITS: [(usize, &[Column]); 7] = [
        (11, &[(0, 0, 0), (0, 0, 1)]),
        (7, &[(0, 0, 2)]),
        (8, &[(1, 0, 0), (1, 0, 1)]),
        (4, &[(1, 0, 2)]),
        (13, &[(1, 1, 0)]),
        (9, &[(1, 1, 1)]),
        (1, &[(1, 1, 2)]),
    ];

    /// Feature value of (camera, half, channel, d, w): distinct, exactly representable.
    fn feature(cam: usize, radar: bool, c: usize, d: usize, w: usize) -> f32 {
        (1000 * cam + 500 * radar as usize + 100 * c + 10 * d + w) as f32 + 1.0
    }

    fn fill(cfg: &ModelConfig, arena: &mut Arena, cam: usize) {
        let (cn, dn, wn) = (cfg.context_channels, cfg.depth_bins, cfg.feat_w());
        let [f, r] = arena.f32s([BufferId::RvtFrustum, BufferId::RadarContext]).unwrap();
        for c in 0..cn {
            for d in 0..dn {
                for w in 0..wn {
                    f[(c * dn + d) * wn + w] = feature(cam, false, c, d, w);
                    r[(c * dn + d) * wn + w] = feature(cam, true, c, d, w);
                }
            }
        }
    }

    #[test]
    fn averages_by_hand() {
        // MICRO tables (geometry::tests::micro_tables_by_hand), cell = iy·4 + ix, [cam][d][w]:
        // camera 0: d0 → 11, 11, 7; d1 → dropped ×3. camera 1: d0 → 8, 8, 4; d1 → 13, 9, 1.
        let cfg = &MICRO;
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        // Garbage in the sums must not survive `clear`.
        arena.f32(BufferId::Bev).unwrap().fill(7.0);
        clear(cfg, &mut arena).unwrap();
        for cam in 0..2 {
            fill(cfg, &mut arena, cam);
            accumulate(cfg, cam, &mut arena).unwrap();
        }
        finish(cfg, &mut arena).unwrap();
        let bev = arena.f32(BufferId::Bev).unwrap().to_vec();
        let cells = cfg.bev_cells();
        let cn = cfg.context_channels;
        let mut want = std::vec![0.0f32; 2 * cn * cells];
        for (cell, cols) in MICRO_HITS {
            for half in 0..2 {
                for c in 0..cn {
                    let sum: f32 = cols.iter().map(|&(n, d, w)| feature(n, half == 1, c, d, w)).sum();
                    want[(half * cn + c) * cells + cell] = sum / cols.len() as f32;
                }
            }
        }
        assert_eq!(bev, want);
        // E.g. cell 11, image channel 0: (f(0,0,0,0) + f(0,0,0,1)) / 2 = (1 + 2) / 2.
        assert_eq!(bev[11], 1.5);
        // Radar channel 2 of cell 8: camera 1, c = 2 at (0, 0) and (0, 1): (1701 + 1702) / 2.
        assert_eq!(bev[(cn + 2) * cells + 8], 1701.5);
        // Empty cells are 0 in every channel, and camera 0's dropped columns (d = 1, values
        // 11..13 + 100c) appear nowhere.
        for cell in [0, 2, 3, 5, 6, 10, 12, 14, 15] {
            assert!((0..2 * cn).all(|c| bev[c * cells + cell] == 0.0));
        }
        let image_total: f32 = bev[..cells].iter().sum();
        assert_eq!(image_total, 1.5 + 3.0 + 1001.5 + 1003.0 + 1011.0 + 1012.0 + 1013.0);
    }

    /// The int8 pooling (§9) on the MICRO tables of `averages_by_hand`, against the rule written
    /// out in f64: quantize each column value, sum `q − z_in`, divide by the count, round half
    /// up onto the output grid; the ring's path (pre-quantized frames) gives the same bytes.
    #[test]
    fn int8_averages_against_f64() {
        use crate::quant::{QParams, Requant, RoundingRule};
        let cfg = &MICRO;
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        let qp = |s: f32, z: i32| QParams::new(s, z).unwrap();
        // Columns up to 2 700 (feature()): s_in = 24 keeps them inside i8, the output grids differ.
        let (input, output) = ([qp(24.0, -100), qp(23.0, -20)], [qp(17.0, -128), qp(25.0, 3)]);
        let requant =
            [0, 1].map(|h| Requant::from_scale(input[h].scale as f64 / output[h].scale as f64).unwrap());
        let q = PoolQ::new(input, output, requant, RoundingRule::SingleRoundHalfUp);
        clear(cfg, &mut arena).unwrap();
        let (cn, cells, columns) = (cfg.context_channels, cfg.bev_cells(), cfg.frustum_columns());
        let mut frame = std::vec![0i8; cfg.cameras * 2 * cn * columns];
        for cam in 0..2 {
            fill(cfg, &mut arena, cam);
            accumulate_i8(cfg, cam, &q, &mut arena).unwrap();
            let [f, r] = arena.f32s([BufferId::RvtFrustum, BufferId::RadarContext]).unwrap();
            let per = 2 * cn * columns;
            quantize_columns(&q, f, r, &mut frame[cam * per..(cam + 1) * per]).unwrap();
        }
        finish_i8(cfg, &q, &mut arena).unwrap();
        let bev = arena.f32(BufferId::Bev).unwrap().to_vec();
        let quantize = |x: f64, p: QParams| {
            ((x / p.scale as f64 + 0.5).floor() + p.zero_point as f64).clamp(-128.0, 127.0)
        };
        let mut want = std::vec![0.0f32; 2 * cn * cells];
        for (cell, cols) in MICRO_HITS {
            for half in 0..2 {
                let (pi, po) = (input[half], output[half]);
                for c in 0..cn {
                    let sum: f64 = cols
                        .iter()
                        .map(|&(n, d, w)| {
                            quantize(feature(n, half == 1, c, d, w) as f64, pi) - pi.zero_point as f64
                        })
                        .sum();
                    let real = sum * pi.scale as f64 / (po.scale as f64 * cols.len() as f64);
                    assert!((real - real.floor() - 0.5).abs() > 1e-6, "a tie: pick other scales");
                    let y = ((real + 0.5).floor() + po.zero_point as f64).clamp(-128.0, 127.0);
                    want[(half * cn + c) * cells + cell] = (y as i32 - po.zero_point) as f32 * po.scale;
                }
            }
        }
        assert_eq!(bev, want);
        // Not the f32 averages: the values moved onto the grids (cell 11, channel 0: (1 + 2)/2
        // = 1.5 in f32; here q = −100 for both, sum 0 → 0).
        assert_eq!(bev[11], 0.0);
        // The ring's path: the pre-quantized frame through the same tables, same bytes.
        let [cell_b] = arena.views([BufferId::LutCell]).unwrap();
        let lut: Vec<i32> = crate::arena::cast::<i32>(cell_b).unwrap().to_vec();
        let [count_b] = arena.views([BufferId::LutCount]).unwrap();
        let count: Vec<u32> = crate::arena::cast::<u32>(count_b).unwrap().to_vec();
        let mut sums = std::vec![0i32; 2 * cn * cells];
        accumulate_frame_i8(cfg, &q, &lut, &frame, &mut sums).unwrap();
        finish_sums_i8(cfg, &q, &count, &mut sums).unwrap();
        let again: Vec<f32> = sums.iter().map(|&b| f32::from_bits(b as u32)).collect();
        assert_eq!(again, bev);
        // A bad table entry is an error before any sum changes.
        let mut bad = lut.clone();
        bad[columns] = cells as i32; // camera 1's first entry
        let before = sums.clone();
        assert_eq!(accumulate_frame_i8(cfg, &q, &bad, &frame, &mut sums), Err(Error::LutMissing));
        assert!(accumulate_frame_i8(cfg, &q, &lut, &frame[1..], &mut sums).is_err());
        assert_eq!(sums, before);
    }

    #[test]
    fn confidence_by_hand() {
        // MICRO tables as in `averages_by_hand`; masks (geometry tests): camera 0 has V = 1
        // except (d = 1, h = 0), camera 1 has V = 1 only for h = 1.
        let cfg = &crate::config::with_top_k(&MICRO, 4);
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        let (dn, hn, wn) = (cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
        assert_eq!((dn, hn, wn), (2, 2, 3));
        let p = |cam: usize, d: usize, h: usize, w: usize| {
            (1 + 16 * cam + 8 * d + 4 * w + 2 * (1 - h)) as f32 / 64.0
        };
        let o = |cam: usize, d: usize, w: usize| (3 + 16 * cam + 4 * d + w) as f32 / 128.0;
        clear_confidence(&mut arena).unwrap();
        for cam in 0..2 {
            {
                let [depth, occ] = arena.f32s([BufferId::CameraDepth, BufferId::RadarOccupancy]).unwrap();
                for d in 0..dn {
                    for w in 0..wn {
                        occ[d * wn + w] = o(cam, d, w);
                        for h in 0..hn {
                            depth[(d * hn + h) * wn + w] = p(cam, d, h, w);
                        }
                    }
                }
            }
            accumulate_confidence(cfg, cam, &mut arena).unwrap();
        }
        finish_confidence(cfg, &mut arena).unwrap();
        let conf = arena.f32(BufferId::PoolConfidence).unwrap().to_vec();
        // P falls with h. Camera 0, d = 0: both rows valid, p_img = P(h = 0). Cell 11 ←
        // columns (0,0,0), (0,0,1).
        let max = |a: f32, b: f32| if a >= b { a } else { b };
        let c11 = max((p(0, 0, 0, 0) + p(0, 0, 0, 1)) * 0.5, (o(0, 0, 0) + o(0, 0, 1)) * 0.5);
        assert_eq!(conf[11], c11);
        assert_eq!(conf[7], max(p(0, 0, 0, 2), o(0, 0, 2)));
        // Camera 1: only h = 1 valid, so the larger P(h = 0) is masked out.
        assert_eq!(conf[8], max((p(1, 0, 1, 0) + p(1, 0, 1, 1)) * 0.5, (o(1, 0, 0) + o(1, 0, 1)) * 0.5));
        assert_eq!(conf[13], max(p(1, 1, 1, 0), o(1, 1, 0)));
        assert_eq!(conf[1], max(p(1, 1, 1, 2), o(1, 1, 2)));
        // Image confidence wins in camera 1 (P ≈ 0.3–0.5 vs O ≈ 0.15–0.2), radar nowhere here.
        assert_eq!(conf[13], p(1, 1, 1, 0));
        for cell in [0, 2, 3, 5, 6, 10, 12, 14, 15] {
            assert_eq!(conf[cell], 0.0, "empty cell {cell}");
        }
    }

    #[test]
    fn bad_camera_or_table_is_an_error() {
        let cfg = &MICRO;
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        build_luts(cfg, &micro_calib(), &mut arena).unwrap();
        clear(cfg, &mut arena).unwrap();
        assert!(matches!(accumulate(cfg, 2, &mut arena), Err(Error::ShapeMismatch { .. })));
        {
            let [cb] = arena.views([BufferId::LutCell]).unwrap();
            let cells: &mut [i32] = cast_mut(cb).unwrap();
            cells[4] = 16;
        }
        let before: Vec<f32> = arena.f32(BufferId::Bev).unwrap().to_vec();
        assert_eq!(accumulate(cfg, 0, &mut arena), Err(Error::LutMissing));
        assert_eq!(arena.f32(BufferId::Bev).unwrap().to_vec(), before);
        assert!(accumulate(cfg, 1, &mut arena).is_ok());
    }
}
