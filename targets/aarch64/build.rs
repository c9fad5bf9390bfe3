//! Embeds the firmware fixture of the configuration named by `CRN_FW_CONFIG` (default `tiny`):
//! writes the raw weight / scene files and the host's CRCs into `OUT_DIR`
//! (`crn_harness::fixture`, seed 0), a `config.rs` selecting the configuration, and passes the
//! linker script.

use std::env;
use std::fs;
use std::path::PathBuf;

use crn_core::config::ALL_CONFIGS;

fn main() {
    println!("cargo:rerun-if-env-changed=CRN_FW_CONFIG");
    println!("cargo:rerun-if-env-changed=CRN_FW_TO");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=link.x");

    // A configuration name, optionally `@f16` or `@int8` for the f16 or int8 blob of the same weights.
    let name = env::var("CRN_FW_CONFIG").unwrap_or_else(|_| "tiny".to_string());
    let Some((cfg, precision)) = crn_harness::fixture::parse_fw_config(&name) else {
        let names: Vec<&str> = ALL_CONFIGS.iter().map(|c| c.name).collect();
        panic!("CRN_FW_CONFIG={name:?} is not a configuration (optionally @f16 or @int8); one of {names:?}");
    };
    let index = ALL_CONFIGS.iter().position(|c| c.name == cfg.name).expect("listed configuration");
    let precision_name = crn_harness::fixture::precision_name(precision);

    // The last stage the firmware runs (`CRN_FW_TO`, a stage name; default decode).
    let to_name = env::var("CRN_FW_TO").unwrap_or_else(|_| "decode".to_string());
    let to = crn_core::pipeline::Stage::from_name(&to_name)
        .unwrap_or_else(|| panic!("CRN_FW_TO={to_name}: not a stage name"));
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("OUT_DIR"));
    let fixture = crn_harness::fixture::fixture_with(cfg, 0, precision);
    crn_harness::fixture::write_fixture(&fixture, &out, to)
        .unwrap_or_else(|e| panic!("writing the {name} fixture into {}: {e}", out.display()));
    let config_rs = format!(
        "/// The configuration this firmware runs (`CRN_FW_CONFIG={name}`).\n\
         pub const CFG: crn_core::ModelConfig = *crn_core::config::ALL_CONFIGS[{index}];\n\
         /// The last stage run (`CRN_FW_TO`).\n\
         pub const TO: crn_core::pipeline::Stage = crn_core::pipeline::Stage::{to:?};\n\
         /// The blob's precision (`CRN_FW_CONFIG` suffix `@f16` / `@int8`).\n\
         pub const PRECISION: &str = {precision_name:?};\n\
         /// The blob's precision, which decides the arena plan.\n\
         pub const BLOB_PRECISION: crn_core::weights::blob::Precision = \
         crn_core::weights::blob::Precision::{precision:?};\n"
    );
    fs::write(out.join("config.rs"), config_rs).expect("writing config.rs");

    let manifest = PathBuf::from(env::var_os("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));
    println!("cargo:rustc-link-search={}", manifest.display());
    println!("cargo:rustc-link-arg=-Tlink.x");
}
