//! crn-harness: f64 reference, synthetic scenes, safetensors I/O and metrics for crn.
