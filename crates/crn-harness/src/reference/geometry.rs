//! Frustum geometry and pooling tables in f64 (CRN-SPEC §4, front-half rules "Geometry and
//! lookup tables").

use crn_core::config::ModelConfig;
use crn_core::input::CameraCalib;

/// 4×4 f64 matrix, row-major.
pub type Mat4 = [[f64; 4]; 4];

/// Geometry tables of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Geometry {
    /// N·D·W: BEV cell `iy·X + ix` of frustum column (n, d, w), from its h = 0 point; −1 when
    /// dropped.
    pub cell: Vec<i64>,
    /// N·D·H·W: frustum point ego z strictly inside (z_min, z_max).
    pub v_mask: Vec<bool>,
    /// N·H·W: any over d of `v_mask`.
    pub a_mask: Vec<bool>,
    /// Y·X: columns of all cameras mapped to each cell.
    pub count: Vec<u32>,
    /// N·D·H·W ego-frame frustum points.
    pub points: Vec<[f64; 3]>,
}

/// Gauss–Jordan inverse with partial pivoting; `None` when |det| < 1e-12 or the inverse is
/// not finite.
pub fn invert4(m: &Mat4) -> Option<Mat4> {
    let mut a = *m;
    let mut inv = identity4();
    let mut det = 1.0;
    for col in 0..4 {
        let pivot = (col..4).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if pivot != col {
            a.swap(pivot, col);
            inv.swap(pivot, col);
            det = -det;
        }
        let p = a[col][col];
        det *= p;
        if p == 0.0 {
            return None;
        }
        for k in 0..4 {
            a[col][k] /= p;
            inv[col][k] /= p;
        }
        for row in 0..4 {
            if row != col {
                let f = a[row][col];
                if f != 0.0 {
                    for k in 0..4 {
                        a[row][k] -= f * a[col][k];
                        inv[row][k] -= f * inv[col][k];
                    }
                }
            }
        }
    }
    let finite = inv.iter().flatten().all(|v| v.is_finite());
    (det.abs() >= 1e-12 && det.is_finite() && finite).then_some(inv)
}

/// Identity matrix.
pub fn identity4() -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

/// Matrix product `a·b`.
pub fn mul4(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            m[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Matrix–vector product `m·v`.
pub fn apply4(m: &Mat4, v: [f64; 4]) -> [f64; 4] {
    let mut r = [0.0; 4];
    for (i, ri) in r.iter_mut().enumerate() {
        *ri = (0..4).map(|k| m[i][k] * v[k]).sum();
    }
    r
}

fn widen4(m: &[[f32; 4]; 4]) -> Mat4 {
    let mut r = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            r[i][j] = m[i][j] as f64;
        }
    }
    r
}

/// Calibration of one camera widened to f64, with the inverses the stages need.
pub(crate) struct CalibF64 {
    /// K (3×3) padded to 4×4.
    pub k4: Mat4,
    /// Its inverse.
    pub k4_inv: Mat4,
    pub cam_to_ego: Mat4,
    pub ego_to_cam: Mat4,
    pub ida_inv: Mat4,
}

/// Validates the calibration of every camera (finite entries, invertible K, ida, cam_to_ego)
/// and widens it. Errors name the camera and the matrix.
pub(crate) fn calib_f64(cfg: &ModelConfig, calib: &[CameraCalib]) -> Result<Vec<CalibF64>, String> {
    if calib.len() != cfg.cameras {
        return Err(format!("calibration: {} cameras, expected {}", calib.len(), cfg.cameras));
    }
    calib
        .iter()
        .enumerate()
        .map(|(n, c)| {
            if !c.is_finite() {
                return Err(format!("calibration of camera {n}: non-finite entry"));
            }
            let mut k4 = identity4();
            for (row, k_row) in k4.iter_mut().zip(&c.intrinsics) {
                for (v, &k) in row.iter_mut().zip(k_row) {
                    *v = k as f64;
                }
            }
            let cam_to_ego = widen4(&c.cam_to_ego);
            let ida = widen4(&c.ida);
            let singular = |what: &str| format!("calibration of camera {n}: {what} is singular");
            let k4_inv = invert4(&k4).ok_or_else(|| singular("intrinsics"))?;
            let ego_to_cam = invert4(&cam_to_ego).ok_or_else(|| singular("cam_to_ego"))?;
            let ida_inv = invert4(&ida).ok_or_else(|| singular("ida"))?;
            Ok(CalibF64 { k4, k4_inv, cam_to_ego, ego_to_cam, ida_inv })
        })
        .collect()
}

