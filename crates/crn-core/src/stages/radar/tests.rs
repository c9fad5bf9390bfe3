//! Tests of the radar stream. Expected numbers are worked by hand in the comments.
//!
//! Test camera: ego (x fwd, y left, z up) → camera (x right, y down, z fwd), so
//! `p_cam = (−y, −z, x)`; K: f = 800, c = (800, 450) on the 1600×900 raw image; ida of TINY:
//! scale 0.11 (176 / 1600), crop 35 rows. A point at ego (x, y, z) lands at
//! `u = 800 − 800·y/x`, `v = 450 − 800·z/x`, depth x, `u' = 0.11·u`, `v' = 0.11·v − 35`.

use super::*;
use crate::config::TINY;
use crate::error::Error;
use crate::input::CameraCalib;
use crate::kernels::activation::sigmoid_inplace;
use crate::kernels::Activation;
use crate::plan::{plan, Plan};
use crate::weights::manifest::{layer_ids, layer_spec, LayerId};
use std::collections::HashMap;
use std::string::String;
use std::vec;
use std::vec::Vec;

struct Lcg(u64);

impl Lcg {
    /// Uniform in [−1, 1).
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

type Store = HashMap<String, Vec<f32>>;

fn layer_name(cfg: &ModelConfig, id: LayerId, suffix: &str) -> String {
    let mut s = String::from(layer_spec(cfg, id).name.as_str());
    s.push_str(suffix);
    s
}

/// Deterministic pseudo-random folded weights, scaled by 1/sqrt(fan-in).
fn random_store(cfg: &ModelConfig, seed: u64) -> Store {
    let mut rng = Lcg(seed);
    let mut store = Store::new();
    for id in layer_ids(cfg) {
        let spec = layer_spec(cfg, id);
        let fan_in = spec.weight_len() / spec.out_ch;
        let scale = 1.0 / (fan_in as f32).sqrt();
        let w: Vec<f32> = (0..spec.weight_len()).map(|_| rng.next() * scale).collect();
        let b: Vec<f32> = (0..spec.out_ch).map(|_| rng.next() * 0.1).collect();
        store.insert(layer_name(cfg, id, ".weight"), w);
        store.insert(layer_name(cfg, id, ".bias"), b);
    }
    store
}

fn weights<'a>(cfg: &ModelConfig, store: &'a Store) -> ModelWeights<'a> {
    ModelWeights::from_lookup(cfg, |name, _shape| {
        store.get(name).map(|v| crate::weights::model::Wt::F32(v.as_slice())).ok_or(Error::WeightMissing)
    })
    .unwrap()
}

/// Arena bytes, pre-filled with 0xFF (every f32 reads as NaN) so stale reads show.
fn arena_bytes(p: &Plan) -> Vec<u8> {
    vec![0xFF; p.arena_bytes + 64]
}

fn arena<'a>(mem: &'a mut [u8], p: Plan) -> Arena<'a> {
    let off = mem.as_ptr().align_offset(64);
    Arena::new(&mut mem[off..off + p.arena_bytes], p).unwrap()
}

