//! `crn dataset` end to end: a small validation set written, read back by `crn run --inputs`
//! unchanged (dataset directory in, nuScenes detections out), the preview picture, and the
//! errors a user gets for bad arguments.

use std::path::PathBuf;

use crn_harness::tensor::{read_safetensors, read_safetensors_metadata};

mod common;
use common::{crn, run_tiny_random};

fn tmp(name: &str) -> PathBuf {
    common::tmp_in("crn-dataset", name)
}

#[test]
fn dataset_is_written_and_runs_through_the_engine() {
    let dir = tmp("val");
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let (ok, out, err) = crn(&[
        "dataset", "--config", "tiny", "--scenes", "2", "--frames", "3", "--split", "val", "--seed", "40",
        "--out", d,
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote 6 keyframes of tiny"), "{out}");

    // Six frame files named by token, each with its metadata; gt.json holds every sample.
    let frames: Vec<PathBuf> =
        std::fs::read_dir(dir.join("frames")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(frames.len(), 6);
    let first = dir.join("frames").join("val-1000000040-000.safetensors");
    let meta = read_safetensors_metadata(&std::fs::read(&first).unwrap()).unwrap();
    assert_eq!(meta["token"], "val-1000000040-000");
    assert_eq!(meta["scene"], "val-1000000040");
    let m = read_safetensors(&first).unwrap();
    for name in [
        "calib.intrinsics",
        "calib.cam_to_ego",
        "calib.ida",
        "ego.pose",
        "ego.pose_cam",
        "radar.points",
        "camera.pixels",
        "gt.depth",
        "gt.boxes",
        "gt.seg",
    ] {
        assert!(m.contains_key(name), "{name} missing");
    }
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("gt.json")).unwrap()).unwrap();
    assert_eq!(gt["samples"].as_object().unwrap().len(), 6);
    assert_eq!(gt["meta"]["config"], "tiny");
    let boxes = gt["results"]["val-1000000040-000"].as_array().unwrap();
    assert!(!boxes.is_empty());
    assert!(
        boxes[0]["size"].as_array().unwrap().len() == 3
            && boxes[0]["rotation"].as_array().unwrap().len() == 4
    );

    // The engine reads the directory unchanged: images → detections for every sample.
    let det = tmp("val-det.json");
    let (ok, out, err) = run_tiny_random(&["--inputs", d, "--detections", det.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("detections of 6 frames"), "{out}");
    let sub: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&det).unwrap()).unwrap();
    let tokens: Vec<&String> = sub["results"].as_object().unwrap().keys().collect();
    let gt_tokens: Vec<&String> = gt["samples"].as_object().unwrap().keys().collect();
    assert_eq!(tokens, gt_tokens);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn preview_writes_a_png() {
    let p = tmp("preview.png");
    let (ok, out, err) = crn(&[
        "dataset",
        "--preview",
        p.to_str().unwrap(),
        "--seed",
        "5",
        "--split",
        "test",
        "--preview-scale",
        "0.1",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("test-2000000005"), "{out}");
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
    let r = dec.read_info().unwrap();
    // Three 160-pixel camera columns, a 4-pixel gap, a BEV square of two 90-pixel rows.
    assert_eq!((r.info().width, r.info().height), (3 * 160 + 4 + 180, 180));
}

#[test]
fn bad_arguments_are_explained() {
    let d = tmp("bad");
    let d = d.to_str().unwrap();
    let (ok, _, err) = crn(&["dataset", "--split", "holdout", "--out", d]);
    assert!(!ok && err.contains("--split"), "{err}");
    let (ok, _, err) = crn(&["dataset", "--seed", "999999999", "--scenes", "2", "--out", d]);
    assert!(!ok && err.contains("seed range"), "{err}");
    let (ok, _, err) = crn(&["dataset", "--frames", "0", "--out", d]);
    assert!(!ok && err.contains("at least 1"), "{err}");
    let (ok, _, err) = crn(&["dataset", "--config", "nope", "--out", d]);
    assert!(!ok && err.contains("nope"), "{err}");
    let (ok, _, err) = crn(&["dataset"]);
    assert!(!ok && err.contains("--out"), "{err}");
}

/// nuScenes class ranges (m) at CRN's ±51.2 m BEV, scaled by R / 51.2 for `crn eval`.
fn class_range(name: &str, bev_range_m: f64) -> f64 {
    let r = match name {
        "pedestrian" | "motorcycle" | "bicycle" => 40.0,
        "traffic_cone" | "barrier" => 30.0,
        _ => 50.0,
    };
    r * bev_range_m / 51.2
}

/// The dataset's ground truth (boxes with points) fed back as detections, shifted by `dx_m`
/// in global x: per class present in range, the AP at each threshold and the translation error.
/// Also returns the classes present and those whose boxes in a sample are all at least
/// `isolation_m` apart (so a shifted box cannot reach a neighbour's centre).
fn oracle(dir: &std::path::Path, dx_m: f64) -> (serde_json::Value, Vec<String>, Vec<String>) {
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("gt.json")).unwrap()).unwrap();
    let range = gt["meta"]["bev_range_m"].as_f64().unwrap();
    let mut results = serde_json::Map::new();
    let mut present = std::collections::BTreeSet::new();
    let mut crowded = std::collections::BTreeSet::new();
    for (token, boxes) in gt["results"].as_object().unwrap() {
        let with_pts: Vec<&serde_json::Value> =
            boxes.as_array().unwrap().iter().filter(|b| b["num_pts"].as_i64().unwrap() != 0).collect();
        for (i, a) in with_pts.iter().enumerate() {
            for b in &with_pts[i + 1..] {
                let (ta, tb) = (&a["translation"], &b["translation"]);
                let d = (ta[0].as_f64().unwrap() - tb[0].as_f64().unwrap())
                    .hypot(ta[1].as_f64().unwrap() - tb[1].as_f64().unwrap());
                if a["detection_name"] == b["detection_name"] && d < 6.0 {
                    crowded.insert(a["detection_name"].as_str().unwrap().to_string());
                }
            }
        }
        let mut preds = Vec::new();
        for b in boxes.as_array().unwrap() {
            if b["num_pts"].as_i64().unwrap() == 0 {
                continue;
            }
            let name = b["detection_name"].as_str().unwrap();
            let e = b["ego_translation"].as_array().unwrap();
            if e[0].as_f64().unwrap().hypot(e[1].as_f64().unwrap()) < class_range(name, range) {
                present.insert(name.to_string());
            }
            let mut t: Vec<f64> =
                b["translation"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            t[0] += dx_m;
            preds.push(serde_json::json!({
                "sample_token": token, "translation": t, "size": b["size"], "rotation": b["rotation"],
                "velocity": b["velocity"], "detection_name": name, "detection_score": 1.0,
                "attribute_name": b["attribute_name"],
            }));
        }
        results.insert(token.clone(), serde_json::Value::Array(preds));
    }
    let sub = serde_json::json!({"meta": {"use_camera": true, "use_lidar": false, "use_radar": true, "use_map": false, "use_external": false}, "results": results});
    let p = tmp(&format!("oracle-{dx_m}.json"));
    std::fs::write(&p, sub.to_string()).unwrap();
    let (ok, out, err) =
        crn(&["eval", "--dataset", dir.to_str().unwrap(), "--detections", p.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let isolated = present.iter().filter(|c| !crowded.contains(*c)).cloned().collect();
    (serde_json::from_str(&out).unwrap(), present.into_iter().collect(), isolated)
}

#[test]
fn ground_truth_fed_back_scores_perfectly_and_a_shift_loses_the_near_thresholds() {
    let dir = tmp("oracle");
    let _ = std::fs::remove_dir_all(&dir);
    let (ok, _, err) = crn(&[
        "dataset",
        "--config",
        "tiny",
        "--scenes",
        "3",
        "--frames",
        "2",
        "--split",
        "test",
        "--seed",
        "7",
        "--out",
        dir.to_str().unwrap(),
        "--supersample",
        "1",
    ]);
    assert!(ok, "{err}");
    let (m, present, _) = oracle(&dir, 0.0);
    assert!(present.len() >= 3, "classes in range: {present:?}");
    for class in &present {
        for th in ["0.5", "1.0", "2.0", "4.0"] {
            // (0.9 + …)/0.9 in the devkit's arithmetic: 1 to a few ulps.
            let ap = m["label_aps"][class][th].as_f64().unwrap();
            assert!((ap - 1.0).abs() < 1e-12, "{class} @ {th}: {ap}");
        }
        for err in ["trans_err", "scale_err", "orient_err", "vel_err", "attr_err"] {
            let e = &m["label_tp_errors"][class][err];
            assert!(e.is_null() || e.as_f64().unwrap().abs() < 1e-9, "{class} {err}: {e}");
        }
    }
    // Every class the data set holds scores 1: mAP is the share of classes present.
    let map = m["mean_ap"].as_f64().unwrap();
    assert!((map - present.len() as f64 / 10.0).abs() < 1e-12, "{map}");

    // Shifted by 0.75 m: lost at 0.5 m only; by exactly 1 m: lost at 0.5 and 1 m (a match needs
    // distance < threshold). Checked on the classes whose boxes stand at least 6 m apart (a
    // shifted cone may land within a metre of the next cone, which the devkit rightly matches).
    for (dx, lost) in [(0.75, vec!["0.5"]), (1.0, vec!["0.5", "1.0"])] {
        let (m, _, isolated) = oracle(&dir, dx);
        assert!(!isolated.is_empty());
        for class in &isolated {
            for th in ["0.5", "1.0", "2.0", "4.0"] {
                let want = if lost.contains(&th) { 0.0 } else { 1.0 };
                let ap = m["label_aps"][class][th].as_f64().unwrap();
                assert!((ap - want).abs() < 1e-12, "shift {dx}: {class} @ {th}: {ap}");
            }
            let te = m["label_tp_errors"][class]["trans_err"].as_f64().unwrap();
            assert!((te - dx).abs() < 1e-9, "shift {dx}: {class} trans_err {te}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn radar_off_runs_every_camera_on_its_dummy_point() {
    let dir = tmp("radar-off");
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let (ok, _, err) = crn(&[
        "dataset",
        "--config",
        "tiny",
        "--frames",
        "1",
        "--split",
        "test",
        "--seed",
        "3",
        "--out",
        d,
        "--supersample",
        "1",
    ]);
    assert!(ok, "{err}");
    let run = |radar: &str| {
        let (ok, out, err) = run_tiny_random(&["--inputs", d, "--radar", radar]);
        assert!(ok, "{err}");
        out.lines().find(|l| l.starts_with("radar:")).unwrap_or_default().to_string()
    };
    let on = run("on");
    let off = run("off");
    // With radar: points kept; without: none, one dummy pillar per camera.
    assert!(!on.starts_with("radar: 0 kept"), "{on}");
    assert!(off.starts_with("radar: 0 kept, 6 pillars") && off.contains("6 dummy"), "{off}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--radar", "maybe"]);
    assert!(!ok && err.contains("--radar"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
