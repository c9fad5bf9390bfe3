//! The `crn` command line, end to end: plan, synth, convert, run from files and from a named
//! stage, and the error messages users see.

use std::path::PathBuf;

use crn_harness::tensor::{read_safetensors, write_safetensors};

mod common;
use common::{crn, run_tiny_random};

fn tmp(name: &str) -> PathBuf {
    common::tmp_in("crn-cli", name)
}

#[test]
fn plan_json_lists_every_buffer_within_the_bound() {
    for cfg in ["crn-r18", "tiny", "crn-r18-205m"] {
        let (ok, out, err) = crn(&["plan", "--config", cfg, "--json"]);
        assert!(ok, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let bufs = v["buffers"].as_array().unwrap();
        assert_eq!(bufs.len(), crn_core::plan::BUFFER_COUNT);
        let arena = v["arena_bytes"].as_u64().unwrap();
        for b in bufs {
            let end = b["offset"].as_u64().unwrap() + b["bytes"].as_u64().unwrap();
            assert!(end <= arena, "{b}");
            assert!(b["first_step"].is_string() && b["dtype"].is_string());
        }
        assert!(v["ratio"].as_f64().unwrap() <= 1.10);
        assert!(bufs.iter().any(|b| b["name"] == "pool.bev"));
    }
    let (ok, out, _) = crn(&["plan", "--config", "crn-r18"]);
    assert!(ok && out.contains("arena / lower bound"), "{out}");
    // f16: the exact-mode feature ring (82.8 MB in f32) and the stack (33.6 MB) in two bytes
    // per value.
    assert!(out.contains("arena by precision: f32 155.41 MiB (100.0 %), f16 99.93 MiB (64.3 %)"), "{out}");
    // The int8 plan: the head's activations are i8, the arenas side by side in JSON.
    let (ok, out, err) = crn(&["plan", "--config", "tiny", "--precision", "int8", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["precision"], "int8");
    let by = &v["arena_bytes_by_precision"];
    let f32_bytes = by["f32"].as_u64().unwrap();
    let f16_bytes = by["f16"].as_u64().unwrap();
    assert!(f16_bytes < f32_bytes && f16_bytes > by["int8"].as_u64().unwrap(), "{by}");
    assert!(by["int8"].as_u64().unwrap() <= f32_bytes);
    let layer1 =
        v["buffers"].as_array().unwrap().iter().find(|b| b["name"] == "head.layer1").unwrap().clone();
    assert_eq!((layer1["dtype"].as_str(), layer1["bytes"].as_u64()), (Some("i8"), Some(16 * 16 * 16)));
    let (ok, _, err) = crn(&["plan", "--config", "tiny", "--precision", "int4"]);
    assert!(!ok && err.contains("unknown precision"), "{err}");
}

#[test]
fn synth_convert_and_run_from_files_and_from_a_stage() {
    let (w, x, blob, dump, dump2) = (
        tmp("w.safetensors"),
        tmp("x.safetensors"),
        tmp("w.crnw"),
        tmp("d.safetensors"),
        tmp("d2.safetensors"),
    );
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();
    let (ok, _, err) =
        crn(&["synth", "--config", "tiny", "--seed", "3", "--weights-out", &s(&w), "--inputs-out", &s(&x)]);
    assert!(ok, "{err}");
    let (ok, out, err) = crn(&["convert", "--config", "tiny", "--weights", &s(&w), "--out", &s(&blob)]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote"), "{out}");

    // Safetensors weights (converted on the fly) and the blob give the same bytes.
    let (ok, _, err) =
        crn(&["run", "--config", "tiny", "--weights", &s(&w), "--inputs", &s(&x), "--dump", &s(&dump)]);
    assert!(ok, "{err}");
    let (ok, _, err) =
        crn(&["run", "--config", "tiny", "--weights", &s(&blob), "--inputs", &s(&x), "--dump", &s(&dump2)]);
    assert!(ok, "{err}");
    let a = read_safetensors(&dump).unwrap();
    let b = read_safetensors(&dump2).unwrap();
    assert_eq!(a, b);
    for name in
        ["camera.context", "camera.depth", "radar.context", "radar.occupancy", "rvt.frustum", "pool.bev"]
    {
        assert!(a.contains_key(name), "{name} missing from the dump");
    }
    assert_eq!(a["pool.bev"].shape, vec![32, 32, 32]);

    // From rvt, reading the dump (it holds the calibration too): same frustum and BEV bytes.
    let (ok, _, err) = crn(&[
        "run",
        "--config",
        "tiny",
        "--weights",
        &s(&blob),
        "--inputs",
        &s(&dump),
        "--from",
        "rvt",
        "--dump",
        &s(&dump2),
    ]);
    assert!(ok, "{err}");
    let c = read_safetensors(&dump2).unwrap();
    assert_eq!(c["rvt.frustum"], a["rvt.frustum"]);
    assert_eq!(c["pool.bev"], a["pool.bev"]);

    // From a tensor name: start after its producer.
    let (ok, out, err) = crn(&[
        "run",
        "--config",
        "tiny",
        "--weights",
        &s(&blob),
        "--inputs",
        &s(&dump),
        "--from",
        "rvt.frustum",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let names: Vec<_> =
        v["stages"].as_array().unwrap().iter().map(|s| s["name"].as_str().unwrap().to_string()).collect();
    let after_pool = [
        "pool.bev",
        "mfa.out",
        "temporal.bev",
        "head.heatmap",
        "head.reg",
        "head.height",
        "head.dim",
        "head.rot",
        "head.vel",
    ];
    assert_eq!(names, after_pool);

    // Weights for another configuration: a typed error, not a crash.
    let (ok, _, err) = crn(&[
        "run",
        "--config",
        "crn-r18",
        "--weights",
        &s(&blob),
        "--scene",
        "synthetic",
        "--to",
        "camera",
    ]);
    assert!(!ok && err.contains("another configuration"), "{err}");
}

#[test]
fn convert_names_missing_unexpected_and_misshaped_tensors() {
    let w = tmp("bad.safetensors");
    let mut sd = crn_harness::synthetic_weights::synthetic_state_dict(&crn_core::config::TINY, 0);
    sd.remove("model.backbone_img.depth_net.depth_conv.3.weight");
    sd.insert("model.something.else".into(), crn_harness::Tensor::zeros(vec![2]));
    let t = sd.get_mut("model.backbone_pts.pred_context.3.bias").unwrap();
    *t = crn_harness::Tensor::zeros(vec![t.len() + 1]);
    write_safetensors(&w, &sd).unwrap();
    let (ok, out, err) = crn(&[
        "convert",
        "--config",
        "tiny",
        "--weights",
        w.to_str().unwrap(),
        "--out",
        tmp("x.crnw").to_str().unwrap(),
    ]);
    assert!(!ok);
    let all = format!("{out}{err}");
    for name in [
        "model.backbone_img.depth_net.depth_conv.3.weight",
        "model.something.else",
        "model.backbone_pts.pred_context.3.bias",
    ] {
        assert!(all.contains(name), "{name} not reported:\n{all}");
    }
}

#[test]
fn unknown_names_are_reported() {
    let (ok, _, err) = crn(&["plan", "--config", "nope"]);
    assert!(!ok && err.contains("crn-r18"), "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--from", "bogus"]);
    assert!(!ok && err.contains("unknown stage"), "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--from", "head"]);
    assert!(!ok && err.contains("temporal.bev"), "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--temporal", "sideways"]);
    assert!(!ok && err.contains("exact"), "{err}");
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--from", "pool", "--to", "camera"]);
    assert!(!ok, "{err}");
}

#[test]
fn report_targets_reads_the_results_of_the_equality_test() {
    let dir = tmp("results");
    std::fs::create_dir_all(&dir).unwrap();
    let run = serde_json::json!({
        "target": "cortex-m7", "config": "tiny", "equal": true, "arena_bytes": 1234,
        "sections": {".text": 10, ".rodata": 20, ".data": 0, ".bss": 30},
        "stack": {"used": 40, "total": 50}, "insns_total": 999, "qemu_wall_s": 1.5,
        "stages": {"camera": {"insns": 111, "calls": 6}, "lut": {"insns": 7, "calls": 1}},
    });
    std::fs::write(dir.join("cortex-m7-tiny.json"), run.to_string()).unwrap();
    // A precision-suffixed configuration: its stages' instructions per MAC use the base
    // configuration's MAC counts (1.5 instructions per camera MAC here).
    let camera_macs = crn_core::macs::camera(&crn_core::config::TINY);
    let int8 = serde_json::json!({
        "target": "cortex-m7", "config": "tiny@int8", "equal": true, "arena_bytes": 1,
        "stages": {"camera": {"insns": camera_macs * 3 / 2, "calls": 6}},
    });
    std::fs::write(dir.join("cortex-m7-tiny@int8.json"), int8.to_string()).unwrap();
    // The kernel bench's result has no configuration: listed, not a table row.
    let bench = serde_json::json!({"equal": true, "runs": [{"layer": "conv3x3", "insns": 5}]});
    std::fs::write(dir.join("cortex-m7-kernels.json"), bench.to_string()).unwrap();
    let (ok, out, err) = crn(&["report", "targets", "--results", dir.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(!out.contains("| ? |"), "{out}");
    assert!(
        out.contains("Other results (not firmware runs): ") && out.contains("cortex-m7-kernels.json"),
        "{out}"
    );
    assert!(out.contains("| cortex-m7 | tiny | 10 | 20 | 0 | 30 | 1234 | 40 / 50 | yes"), "{out}");
    // Columns: lut, then every stage (image first, which this run did not count).
    assert!(out.contains("| cortex-m7 | tiny | 7 | – | 111 |"), "{out}");
    // Instructions per MAC: image, camera, radar, … (stages without MACs have no column).
    assert!(
        out.contains("| target | config | image | camera | radar | rvt | mfa | temporal | head |"),
        "{out}"
    );
    assert!(out.contains("| cortex-m7 | tiny@int8 | – | 1.50 | – | – | – | – | – |"), "{out}");
    let (ok, out, _) = crn(&["report", "targets", "--json", "--results", dir.to_str().unwrap()]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v[0]["insns_total"], 999);
    assert_eq!(v.as_array().map(Vec::len), Some(2), "{out}");
    let (ok, _, err) = crn(&["report", "targets", "--results", tmp("nothing-here").to_str().unwrap()]);
    assert!(!ok && err.contains("cargo test"), "{err}");
}

#[test]
fn sparse_and_dense_mfa_side_by_side() {
    let (ok, out, err) =
        run_tiny_random(&["--scene", "synthetic", "--top-k", "256", "--also-top-k", "all", "--json"]);
    assert!(ok, "{err}");
    // Two JSON documents: the run, then the comparison.
    let mut docs = serde_json::Deserializer::from_str(&out).into_iter::<serde_json::Value>();
    let run = docs.next().unwrap().unwrap();
    assert_eq!(run["mfa"]["queries"], 256);
    let cmp = docs.next().unwrap().unwrap();
    assert_eq!(cmp["selected_cells"], 256);
    assert!(cmp["rel_l2_at_selected"].as_f64().unwrap() < 1e-5, "{cmp}");
    let (ok, _, err) = run_tiny_random(&["--scene", "synthetic", "--also-top-k", "64"]);
    assert!(!ok && err.contains("sparse first run"), "{err}");
}

#[test]
fn sequence_from_images_to_detections_json_png_and_dump() {
    let (det, png, dump) = (tmp("det.json"), tmp("bev.png"), tmp("last.safetensors"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let (ok, out, err) = run_tiny_random(&[
        "--scene",
        "synthetic",
        "--frames",
        "3",
        "--images",
        "--detections",
        &s(&det),
        "--bev-png",
        &s(&png),
        "--dump",
        &s(&dump),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("stacked frames [2, 1, 0, 0]"), "{out}");
    // nuScenes submission: one entry per frame, boxes with the submission fields.
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&det).unwrap()).unwrap();
    let results = v["results"].as_object().unwrap();
    assert_eq!(results.len(), 3);
    let first = &results["synthetic-seed0-frame2"][0];
    for key in ["translation", "size", "rotation", "velocity", "detection_name", "detection_score"] {
        assert!(!first[key].is_null(), "{key} missing in {first}");
    }
    assert_eq!(first["rotation"].as_array().unwrap().len(), 4);
    // The picture decodes and has the configured size; the dump carries the head tensors and
    // the inputs (images were generated, so the network input is in the dump).
    let decoder = png::Decoder::new(std::fs::File::open(&png).unwrap());
    let info = decoder.read_info().unwrap().info().clone();
    let side = crn_harness::bev_png::BevPngConfig::for_model(&crn_core::config::TINY).side_px().unwrap();
    assert_eq!((info.width as usize, info.height as usize), (side, side));
    // A sequence dump is one file per frame: last-0, last-1, last-2.
    assert!(!dump.exists());
    let frame = |i: usize| dump.with_file_name(format!("last-{i}.safetensors"));
    let m0 = crn_harness::tensor::read_safetensors(&frame(0)).unwrap();
    let m = crn_harness::tensor::read_safetensors(&frame(2)).unwrap();
    assert_ne!(m0["ego.pose"].data, m["ego.pose"].data);
    for name in ["camera.image", "camera.neck", "temporal.bev", "head.heatmap", "ego.pose", "radar.points"] {
        assert!(m.contains_key(name), "{name} not dumped");
    }
}

#[test]
fn fidelity_report_prints_the_error_budget() {
    // f16 on `tiny`, 2 frames: the budget rows in the text and in JSON, one per handover stage.
    let args = ["report", "fidelity", "--config", "tiny", "--precision", "f16", "--frames", "2", "--budget"];
    let (ok, out, err) = crn(&args);
    assert!(ok, "{err}");
    assert!(
        out.contains("error budget: f32 detections matched when the f16 and f32 paths hand over"),
        "{out}"
    );
    assert!(out.contains("handover at  f16 before, f32 from  f32 before, f16 from"), "{out}");
    let (ok, out, err) = crn(&[&args[..], &["--json"]].concat());
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let rows = v["budget"]["rows"].as_array().unwrap();
    let stages: Vec<&str> = rows.iter().map(|r| r["stage"].as_str().unwrap()).collect();
    assert_eq!(stages, ["camera", "radar", "rvt", "pool", "head", "decode"]);
    let e2e = &v["budget"]["end_to_end"];
    assert_eq!(e2e["total"], v["reports"][0]["detections"]["total"]);
    assert_eq!(e2e["matched"], v["reports"][0]["detections"]["matched"]);
    for r in rows {
        for side in ["candidate_then_f32", "f32_then_candidate"] {
            let m = &r[side];
            assert_eq!(m["total"], e2e["total"], "{r}");
            assert!(m["ratio"].as_f64().unwrap() > 0.9, "{r}"); // f16: measured ≥ 0.99
        }
    }
    // Without --budget there is none.
    let (ok, out, _) =
        crn(&["report", "fidelity", "--config", "tiny", "--precision", "f16", "--frames", "1", "--json"]);
    assert!(ok);
    assert!(serde_json::from_str::<serde_json::Value>(&out).unwrap()["budget"].is_null());
}

/// `crn` with `args`, then with `args --json`: the text output and the parsed JSON (both runs
/// must succeed).
fn text_and_json(args: &[&str]) -> (String, serde_json::Value) {
    let (ok, text, err) = crn(args);
    assert!(ok, "{err}");
    let (ok, out, err) = crn(&[args, &["--json"]].concat());
    assert!(ok, "{err}");
    (text, serde_json::from_str(&out).unwrap())
}

#[test]
fn fidelity_report_prints_the_weight_rounding_rows() {
    let args = |precision| {
        [
            "report",
            "fidelity",
            "--config",
            "tiny",
            "--precision",
            precision,
            "--frames",
            "1",
            "--weight-rounding",
        ]
    };
    // int8 on `tiny`, 1 frame: one row for all int8 layers, then one per stage, text and JSON.
    let (out, v) = text_and_json(&args("int8"));
    assert!(
        out.contains("weight rounding: f32 detections matched by f32 runs whose int8 layers' weights"),
        "{out}"
    );
    assert!(out.contains("weights rounded  layers  detections matched"), "{out}");
    let rows = v["weight_rounding"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["stages"].as_str().unwrap()).collect();
    assert_eq!(names, ["all", "image", "camera", "radar", "rvt", "mfa", "temporal", "head"]);
    for r in rows {
        assert_eq!(r["matched"]["total"], v["reports"][0]["detections"]["total"], "{r}");
        assert!(r["layers"].as_u64().unwrap() > 0, "{r}");
    }
    // f16: the per-stage report of the f32 run with the f16 weights, text and JSON.
    let (out, v) = text_and_json(&args("f16"));
    assert!(out.contains("f16 weights alone, every activation f32"), "{out}");
    let rows = v["f16_weights"]["rows"].as_array().unwrap();
    assert_eq!(rows.len(), v["reports"][0]["rows"].as_array().unwrap().len());
    assert!(v["weight_rounding"].is_null());
}
