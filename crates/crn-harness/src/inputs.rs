//! The engine's input files: one safetensors file per frame with these f32 tensors
//! (row-major, N = `cfg.cameras`, H×W = `cfg.feat_h()`×`cfg.feat_w()`).
//!
//! | name               | shape                       | dtype | units                   | frame / meaning |
//! |--------------------|-----------------------------|-------|-------------------------|-----------------|
//! | `calib.intrinsics` | (N, 3, 3)                   | f32   | px                      | pinhole K of the raw image (1600×900 for nuScenes) |
//! | `calib.cam_to_ego` | (N, 4, 4)                   | f32   | m (rotation unitless)   | camera → ego (sensor2ego), ego: x forward, y left, z up, origin at the rear axle on the ground |
//! | `calib.ida`        | (N, 4, 4)                   | f32   | px                      | raw pixel → network-input pixel (eval: `u' = s·u`, `v' = s·v − crop`) |
//! | `radar.points`     | (P, 7)                      | f32   | m, dBsm, m/s, index     | x, y, z (m, ego); RCS (dBsm); vx, vy (m/s, ego frame, ego-motion compensated); sweep index (0 = newest, integral value) |
//! | `camera.neck`      | (N, neck_channels, H, W)    | f32   | —                       | camera neck features at stride 16, camera order FRONT_LEFT, FRONT, FRONT_RIGHT, BACK_LEFT, BACK, BACK_RIGHT |
//!
//! `P = 0` is allowed (shape `(0, 7)`): a frame without radar. Camera order everywhere is the
//! model order of [`crate::scene::CAMERA_NAMES`]. Stage tensors of dumps (for example
//! `camera.depth` (N, D, H, W)) are read with [`tensor_checked`].

use crn_core::input::{radar_field, CameraCalib, RadarPoint};
use crn_core::ModelConfig;

use crate::scene::Scene;
use crate::tensor::{Tensor, TensorMap};

/// Name of the intrinsics tensor, (N, 3, 3).
pub const CALIB_INTRINSICS: &str = "calib.intrinsics";
/// Name of the camera → ego tensor, (N, 4, 4).
pub const CALIB_CAM_TO_EGO: &str = "calib.cam_to_ego";
/// Name of the image-data-augmentation tensor, (N, 4, 4).
pub const CALIB_IDA: &str = "calib.ida";
/// Name of the radar point tensor, (P, 7).
pub const RADAR_POINTS: &str = "radar.points";
/// Name of the camera neck feature tensor, (N, neck_channels, H, W).
pub const CAMERA_NECK: &str = "camera.neck";

/// Why an input file cannot be used.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum InputError {
    /// A required tensor is not in the file.
    Missing {
        /// Tensor name.
        name: String,
    },
    /// A tensor has the wrong shape.
    Shape {
        /// Tensor name.
        name: String,
        /// Expected shape, as text (`(6, 3, 3)`, `(P, 7)`).
        expected: String,
        /// Shape found in the file.
        got: Vec<usize>,
    },
}

impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InputError::Missing { name } => write!(f, "input tensor `{name}` is missing"),
            InputError::Shape { name, expected, got } => {
                write!(f, "input tensor `{name}`: expected shape {expected}, got {}", shape_text(got))
            }
        }
    }
}

impl std::error::Error for InputError {}

fn shape_text(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    format!("({})", parts.join(", "))
}

fn get<'a>(map: &'a TensorMap, name: &str) -> Result<&'a Tensor, InputError> {
    map.get(name).ok_or_else(|| InputError::Missing { name: name.to_string() })
}

/// The tensor `name` with exactly `expected_shape`; errors name the tensor and both shapes.
pub fn tensor_checked<'a>(
    map: &'a TensorMap,
    name: &str,
    expected_shape: &[usize],
) -> Result<&'a Tensor, InputError> {
    let t = get(map, name)?;
    if t.shape != expected_shape || t.data.len() != expected_shape.iter().product::<usize>() {
        return Err(InputError::Shape {
            name: name.to_string(),
            expected: shape_text(expected_shape),
            got: t.shape.clone(),
        });
    }
    Ok(t)
}

