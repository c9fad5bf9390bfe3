//! `crn run`'s defaults: the trained `tiny` weights built into the binary on the world's first
//! validation scene (generated in memory, equal to the `crn dataset` files), the picture with
//! ground truth, and the errors of the new options.

use std::path::{Path, PathBuf};

use crn_harness::tensor::read_safetensors;

mod common;
use common::{crn, run_tiny_random};

fn tmp(name: &str) -> PathBuf {
    common::tmp_in("crn-world-scene", name)
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

/// Car detections against ground-truth cars in one frame: `gt` = (found, total) ground-truth
/// cars with a centre within `near_m` of the ego (ground plane) that have a car detection of
/// score > `min_score` within `match_m`; `det` = (true, total) such car detections within
/// `near_m` that have a ground-truth car within `match_m`. The frame dump `dump` holds the
/// ground truth (ego frame) and pose; `det` is the nuScenes submission (global frame).
struct Cars {
    gt: (usize, usize),
    det: (usize, usize),
}

fn cars(dump: &Path, det: &Path, token: &str, near_m: f64, min_score: f64, match_m: f64) -> Cars {
    let m = read_safetensors(dump).unwrap();
    let p: Vec<f64> = m["ego.pose"].data.iter().map(|&v| f64::from(v)).collect();
    // global → ego on the ground plane (the pose is a rotation about z and a translation).
    let to_ego = |x: f64, y: f64| {
        let (dx, dy) = (x - p[3], y - p[7]);
        [p[0] * dx + p[4] * dy, p[1] * dx + p[5] * dy]
    };
    let sub: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(det).unwrap()).unwrap();
    let dets: Vec<[f64; 2]> = sub["results"][token]
        .as_array()
        .unwrap_or_else(|| panic!("no results for {token}"))
        .iter()
        .filter(|d| d["detection_name"] == "car" && d["detection_score"].as_f64().unwrap() > min_score)
        .map(|d| to_ego(d["translation"][0].as_f64().unwrap(), d["translation"][1].as_f64().unwrap()))
        .collect();
    let gts: Vec<[f64; 2]> = m["gt.boxes"]
        .data
        .chunks_exact(9)
        .zip(&m["gt.labels"].data)
        .filter(|(_, &label)| label == 0.0)
        .map(|(b, _)| [f64::from(b[0]), f64::from(b[1])])
        .collect();
    let near = |a: &[f64; 2]| a[0].hypot(a[1]) <= near_m;
    let close = |a: &[f64; 2], b: &[f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) <= match_m;
    let count = |from: &[[f64; 2]], to: &[[f64; 2]]| {
        let mine: Vec<_> = from.iter().filter(|a| near(a)).collect();
        (mine.iter().filter(|a| to.iter().any(|b| close(a, b))).count(), mine.len())
    };
    Cars { gt: count(&gts, &dets), det: count(&dets, &gts) }
}

#[test]
fn default_run_finds_the_cars_of_the_first_validation_scene_with_the_trained_weights() {
    let frames = 4;
    let mut found = Vec::new();
    for weights in [None, Some("random")] {
        let tag = weights.unwrap_or("trained");
        let (det, dump) = (tmp(&format!("{tag}-det.json")), tmp(&format!("{tag}.safetensors")));
        let mut args = vec!["run", "--config", "tiny", "--frames", "4"];
        let (ds, dd) = (s(&det), s(&dump));
        args.extend(["--detections", &ds, "--dump", &dd]);
        if let Some(w) = weights {
            args.extend(["--weights", w]);
        }
        let (ok, out, err) = crn(&args);
        assert!(ok, "{err}");
        let used = match weights {
            None => "weights: trained tiny weights (weights/tiny.safetensors)",
            Some(_) => "weights: seeded random weights (--seed 0)",
        };
        assert!(out.contains(used), "{out}");
        assert!(out.contains("scene: world validation scene val-1000000000 (4 keyframes"), "{out}");
        // The world frames carry images and no neck features: the run starts at the image stage.
        assert!(out.contains("stages image..decode"), "{out}");
        // Over the four keyframes: ground-truth cars within 10 m of the ego, and car detections
        // with score > 0.3 within 10 m, matched within 1 m.
        let (mut g, mut d) = ((0, 0), (0, 0));
        for k in 0..frames {
            let f = dump.with_file_name(format!("{tag}-{k}.safetensors"));
            let c = cars(&f, &det, &format!("val-1000000000-{k:03}"), 10.0, 0.3, 1.0);
            g = (g.0 + c.gt.0, g.1 + c.gt.1);
            d = (d.0 + c.det.0, d.1 + c.det.1);
        }
        eprintln!(
            "{tag}: {} of {} ground-truth cars within 10 m found, {} of {} car detections (score > 0.3) within 10 m on a car",
            g.0, g.1, d.0, d.1
        );
        found.push((g, d));
    }
    // Measured with the first trained weights: 6 of 6 cars found, 6 of 11 detections on a car;
    // random weights: 2 of 6, 1 of 134.
    let good = |(g, d): ((usize, usize), (usize, usize))| 10 * g.0 >= 7 * g.1 && 10 * d.0 >= 4 * d.1;
    let (trained, random) = (found[0], found[1]);
    assert!(trained.0 .1 >= 4, "the scene should have cars near the ego: {trained:?}");
    assert!(
        good(trained),
        "trained weights: want ≥ 70 % of the cars found, ≥ 40 % of the detections on one: {trained:?}"
    );
    assert!(!good(random), "random weights should not pass: {random:?}");
}

