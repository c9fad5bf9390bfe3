//! Radar stream of one camera (CRN-SPEC §2, §13; `docs/front-half-rules.md`):
//! ego-frame radar points → perspective-view points ([`project`]) → pillars ([`voxelize`]) →
//! PillarFeatureNet ([`pfn`]) → canvas ([`scatter`]) → SECOND → SECONDFPN → context and
//! occupancy heads ([`backbone_and_heads`]), writing `radar.context` and `radar.occupancy`.
//!
//! Every buffer is a planned arena buffer; each step borrows only the buffers alive at it
//! (`plan.rs`), so buffers whose lifetimes do not overlap may share bytes.
//!
//! Counters ([`RadarDiag`]) account for every point:
//! - frame level (counted only when `first_camera`): `nonfinite`, `sweep`;
//! - projection: points surviving the frame tests = `behind + beyond + outside_image +
//!   truncated + kept`, and [`project`] returns `n = kept + dummy`;
//! - voxelization: `n = voxel_range + pillar_full + pillar_overflow + Σ counts`, and `pillars`
//!   is the number of pillars opened (the dummy point's included).
//!
//! Counters are added to (saturating), never reset, so a caller can keep one per camera or
//! accumulate a frame total.

mod backbone;
pub mod int8;
mod pillars;
mod project;

pub use backbone::{backbone_and_heads, backbone_and_heads_observed};
pub use pillars::{pfn, pfn_observed, scatter, scatter_into, voxelize, PFN_INPUT_NAME};
pub use project::{project, PV_FEATURES};

use crate::arena::{cast, cast_mut, Arena};
use crate::config::ModelConfig;
use crate::error::Result;
use crate::geometry::CameraProjection;
use crate::input::RadarPoint;
use crate::pipeline::Observer;
use crate::plan::BufferId;
use crate::weights::manifest::LayerId;
use crate::weights::model::ModelWeights;

#[cfg(test)]
mod tests;

/// Per-camera drop/keep counters; frame-level counters counted only when `first_camera`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RadarDiag {
    /// Points with a non-finite field (frame level).
    pub nonfinite: u32,
    /// Points whose sweep index is not an integer in `[0, radar_sweeps)` (frame level).
    pub sweep: u32,
    /// Camera depth ≤ 0.1 m (offline f64 projection).
    pub behind: u32,
    /// Camera depth ≥ 100 m (offline) or ≥ `depth_max` (online, f32).
    pub beyond: u32,
    /// Outside the raw image (offline) or outside the network input after ida (online).
    pub outside_image: u32,
    /// Points after the first `radar_points_per_camera` in sweep order.
    pub truncated: u32,
    /// Perspective-view points outside the pillar grid.
    pub voxel_range: u32,
    /// Points whose pillar already holds `max_points_per_pillar` points.
    pub pillar_full: u32,
    /// Points that would open pillar number `max_pillars` or later.
    pub pillar_overflow: u32,
    /// 1 when the camera got the dummy point.
    pub dummy: u32,
    /// Real points written to the perspective-view buffer (after truncation; the dummy point
    /// is not counted).
    pub kept: u32,
    /// Pillars opened (the dummy point's included).
    pub pillars: u32,
}

/// Adds one to a counter without overflow.
#[inline]
fn bump(counter: &mut u32) {
    *counter = counter.saturating_add(1);
}

/// Steps RadarProject..=RadarOccupancyHead for one camera; writes RadarContext and
/// RadarOccupancy. In an int8 model (the PillarFeatureNet stored in int8) the steps after the
/// voxelization are [`int8::run_i8`] (`docs/int8-contract.md` §19). For calibration the f32
/// path hands the PFN input and every layer output to [`Observer::layer_output`]
/// ([`pfn_observed`], [`backbone_and_heads_observed`]).
#[allow(clippy::too_many_arguments)]
pub fn run(
    cfg: &ModelConfig,
    w: &ModelWeights,
    proj: &CameraProjection,
    points: &[RadarPoint],
    first_camera: bool,
    arena: &mut Arena,
    diag: &mut RadarDiag,
    obs: &mut dyn Observer,
) -> Result<()> {
    use BufferId as B;
    cfg.check()?;
    // RadarProject.
    let n = {
        let [pv] = arena.f32s([B::RadarPv])?;
        project(cfg, proj, points, first_camera, pv, diag)
    };
    // RadarVoxelize.
    let pillars = {
        let [pv, points, coords, counts, map] =
            arena.views([B::RadarPv, B::PillarPoints, B::PillarCoords, B::PillarCounts, B::PillarMap])?;
        voxelize(
            cfg,
            cast::<f32>(pv)?,
            n,
            cast_mut::<f32>(points)?,
            cast_mut::<u32>(coords)?,
            cast_mut::<u8>(counts)?,
            cast_mut::<u16>(map)?,
            diag,
        )
    };
    if w.layer(LayerId::Pfn { i: 0 })?.q.is_some() {
        return int8::run_i8(cfg, w, arena, pillars, obs);
    }
    // RadarPfn.
    {
        let [points, counts, scratch, features] =
            arena.views([B::PillarPoints, B::PillarCounts, B::PfnScratch, B::PillarFeatures])?;
        pfn_observed(
            cfg,
            w,
            cast::<f32>(points)?,
            cast::<u8>(counts)?,
            pillars,
            cast_mut::<f32>(scratch)?,
            cast_mut::<f32>(features)?,
            obs,
        )?;
    }
    // RadarScatter.
    {
        let [features, coords, canvas] = arena.views([B::PillarFeatures, B::PillarCoords, B::RadarCanvas])?;
        scatter(cfg, cast::<f32>(features)?, cast::<u32>(coords)?, pillars, cast_mut::<f32>(canvas)?)?;
    }
    // Second0..=RadarOccupancyHead.
    backbone_and_heads_observed(cfg, w, arena, obs)
}
