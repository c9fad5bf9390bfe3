//! crn-core: a `no_std`, heap-free inference engine for CRN (Camera Radar Net, ICCV 2023).
//!
//! Every buffer lives in one caller-provided arena whose layout is a `const fn` of the
//! [`config::ModelConfig`] ([`plan`]). Stages follow the paper's figure: radar → camera → rvt →
//! pool. See `DESIGN.md` and `CRN-SPEC.md` in the shared documentation for the contract.
#![no_std]
// `deny`, not `forbid`: `kernels::dsp` (inline assembly) is the one module that allows it.
#![deny(unsafe_code)]
#![deny(missing_docs)]
#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic, clippy::todo, clippy::unimplemented)
)]

#[cfg(test)]
extern crate std;

pub mod arena;
pub mod config;
pub mod error;
pub mod fmt;
pub mod geometry;
pub mod input;
pub mod kernels;
pub mod macs;
pub mod pipeline;
pub mod plan;
pub mod quant;
pub mod stages;
pub mod weights;

pub use config::ModelConfig;
pub use error::{Error, Result};
