//! Kernels: one operation per file, each with its contract (layouts, padding, accumulation
//! order) on top. Every kernel has a plain scalar specification (`*_spec`) and the version the
//! engine runs; the two are byte-identical (tested), because each output element receives the
//! same terms in the same order: bias first, then increasing (input channel, ky, kx).
//!
//! Layouts: activations CHW (channel-major, row-major planes), conv weights OIHW, transposed
//! conv weights IOHW, linear weights `[out][in]`.

pub mod activation;
pub mod bilinear;
pub mod conv2d;
pub mod conv2d_i8;
pub mod conv_transpose2d;
// The one module of crn-core allowed `unsafe` (inline assembly of the DSP instructions).
#[allow(unsafe_code)]
pub mod dsp;
pub mod layernorm;
pub mod linear;
pub mod linear_i8;
pub mod maxpool;
pub mod topk;

pub use crate::weights::manifest::Padding;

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
