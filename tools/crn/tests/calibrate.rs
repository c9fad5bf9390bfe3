//! `crn calibrate` end to end: the ranges it writes against ranges computed here from the
//! stage dumps of `crn run` over the same frames.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crn_harness::calibration::{CalibrationFile, HISTOGRAM_BINS};
use crn_harness::tensor::read_safetensors;

mod common;
use common::{crn, run_tiny_random};

fn tmp(name: &str) -> PathBuf {
    common::tmp_in("crn-calibrate", name)
}

/// Exact nearest-rank percentiles (`k = ⌈p/100·n⌉`, `p_hi = x_(k)`, `p_lo = x_(n+1−k)`).
fn exact_percentiles(sorted: &[f32], percent: f64) -> (f32, f32) {
    let n = sorted.len();
    let k = ((percent / 100.0 * n as f64) - 1e-9).ceil().clamp(1.0, n as f64) as usize;
    (sorted[n - k], sorted[k - 1])
}

#[test]
fn ranges_match_an_independent_pass_over_the_dumps() {
    let (out, dump) = (tmp("calibration.json"), tmp("dump.safetensors"));
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();
    let (ok, stdout, err) =
        crn(&["calibrate", "--config", "tiny", "--frames", "2", "--percentile", "99.9", "--out", &s(&out)]);
    assert!(ok, "{err}");
    assert!(stdout.contains("wrote the ranges"), "{stdout}");
    let (ok, _, err) = run_tiny_random(&["--scene", "synthetic", "--frames", "2", "--dump", &s(&dump)]);
    assert!(ok, "{err}");

    let file = CalibrationFile::read(&out).unwrap();
    file.check_config(&crn_core::config::TINY).unwrap();
    assert_eq!((file.frames, file.percentile, file.histogram_bins), (2, Some(99.9), Some(HISTOGRAM_BINS)));

    // Pool every stage tensor of both frame dumps (the dumps hold the inputs too: `camera.neck`
    // is a stage tensor the run read, and calibration records it as well).
    let mut pooled: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for i in 0..2 {
        let m = read_safetensors(&dump.with_file_name(format!("dump-{i}.safetensors"))).unwrap();
        for t in crn_core::pipeline::TENSORS {
            if let Some(x) = m.get(t.name()) {
                pooled.entry(t.name().to_string()).or_default().extend_from_slice(&x.data);
            }
        }
    }
    // Stage tensors first, in production order; then the head's layer outputs and residual
    // sums (what the int8 converter also needs), by name.
    let is_stage = |n: &str| crn_core::pipeline::TensorName::from_name(n).is_some();
    let names: Vec<&str> = file.tensors.iter().map(|t| t.name.as_str()).filter(|n| is_stage(n)).collect();
    let layers: Vec<&str> = file.tensors.iter().map(|t| t.name.as_str()).filter(|n| !is_stage(n)).collect();
    assert_eq!(file.tensors.iter().position(|t| !is_stage(&t.name)), Some(names.len()));
    let cfg = &crn_core::config::TINY;
    let head_layers = crn_core::weights::manifest::layer_ids(cfg)
        .into_iter()
        .filter(|&id| crn_core::stages::head::layer_name(cfg, id).starts_with("model.head."))
        .count();
    let depth_layers = crn_core::weights::manifest::layer_ids(cfg)
        .into_iter()
        .filter(|&id| {
            crn_core::stages::head::layer_name(cfg, id).starts_with("model.backbone_img.depth_net.")
        })
        .count();
    let mfa_layers = crn_core::weights::manifest::layer_ids(cfg)
        .into_iter()
        .filter(|&id| crn_core::stages::head::layer_name(cfg, id).starts_with("model.fuser."))
        .count();
    // From the neck features (no --images): every head layer, the head trunk's 6 residual
    // sums, the two halves of pool.bev (the int8 pooling's output ranges), the reduce_conv's
    // input stack (its output is temporal.bev, a stage tensor), every DepthNet layer but
    // the context output (camera.context) with its 3 residual sums, and every MFA layer
    // (`model.fuser.*` but the reduce_conv) except the two positional embeddings and the L
    // sampling-offset layers (§18: no int8 output), with the 2 + 2L LayerNorm inputs
    // (`<norm>.in`).
    // The radar stream (§19): the PFN input (`radar.pfn_input`) and every radar layer but the
    // context output conv (radar.context, a stage tensor), as many keys as radar layers; the
    // occupancy output conv's key is its logits before the sigmoid.
    // RVT's 5 (§20: the two halves of the ViewAggregation input and the three requantized
    // convs; the out conv writes rvt.frustum).
    let l = cfg.mfa_layers;
    let mfa_keys = mfa_layers - 1 - 2 - l + 2 + 2 * l;
    let radar_keys = crn_core::weights::manifest::layer_ids(cfg)
        .into_iter()
        .filter(|&id| crn_core::weights::model::int8_radar_layer(id))
        .count();
    let rvt_keys = 5;
    assert_eq!(
        layers.len(),
        head_layers + 6 + 2 + 1 + depth_layers - 1 + 3 + mfa_keys + radar_keys + rvt_keys,
        "{layers:?}"
    );
    assert_eq!(layers.iter().filter(|n| n.starts_with("model.backbone_pts.")).count(), radar_keys - 1);
    assert!(layers.contains(&crn_core::stages::radar::PFN_INPUT_NAME));
    for name in crn_core::stages::rvt::INPUT_HALF_NAMES {
        assert!(layers.contains(&name), "{name} missing");
    }
    assert_eq!(layers.iter().filter(|n| n.contains(".view_aggregation_net.")).count(), 3);
    assert_eq!(layers.iter().filter(|n| n.starts_with("model.fuser.")).count(), mfa_keys);
    assert!(layers.contains(&"temporal.stack"));
    // The halves' ranges are those of the dumped pool.bev's channel halves.
    let bev = &pooled["pool.bev"];
    let per_frame = bev.len() / 2;
    for (h, name) in crn_core::stages::pool::BEV_HALF_NAMES.iter().enumerate() {
        let part: Vec<f32> = bev
            .chunks_exact(per_frame)
            .flat_map(|f| f[h * per_frame / 2..(h + 1) * per_frame / 2].iter().copied())
            .collect();
        let lo = part.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = part.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let t = file.get(name).unwrap_or_else(|| panic!("{name} missing"));
        assert_eq!((t.min, t.max, t.count), (Some(lo), Some(hi), part.len() as u64), "{name}");
    }
    for id in
        [crn_core::weights::manifest::LayerId::HeadStem, crn_core::weights::manifest::LayerId::HeadShared]
    {
        let n = crn_core::stages::head::layer_name(cfg, id);
        let t = file.get(&n).unwrap_or_else(|| panic!("{n} missing"));
        // ReLU outputs, two frames of a non-empty map.
        assert!(t.count > 0 && t.min == Some(0.0) && t.max.unwrap() > 0.0, "{t:?}");
    }
    let expected: Vec<&str> =
        crn_core::pipeline::TENSORS.iter().map(|t| t.name()).filter(|n| pooled.contains_key(*n)).collect();
    assert_eq!(names, expected);
    for name in ["camera.neck", "camera.depth", "pool.bev", "mfa.out", "temporal.bev", "head.heatmap"] {
        assert!(names.contains(&name), "{name} missing");
    }

    for t in file.tensors.iter().filter(|t| is_stage(&t.name)) {
        let data = &pooled[&t.name];
        let finite: Vec<f32> = data.iter().copied().filter(|v| v.is_finite()).collect();
        assert_eq!(t.count as usize, finite.len(), "{}", t.name);
        assert_eq!(t.nonfinite as usize, data.len() - finite.len(), "{}", t.name);
        // Two frames of the full tensor, all cameras pooled.
        let tn = crn_core::pipeline::TensorName::from_name(&t.name).unwrap();
        assert_eq!(data.len(), 2 * tn.len(cfg), "{}", t.name);
        let lo = finite.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = finite.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!((t.min, t.max), (Some(lo), Some(hi)), "{}", t.name);
        assert!(lo <= hi);
        let mean = finite.iter().map(|&v| v as f64).sum::<f64>() / finite.len() as f64;
        let m = t.mean.unwrap();
        assert!((m - mean).abs() <= 1e-9 * mean.abs().max(hi.abs() as f64), "{}: {m} vs {mean}", t.name);

        // Percentiles: outside the exact values by less than one histogram bin, whose width
        // is 2R/B with R the smallest power of two ≥ max |x|.
        let mut sorted = finite.clone();
        sorted.sort_by(f32::total_cmp);
        let (elo, ehi) = exact_percentiles(&sorted, 99.9);
        let max_abs = lo.abs().max(hi.abs()) as f64;
        let r = if max_abs > 0.0 { 2f64.powi(max_abs.log2().ceil() as i32) } else { 2f64.powi(-64) };
        let w = 2.0 * r / HISTOGRAM_BINS as f64;
        assert_eq!(t.histogram_bin_width, Some(w), "{}", t.name);
        let (plo, phi) = (t.p_lo.unwrap() as f64, t.p_hi.unwrap() as f64);
        assert!(plo <= elo as f64 && plo > elo as f64 - w, "{}: p_lo {plo} vs exact {elo}", t.name);
        assert!(phi >= ehi as f64 && phi < ehi as f64 + w, "{}: p_hi {phi} vs exact {ehi}", t.name);
        // And a real clip: the 99.9 % range is inside [min, max].
        assert!(lo as f64 <= plo && phi <= hi as f64);
    }
}

