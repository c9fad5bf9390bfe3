//! Kernels: one operation per file, each with its contract (layouts, padding, accumulation
//! order) on top. Every kernel has a plain scalar specification (`*_spec`) and the version the
//! engine runs; the two are byte-identical (tested), because each output element receives the
//! same terms in the same order: bias first, then increasing (input channel, ky, kx).
//!
//! Layouts: activations CHW (channel-major, row-major planes), conv weights OIHW, transposed
//! conv weights IOHW, linear weights `[out][in]`.

pub mod activation;
pub mod bench;
pub mod bilinear;
pub mod conv2d;
pub mod conv2d_i8;
pub mod conv2d_i8_acc;
pub mod conv_transpose2d;
pub mod conv_transpose2d_i8;
// The one module of crn-core allowed `unsafe` (inline assembly of the DSP instructions).
#[allow(unsafe_code)]
pub mod dsp;
pub mod layernorm;
pub mod linear;
pub mod linear_i8;
pub mod maxpool;
pub mod topk;

pub use crate::weights::manifest::Padding;

/// A stored weight element, read as f32. f32 weights are read as they are; f16 weights are
/// widened exactly (every f16 is an f32), so a kernel's arithmetic is f32 in both cases and the
/// f32 instantiation is the same code as before the f16 path existed.
pub trait Elem: Copy {
    /// The value as f32 (exact).
    fn f32(self) -> f32;
}

impl Elem for f32 {
    #[inline(always)]
    fn f32(self) -> f32 {
        self
    }
}

impl Elem for half::f16 {
    #[inline(always)]
    fn f32(self) -> f32 {
        self.to_f32()
    }
}

/// Rounds every value of `buf` to the nearest f16 (ties to even) and stores it back as f32: the
/// f16 path's one narrowing per stored value (DESIGN.md "Numbers"; `docs/f16-contract.md`).
/// Idempotent: values already on the f16 grid are unchanged. Beyond the f16 range a value becomes
/// ±∞ (as an f16 store would); NaN stays NaN.
pub fn narrow_f16(buf: &mut [f32]) {
    for v in buf {
        *v = half::f16::from_f32(*v).to_f32();
    }
}

/// Activation fused into a kernel's output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// Identity.
    None,
    /// max(x, 0).
    Relu,
}

impl Activation {
    /// Applies the activation to one value.
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            Activation::Relu => {
                if x > 0.0 {
                    x
                } else {
                    0.0
                }
            }
        }
    }
}

use crate::error::{Error, Result};

/// Checks a slice length, returning [`Error::ShapeMismatch`] otherwise.
#[inline]
pub fn check_len(expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(Error::ShapeMismatch { expected, got })
    }
}