/// Frustum constants (u_w, v_h, d_k), each computed in f64 and rounded to f32.
pub(crate) fn frustum_constants(cfg: &ModelConfig) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let linspace = |n: usize, extent: usize| -> Vec<f64> {
        (0..n)
            .map(|i| {
                let v = if n > 1 { i as f64 * (extent as f64 - 1.0) / (n as f64 - 1.0) } else { 0.0 };
                v as f32 as f64
            })
            .collect()
    };
    let u = linspace(cfg.feat_w(), cfg.image_w);
    let v = linspace(cfg.feat_h(), cfg.image_h);
    let d = (0..cfg.depth_bins)
        .map(|k| (cfg.depth_min_m as f64 + cfg.depth_step_m as f64 * k as f64) as f32 as f64)
        .collect();
    (u, v, d)
}

/// BEV cell of an ego point: `trunc((x − bev_min)/cell)` per axis (toward zero, so
/// (bev_min − cell, bev_min) lands in cell 0), dropped outside `[0, X) × [0, Y)`.
pub(crate) fn bev_cell(cfg: &ModelConfig, x: f64, y: f64) -> Option<usize> {
    let (min, cell) = (cfg.bev_min_m as f64, cfg.bev_cell_m as f64);
    let ix = ((x - min) / cell).trunc();
    let iy = ((y - min) / cell).trunc();
    let inside = |i: f64, n: usize| i >= 0.0 && i < n as f64;
    (inside(ix, cfg.bev_x) && inside(iy, cfg.bev_y)).then(|| iy as usize * cfg.bev_x + ix as usize)
}

