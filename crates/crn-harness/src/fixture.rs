//! Firmware fixtures: the built-in weights and scene of a configuration as raw little-endian
//! files a firmware embeds with `include_bytes!`, and the host's CRC32 per stage output for the
//! same run, so host and target can be compared byte for byte.
//!
//! Files written by [`write_fixture`]:
//! - `weights.bin`: the engine blob (f32);
//! - `neck.bin`: `camera.neck` (N, neck, H, W) as f32 LE;
//! - `points.bin`: `radar.points` (P, 7) as f32 LE;
//! - `calib.bin`: N × [`CameraCalib::FLOATS`] f32 LE (intrinsics, cam_to_ego, ida, row-major);
//! - `raw_images.bin`: N raw camera images (raw_h × raw_w × 3 u8, RGB), for firmware that runs
//!   the image stage;
//! - `host_crc.txt`: one line `CRC <tensor> <crc32 hex>` per stage output, as the firmware
//!   prints them, for a run from the neck features (camera … the firmware's last stage);
//! - `host_crc_image.txt`: the same for a run from the raw images (image … last stage).

use std::io;
use std::path::Path;

use crn_core::config::ModelConfig;
use crn_core::input::{CameraCalib, RadarPoint};
use crn_core::pipeline::{CrcObserver, Engine, FrameInputs, ImageInput, Stage, StageRange};
use crn_core::plan::plan;
use crn_core::weights::blob::Precision;

use crate::aligned::AlignedBuf;
use crate::{checkpoint, scene, synthetic_weights};

/// The inputs of one firmware run.
#[derive(Clone, Debug)]
pub struct Fixture {
    /// Configuration.
    pub cfg: ModelConfig,
    /// Engine weight blob.
    pub blob: Vec<u8>,
    /// `camera.neck`.
    pub neck: Vec<f32>,
    /// `radar.points`.
    pub points: Vec<RadarPoint>,
    /// Calibration per camera.
    pub calib: Vec<CameraCalib>,
    /// Raw camera images (N × raw_h × raw_w × 3 u8, RGB interleaved).
    pub raw_images: Vec<u8>,
}

/// The built-in synthetic weights (f32 blob) and scene of `seed`.
pub fn fixture(cfg: &ModelConfig, seed: u64) -> Fixture {
    fixture_with(cfg, seed, Precision::F32)
}

/// A firmware configuration string: a configuration name, optionally with `@f16` or `@int8`
/// for the f16 or int8 blob of the same weights (`tiny@f16`, `tiny@int8`). `None` for an
/// unknown name or precision.
pub fn parse_fw_config(s: &str) -> Option<(&'static ModelConfig, Precision)> {
    let (name, precision) = match s.split_once('@') {
        None => (s, Precision::F32),
        Some((n, "f32")) => (n, Precision::F32),
        Some((n, "f16")) => (n, Precision::F16),
        Some((n, "int8")) => (n, Precision::Int8),
        Some(_) => return None,
    };
    crn_core::config::by_name(name).map(|c| (c, precision))
}

/// `f32`, `f16` or `int8` (the firmware banner's word for the blob's precision).
pub fn precision_name(p: Precision) -> &'static str {
    match p {
        Precision::F32 => "f32",
        Precision::F16 => "f16",
        Precision::Int8 => "int8",
    }
}

/// Like [`fixture`], with the weights converted to `precision` (int8: calibrated on the
/// synthetic sequence of `seed + 1`, [`crate::int8::default_calibration_run`]).
pub fn fixture_with(cfg: &ModelConfig, seed: u64, precision: Precision) -> Fixture {
    let sd = synthetic_weights::synthetic_state_dict(cfg, seed);
    // The synthetic state dict always matches the manifest; a failure is a harness bug.
    let blob = match precision {
        Precision::Int8 => {
            crate::int8::convert_with_default_calibration(cfg, &sd, None, seed, Default::default())
                .unwrap_or_else(|r| panic!("synthetic weights, int8: {r}"))
        }
        _ => checkpoint::convert_to(cfg, &sd, precision).unwrap_or_else(|r| panic!("synthetic weights: {r}")),
    };
    let sc = scene::synthetic_scene(cfg, seed);
    let raw_images = crate::images::raw_images(cfg, seed);
    Fixture { cfg: *cfg, blob, neck: sc.neck.data, points: sc.radar_points, calib: sc.calib, raw_images }
}

