//! crn firmware for `aarch64-unknown-none` under QEMU `virt` (Cortex-A53).
//!
//! Runs one frame of the engine (`StageRange::FROM_IMAGE`: raw camera images to detections) on
//! the built-in fixture of the configuration chosen at build time (`CRN_FW_CONFIG`, see `build.rs`) and prints, one line each over the PL011
//! UART (see README.md):
//!
//! ```text
//! CRN-FW target=aarch64 config=<name> precision=<f32|f16>
//! ARENA bytes=<n>
//! STAGE <lut|image|camera|…|decode> insns=<n>
//! CRC <tensor> <crc32, 8 hex digits>
//! CRC detections <crc32, 8 hex digits>
//! STACK used=<bytes> total=<bytes>
//! DONE status=0
//! ```
//!
//! An engine error prints `ERROR <message>` and exits with status 1; a panic prints
//! `ERROR panic: …` and exits with 101; a CPU exception exits with 3.

#![no_std]
#![no_main]
#![deny(unsafe_code)]

mod rt;

mod config {
    include!(concat!(env!("OUT_DIR"), "/config.rs"));
}

use core::fmt::Write;

use crn_core::config::MAX_CAMERAS;
use crn_core::input::{CameraCalib, RadarPoint};
use crn_core::pipeline::{
    CrcObserver, Engine, FrameInputs, ImageInput, Observer, Stage, StageRange, TensorData, TensorName, STAGES,
};
use crn_core::plan::plan_for;
use crn_core::stages::decode::Detection;

use config::CFG;
use rt::pmu::InstructionCounter;
use rt::Uart;

/// Bytes with the alignment the engine wants for a weight blob (16) and more (64, the blob's
/// data alignment), so f32 views of embedded files are plain casts.
#[repr(C, align(64))]
struct Aligned<const N: usize>([u8; N]);

/// `include_bytes!` of a fixture file from `OUT_DIR`, 64-byte aligned.
macro_rules! include_fixture {
    ($file:literal) => {{
        const BYTES: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/", $file));
        static ALIGNED: Aligned<{ BYTES.len() }> =
            Aligned(*include_bytes!(concat!(env!("OUT_DIR"), "/", $file)));
        &ALIGNED.0[..]
    }};
}

/// The host's `CRC …` lines for the same fixture (`crn_harness::fixture::write_fixture`).
const HOST_CRC: &str = include_str!(concat!(env!("OUT_DIR"), "/host_crc_image.txt"));

/// Counter slots in print order: the lookup tables, then every engine stage (slot 1 + `Stage`).
const COUNTED: [&str; 1 + STAGES.len()] = {
    let mut names = ["lut"; 1 + STAGES.len()];
    let mut i = 0;
    while i < STAGES.len() {
        names[1 + i] = STAGES[i].name();
        i += 1;
    }
    names
};

/// Forwards stage outputs to a [`CrcObserver`] and sums instructions per stage over cameras.
struct FirmwareObserver {
    crcs: CrcObserver,
    counter: InstructionCounter,
    begin: u64,
    insns: [u64; COUNTED.len()],
}

impl FirmwareObserver {
    fn begin(&mut self) {
        self.begin = self.counter.now();
    }
    fn end(&mut self, slot: usize) {
        let elapsed = self.counter.now() - self.begin;
        if let Some(n) = self.insns.get_mut(slot) {
            *n += elapsed;
        }
    }
}

impl Observer for FirmwareObserver {
    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        self.crcs.stage_output(name, camera, data);
    }
    fn detections(&mut self, dets: &[Detection]) {
        self.crcs.detections(dets);
    }
    fn stage_begin(&mut self, _stage: Stage, _camera: Option<usize>) {
        self.begin();
    }
    fn stage_end(&mut self, stage: Stage, _camera: Option<usize>) {
        self.end(1 + stage as usize);
    }
}