fn calib(ida_u_offset: f32) -> CameraCalib {
    CameraCalib {
        intrinsics: [[800.0, 0.0, 800.0], [0.0, 800.0, 450.0], [0.0, 0.0, 1.0]],
        cam_to_ego: [
            [0.0, 0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        ida: [
            [0.11, 0.0, 0.0, ida_u_offset],
            [0.0, 0.11, 0.0, -35.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    }
}

fn camera() -> CameraProjection {
    CameraProjection::new(&calib(0.0), 0).unwrap()
}

fn pt(x: f32, y: f32, z: f32, sweep: f32) -> RadarPoint {
    [x, y, z, 4.783, 0.0, 0.0, sweep]
}

fn project_vec(
    cfg: &ModelConfig,
    proj: &CameraProjection,
    points: &[RadarPoint],
    first: bool,
) -> (Vec<f32>, usize, RadarDiag) {
    let mut pv = vec![f32::NAN; cfg.radar_points_per_camera * PV_FEATURES];
    let mut d = RadarDiag::default();
    let n = project(cfg, proj, points, first, &mut pv, &mut d);
    (pv, n, d)
}

struct Pillars {
    points: Vec<f32>,
    coords: Vec<u32>,
    counts: Vec<u8>,
    map: Vec<u16>,
    n: usize,
    diag: RadarDiag,
}

fn voxelize_vec(cfg: &ModelConfig, pv: &[f32]) -> Pillars {
    let slots = cfg.max_points_per_pillar;
    let p = cfg.max_pillars;
    let mut out = Pillars {
        points: vec![f32::NAN; p * slots * PV_FEATURES],
        coords: vec![7; 2 * p],
        counts: vec![9; p],
        map: vec![3; cfg.radar_cells()],
        n: 0,
        diag: RadarDiag::default(),
    };
    out.n = voxelize(
        cfg,
        pv,
        pv.len() / PV_FEATURES,
        &mut out.points,
        &mut out.coords,
        &mut out.counts,
        &mut out.map,
        &mut out.diag,
    );
    out
}

#[test]
fn point_straight_ahead_has_hand_worked_features() {
    // Ego (10, 0, 0): p_cam = (0, 0, 10), u = 800, v = 450, depth 10.
    // u' = 800·0.11f32 = 87.9999995 → f32 88.0; rcs_n = (12.359 − 4.783)/7.576 = 1;
    // |v| = |(3, 4)| = 5, spd_n = (5 − 0.677)/1.976 = 4.323/1.976 = 2.1877530.
    let p = [10.0, 0.0, 0.0, 12.359, 3.0, 4.0, 0.0];
    let (pv, n, d) = project_vec(&TINY, &camera(), &[p], true);
    assert_eq!(n, 1);
    assert_eq!(d, RadarDiag { kept: 1, ..Default::default() });
    assert_eq!(pv[0], 88.0);
    assert_eq!(pv[1], 10.0);
    assert_eq!(pv[2], 1.0);
    assert!((pv[3] - 1.0).abs() < 1e-6, "rcs_n {}", pv[3]);
    assert!((pv[4] - 2.187_753).abs() < 1e-5, "spd_n {}", pv[4]);
}

#[test]
fn each_drop_reason_increments_exactly_its_counter() {
    let good = pt(10.0, 0.0, 0.0, 0.0);
    // The good point is kept in every case.
    let d0 = RadarDiag { kept: 1, ..Default::default() };
    let cases: [(&str, RadarPoint, RadarDiag); 13] = [
        ("nan rcs", [10.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0], RadarDiag { nonfinite: 1, ..d0 }),
        ("inf x", [f32::INFINITY, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], RadarDiag { nonfinite: 1, ..d0 }),
        // NaN sweep is a non-finite field: rule 1 comes before rule 2.
        ("nan sweep", pt(10.0, 0.0, 0.0, f32::NAN), RadarDiag { nonfinite: 1, ..d0 }),
        ("sweep 6", pt(10.0, 0.0, 0.0, 6.0), RadarDiag { sweep: 1, ..d0 }),
        ("sweep 2.5", pt(10.0, 0.0, 0.0, 2.5), RadarDiag { sweep: 1, ..d0 }),
        ("sweep -1", pt(10.0, 0.0, 0.0, -1.0), RadarDiag { sweep: 1, ..d0 }),
        // depth −5 and 0.05 ≤ 0.1.
        ("behind", pt(-5.0, 0.0, 0.0, 0.0), RadarDiag { behind: 1, ..d0 }),
        ("behind 0.05", pt(0.05, 0.0, 0.0, 0.0), RadarDiag { behind: 1, ..d0 }),
        // depth 100 ≥ 100 (offline); depth 20 ≥ 13.2 = TINY depth_max (online).
        ("beyond 100", pt(100.0, 0.0, 0.0, 0.0), RadarDiag { beyond: 1, ..d0 }),
        ("beyond max", pt(20.0, 0.0, 0.0, 0.0), RadarDiag { beyond: 1, ..d0 }),
        // y = 20: u = 800 − 800·20/10 = −800, outside the raw image.
        ("outside raw", pt(10.0, 20.0, 0.0, 0.0), RadarDiag { outside_image: 1, ..d0 }),
        // z = 4.375: v = 450 − 350 = 100 (inside raw), v' = 11 − 35 = −24 → outside.
        ("outside ida", pt(10.0, 0.0, 4.375, 0.0), RadarDiag { outside_image: 1, ..d0 }),
        // Both tests fail at once: behind is tested first.
        ("behind first", pt(-10.0, 20.0, 0.0, 0.0), RadarDiag { behind: 1, ..d0 }),
    ];
    for (name, bad, expect) in cases {
        let (pv, n, d) = project_vec(&TINY, &camera(), &[good, bad], true);
        assert_eq!(d, expect, "{name}");
        assert_eq!((n, pv[0]), (1, 88.0), "{name}");
        // Frame-level drops are counted by the first camera only; the point is dropped anyway.
        let (_, n, d) = project_vec(&TINY, &camera(), &[bad, good], false);
        let frame_level = expect.nonfinite + expect.sweep > 0;
        let want = if frame_level { d0 } else { expect };
        assert_eq!((n, d), (1, want), "{name} (not first camera)");
    }
    // Depth 13 < 13.2 and u' = 88 is kept.
    let (pv, n, _) = project_vec(&TINY, &camera(), &[pt(13.0, 0.0, 0.0, 5.0)], true);
    assert_eq!((n, pv[1]), (1, 13.0));
}

#[test]
fn u_in_minus_one_to_zero_passes_projection_then_fails_voxel_range() {
    // ida u-offset −88.5: u' = 88 − 88.5 = −0.5, trunc → 0 passes; floor(−0.5/8) = −1.
    let proj = CameraProjection::new(&calib(-88.5), 0).unwrap();
    let (pv, n, d) = project_vec(&TINY, &proj, &[pt(10.0, 0.0, 0.0, 0.0)], true);
    assert_eq!((n, pv[0], d), (1, -0.5, RadarDiag { kept: 1, ..Default::default() }));
    let v = voxelize_vec(&TINY, &pv[..PV_FEATURES]);
    assert_eq!(v.n, 0);
    assert_eq!(v.diag, RadarDiag { voxel_range: 1, ..Default::default() });
    // Offset −89.5: u' = −1.5, trunc → −1 fails the image test.
    let proj = CameraProjection::new(&calib(-89.5), 0).unwrap();
    let (_, n, d) = project_vec(&TINY, &proj, &[pt(10.0, 0.0, 0.0, 0.0)], true);
    assert_eq!((n, d.outside_image, d.dummy), (1, 1, 1));
}

/// Points at ego (10, −0.1·(i+1), 0): u = 800 + 8·(i+1), u' = 88 + 0.88·(i+1).
fn row_of_points(sweeps: &[f32]) -> Vec<RadarPoint> {
    sweeps.iter().enumerate().map(|(i, &s)| pt(10.0, -0.1 * (i + 1) as f32, 0.0, s)).collect()
}

#[test]
fn points_are_grouped_by_sweep_in_input_order() {
    // Sweeps [2, 0, 1, 0] → order p1, p3 (sweep 0), p2 (sweep 1), p0 (sweep 2).
    let points = row_of_points(&[2.0, 0.0, 1.0, 0.0]);
    let (pv, n, d) = project_vec(&TINY, &camera(), &points, true);
    assert_eq!((n, d), (4, RadarDiag { kept: 4, ..Default::default() }));
    let expect = [89.76, 91.52, 90.64, 88.88];
    for (i, e) in expect.iter().enumerate() {
        assert!((pv[i * PV_FEATURES] - e).abs() < 1e-4, "{i}: {}", pv[i * 5]);
    }
}

#[test]
fn truncation_keeps_the_first_points_in_sweep_order() {
    let cfg = ModelConfig { radar_points_per_camera: 3, ..TINY };
    // Sweeps [1, 0, 1, 0]: sweep order p1, p3, p0, p2 → p2 is truncated.
    let points = row_of_points(&[1.0, 0.0, 1.0, 0.0]);
    let mut pv = vec![f32::NAN; 10 * PV_FEATURES];
    let mut d = RadarDiag::default();
    let n = project(&cfg, &camera(), &points, true, &mut pv, &mut d);
    assert_eq!((n, d), (3, RadarDiag { truncated: 1, kept: 3, ..Default::default() }));
    for (i, e) in [89.76, 91.52, 88.88].iter().enumerate() {
        assert!((pv[i * PV_FEATURES] - e).abs() < 1e-4, "{i}");
    }
    assert!(pv[3 * PV_FEATURES].is_nan(), "nothing written past capacity");
    // A pv buffer smaller than the configured cap is the cap: 2 points kept, 2 truncated.
    let mut small = [0.0f32; 2 * PV_FEATURES + 3];
    let mut d = RadarDiag::default();
    let n = project(&cfg, &camera(), &points, true, &mut small, &mut d);
    assert_eq!((n, d.truncated, d.kept), (2, 2, 2));
}

#[test]
fn empty_camera_gets_the_dummy_point() {
    // depth_max − 1 = 13.2 − 1 = 12.2.
    for points in [&[][..], &[pt(-1.0, 0.0, 0.0, 0.0)][..]] {
        let (pv, n, d) = project_vec(&TINY, &camera(), points, true);
        assert_eq!((n, d.dummy, d.kept), (1, 1, 0));
        assert_eq!(pv[0], 0.1);
        assert!((pv[1] - 12.2).abs() < 1e-5);
        assert_eq!(&pv[2..5], &[0.1, 0.0, 0.0]);
        // It opens one real pillar: ix = floor(0.1/8) = 0, iy = floor(10.2/0.4) = 25.
        let v = voxelize_vec(&TINY, &pv[..n * PV_FEATURES]);
        assert_eq!((v.n, v.counts[0], v.diag.pillars), (1, 1, 1));
        assert_eq!(&v.coords[..2], &[25, 0]);
    }
    // No room for even the dummy: nothing written, no panic.
    let mut tiny = [0.0f32; 4];
    let mut d = RadarDiag::default();
    assert_eq!(project(&TINY, &camera(), &[], true, &mut tiny, &mut d), 0);
    assert_eq!(d, RadarDiag::default());
}

#[test]
fn nine_points_in_one_pillar_drop_one_as_full() {
    // u = 12.0..12.8 → ix = 1; depth 3.0 → iy = floor(1/0.4) = 2. rcs_n field = i.
    let pv: Vec<f32> = (0..9).flat_map(|i| [12.0 + 0.1 * i as f32, 3.0, 1.0, i as f32, 0.0]).collect();
    let v = voxelize_vec(&TINY, &pv);
    assert_eq!(v.diag, RadarDiag { pillar_full: 1, pillars: 1, ..Default::default() });
    assert_eq!((v.n, v.counts[0], &v.coords[..2]), (1, 8, &[2, 1][..]));
    assert_eq!(v.map[2 * 22 + 1], 1);
    assert_eq!(v.map.iter().filter(|&&m| m != 0).count(), 1);
    assert_eq!(&v.points[7 * 5..8 * 5], &pv[7 * 5..8 * 5]);
    assert!(v.points[8 * 5..].iter().all(|&x| x == 0.0), "empty slots zero");
    assert!(v.counts[1..].iter().all(|&c| c == 0));
}

#[test]
fn pillar_overflow_keeps_the_first_pillars() {
    // Point k sits in cell (row k / 22, col k % 22): u = 8·col + 4, depth = 2.2 + 0.4·row.
    let cell_point = |k: usize| {
        let (row, col) = (k / 22, k % 22);
        [8.0 * col as f32 + 4.0, 2.2 + 0.4 * row as f32, 1.0, 0.0, 0.0]
    };
    let mut pv: Vec<f32> = (0..=TINY.max_pillars).flat_map(cell_point).collect();
    // Then one more point into pillar 0 (kept) and one into the refused cell 128 (overflow).
    pv.extend(cell_point(0));
    pv.extend(cell_point(TINY.max_pillars));
    let v = voxelize_vec(&TINY, &pv);
    assert_eq!(v.diag, RadarDiag { pillar_overflow: 2, pillars: 128, ..Default::default() });
    assert_eq!(v.n, 128);
    for k in 0..128 {
        assert_eq!((v.coords[2 * k], v.coords[2 * k + 1]), ((k / 22) as u32, (k % 22) as u32));
        assert_eq!(v.map[k], k as u16 + 1);
    }
    assert_eq!((v.counts[0], v.counts[1]), (2, 1));
    assert_eq!(v.map[128], 0);
}

#[test]
fn voxel_range_drops() {
    let cases: [[f32; 5]; 7] = [
        [-0.5, 3.0, 1.0, 0.0, 0.0],     // ix = −1
        [176.0, 3.0, 1.0, 0.0, 0.0],    // ix = 22 = cols
        [10.0, 1.9, 1.0, 0.0, 0.0],     // iy = −1
        [10.0, 13.3, 1.0, 0.0, 0.0],    // iy = 28 = rows
        [10.0, 3.0, 2.0, 0.0, 0.0],     // iz = 1
        [10.0, 3.0, -0.1, 0.0, 0.0],    // iz = −1
        [f32::NAN, 3.0, 1.0, 0.0, 0.0], // NaN
    ];
    for c in cases {
        let v = voxelize_vec(&TINY, &c);
        assert_eq!((v.n, v.diag), (0, RadarDiag { voxel_range: 1, ..Default::default() }), "{c:?}");
    }
}

/// PFN weights worked by hand (TINY: pfn 8 → 16). Layer-1 inputs are
/// `[du, dd, dz, rcs, spd, du, dd, dz]`, layer-2 inputs `[x0..x7, m0..m7]`.
fn hand_pfn_store() -> Store {
    let cfg = &TINY;
    let mut store = random_store(cfg, 5);
    let mut w0 = vec![0.0f32; 8 * 8];
    let mut b0 = vec![0.0f32; 8];
    w0[3] = -1.0; // x0 = ReLU(1 − rcs)
    b0[0] = 1.0;
    w0[8] = 1.0; // x1 = ReLU(du)
    w0[2 * 8 + 1] = -1.0; // x2 = ReLU(−dd)
    w0[3 * 8 + 4] = 2.0; // x3 = ReLU(2·spd)
    w0[4 * 8] = 1.0; // x4 = ReLU(du + du)
    w0[4 * 8 + 5] = 1.0;
    for b in &mut b0[5..] {
        *b = -1.0; // x5..x7 = 0
    }
    let mut w1 = vec![0.0f32; 16 * 16];
    let mut b1 = vec![0.0f32; 16];
    w1[0] = 1.0; // q0 = ReLU(x0)
    w1[16 + 8] = 2.0; // q1 = ReLU(2·m0)
    w1[2 * 16 + 1] = 1.0; // q2 = ReLU(x1)
    w1[3 * 16] = -1.0; // q3 = ReLU(0.5 − x0)
    b1[3] = 0.5;
    w1[4 * 16 + 2] = 1.0; // q4 = ReLU(x2)
    w1[5 * 16 + 3] = 1.0; // q5 = ReLU(x3)
    w1[6 * 16 + 4] = 1.0; // q6 = ReLU(x4)
    w1[7 * 16 + 12] = 1.0; // q7 = ReLU(m4 − x4)
    w1[7 * 16 + 4] = -1.0;
    let l0 = LayerId::Pfn { i: 0 };
    let l1 = LayerId::Pfn { i: 1 };
    store.insert(layer_name(cfg, l0, ".weight"), w0);
    store.insert(layer_name(cfg, l0, ".bias"), b0);
    store.insert(layer_name(cfg, l1, ".weight"), w1);
    store.insert(layer_name(cfg, l1, ".bias"), b1);
    store
}

#[test]
fn pfn_padded_slots_take_part_in_the_max() {
    let cfg = &TINY;
    let store = hand_pfn_store();
    let w = weights(cfg, &store);
    // Pillar 0: one point u' = 13 (ix 1, du = 13 − 12 = 1), depth 2.9 (iy 2, dd = 2.9 − 3.0 =
    // −0.1), rcs 3, spd 0.5. Real slot x = [0, 1, 0.1, 1, 2, 0, 0, 0]; padded x = ReLU(b) =
    // [1, 0, …]; m = [1, 1, 0.1, 1, 2, 0, 0, 0].
    // q0: real 0, padded 1 → 1 (padding wins); q1 = 2·m0 = 2; q2 = 1; q3: real 0.5, padded 0
    // → 0.5; q4 = 0.1; q5 = 1; q6 = 2; q7: real 0, padded m4 = 2 → 2.
    // Pillar 1: eight copies of u' = 30 (ix 3, du = 30 − 28 = 2), depth 5.0 (iy 7, dd = 0),
    // rcs 3, spd 2 — no padded slot: x = [0, 2, 0, 4, 4, 0, 0, 0] = m;
    // q = [0, 0, 2, 0.5, 0, 4, 4, 0].
    let mut pv = vec![13.0, 2.9, 1.0, 3.0, 0.5];
    for _ in 0..8 {
        pv.extend([30.0, 5.0, 1.0, 3.0, 2.0]);
    }
    let v = voxelize_vec(cfg, &pv);
    assert_eq!(v.n, 2);
    let mut scratch = vec![f32::NAN; 8 * (2 * 8 + 16)];
    let mut features = vec![f32::NAN; cfg.max_pillars * 16];
    pfn(cfg, &w, &v.points, &v.counts, v.n, &mut scratch, &mut features).unwrap();
    let expect0 = [1.0, 2.0, 1.0, 0.5, 0.1, 1.0, 2.0, 2.0];
    let expect1 = [0.0, 0.0, 2.0, 0.5, 0.0, 4.0, 4.0, 0.0];
    for c in 0..16 {
        let (e0, e1) = (expect0.get(c).copied().unwrap_or(0.0), expect1.get(c).copied().unwrap_or(0.0));
        assert!((features[c] - e0).abs() < 1e-6, "pillar 0 ch {c}: {}", features[c]);
        assert!((features[16 + c] - e1).abs() < 1e-6, "pillar 1 ch {c}: {}", features[16 + c]);
    }
    assert!(features[32].is_nan(), "only the pillars given are written");
    // Wrong scratch size is an error, not a panic.
    assert!(pfn(cfg, &w, &v.points, &v.counts, v.n, &mut scratch[1..], &mut features).is_err());
    assert!(pfn(cfg, &w, &v.points, &v.counts, 1000, &mut scratch, &mut features).is_err());
}

#[test]
fn scatter_places_features_at_their_cells() {
    let cfg = &TINY;
    let (c1, cells) = (16, 28 * 22);
    let features: Vec<f32> = (0..2).flat_map(|p| (0..c1).map(move |c| (100 * p + c + 1) as f32)).collect();
    let coords = [3u32, 5, 0, 21];
    let mut canvas = vec![f32::NAN; c1 * cells];
    scatter(cfg, &features, &coords, 2, &mut canvas).unwrap();
    for c in 0..c1 {
        for cell in 0..cells {
            let v = canvas[c * cells + cell];
            let want = match cell {
                71 => (c + 1) as f32, // row 3, col 5: 3·22 + 5
                21 => (101 + c) as f32,
                _ => 0.0,
            };
            assert_eq!(v, want, "ch {c} cell {cell}");
        }
    }
    assert!(scatter(cfg, &features, &[28, 0], 1, &mut canvas).is_err());
    assert!(scatter(cfg, &features, &[0, 22], 1, &mut canvas).is_err());
    assert!(scatter(cfg, &features, &coords, 3, &mut canvas).is_err());
}

/// The same stream composed from separate std buffers (no sharing, each conv in sequence),
/// to check the arena choreography: lifetimes, ping-pong and the FPN / head wiring.
fn reference_stream(
    cfg: &ModelConfig,
    w: &ModelWeights,
    proj: &CameraProjection,
    points: &[RadarPoint],
) -> (Vec<f32>, Vec<f32>, RadarDiag) {
    let (pv, n, mut diag) = project_vec(cfg, proj, points, true);
    let v = voxelize_vec(cfg, &pv[..n * PV_FEATURES]);
    diag.voxel_range += v.diag.voxel_range;
    diag.pillar_full += v.diag.pillar_full;
    diag.pillar_overflow += v.diag.pillar_overflow;
    diag.pillars += v.diag.pillars;
    // Voxelization ledger: every perspective-view point is dropped once or stored once.
    let stored: u32 = v.counts[..v.n].iter().map(|&c| u32::from(c)).sum();
    assert_eq!(n as u32, v.diag.voxel_range + v.diag.pillar_full + v.diag.pillar_overflow + stored);
    assert_eq!(n as u32, diag.kept + diag.dummy);
    let (c0, c1) = (cfg.pfn_channels[0], cfg.pfn_channels[1]);
    let slots = cfg.max_points_per_pillar;
    let mut scratch = vec![0.0; slots * (2 * c0 + c1)];
    let mut features = vec![0.0; cfg.max_pillars * c1];
    pfn(cfg, w, &v.points, &v.counts, v.n, &mut scratch, &mut features).unwrap();
    let mut canvas = vec![0.0; c1 * cfg.radar_cells()];
    scatter(cfg, &features, &v.coords, v.n, &mut canvas).unwrap();
    let conv = |id, x: &[f32], in_hw: (usize, usize), act, out_hw: (usize, usize)| {
        let l = w.layer(id).unwrap();
        let mut o = vec![0.0; l.out_ch * out_hw.0 * out_hw.1];
        l.run_conv(x, in_hw.0, in_hw.1, act, &mut o, out_hw).unwrap();
        o
    };
    let relu = Activation::Relu;
    let mut x = canvas;
    let mut hw = (cfg.radar_rows(), cfg.radar_cols());
    let mut stages = Vec::new();
    for stage in 0..3u8 {
        let out_hw = cfg.second_hw(stage as usize);
        for conv_i in 0..=cfg.second_layers[stage as usize] as u8 {
            let id = LayerId::Second { stage, conv: conv_i };
            x = conv(id, &x, if conv_i == 0 { hw } else { out_hw }, relu, out_hw);
        }
        hw = out_hw;
        stages.push(x.clone());
    }
    let grid = (cfg.depth_bins, cfg.feat_w());
    let mut fpn = Vec::new();
    for branch in 0..3u8 {
        let in_hw = cfg.second_hw(branch as usize);
        fpn.extend(conv(LayerId::RadarFpn { branch }, &stages[branch as usize], in_hw, relu, grid));
    }
    let mid = conv(LayerId::RadarContextConv, &fpn, grid, relu, grid);
    let context = conv(LayerId::RadarContextOut, &mid, grid, Activation::None, grid);
    let mid = conv(LayerId::RadarOccupancyConv, &fpn, grid, relu, grid);
    let mut occupancy = conv(LayerId::RadarOccupancyOut, &mid, grid, Activation::None, grid);
    sigmoid_inplace(&mut occupancy);
    (context, occupancy, diag)
}

fn random_points(n: usize, seed: u64) -> Vec<RadarPoint> {
    let mut r = Lcg(seed);
    (0..n)
        .map(|_| {
            let x = 6.0 + 10.0 * r.next(); // −4..16 m: some behind, some beyond 13.2 m
            let y = 6.0 * r.next();
            let z = 1.5 * r.next();
            let sweep = ((r.next() + 1.0) * 3.5) as u32 as f32; // 0..=6, 6 invalid
            [x, y, z, 10.0 * r.next(), 3.0 * r.next(), 3.0 * r.next(), sweep]
        })
        .collect()
}

fn run_arena(
    cfg: &ModelConfig,
    w: &ModelWeights,
    proj: &CameraProjection,
    points: &[RadarPoint],
) -> (Vec<f32>, Vec<f32>, RadarDiag) {
    let p = plan(cfg);
    let mut mem = arena_bytes(&p);
    let mut a = arena(&mut mem, p);
    let mut diag = RadarDiag::default();
    run(cfg, w, proj, points, true, &mut a, &mut diag, &mut crate::pipeline::NoObserver).unwrap();
    let context = a.f32(BufferId::RadarContext).unwrap().to_vec();
    let occupancy = a.f32(BufferId::RadarOccupancy).unwrap().to_vec();
    (context, occupancy, diag)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn run_on_tiny_matches_the_unshared_composition() {
    // TINY (D = 14, W = 11: the transposed branch crops 12 → 11 columns) and an odd-D variant
    // (D = 15: stage 2 is 8 rows, the transposed branch crops 16 → 15 rows).
    let odd = ModelConfig { depth_bins: 15, ..TINY };
    for cfg in [&TINY, &odd] {
        assert!(cfg.check().is_ok());
        let store = random_store(cfg, 11);
        let w = weights(cfg, &store);
        let points = random_points(400, 3);
        let (context, occupancy, diag) = run_arena(cfg, &w, &camera(), &points);
        let (rc, ro, rd) = reference_stream(cfg, &w, &camera(), &points);
        assert_eq!(diag, rd);
        assert_eq!(bits(&context), bits(&rc), "{}", cfg.depth_bins);
        assert_eq!(bits(&occupancy), bits(&ro), "{}", cfg.depth_bins);
        assert_eq!(context.len(), 16 * cfg.depth_bins * 11);
        assert!(context.iter().all(|v| v.is_finite()));
        assert!(occupancy.iter().all(|&v| v > 0.0 && v < 1.0));
        assert!(context.iter().any(|&v| v != context[0]));
        // Every point is accounted for (rules: frame, camera, truncation, pillars).
        let frame_ok = points.len() as u32 - diag.nonfinite - diag.sweep;
        assert_eq!(frame_ok, diag.behind + diag.beyond + diag.outside_image + diag.truncated + diag.kept);
        assert_eq!(diag.kept as usize, cfg.radar_points_per_camera);
        assert!(diag.sweep > 0 && diag.behind > 0 && diag.beyond > 0 && diag.truncated > 0);
        assert!(diag.kept > 0 && diag.pillars > 1);
        // Deterministic: the same frame again gives the same bytes.
        let (c2, o2, d2) = run_arena(cfg, &w, &camera(), &points);
        assert_eq!((bits(&c2), bits(&o2), d2), (bits(&context), bits(&occupancy), diag));
    }
}

#[test]
fn backbone_starts_from_a_canvas_in_the_arena() {
    let cfg = &TINY;
    let store = random_store(cfg, 17);
    let w = weights(cfg, &store);
    let p = plan(cfg);
    let mut mem = arena_bytes(&p);
    let mut a = arena(&mut mem, p);
    // A canvas that is zero except one pillar: the same as running the stream on one point
    // whose pillar features are those values. Compare with the full run on that point.
    let points = [pt(10.0, 0.0, 0.0, 0.0)];
    let (context, occupancy, _) = run_arena(cfg, &w, &camera(), &points);
    let canvas = {
        // Re-derive the canvas of that point without the arena.
        let (pv, n, _) = project_vec(cfg, &camera(), &points, true);
        let v = voxelize_vec(cfg, &pv[..n * PV_FEATURES]);
        let mut scratch = vec![0.0; 8 * 32];
        let mut f = vec![0.0; 128 * 16];
        pfn(cfg, &w, &v.points, &v.counts, v.n, &mut scratch, &mut f).unwrap();
        let mut c = vec![0.0; 16 * cfg.radar_cells()];
        scatter(cfg, &f, &v.coords, v.n, &mut c).unwrap();
        c
    };
    a.f32(BufferId::RadarContext).unwrap().fill(f32::NAN);
    a.f32(BufferId::RadarCanvas).unwrap().copy_from_slice(&canvas);
    backbone_and_heads(cfg, &w, &mut a).unwrap();
    assert_eq!(bits(a.f32(BufferId::RadarContext).unwrap()), bits(&context));
    assert_eq!(bits(a.f32(BufferId::RadarOccupancy).unwrap()), bits(&occupancy));
}

#[test]
fn bad_inputs_never_panic() {
    let cfg = &TINY;
    let store = random_store(cfg, 23);
    let w = weights(cfg, &store);
    let nan = [[f32::NAN; 7]; 50];
    let big = f32::MAX;
    let huge = [
        [1e30, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        [-1e30, 1e30, 1e30, 1.0, 0.0, 0.0, 0.0],
        [big, big, big, 1.0, 0.0, 0.0, 0.0],
        [-big, -big, -big, 1.0, 0.0, 0.0, 0.0],
        [50.0, 3e38, 0.0, 1.0, 0.0, 0.0, 0.0],
        [0.2, 0.0, 3e38, 1.0, 0.0, 0.0, 0.0],
        [10.0, 0.0, 0.0, big, 0.0, 0.0, 1e9],
    ];
    let empty: [RadarPoint; 0] = [];
    for (name, points) in [("empty", &empty[..]), ("nan", &nan[..]), ("huge", &huge[..])] {
        let (context, occupancy, diag) = run_arena(cfg, &w, &camera(), points);
        assert_eq!(diag.dummy, 1, "{name}");
        assert!(context.iter().all(|v| v.is_finite()), "{name}");
        assert!(occupancy.iter().all(|&v| v > 0.0 && v < 1.0), "{name}");
    }
    let (_, _, d) = run_arena(cfg, &w, &camera(), &nan);
    assert_eq!((d.nonfinite, d.kept, d.pillars), (50, 0, 1));
    let (_, _, d) = run_arena(cfg, &w, &camera(), &huge);
    assert_eq!((d.beyond, d.behind, d.outside_image, d.sweep), (2, 2, 2, 1));
    // A finite velocity whose square overflows f32 makes spd_n infinite: dropped as
    // non-finite (rule 1). A huge but finite RCS stays (nothing panics).
    let fast = [[10.0, 0.0, 0.0, 1.0, big, big, 0.0], [10.0, 0.1, 0.0, big, 0.0, 0.0, 0.0]];
    let (context, _, d) = run_arena(cfg, &w, &camera(), &fast[..1]);
    assert_eq!((d.nonfinite, d.kept, d.dummy), (1, 0, 1));
    assert!(context.iter().all(|v| v.is_finite()));
    let _ = run_arena(cfg, &w, &camera(), &fast);
    // Sub-steps with undersized or inconsistent buffers.
    let mut d = RadarDiag::default();
    // Two in-range points (ix 1, iy 2) and two stray floats; no pillar capacity, short map.
    let pv = [10.0f32, 3.0, 1.0, 0.0, 0.0, 10.0, 3.0, 1.0, 0.0, 0.0, 1.0, 1.0];
    let (mut pp, mut co, mut cn, mut mp) = ([0.0f32; 7], [0u32; 1], [0u8; 0], [0u16; 50]);
    assert_eq!(voxelize(cfg, &pv, 99, &mut pp, &mut co, &mut cn, &mut mp, &mut d), 0);
    assert_eq!((d.pillar_overflow, d.voxel_range), (2, 0));
    let mut short_map = [0u16; 3];
    assert_eq!(voxelize(cfg, &pv, 2, &mut pp, &mut co, &mut cn, &mut short_map, &mut d), 0);
    assert_eq!(d.voxel_range, 2);
    // An arena for another configuration is an error, not a panic.
    let other = ModelConfig { depth_bins: 15, ..TINY };
    let p = plan(&TINY);
    let mut mem = arena_bytes(&p);
    let mut a = arena(&mut mem, p);
    let store15 = random_store(&other, 1);
    let w15 = weights(&other, &store15);
    assert!(
        run(&other, &w15, &camera(), &[], true, &mut a, &mut d, &mut crate::pipeline::NoObserver).is_err()
    );
    let bad = ModelConfig { max_pillars: 0, ..TINY };
    assert!(run(&bad, &w, &camera(), &[], true, &mut a, &mut d, &mut crate::pipeline::NoObserver).is_err());
}

#[test]
#[ignore = "full-size shapes, a few seconds: cargo test --release -- --ignored full_size"]
fn full_size_shapes_run() {
    use crate::config::{CRN_R18, CRN_R18_RANGE_77};
    // The nuScenes-like ida of the full configs: scale 0.44, crop 140 rows.
    let mut c = calib(0.0);
    c.ida[0][0] = 0.44;
    c.ida[1][1] = 0.44;
    c.ida[1][3] = -140.0;
    let proj = CameraProjection::new(&c, 0).unwrap();
    for cfg in [&CRN_R18, &CRN_R18_RANGE_77] {
        let cfg = &ModelConfig { cameras: 1, ..*cfg };
        let store = random_store(cfg, 29);
        let w = weights(cfg, &store);
        let points = random_points(3000, 8);
        let (context, occupancy, diag) = run_arena(cfg, &w, &proj, &points);
        assert_eq!(context.len(), cfg.context_channels * cfg.depth_bins * 44);
        assert!(context.iter().all(|v| v.is_finite()), "{}", cfg.name);
        assert!(occupancy.iter().all(|&v| v > 0.0 && v < 1.0), "{}", cfg.name);
        assert!(diag.pillars > 10, "{diag:?}");
    }
}