/// The input tensors of a scene (see the module table).
pub fn scene_to_inputs(scene: &Scene) -> TensorMap {
    let n = scene.calib.len();
    let mut k = Vec::with_capacity(n * 9);
    let mut e = Vec::with_capacity(n * 16);
    let mut a = Vec::with_capacity(n * 16);
    for c in &scene.calib {
        k.extend(c.intrinsics.iter().flatten());
        e.extend(c.cam_to_ego.iter().flatten());
        a.extend(c.ida.iter().flatten());
    }
    let p = scene.radar_points.len();
    let pts: Vec<f32> = scene.radar_points.iter().flatten().copied().collect();
    let mut m = TensorMap::new();
    m.insert(CALIB_INTRINSICS.into(), Tensor { shape: vec![n, 3, 3], data: k });
    m.insert(CALIB_CAM_TO_EGO.into(), Tensor { shape: vec![n, 4, 4], data: e });
    m.insert(CALIB_IDA.into(), Tensor { shape: vec![n, 4, 4], data: a });
    m.insert(RADAR_POINTS.into(), Tensor { shape: vec![p, radar_field::COUNT], data: pts });
    m.insert(CAMERA_NECK.into(), scene.neck.clone());
    m
}

/// The calibration of `cfg.cameras` cameras from `calib.intrinsics`, `calib.cam_to_ego` and
/// `calib.ida`. Values are returned as stored (no finiteness or rigidity check: the engine
/// reports those).
pub fn calib_from_inputs(cfg: &ModelConfig, map: &TensorMap) -> Result<Vec<CameraCalib>, InputError> {
    let n = cfg.cameras;
    let k = tensor_checked(map, CALIB_INTRINSICS, &[n, 3, 3])?;
    let e = tensor_checked(map, CALIB_CAM_TO_EGO, &[n, 4, 4])?;
    let a = tensor_checked(map, CALIB_IDA, &[n, 4, 4])?;
    let mut out = Vec::with_capacity(n);
    for cam in 0..n {
        let mut c = CameraCalib { intrinsics: [[0.0; 3]; 3], cam_to_ego: [[0.0; 4]; 4], ida: [[0.0; 4]; 4] };
        for r in 0..3 {
            for q in 0..3 {
                c.intrinsics[r][q] = k.data[cam * 9 + r * 3 + q];
            }
        }
        for r in 0..4 {
            for q in 0..4 {
                c.cam_to_ego[r][q] = e.data[cam * 16 + r * 4 + q];
                c.ida[r][q] = a.data[cam * 16 + r * 4 + q];
            }
        }
        out.push(c);
    }
    Ok(out)
}

/// The radar points of `radar.points` (P, 7), in file order. P = 0 is allowed; a
/// one-dimensional empty tensor (shape `(0,)`) is accepted as P = 0 too.
pub fn radar_from_inputs(map: &TensorMap) -> Result<Vec<RadarPoint>, InputError> {
    let t = get(map, RADAR_POINTS)?;
    let ok = t.shape.len() == 2
        && t.shape[1] == radar_field::COUNT
        && t.data.len() == t.shape[0] * radar_field::COUNT;
    let empty_1d = t.shape == [0] && t.data.is_empty();
    if empty_1d {
        return Ok(Vec::new());
    }
    if !ok {
        return Err(InputError::Shape {
            name: RADAR_POINTS.to_string(),
            expected: format!("(P, {})", radar_field::COUNT),
            got: t.shape.clone(),
        });
    }
    Ok(t.data
        .chunks_exact(radar_field::COUNT)
        .map(|c| {
            let mut p = [0.0f32; radar_field::COUNT];
            p.copy_from_slice(c);
            p
        })
        .collect())
}