#[test]
fn inputs_directory_and_bad_arguments() {
    let dir = tmp("inputs");
    std::fs::create_dir_all(&dir).unwrap();
    let x = dir.join("a.safetensors");
    let (ok, _, err) =
        crn(&["synth", "--config", "tiny", "--seed", "2", "--inputs-out", x.to_str().unwrap()]);
    assert!(ok, "{err}");
    std::fs::write(dir.join("notes.txt"), "not an input").unwrap();
    let out = tmp("dir.json");
    let (ok, _, err) = crn(&[
        "calibrate",
        "--config",
        "tiny",
        "--inputs",
        dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let file = CalibrationFile::read(&out).unwrap();
    assert_eq!((file.frames, file.percentile), (1, None));
    assert!(file.tensors.iter().all(|t| t.p_lo.is_none() && t.min.unwrap() <= t.max.unwrap()));
    // Compare with a dump of the same file.
    let dump = tmp("dir-dump.safetensors");
    let (ok, _, err) = run_tiny_random(&["--inputs", x.to_str().unwrap(), "--dump", dump.to_str().unwrap()]);
    assert!(ok, "{err}");
    let m = read_safetensors(&dump).unwrap();
    let bev = &m["pool.bev"].data;
    let t = file.get("pool.bev").unwrap();
    assert_eq!(t.count as usize, bev.len());
    assert_eq!(t.max, Some(bev.iter().copied().fold(f32::NEG_INFINITY, f32::max)));

    let empty = tmp("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, _, err) = crn(&["calibrate", "--config", "tiny", "--inputs", empty.to_str().unwrap()]);
    assert!(!ok && err.contains("no *.safetensors"), "{err}");
    let (ok, _, err) = crn(&["calibrate", "--config", "tiny", "--frames", "1", "--percentile", "40"]);
    assert!(!ok && err.contains("(50, 100]"), "{err}");
    let (ok, _, err) = crn(&["calibrate", "--config", "tiny", "--frames", "0"]);
    assert!(!ok && err.contains("at least one frame"), "{err}");
}

/// calibrate → convert --precision int8 → run: the blob written from a calibration file runs,
/// equals the blob the run builds on the fly from the same file, and the errors users see.
#[test]
fn int8_convert_from_a_calibration_file_and_run() {
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();
    let (calib, w, blob, dump, dump2) = (
        tmp("int8-calib.json"),
        tmp("int8-w.safetensors"),
        tmp("int8.crnw"),
        tmp("i8a.safetensors"),
        tmp("i8b.safetensors"),
    );
    // Without --images the calibration lacks the image backbone's ranges: conversion says so.
    let (ok, _, err) =
        crn(&["calibrate", "--config", "tiny", "--frames", "1", "--seed", "1", "--out", &s(&calib)]);
    assert!(ok, "{err}");
    let (ok, _, err) = crn(&["synth", "--config", "tiny", "--weights-out", &s(&w)]);
    assert!(ok, "{err}");
    // `crn convert --precision int8` of the synthetic weights for `config` with `calib`.
    let (ws, bs, cs) = (s(&w), s(&blob), s(&calib));
    let convert = |config: &'static str| {
        crn(&[
            "convert",
            "--config",
            config,
            "--weights",
            &ws,
            "--out",
            &bs,
            "--precision",
            "int8",
            "--calibration",
            &cs,
        ])
    };
    let (ok, _, err) = convert("tiny");
    assert!(!ok && err.contains("camera.image") && err.contains("--images"), "{err}");
    let (ok, _, err) = crn(&[
        "calibrate",
        "--config",
        "tiny",
        "--frames",
        "2",
        "--seed",
        "1",
        "--images",
        "--out",
        &s(&calib),
    ]);
    assert!(ok, "{err}");
    // int8 conversion needs the calibration file.
    let (ok, _, err) =
        crn(&["convert", "--config", "tiny", "--weights", &s(&w), "--out", &s(&blob), "--precision", "int8"]);
    assert!(!ok && err.contains("--calibration"), "{err}");
    let (ok, out, err) = convert("tiny");
    assert!(ok, "{err}");
    assert!(out.contains("precision int8"), "{out}");
    let bytes = std::fs::read(&blob).unwrap();
    assert_eq!(bytes[crn_core::weights::blob::header::PRECISION], 2);
    let (ok, _, err) = crn(&[
        "run",
        "--config",
        "tiny",
        "--weights",
        &s(&blob),
        "--scene",
        "synthetic",
        "--precision",
        "int8",
        "--dump",
        &s(&dump),
    ]);
    assert!(ok, "{err}");
    let (ok, _, err) = crn(&[
        "run",
        "--config",
        "tiny",
        "--weights",
        &s(&w),
        "--scene",
        "synthetic",
        "--precision",
        "int8",
        "--calibration",
        &s(&calib),
        "--dump",
        &s(&dump2),
    ]);
    assert!(ok, "{err}");
    let (a, b) = (read_safetensors(&dump).unwrap(), read_safetensors(&dump2).unwrap());
    assert_eq!(a, b);
    assert!(a.contains_key("head.heatmap"));
    // An int8 blob is not an f32 blob.
    let (ok, _, err) = crn(&["run", "--config", "tiny", "--weights", &s(&blob)]);
    assert!(!ok && err.contains("--precision"), "{err}");
    // A calibration of another configuration is refused.
    let (ok, _, err) = convert("crn-r18");
    assert!(!ok && err.contains("calibration is for configuration tiny"), "{err}");
}
