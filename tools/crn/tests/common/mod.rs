//! Helpers shared by the command-line tests.

use std::path::PathBuf;
use std::process::Command;

/// Runs the `crn` binary: (success, stdout, stderr).
pub fn crn(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_crn")).args(args).output().expect("run crn");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// `name` in a per-process temporary directory `<tmp>/<group>-<pid>` (created).
pub fn tmp_in(group: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("{group}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// `crn run --config tiny --weights random` followed by `args`: the seeded random weights of
/// the CLI tests that check plumbing, not accuracy.
#[allow(dead_code)]
pub fn run_tiny_random(args: &[&str]) -> (bool, String, String) {
    let mut all = vec!["run", "--config", "tiny", "--weights", "random"];
    all.extend_from_slice(args);
    crn(&all)
}