/// Builds the geometry tables of one frame (CRN-SPEC §4):
/// `X = cam_to_ego · K₄⁻¹ · (u0·d, v0·d, d, 1)` with `(u0, v0) = ida⁻¹ · (u_w, v_h, d_k, 1)`.
/// Non-finite or singular calibration is an error.
pub fn geometry(cfg: &ModelConfig, calib: &[CameraCalib]) -> Result<Geometry, String> {
    let mats = calib_f64(cfg, calib)?;
    let (us, vs, ds) = frustum_constants(cfg);
    let (n_cam, d_n, h_n, w_n) = (cfg.cameras, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let (z_min, z_max) = (cfg.z_min_m as f64, cfg.z_max_m as f64);
    let mut g = Geometry {
        cell: vec![-1; n_cam * d_n * w_n],
        v_mask: vec![false; n_cam * d_n * h_n * w_n],
        a_mask: vec![false; n_cam * h_n * w_n],
        count: vec![0; cfg.bev_cells()],
        points: vec![[0.0; 3]; n_cam * d_n * h_n * w_n],
    };
    for (n, m) in mats.iter().enumerate() {
        // The reference multiplies the matrices first (sensor2ego · K⁻¹), then applies them.
        let combine = mul4(&m.cam_to_ego, &m.k4_inv);
        for (d, &dk) in ds.iter().enumerate() {
            for (h, &vh) in vs.iter().enumerate() {
                for (w, &uw) in us.iter().enumerate() {
                    let raw = apply4(&m.ida_inv, [uw, vh, dk, 1.0]);
                    let x = apply4(&combine, [raw[0] * dk, raw[1] * dk, dk, 1.0]);
                    let i = ((n * d_n + d) * h_n + h) * w_n + w;
                    g.points[i] = [x[0], x[1], x[2]];
                    let valid = z_min < x[2] && x[2] < z_max;
                    g.v_mask[i] = valid;
                    if valid {
                        g.a_mask[(n * h_n + h) * w_n + w] = true;
                    }
                    if h == 0 {
                        if let Some(c) = bev_cell(cfg, x[0], x[1]) {
                            g.cell[(n * d_n + d) * w_n + w] = c as i64;
                            g.count[c] += 1;
                        }
                    }
                }
            }
        }
    }
    Ok(g)
}

/// The reference implementation's rounding of the frustum geometry (CRN-SPEC §13), written
/// out on its own from the f64 tables `g` (of [`geometry`] or a past frame's
/// `temporal::geometry_with_extrinsics`): each ego-frame point is cast to half precision the
/// way PyTorch casts a double tensor (`.half()`: double → float → half, round to nearest
/// even), the validity mask is `z_min < z₁₆ < z_max`, and the cell is the reference's voxel
/// index in float32: `voxel_coord = float32(min + size/2)`, `voxel_size = float32(size)`,
/// `((x₁₆ − (voxel_coord − voxel_size/2)) / voxel_size).int()` (toward zero), dropped
/// outside [0, X) × [0, Y).
pub fn fp16_reference_rule(cfg: &ModelConfig, g: &Geometry) -> Geometry {
    let (n_cam, d_n, h_n, w_n) = (cfg.cameras, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let half = |v: f64| -> f64 { f64::from(half::f16::from_f32(v as f32)) };
    let size = cfg.bev_cell_m;
    let voxel_coord = (f64::from(cfg.bev_min_m) + f64::from(size) / 2.0) as f32;
    let lower = voxel_coord - size / 2.0;
    let index = |v: f64, n: usize| -> Option<usize> {
        let i = ((v as f32 - lower) / size) as i64; // `.int()`: toward zero
        (i >= 0 && (i as usize) < n).then_some(i as usize)
    };
    let (z_min, z_max) = (f64::from(cfg.z_min_m), f64::from(cfg.z_max_m));
    let mut out = Geometry {
        cell: vec![-1; n_cam * d_n * w_n],
        v_mask: vec![false; g.v_mask.len()],
        a_mask: vec![false; g.a_mask.len()],
        count: vec![0; cfg.bev_cells()],
        points: g.points.iter().map(|p| p.map(half)).collect(),
    };
    for n in 0..n_cam {
        for d in 0..d_n {
            for h in 0..h_n {
                for w in 0..w_n {
                    let i = ((n * d_n + d) * h_n + h) * w_n + w;
                    let p = out.points[i];
                    if z_min < p[2] && p[2] < z_max {
                        out.v_mask[i] = true;
                        out.a_mask[(n * h_n + h) * w_n + w] = true;
                    }
                    if h == 0 {
                        if let (Some(ix), Some(iy)) = (index(p[0], cfg.bev_x), index(p[1], cfg.bev_y)) {
                            let c = iy * cfg.bev_x + ix;
                            out.cell[(n * d_n + d) * w_n + w] = c as i64;
                            out.count[c] += 1;
                        }
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crn_core::config::TINY;

    /// Test rig: K = [[128, 0, 192], [0, 128, 96], [0, 0, 1]]; ida = scale 0.5 and crop
    /// (u' = 0.5u − 8, v' = 0.5v − 20, so u = 2u' + 16, v = 2v' + 40); cam_to_ego maps camera
    /// z (forward) → ego x, camera x → ego −y, camera y → ego −z, plus translation t.
    /// All constants are exact in binary, so the hand values below are exact.
    pub fn rig(t: [f32; 3]) -> CameraCalib {
        CameraCalib {
            intrinsics: [[128.0, 0.0, 192.0], [0.0, 128.0, 96.0], [0.0, 0.0, 1.0]],
            cam_to_ego: [
                [0.0, 0.0, 1.0, t[0]],
                [-1.0, 0.0, 0.0, t[1]],
                [0.0, -1.0, 0.0, t[2]],
                [0.0, 0.0, 0.0, 1.0],
            ],
            ida: [[0.5, 0.0, 0.0, -8.0], [0.0, 0.5, 0.0, -20.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        }
    }

    /// TINY frustum (D = 14, H = 4, W = 11; u_w = 17.5w, v_h = 21h) on a ±51.2 m, 128×128 grid.
    fn cfg(cameras: usize) -> ModelConfig {
        ModelConfig { cameras, bev_x: 128, bev_y: 128, bev_min_m: -51.2, ..TINY }
    }

    fn idx(c: &ModelConfig, n: usize, d: usize, h: usize, w: usize) -> usize {
        ((n * c.depth_bins + d) * c.feat_h() + h) * c.feat_w() + w
    }

    #[test]
    fn hand_computed_point_and_cell() {
        let c = cfg(1);
        let g = geometry(&c, &[rig([1.5, 0.5, 1.6])]).unwrap();
        // (w, h, k) = (2, 1, 5): u' = 17.5·2 = 35, v' = 21·1 = 21, d = f32(2 + 0.8·5) = 6.
        // ida⁻¹: u = 2·35 + 16 = 86, v = 2·21 + 40 = 82.
        // K⁻¹·(86·6, 82·6, 6): x_c = 6·(86 − 192)/128 = −4.96875, y_c = 6·(82 − 96)/128 =
        // −0.65625, z_c = 6.
        // ego = (z_c + 1.5, −x_c + 0.5, −y_c + 1.6) = (7.5, 5.46875, 0.65625 + f32(1.6)).
        let p = g.points[idx(&c, 0, 5, 1, 2)];
        assert_eq!(p[0], 7.5);
        assert_eq!(p[1], 5.46875);
        assert_eq!(p[2], 0.65625 + 1.6f32 as f64);
        assert!(g.v_mask[idx(&c, 0, 5, 1, 2)]);
        // Cell from the h = 0 point (same x, y for this level camera):
        // ix = trunc((7.5 + 51.2)/0.8) = trunc(73.375) = 73,
        // iy = trunc((5.46875 + 51.2)/0.8) = trunc(70.836) = 70 → 70·128 + 73 = 9033.
        let h0 = g.points[idx(&c, 0, 5, 0, 2)];
        assert_eq!((h0[0], h0[1]), (7.5, 5.46875));
        assert_eq!(g.cell[5 * c.feat_w() + 2], 9033);
        // h = 0 at d = 6: v = 40, y_c = 6·(40 − 96)/128 = −2.625, z = 2.625 + 1.6 = 4.225 > 3.
        assert!(!g.v_mask[idx(&c, 0, 5, 0, 2)]);
        // Counts: every one of the 14·11 columns lands in the grid (|x|, |y| < 20 m).
        assert_eq!(g.count.iter().sum::<u32>(), 154);
        assert_eq!(g.count[9033], 1);
        assert!(g.cell.iter().all(|&i| i >= 0));
    }

    #[test]
    fn bev_edges_truncate_toward_zero() {
        // At d = 2 (k = 0) ego x = 2 + t_x exactly; w = 0 gives u = 16, x_c = 2·(16 − 192)/128
        // = −2.75, ego y = 2.75 + 0.5 = 3.25 → iy = trunc(54.45/0.8) = 68.
        let c = cfg(5);
        let cams = [
            rig([-53.5, 0.5, 1.6]),   // x = −51.5: (−51.5 + 51.2)/0.8 = −0.375 → 0, kept
            rig([-54.1, 0.5, 1.6]),   // x = −52.1: −1.125 → −1, dropped
            rig([49.2, 0.5, 1.6]),    // x = f32(51.2): exactly 128 → dropped (upper edge strict)
            rig([49.1, 0.5, 1.6]),    // x = 51.1: 127.875 → 127, kept
            rig([-51.2, -54.9, 1.6]), // x = −49.2 → ix 2; y = 2.75 − 54.9 = −52.15 → dropped
        ];
        let g = geometry(&c, &cams).unwrap();
        let col = |n: usize| g.cell[n * c.depth_bins * c.feat_w()];
        assert_eq!(g.points[idx(&c, 0, 0, 0, 0)][0], -51.5);
        assert_eq!(col(0), 68 * 128);
        assert_eq!(col(1), -1);
        // f32(49.2) + 2 = f32(51.2) = 64·f32(0.8), and bev_min = −f32(51.2): the quotient is 128.
        assert_eq!(g.points[idx(&c, 2, 0, 0, 0)][0], 51.2f32 as f64);
        assert_eq!(col(2), -1);
        assert_eq!(col(3), 68 * 128 + 127);
        assert_eq!(col(4), -1);
        // d = f32(2.8), w = 0: x_c = 2.8·(16 − 192)/128 = −3.85, y = 4.35 → iy = trunc(69.44)
        // = 69. Camera 0: x = −50.7 → trunc(0.625) = 0; camera 1: x = −51.3 → trunc(−0.125)
        // = 0, kept.
        assert_eq!(g.cell[c.feat_w()], 69 * 128);
        assert_eq!(g.cell[c.depth_bins * c.feat_w() + c.feat_w()], 69 * 128);
        // Cell (68, 0) also receives (d = 2.8, w = 1) of cameras 0, 1 (y = 3.58) and
        // (d = 3.6, w = 2) of camera 1 (x = −50.5, y = 3.48).
        assert_eq!(g.count[68 * 128], 4);
        for (cell, &n) in g.count.iter().enumerate() {
            assert_eq!(n as usize, g.cell.iter().filter(|&&c| c == cell as i64).count());
        }
    }

    #[test]
    fn z_mask_is_strict() {
        // At d = 2, ego z = −y_c + t_z with y_c = 2·(v − 96)/128 and v = 42h + 40:
        // h = 0: y_c = −0.875; h = 1: −0.21875; h = 2: 0.4375; h = 3: 1.09375.
        let c = cfg(2);
        let g = geometry(&c, &[rig([10.0, 0.0, 2.125]), rig([10.0, 0.0, -3.90625])]).unwrap();
        let z = |n, h| g.points[idx(&c, n, 0, h, 0)][2];
        // Camera 0: z(h=0) = 3.0 exactly → outside; z(h=1) = 2.34375 → inside.
        assert_eq!(z(0, 0), 3.0);
        assert!(!g.v_mask[idx(&c, 0, 0, 0, 0)]);
        assert_eq!(z(0, 1), 2.34375);
        assert!(g.v_mask[idx(&c, 0, 0, 1, 0)]);
        // Camera 1: z(h=3) = −5.0 exactly → outside; z(h=2) = −4.34375 → inside.
        assert_eq!(z(1, 3), -5.0);
        assert!(!g.v_mask[idx(&c, 1, 0, 3, 0)]);
        assert_eq!(z(1, 2), -4.34375);
        assert!(g.v_mask[idx(&c, 1, 0, 2, 0)]);
        // A = any over d: camera 0, h = 1 is valid at d = 2, so A is set.
        assert!(g.a_mask[c.feat_w()]);
        // Camera 0, h = 0: y_c = −0.4375·d, z = 0.4375·d + 2.125 ≥ 3 for every d ≥ 2.
        assert!(!g.a_mask[0]);
        for (n, a) in g.a_mask.chunks(c.feat_h() * c.feat_w()).enumerate() {
            for (hw, &av) in a.iter().enumerate() {
                let (h, w) = (hw / c.feat_w(), hw % c.feat_w());
                let any = (0..c.depth_bins).any(|d| g.v_mask[idx(&c, n, d, h, w)]);
                assert_eq!(av, any);
            }
        }
    }

    #[test]
    fn bad_calibration_is_an_error() {
        let c = cfg(1);
        let mut cam = rig([0.0; 3]);
        cam.intrinsics[1][1] = 0.0;
        cam.intrinsics[1][2] = 0.0;
        assert!(geometry(&c, &[cam]).unwrap_err().contains("intrinsics"));
        let mut cam = rig([0.0; 3]);
        cam.ida[0][0] = f32::NAN;
        assert!(geometry(&c, &[cam]).unwrap_err().contains("non-finite"));
        let mut cam = rig([0.0; 3]);
        cam.cam_to_ego[2] = [0.0; 4];
        assert!(geometry(&c, &[cam]).unwrap_err().contains("cam_to_ego"));
        let mut cam = rig([0.0; 3]);
        cam.ida[1][1] = 1e-14;
        assert!(geometry(&c, &[cam]).unwrap_err().contains("ida"));
        assert!(geometry(&c, &[rig([0.0; 3]); 2]).is_err());
        let inv = invert4(&widen4(&rig([1.0, 2.0, 3.0]).cam_to_ego)).unwrap();
        let back = mul4(&inv, &widen4(&rig([1.0, 2.0, 3.0]).cam_to_ego));
        assert_eq!(back, identity4());
    }
}
