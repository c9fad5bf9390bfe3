//! Embeds one configuration: writes the built-in weights and scene (seed 0) of the
//! configuration named by `CRN_FW_CONFIG` (default `tiny`) into `OUT_DIR/fixture/` with
//! `crn_harness::fixture`, and `OUT_DIR/config.rs` naming the matching `crn_core::config`
//! constant. Also puts `memory.x` on the linker search path for cortex-m-rt's `link.x`.

use std::env;
use std::fs;
use std::path::PathBuf;

/// Configurations this firmware can embed: (name, `crn_core::config` constant).
const CONFIGS: [(&str, &str); 2] = [("tiny", "TINY"), ("crn-r18-1cam", "CRN_R18_ONE_CAMERA")];

/// Seed of the built-in synthetic weights and scene (the host test uses the same).
const SEED: u64 = 0;

fn main() {
    println!("cargo::rerun-if-env-changed=CRN_FW_CONFIG");
    println!("cargo::rerun-if-env-changed=CRN_FW_TO");
    println!("cargo::rerun-if-changed=memory.x");
    println!("cargo::rerun-if-changed=build.rs");

    // A configuration name, optionally `@f16` or `@int8` for the f16 or int8 blob of the same weights.
    let name = env::var("CRN_FW_CONFIG").unwrap_or_else(|_| "tiny".to_string());
    let (cfg, precision) = crn_harness::fixture::parse_fw_config(&name)
        .unwrap_or_else(|| panic!("CRN_FW_CONFIG={name}: unknown configuration or precision"));
    let Some(&(_, ident)) = CONFIGS.iter().find(|(n, _)| *n == cfg.name) else {
        let known: Vec<&str> = CONFIGS.iter().map(|(n, _)| *n).collect();
        panic!("CRN_FW_CONFIG={name}: not a firmware configuration (known: {})", known.join(", "));
    };
    let precision_name = crn_harness::fixture::precision_name(precision);
    let cfg_name = cfg.name;

    // The last stage the firmware runs (`CRN_FW_TO`, a stage name; default decode).
    let to_name = env::var("CRN_FW_TO").unwrap_or_else(|_| "decode".to_string());
    let to = crn_core::pipeline::Stage::from_name(&to_name)
        .unwrap_or_else(|| panic!("CRN_FW_TO={to_name}: not a stage name"));
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("OUT_DIR is set by cargo"));
    let fixture = crn_harness::fixture::fixture_with(cfg, SEED, precision);
    crn_harness::fixture::write_fixture(&fixture, &out.join("fixture"), to)
        .unwrap_or_else(|e| panic!("writing the {name} fixture: {e}"));

    let config_rs = format!(
        "/// The embedded configuration.\n\
         pub const CFG: crn_core::config::ModelConfig = crn_core::config::{ident};\n\
         /// Its name (`CRN_FW_CONFIG`).\n\
         pub const CONFIG_NAME: &str = {cfg_name:?};\n\
         /// The last stage run (`CRN_FW_TO`).\n\
         pub const TO: crn_core::pipeline::Stage = crn_core::pipeline::Stage::{to:?};\n\
         /// The blob's precision (`CRN_FW_CONFIG` suffix `@f16` / `@int8`).\n\
         pub const PRECISION: &str = {precision_name:?};\n\
         /// The blob's precision, which decides the arena plan.\n\
         pub const BLOB_PRECISION: crn_core::weights::blob::Precision = \
         crn_core::weights::blob::Precision::{precision:?};\n"
    );
    fs::write(out.join("config.rs"), config_rs).expect("write config.rs");

    fs::copy("memory.x", out.join("memory.x")).expect("copy memory.x");
    println!("cargo::rustc-link-search={}", out.display());
}
