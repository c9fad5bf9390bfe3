//! Input types of one frame: calibration and radar points (see README "Inputs").

/// Calibration of one camera, as the reference feeds it (f32, row-major).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraCalib {
    /// Pinhole intrinsics K of the raw image (pixels), 3×3.
    pub intrinsics: [[f32; 3]; 3],
    /// Camera → ego transform (sensor2ego), 4×4, metres.
    pub cam_to_ego: [[f32; 4]; 4],
    /// Image-data-augmentation matrix (ida) mapping raw pixels to network-input pixels, 4×4:
    /// `u' = ida[0][0]·u + ida[0][1]·v + ida[0][3]`, likewise v'; rows 2 and 3 are identity at
    /// evaluation (eval: scale 0.44, crop 140 rows).
    pub ida: [[f32; 4]; 4],
}

impl CameraCalib {
    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.intrinsics.iter().flatten().all(|v| v.is_finite())
            && self.cam_to_ego.iter().flatten().all(|v| v.is_finite())
            && self.ida.iter().flatten().all(|v| v.is_finite())
    }
}

/// Fields of one radar point in the ego frame, tensor `radar.points` of shape (P, 7).
pub mod radar_field {
    /// x, metres, ego frame (forward).
    pub const X: usize = 0;
    /// y, metres, ego frame (left).
    pub const Y: usize = 1;
    /// z, metres, ego frame (up).
    pub const Z: usize = 2;
    /// Radar cross-section, dBsm.
    pub const RCS: usize = 3;
    /// Ego-motion-compensated velocity x, m/s.
    pub const VX: usize = 4;
    /// Ego-motion-compensated velocity y, m/s.
    pub const VY: usize = 5;
    /// Sweep index (0 = newest); integral value stored as f32.
    pub const SWEEP: usize = 6;
    /// Number of fields.
    pub const COUNT: usize = 7;
}

/// One radar point: `[x, y, z, rcs, vx_comp, vy_comp, sweep_index]` (see [`radar_field`]).
pub type RadarPoint = [f32; radar_field::COUNT];