/// Why a run failed (printed after `ERROR`).
enum Failure {
    Engine(crn_core::Error),
    Fixture(&'static str),
    CrcMismatch(TensorName),
}

impl From<crn_core::Error> for Failure {
    fn from(e: crn_core::Error) -> Self {
        Failure::Engine(e)
    }
}

impl core::fmt::Display for Failure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Failure::Engine(e) => write!(f, "{e}"),
            Failure::Fixture(what) => write!(f, "embedded fixture: {what}"),
            Failure::CrcMismatch(t) => write!(f, "{} differs from the host CRC", t.name()),
        }
    }
}

/// The firmware's main: prints the protocol and returns the exit status.
fn run(arena: &'static mut [u8]) -> u32 {
    let mut out = Uart;
    let _ = writeln!(out, "CRN-FW target=aarch64 config={} precision={}", CFG.name, config::PRECISION);
    let _ = writeln!(out, "ARENA bytes={}", plan_for(&CFG, config::BLOB_PRECISION).arena_bytes);
    match frame(arena, &mut out) {
        Ok(()) => {
            let (used, total) = rt::stack_used();
            let _ = writeln!(out, "STACK used={used} total={total}");
            let _ = writeln!(out, "DONE status=0");
            0
        }
        Err(e) => {
            let _ = writeln!(out, "ERROR {e}");
            1
        }
    }
}

fn frame(arena: &'static mut [u8], out: &mut Uart) -> Result<(), Failure> {
    let blob = include_fixture!("weights.bin");
    let images: &[u8] = include_fixture!("raw_images.bin");
    let points: &[RadarPoint] = bytemuck::try_cast_slice(include_fixture!("points.bin"))
        .map_err(|_| Failure::Fixture("points.bin is not whole points"))?;
    let calib_floats: &[f32] = bytemuck::try_cast_slice(include_fixture!("calib.bin"))
        .map_err(|_| Failure::Fixture("calib.bin is not whole f32s"))?;

    let zero = CameraCalib { intrinsics: [[0.0; 3]; 3], cam_to_ego: [[0.0; 4]; 4], ida: [[0.0; 4]; 4] };
    let mut calib = [zero; MAX_CAMERAS];
    let cameras = calib.get_mut(..CFG.cameras).ok_or(Failure::Fixture("too many cameras"))?;
    for (n, c) in cameras.iter_mut().enumerate() {
        let floats = calib_floats.get(n * CameraCalib::FLOATS..).unwrap_or(&[]);
        *c = CameraCalib::from_floats(floats).ok_or(Failure::Fixture("calib.bin too short"))?;
    }

    let mut engine = Engine::new(&CFG, blob, arena)?;
    let mut obs = FirmwareObserver {
        crcs: CrcObserver::new(),
        counter: InstructionCounter::start(),
        begin: 0,
        insns: [0; COUNTED.len()],
    };
    obs.begin();
    let lut = engine.set_calibration(cameras);
    obs.end(0);
    lut?;
    let inputs = FrameInputs { radar_points: Some(points), ..FrameInputs::default() };
    let range = StageRange::new(Stage::Image, config::TO)?;
    engine.run_with_images(&inputs, Some(ImageInput::Raw(images)), range, &mut obs)?;

    for (name, insns) in COUNTED.iter().zip(obs.insns) {
        let _ = writeln!(out, "STAGE {name} insns={insns}");
    }
    for (t, crc) in obs.crcs.all() {
        let _ = writeln!(out, "CRC {} {crc:08x}", t.name());
    }
    if let Some(crc) = obs.crcs.detections_crc() {
        let _ = writeln!(out, "CRC detections {crc:08x}");
    }
    for (t, crc) in obs.crcs.all() {
        let mut expected = HOST_CRC.lines().filter_map(|l| l.strip_prefix("CRC ")?.split_once(' '));
        let host = expected.find(|(name, _)| *name == t.name()).map(|(_, hex)| hex);
        if host.and_then(|h| u32::from_str_radix(h, 16).ok()) != Some(crc) {
            return Err(Failure::CrcMismatch(t));
        }
    }
    Ok(())
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo<'_>) -> ! {
    let mut out = Uart;
    let _ = write!(out, "ERROR panic");
    if let Some(at) = info.location() {
        let _ = write!(out, " at {}:{}", at.file(), at.line());
    }
    let _ = writeln!(out, ": {}", info.message());
    rt::exit(101)
}