fn f32_bytes<'a>(v: impl IntoIterator<Item = &'a f32>) -> Vec<u8> {
    v.into_iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Name under which the detections' CRC32 is listed after the stage tensors (the firmware
/// prints `CRC detections <crc>`; bytes as [`CrcObserver::detections_crc`]).
pub const DETECTIONS: &str = "detections";

/// Runs the host engine on the fixture over `range` — from the neck features (`range.from` =
/// camera) or the raw images (`range.from` = image) — and returns the CRC32 of every stage
/// output, by tensor name in production order, then of the detections ([`DETECTIONS`]) when
/// the range decodes.
pub fn host_crcs(f: &Fixture, range: StageRange) -> crn_core::Result<Vec<(String, u32)>> {
    let blob = AlignedBuf::new(&f.blob);
    let mut arena = AlignedBuf::zeroed(plan(&f.cfg).arena_bytes);
    let mut engine = Engine::new(&f.cfg, blob.as_bytes(), arena.as_bytes_mut())?;
    engine.set_calibration(&f.calib)?;
    let inputs =
        FrameInputs { radar_points: Some(&f.points), camera_neck: Some(&f.neck), ..FrameInputs::default() };
    let mut crcs = CrcObserver::new();
    let images = if range.runs(Stage::Image) { Some(ImageInput::Raw(&f.raw_images)) } else { None };
    engine.run_with_images(&inputs, images, range, &mut crcs)?;
    let mut out: Vec<(String, u32)> = crcs.all().map(|(t, c)| (t.name().to_string(), c)).collect();
    if let Some(c) = crcs.detections_crc() {
        out.push((DETECTIONS.to_string(), c));
    }
    Ok(out)
}

/// Writes the fixture files (see the module documentation) into `dir`; the host CRCs are of
/// runs that end at stage `to` (the firmware's last stage).
pub fn write_fixture(f: &Fixture, dir: &Path, to: Stage) -> io::Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("weights.bin"), &f.blob)?;
    std::fs::write(dir.join("neck.bin"), f32_bytes(&f.neck))?;
    std::fs::write(dir.join("points.bin"), f32_bytes(f.points.iter().flatten()))?;
    let calib: Vec<f32> = f.calib.iter().flat_map(|c| c.to_floats()).collect();
    std::fs::write(dir.join("calib.bin"), f32_bytes(&calib))?;
    std::fs::write(dir.join("raw_images.bin"), &f.raw_images)?;
    for (file, from) in [("host_crc.txt", Stage::Camera), ("host_crc_image.txt", Stage::Image)] {
        let range = StageRange::new(from, to).map_err(|e| io::Error::other(e.to_string()))?;
        let crcs = host_crcs(f, range).map_err(|e| io::Error::other(e.to_string()))?;
        let text: String = crcs.iter().map(|(t, c)| format!("CRC {t} {c:08x}\n")).collect();
        std::fs::write(dir.join(file), text)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crn_core::config::TINY;

    #[test]
    fn files_round_trip_and_crcs_are_stable() {
        let f = fixture(&TINY, 0);
        let dir = std::env::temp_dir().join(format!("crn-fixture-{}", std::process::id()));
        write_fixture(&f, &dir, Stage::Decode).unwrap();
        let calib = std::fs::read(dir.join("calib.bin")).unwrap();
        let floats: Vec<f32> =
            calib.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        for (n, c) in f.calib.iter().enumerate() {
            assert_eq!(CameraCalib::from_floats(&floats[n * CameraCalib::FLOATS..]), Some(*c));
        }
        let points = std::fs::read(dir.join("points.bin")).unwrap();
        assert_eq!(points.len(), f.points.len() * 7 * 4);
        let text = std::fs::read_to_string(dir.join("host_crc.txt")).unwrap();
        // Dense TINY: six front-half tensors, mfa.out, temporal.bev, six head tensors and the
        // detections.
        assert_eq!(text.lines().count(), 15);
        assert!(text.lines().last().unwrap().starts_with("CRC detections "));
        let all = StageRange::ALL;
        assert_eq!(host_crcs(&f, all).unwrap(), host_crcs(&fixture(&TINY, 0), all).unwrap());
        assert_ne!(host_crcs(&f, all).unwrap(), host_crcs(&fixture(&TINY, 1), all).unwrap());
        // From the images: camera.image and camera.neck come first, then the same tensor list.
        let image = std::fs::read_to_string(dir.join("host_crc_image.txt")).unwrap();
        let names: Vec<&str> = image.lines().map(|l| l.split(' ').nth(1).unwrap()).collect();
        assert_eq!(&names[..2], ["camera.image", "camera.neck"]);
        assert_eq!(names.len(), 17);
    }
}
