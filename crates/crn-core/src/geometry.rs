//! Geometry: calibration inversion and the frustum → BEV lookup tables (CRN-SPEC §4,
//! docs/front-half-rules.md). All geometry is computed once, in f64, from the f32 calibration.

use crate::error::{Error, Result};
use crate::input::CameraCalib;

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
        let ego_to_cam = invert4(&widen4(&calib.cam_to_ego))
            .ok_or(Error::CalibrationSingular { camera: cam })?;
        invert4(&pad_intrinsics(&calib.intrinsics))
            .ok_or(Error::CalibrationSingular { camera: cam })?;
        invert4(&widen4(&calib.ida)).ok_or(Error::CalibrationSingular { camera: cam })?;
        let mut k = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                k[r][c] = calib.intrinsics[r][c] as f64;
            }
        }
        Ok(CameraProjection {
            ego_to_cam,
            intrinsics: k,
            ida: calib.ida,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_of_a_rigid_transform() {
        // Rotation of 90° about z plus a translation: inverse is Rᵀ, −Rᵀt.
        let m = [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let inv = invert4(&m).unwrap();
        let expect = [
            [0.0, 1.0, 0.0, -2.0],
            [-1.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0, -3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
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
