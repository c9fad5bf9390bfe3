//! Weights: the model's layer list ([`manifest`]), the in-place blob format ([`blob`]) and the
//! engine's per-layer view of them ([`model`]).

pub mod blob;
pub mod manifest;
pub mod model;

pub use model::{LayerW, ModelWeights};
