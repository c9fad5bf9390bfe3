//! The trained `tiny` weights the binary ships (`weights/tiny.safetensors`, reference-named
//! checkpoint tensors, embedded at build time) and the choice of weights of `crn run`.

use std::path::{Path, PathBuf};

use crn_core::config::{ModelConfig, TINY};

/// `weights/tiny.safetensors` of the repository, as the binary was built with it.
pub(crate) const TINY_SAFETENSORS: &[u8] = include_bytes!("../../../weights/tiny.safetensors");

/// Where the embedded weights come from, for messages.
pub(crate) const TINY_SAFETENSORS_PATH: &str = "weights/tiny.safetensors";

/// The `--weights` value that selects the seeded synthetic random weights.
pub(crate) const RANDOM: &str = "random";

/// Weights of a run.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Weights {
    /// The seeded synthetic random weights (`--seed`).
    Random,
    /// The embedded trained `tiny` weights.
    TrainedTiny,
    /// A checkpoint or blob file.
    File(PathBuf),
}

/// Whether the embedded trained weights fit `cfg`: every field that shapes or interprets the
/// weights equals `tiny`'s (the weight fingerprint; MFA top-k and the temporal mode are not
/// part of it, so `tiny-sparse` and `tiny --temporal streaming` qualify).
pub(crate) fn has_trained(cfg: &ModelConfig) -> bool {
    cfg.fingerprint() == TINY.fingerprint()
}

impl Weights {
    /// `--weights` of a command whose default is the seeded random weights: `random` or no
    /// value gives them, anything else is a file.
    pub(crate) fn random_by_default(arg: Option<&Path>) -> Weights {
        match arg {
            None => Weights::Random,
            Some(p) if p == Path::new(RANDOM) => Weights::Random,
            Some(p) => Weights::File(p.to_path_buf()),
        }
    }

    /// `crn run --weights`: no value gives the trained weights when the configuration has
    /// them (else the seeded random weights), `random` the seeded random weights, anything
    /// else is a file.
    pub(crate) fn for_run(cfg: &ModelConfig, arg: Option<&Path>) -> Weights {
        match Weights::random_by_default(arg) {
            Weights::Random if arg.is_none() && has_trained(cfg) => Weights::TrainedTiny,
            w => w,
        }
    }

    /// What the run used, as printed.
    pub(crate) fn describe(&self, seed: u64) -> String {
        match self {
            Weights::Random => format!("seeded random weights (--seed {seed})"),
            Weights::TrainedTiny => format!("trained tiny weights ({TINY_SAFETENSORS_PATH})"),
            Weights::File(p) => p.display().to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crn_core::config::{CRN_R18, TINY_R50, TINY_SPARSE};

    #[test]
    fn the_trained_weights_serve_the_tiny_family_only() {
        assert!(has_trained(&TINY) && has_trained(&TINY_SPARSE));
        let streaming =
            crn_core::config::with_temporal_mode(&TINY, crn_core::config::TemporalMode::Streaming);
        assert!(has_trained(&streaming));
        assert!(!has_trained(&CRN_R18) && !has_trained(&TINY_R50));
        assert_eq!(Weights::for_run(&TINY, None), Weights::TrainedTiny);
        assert_eq!(Weights::for_run(&CRN_R18, None), Weights::Random);
        assert_eq!(Weights::for_run(&TINY, Some(Path::new("random"))), Weights::Random);
        assert_eq!(
            Weights::for_run(&TINY, Some(Path::new("w.safetensors"))),
            Weights::File("w.safetensors".into())
        );
        assert_eq!(Weights::random_by_default(None), Weights::Random);
        // The embedded file is a safetensors checkpoint (not a blob).
        assert!(crn_harness::tensor::read_safetensors_bytes(TINY_SAFETENSORS).is_ok());
    }
}