#[test]
fn world_frames_equal_the_dataset_files_tensor_by_tensor() {
    let dir = tmp("val-0");
    let _ = std::fs::remove_dir_all(&dir);
    let (ok, _, err) = crn(&[
        "dataset",
        "--config",
        "tiny",
        "--split",
        "val",
        "--seed",
        "0",
        "--scenes",
        "1",
        "--frames",
        "2",
        "--out",
        &s(&dir),
    ]);
    assert!(ok, "{err}");
    let dump = tmp("world.safetensors");
    let (ok, _, err) = crn(&[
        "run",
        "--config",
        "tiny",
        "--frames",
        "2",
        "--weights",
        "random",
        "--to",
        "camera.neck",
        "--dump",
        &s(&dump),
    ]);
    assert!(ok, "{err}");
    for k in 0..2 {
        let file =
            read_safetensors(&dir.join("frames").join(format!("val-1000000000-00{k}.safetensors"))).unwrap();
        let ran = read_safetensors(&dump.with_file_name(format!("world-{k}.safetensors"))).unwrap();
        assert!(file.len() >= 17 && file.contains_key("camera.pixels"), "{:?}", file.keys());
        for (name, t) in &file {
            assert_eq!(ran.get(name), Some(t), "frame {k}: {name}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bev_png_with_ground_truth_and_the_synthetic_scene() {
    let png_path = tmp("frame.png");
    let (ok, out, err) = run_tiny_random(&["--frames", "1", "--bev-png", &s(&png_path)]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote the BEV picture"), "{out}");
    let size = |p: &Path| {
        let decoder = png::Decoder::new(std::fs::File::open(p).unwrap());
        let info = decoder.read_info().unwrap().info().clone();
        (info.width as usize, info.height as usize)
    };
    let rows = crn_world::dataset::stored_rows(&crn_core::config::TINY);
    assert_eq!(size(&png_path), crn_world::preview::frame_picture_size(6, rows, 176));
    // The synthetic scene has no ground truth: the BEV picture alone, as before.
    let (ok, out, err) = crn(&[
        "run",
        "--config",
        "tiny",
        "--scene",
        "synthetic",
        "--weights",
        "random",
        "--bev-png",
        &s(&png_path),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("scene: the synthetic sequence of seed 0 (1 frames)"), "{out}");
    assert!(out.contains("stages camera..decode"), "{out}");
    let side = crn_harness::bev_png::BevPngConfig::for_model(&crn_core::config::TINY).side_px().unwrap();
    assert_eq!(size(&png_path), (side, side));
}

#[test]
fn scene_and_weights_options_and_their_errors() {
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--scene", "foo"]);
    assert!(!ok && err.contains("--scene \"foo\": expected `world` or `synthetic`"), "{err}");
    // A configuration without trained weights: random ones, by default and on request.
    for extra in [&[][..], &["--weights", "random"][..]] {
        let (ok, out, err) =
            crn(&[&["run", "--config", "tiny-r50", "--to", "camera.neck"][..], extra].concat());
        assert!(ok, "{err}");
        assert!(out.contains("weights: seeded random weights (--seed 0)"), "{out}");
    }
    // The trained weights serve tiny-sparse and streaming temporal fusion too (JSON names them).
    let (ok, out, err) = crn(&["run", "--config", "tiny-sparse", "--temporal", "streaming", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["weights"], "trained tiny weights (weights/tiny.safetensors)");
    assert!(v["scene"].as_str().unwrap().starts_with("world validation scene val-1000000000"), "{v}");
    // Another validation scene.
    let (ok, out, err) = crn(&["run", "--config", "tiny", "--world-seed", "2", "--to", "camera.neck"]);
    assert!(ok, "{err}");
    assert!(out.contains("world validation scene val-1000000002"), "{out}");
    // --world-seed and --scene choose the built-in scene: refused with --inputs.
    let x = tmp("x.safetensors");
    let (ok, _, err) = crn(&["synth", "--config", "tiny", "--inputs-out", &s(&x)]);
    assert!(ok, "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--inputs", &s(&x), "--world-seed", "3"]);
    assert!(!ok && err.contains("--world-seed 3 chooses a world scene: not with --inputs"), "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--inputs", &s(&x), "--scene", "world"]);
    assert!(!ok && err.contains("not with --inputs"), "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--scene", "synthetic", "--world-seed", "1"]);
    assert!(!ok && err.contains("not with --scene synthetic"), "{err}");
    // Without --scene, --inputs files run with the trained weights.
    let (ok, out, err) = crn(&["run", "--config", "tiny", "--inputs", &s(&x)]);
    assert!(ok, "{err}");
    assert!(out.contains("trained tiny weights") && !out.contains("scene:"), "{out}");
}
