//! Stages in the order of the paper's figure: image → camera → radar → rvt → pool → mfa →
//! temporal → head → decode. Each stage reads
//! its inputs from and writes its outputs to the planned arena buffers, borrowing only the
//! buffers alive at the step it runs.

pub mod camera;
pub mod decode;
pub mod head;
pub mod image;
pub mod mfa;
pub mod mfa_i8;
pub mod mfa_sparse_i8;
pub mod pool;
pub mod radar;
pub mod rvt;
pub mod rvt_i8;
pub mod temporal;