/// The camera neck features `camera.neck` (N, neck_channels, H, W) of `cfg`.
pub fn neck_from_inputs<'a>(cfg: &ModelConfig, map: &'a TensorMap) -> Result<&'a Tensor, InputError> {
    tensor_checked(map, CAMERA_NECK, &[cfg.cameras, cfg.neck_channels, cfg.feat_h(), cfg.feat_w()])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{synthetic_scene, with_bad_points, without_radar};
    use crate::tensor::{read_safetensors_bytes, write_safetensors_bytes};
    use crn_core::config::{CRN_R18, TINY};

    fn roundtrip(m: &TensorMap) -> TensorMap {
        read_safetensors_bytes(&write_safetensors_bytes(m).unwrap()).unwrap()
    }

    #[test]
    fn scene_roundtrips_through_safetensors() {
        for cfg in [&TINY, &CRN_R18] {
            let scene = with_bad_points(&synthetic_scene(cfg, 3));
            let back = roundtrip(&scene_to_inputs(&scene));
            let calib = calib_from_inputs(cfg, &back).unwrap();
            assert_eq!(calib, scene.calib);
            let pts = radar_from_inputs(&back).unwrap();
            assert_eq!(pts.len(), scene.radar_points.len());
            for (a, b) in pts.iter().zip(&scene.radar_points) {
                // Bitwise (NaN-safe) equality.
                let a: Vec<u32> = a.iter().map(|v| v.to_bits()).collect();
                let b: Vec<u32> = b.iter().map(|v| v.to_bits()).collect();
                assert_eq!(a, b);
            }
            assert_eq!(neck_from_inputs(cfg, &back).unwrap(), &scene.neck);
        }
    }

    #[test]
    fn empty_radar_is_allowed() {
        let scene = without_radar(&synthetic_scene(&TINY, 1));
        let back = roundtrip(&scene_to_inputs(&scene));
        assert_eq!(back[RADAR_POINTS].shape, vec![0, 7]);
        assert_eq!(radar_from_inputs(&back).unwrap(), Vec::<RadarPoint>::new());
    }

    #[test]
    fn missing_and_misshaped_tensors_are_named() {
        let scene = synthetic_scene(&TINY, 2);
        let mut m = scene_to_inputs(&scene);
        m.remove(CALIB_IDA);
        let e = calib_from_inputs(&TINY, &m).unwrap_err();
        assert_eq!(e, InputError::Missing { name: CALIB_IDA.into() });
        assert!(e.to_string().contains("calib.ida"), "{e}");

        let mut m = scene_to_inputs(&scene);
        m.insert(CALIB_INTRINSICS.into(), Tensor::zeros(vec![5, 3, 3]));
        let e = calib_from_inputs(&TINY, &m).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("calib.intrinsics") && s.contains("(6, 3, 3)") && s.contains("(5, 3, 3)"), "{s}");

        let mut m = scene_to_inputs(&scene);
        m.insert(RADAR_POINTS.into(), Tensor::zeros(vec![4, 6]));
        let s = radar_from_inputs(&m).unwrap_err().to_string();
        assert!(s.contains("radar.points") && s.contains("(P, 7)") && s.contains("(4, 6)"), "{s}");
        m.remove(RADAR_POINTS);
        let s = radar_from_inputs(&m).unwrap_err().to_string();
        assert!(s.contains("radar.points") && s.contains("missing"), "{s}");

        let mut m = scene_to_inputs(&scene);
        m.insert("camera.depth".into(), Tensor::zeros(vec![6, 14, 4, 11]));
        assert!(tensor_checked(&m, "camera.depth", &[6, 14, 4, 11]).is_ok());
        let s = tensor_checked(&m, "camera.depth", &[6, 14, 4, 12]).unwrap_err().to_string();
        assert!(
            s.contains("camera.depth") && s.contains("(6, 14, 4, 12)") && s.contains("(6, 14, 4, 11)"),
            "{s}"
        );
        let s = neck_from_inputs(&CRN_R18, &m).unwrap_err().to_string();
        assert!(s.contains("camera.neck") && s.contains("(6, 256, 16, 44)"), "{s}");
    }
}
