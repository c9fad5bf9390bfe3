//! `crn run --camera-poses` and `--geometry` on a world dataset: the per-camera capture poses
//! of `ego.pose_cam` change what the engine computes (the library-level equality with the f64
//! reference is `tests/temporal.rs`), the fp16 geometry rule runs, and bad values are refused.

use std::path::PathBuf;

mod common;
use common::crn;

fn weights() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../weights/tiny.safetensors").to_str().unwrap().into()
}

fn detections(dir: &str, extra: &[&str], name: &str) -> serde_json::Value {
    let out = common::tmp_in("crn-geometry", name);
    let w = weights();
    let mut args = vec!["run", "--config", "tiny", "--weights", &w, "--inputs", dir, "--frames", "3"];
    args.extend_from_slice(extra);
    let o = out.to_str().unwrap();
    args.extend_from_slice(&["--detections", o]);
    let (ok, stdout, err) = crn(&args);
    assert!(ok, "crn {args:?}: {err}\n{stdout}");
    serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&out).unwrap()).unwrap()["results"]
        .clone()
}

#[test]
fn capture_poses_and_the_fp16_rule_on_a_world_sequence() {
    let dir = common::tmp_in("crn-geometry", "val");
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let (ok, _, err) = crn(&[
        "dataset", "--config", "tiny", "--scenes", "1", "--frames", "3", "--split", "val", "--seed", "41",
        "--out", d,
    ]);
    assert!(ok, "{err}");
    let plain = detections(d, &[], "plain.json");
    let explicit_off = detections(d, &["--camera-poses", "off", "--geometry", "exact"], "off.json");
    assert_eq!(plain, explicit_off, "the defaults are one pose per frame and the exact geometry");
    // The world's cameras fire 0–42 ms apart while the ego drives: their poses differ, so the
    // radar projection (every frame) and the past frames' placement change the outputs.
    let captured = detections(d, &["--camera-poses", "on"], "on.json");
    assert_ne!(plain, captured, "--camera-poses on changed nothing");
    let fp16 = detections(d, &["--geometry", "reference-fp16"], "fp16.json");
    for frame in fp16.as_object().unwrap().values() {
        assert!(frame.as_array().is_some());
    }
    assert_eq!(fp16.as_object().unwrap().len(), 3);

    let w = weights();
    for (flag, value, message) in [
        ("--geometry", "fp16", "--geometry \"fp16\": expected exact or reference-fp16"),
        ("--camera-poses", "yes", "--camera-poses \"yes\": expected on or off"),
    ] {
        let (ok, _, err) =
            crn(&["run", "--config", "tiny", "--weights", &w, "--inputs", d, "--frames", "1", flag, value]);
        assert!(!ok && err.contains(message), "{flag} {value}: {err}");
    }
}
