//! The one error type of crn-core. Every fallible operation returns [`Error`]; nothing in the
//! engine panics on any input.

use crate::config::ConfigError;

/// Everything that can go wrong in crn-core.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Error {
    /// The configuration breaks a consistency rule.
    Config(ConfigErrorKind),
    /// The arena is smaller than the plan needs.
    ArenaTooSmall {
        /// Bytes the plan needs.
        needed: usize,
        /// Bytes given.
        given: usize,
    },
    /// The arena does not start on the plan's alignment (16 bytes).
    ArenaMisaligned,
    /// Two buffers requested together overlap in the plan (an engine bug, reported not panicked).
    BufferOverlap,
    /// A caller-supplied slice has the wrong number of elements.
    ShapeMismatch {
        /// Elements expected.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// A required input tensor was not supplied.
    MissingInput(InputName),
    /// Calibration contains NaN or infinity.
    CalibrationNonFinite {
        /// Camera index.
        camera: u8,
    },
    /// A calibration matrix cannot be inverted.
    CalibrationSingular {
        /// Camera index.
        camera: u8,
    },
    /// The lookup tables have not been built (call `Engine::set_calibration` first).
    LutMissing,
    /// Weight blob shorter than its header or than the size its header states.
    BlobTruncated,
    /// Weight blob does not start with the magic bytes.
    BlobBadMagic,
    /// Weight blob format version not supported by this engine.
    BlobVersion {
        /// Version found in the blob.
        found: u32,
    },
    /// Weight blob CRC32 does not match its contents.
    BlobCrc,
    /// Weight blob was converted for another configuration.
    BlobFingerprint,
    /// Weight blob not aligned for in-place reads, or a tensor offset misaligned.
    BlobMisaligned,
    /// A field of the blob header or tensor table is out of range.
    BlobMalformed,
    /// Weight blob precision not supported by this engine.
    BlobPrecision,
    /// A tensor the model needs is not in the blob.
    WeightMissing,
    /// A tensor in the blob has another shape or dtype than the model needs.
    WeightShape,
    /// The requested stage range is empty or unknown.
    StageRange,
    /// An int8 kernel or quantization parameter rejected its input (int8 path).
    Quant(crate::quant::QuantError),
    /// Two int8 layers disagree on the quantization of the tensor between them (the producer's
    /// output zero point is not the consumer's input zero point): a blob the converter did not
    /// write consistently.
    QuantChain,
    /// An ego pose (ego → global) is not finite, not rigid-shaped (last row ≠ 0 0 0 1) or
    /// singular (temporal fusion, CRN-SPEC §6).
    EgoPoseInvalid,
}

/// [`ConfigError`] mirrored with a `defmt` derive.
pub type ConfigErrorKind = ConfigError;

#[cfg(feature = "defmt")]
impl defmt::Format for ConfigError {
    fn format(&self, f: defmt::Formatter) {
        defmt::write!(f, "{}", *self as u8)
    }
}

/// Names of the inputs an engine run can require (for [`Error::MissingInput`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum InputName {
    /// `radar.points`
    RadarPoints,
    /// `camera.neck`
    CameraNeck,
    /// A stage tensor supplied instead of running the stage that produces it.
    Tensor(crate::pipeline::TensorName),
    /// `ego.pose` (needed when per-camera capture poses are given).
    EgoPose,
}

impl InputName {
    /// The tensor name the inputs file uses (`radar.points`, `camera.depth`, …).
    pub const fn name(self) -> &'static str {
        match self {
            InputName::RadarPoints => "radar.points",
            InputName::CameraNeck => "camera.neck",
            InputName::Tensor(t) => t.name(),
            InputName::EgoPose => "ego.pose",
        }
    }
}

impl From<ConfigError> for Error {
    fn from(e: ConfigError) -> Self {
        Error::Config(e)
    }
}

impl From<crate::quant::QuantError> for Error {
    fn from(e: crate::quant::QuantError) -> Self {
        Error::Quant(e)
    }
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Config(e) => write!(f, "inconsistent configuration: {e:?}"),
            Error::ArenaTooSmall { needed, given } => {
                write!(f, "arena too small: {given} bytes given, {needed} needed")
            }
            Error::ArenaMisaligned => write!(f, "arena not 16-byte aligned"),
            Error::BufferOverlap => write!(f, "plan buffers overlap"),
            Error::ShapeMismatch { expected, got } => {
                write!(f, "shape mismatch: expected {expected} elements, got {got}")
            }
            Error::MissingInput(n) => write!(f, "missing input tensor {}", n.name()),
            Error::CalibrationNonFinite { camera } => {
                write!(f, "camera {camera}: calibration not finite")
            }
            Error::CalibrationSingular { camera } => {
                write!(f, "camera {camera}: calibration matrix singular")
            }
            Error::LutMissing => write!(f, "lookup tables not built"),
            Error::BlobTruncated => write!(f, "weight blob truncated"),
            Error::BlobBadMagic => write!(f, "not a crn weight blob (bad magic)"),
            Error::BlobVersion { found } => write!(f, "unsupported blob version {found}"),
            Error::BlobCrc => write!(f, "weight blob CRC32 mismatch"),
            Error::BlobFingerprint => write!(f, "weight blob built for another configuration"),
            Error::BlobMisaligned => write!(f, "weight blob misaligned"),
            Error::BlobMalformed => write!(f, "weight blob malformed"),
            Error::BlobPrecision => write!(f, "unsupported weight precision"),
            Error::WeightMissing => write!(f, "weight tensor missing"),
            Error::WeightShape => write!(f, "weight tensor has the wrong shape"),
            Error::StageRange => write!(f, "empty or unknown stage range"),
            Error::Quant(e) => write!(f, "int8: {e:?}"),
            Error::QuantChain => write!(f, "int8 layers disagree on a tensor's zero point"),
            Error::EgoPoseInvalid => write!(f, "ego pose not finite, not rigid or singular"),
        }
    }
}

/// Result alias of crn-core.
pub type Result<T> = core::result::Result<T, Error>;
