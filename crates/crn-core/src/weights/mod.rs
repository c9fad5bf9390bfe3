//! Weights: the model's layer list ([`manifest`]) and the in-place blob format ([`blob`]).

pub mod blob;
pub mod manifest;
