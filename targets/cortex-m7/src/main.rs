//! crn firmware for Cortex-M7 under QEMU `mps2-an500`.
//!
//! Runs one frame of one configuration (`CRN_FW_CONFIG`, default `tiny`) end to end —
//! lookup tables, camera, radar, rvt and pool for every camera, then MFA, temporal fusion, the
//! head and decode (`StageRange::ALL`, from the neck features) — from a `static` arena
//! sized by the const plan, on the weights and scene the build script embedded, and prints over
//! semihosting (one line each; see `targets/README.md`):
//!
//! ```text
//! CRN-FW target=cortex-m7 config=tiny precision=f32   (f16 / int8 for a `tiny@f16` / `tiny@int8` build)
//! ARENA bytes=<n>
//! CRC <tensor> <crc32, 8 hex digits>      one per stage output, production order
//! CRC detections <crc32>                  the decoded detections (CrcObserver byte layout)
//! STACK used=<bytes> total=<bytes>
//! DONE status=0
//! ```
//!
//! On an error it prints `ERROR <message>` and exits with status 1 (a panic: status 101).

#![no_std]
#![no_main]
#![deny(unsafe_code)]

mod mark;
mod semihost;
mod stack;

use core::fmt;

use cortex_m_rt::entry;
use crn_core::config::MAX_CAMERAS;
use crn_core::input::{CameraCalib, RadarPoint};
use crn_core::pipeline::{
    CrcObserver, Engine, FrameInputs, Observer, Stage, StageRange, TensorData, TensorName,
};
use crn_core::plan::{plan_for, Plan};
use crn_core::stages::decode::Detection;
use static_cell::ConstStaticCell;

use semihost::line;

mod config {
    include!(concat!(env!("OUT_DIR"), "/config.rs"));
}
use config::{CFG, CONFIG_NAME};

/// Name printed in the banner (the directory under `targets/`).
const TARGET: &str = "cortex-m7";

/// The arena layout of the embedded configuration and blob precision, computed at compile time.
const PLAN: Plan = plan_for(&CFG, config::BLOB_PRECISION);

/// Bytes aligned to 64, the strictest alignment anything here needs (arena: 64, weight blob:
/// 16, f32 data: 4).
#[repr(C, align(64))]
struct Aligned<T: ?Sized>(T);

/// The engine's arena: exactly the planned bytes, zero-initialised (`.bss`), handed out once.
static ARENA: ConstStaticCell<Aligned<[u8; PLAN.arena_bytes]>> =
    ConstStaticCell::new(Aligned([0; PLAN.arena_bytes]));

/// Embeds a fixture file written by the build script, aligned.
macro_rules! fixture_file {
    ($name:literal) => {
        &Aligned(*include_bytes!(concat!(env!("OUT_DIR"), "/fixture/", $name)))
    };
}

/// Engine weight blob (f32).
static WEIGHTS: &Aligned<[u8]> = fixture_file!("weights.bin");
/// `camera.neck` (N, neck, H, W), f32 LE.
static NECK: &Aligned<[u8]> = fixture_file!("neck.bin");
/// `radar.points` (P, 7), f32 LE.
static POINTS: &Aligned<[u8]> = fixture_file!("points.bin");
/// N × `CameraCalib::FLOATS` f32 LE.
static CALIB: &Aligned<[u8]> = fixture_file!("calib.bin");

/// What can stop a run.
enum FwError {
    /// The engine refused or failed.
    Engine(crn_core::Error),
    /// An embedded fixture file has the wrong size or alignment.
    Fixture(&'static str),
}

impl From<crn_core::Error> for FwError {
    fn from(e: crn_core::Error) -> Self {
        FwError::Engine(e)
    }
}

impl fmt::Display for FwError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FwError::Engine(e) => write!(f, "{e}"),
            FwError::Fixture(file) => write!(f, "embedded {file}: wrong size or alignment"),
        }
    }
}

/// CRC32 of every stage output, plus the stage markers for the instruction-counting plugin.
struct FwObserver {
    crcs: CrcObserver,
}

impl Observer for FwObserver {
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        self.crcs.stage_output(name, camera, data);
    }
    fn detections(&mut self, dets: &[Detection]) {
        self.crcs.detections(dets);
    }
    fn stage_begin(&mut self, stage: Stage, _camera: Option<usize>) {
        mark::crn_stage_mark(mark::code(mark::stage_index(stage), false));
    }
    fn stage_end(&mut self, stage: Stage, _camera: Option<usize>) {
        mark::crn_stage_mark(mark::code(mark::stage_index(stage), true));
    }
}

/// Reads the embedded calibration of every camera.
fn calibration() -> Result<[CameraCalib; MAX_CAMERAS], FwError> {
    let floats: &[f32] = bytemuck::try_cast_slice(&CALIB.0).map_err(|_| FwError::Fixture("calib.bin"))?;
    let zero = CameraCalib { intrinsics: [[0.0; 3]; 3], cam_to_ego: [[0.0; 4]; 4], ida: [[0.0; 4]; 4] };
    let mut calib = [zero; MAX_CAMERAS];
    for (n, c) in calib.iter_mut().enumerate().take(CFG.cameras) {
        let v = floats.get(n * CameraCalib::FLOATS..).unwrap_or(&[]);
        *c = CameraCalib::from_floats(v).ok_or(FwError::Fixture("calib.bin"))?;
    }
    Ok(calib)
}

fn run() -> Result<(), FwError> {
    line!("CRN-FW target={TARGET} config={CONFIG_NAME} precision={}", config::PRECISION);
    line!("ARENA bytes={}", PLAN.arena_bytes);

    let neck: &[f32] = bytemuck::try_cast_slice(&NECK.0).map_err(|_| FwError::Fixture("neck.bin"))?;
    let points: &[RadarPoint] =
        bytemuck::try_cast_slice(&POINTS.0).map_err(|_| FwError::Fixture("points.bin"))?;
    let calib = calibration()?;

    let arena = ARENA.take();
    let mut engine = Engine::new(&CFG, &WEIGHTS.0, &mut arena.0)?;
    mark::crn_stage_mark(mark::code(mark::LUT, false));
    engine.set_calibration(calib.get(..CFG.cameras).unwrap_or(&[]))?;
    mark::crn_stage_mark(mark::code(mark::LUT, true));

    let inputs =
        FrameInputs { radar_points: Some(points), camera_neck: Some(neck), ..FrameInputs::default() };
    let mut obs = FwObserver { crcs: CrcObserver::new() };
    engine.run(&inputs, StageRange::new(Stage::Camera, config::TO)?, &mut obs)?;

    for (tensor, crc) in obs.crcs.all() {
        line!("CRC {} {crc:08x}", tensor.name());
    }
    if let Some(crc) = obs.crcs.detections_crc() {
        line!("CRC detections {crc:08x}");
    }
    let stack = stack::measure();
    line!("STACK used={} total={}", stack.used, stack.total);
    Ok(())
}

#[entry]
fn main() -> ! {
    match run() {
        Ok(()) => {
            line!("DONE status=0");
            semihost::exit(0)
        }
        Err(e) => {
            line!("ERROR {e}");
            semihost::exit(1)
        }
    }
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo<'_>) -> ! {
    line!("ERROR panic: {}", info.message());
    semihost::exit(101)
}
