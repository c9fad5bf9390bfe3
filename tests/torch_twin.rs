//! The engine against the PyTorch twin of CRN (`tools/train/crn_torch`, reference state_dict
//! names), from fixtures PyTorch wrote (no PyTorch is needed here; the fixtures are committed):
//! - `tests/fixtures/torch/tiny-seq.safetensors`: the built-in `tiny` weights of seed 0 on a
//!   three-frame sequence (`tools/train/write_fixture.py`): the image stream from frame 0's
//!   pixels, and camera → head over the sequence (exact temporal fusion);
//! - `tests/fixtures/torch/tiny-trained-val.safetensors`: the shipped trained weights
//!   (`weights/tiny.safetensors`, `tools/train/runs/tiny-run3`) on the first three keyframes
//!   of a validation scene (`tools/train/write_trained_fixture.py`), images → detections.
//!
//! The f32 engine must give every stage output within relative L2 1e-4 of PyTorch's, and the
//! same decoded boxes.

use std::collections::BTreeMap;

use crn_core::config::TINY;
use crn_core::input::RadarPoint;
use crn_core::pipeline::{
    Engine, FrameInputs, ImageInput, Observer, Stage, StageRange, TensorData, TensorName,
};
use crn_core::plan::plan;
use crn_core::stages::decode::Detection;
use crn_harness::aligned::AlignedBuf;
use crn_harness::metrics::compare;
use crn_harness::tensor::{read_safetensors, TensorMap};
use crn_harness::{checkpoint, inputs, synthetic_weights};

const TOL: f64 = 1e-4;

fn read(rel: &str) -> TensorMap {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    read_safetensors(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn fixture() -> TensorMap {
    read("fixtures/torch/tiny-seq.safetensors")
}

/// Every tensor of a run, all cameras, and the detections.
struct Collect(BTreeMap<&'static str, Vec<f32>>, Vec<Detection>);

impl Observer for Collect {
    fn detections(&mut self, dets: &[Detection]) {
        self.1.extend_from_slice(dets);
    }

    fn stage_output(&mut self, name: TensorName, camera: Option<usize>, data: TensorData<'_>) {
        let full = self.0.entry(name.name()).or_insert_with(|| vec![f32::NAN; name.len(&TINY)]);
        let off = camera.unwrap_or(0) * name.per_camera_len(&TINY);
        data.copy_to(&mut full[off..off + data.len()]).expect("copy");
    }
}

fn check(what: &str, got: &[f32], want: &[f32], worst: &mut f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let r: Vec<f64> = want.iter().map(|&v| f64::from(v)).collect();
    let c = compare(got, &r);
    println!("{what:<22} rel L2 {:.2e}  max abs {:.2e}", c.rel_l2, c.max_abs);
    assert!(c.rel_l2 <= TOL, "{what}: relative L2 {:.3e} > {TOL:e}", c.rel_l2);
    *worst = worst.max(c.rel_l2);
}

#[test]
fn engine_equals_the_pytorch_twin_at_every_stage() {
    let fx = fixture();
    let cfg = TINY;
    let sd = synthetic_weights::synthetic_state_dict(&cfg, 0);
    let blob = AlignedBuf::new(&checkpoint::convert(&cfg, &sd).expect("convert"));
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    let calib = inputs::calib_from_inputs(&cfg, &fx).expect("calibration");
    engine.set_calibration(&calib).expect("set calibration");
    let mut worst = 0.0f64;

    // The image stream: frame 0's pixels (the dataset layout: eval scale, before the crop).
    let px: Vec<u8> = fx["image.pixels"].data.iter().map(|&v| v as u8).collect();
    let (h, w) = (cfg.image_h, cfg.image_w);
    let crop = cfg.ida_crop_top() as usize;
    let rows = fx["image.pixels"].shape[1];
    let mut image = vec![0.0f32; cfg.cameras * 3 * h * w];
    for (cam, dst) in image.chunks_exact_mut(3 * h * w).enumerate() {
        let src = &px[(cam * rows + crop) * w * 3..(cam * rows + crop + h) * w * 3];
        crn_core::stages::image::normalize(src, h, w, dst).expect("normalize");
    }
    let mut c = Collect(BTreeMap::new(), Vec::new());
    let only_image = StageRange::new(Stage::Image, Stage::Image).expect("range");
    engine
        .run_with_images(&FrameInputs::default(), Some(ImageInput::Normalised(&image)), only_image, &mut c)
        .expect("image stage");
    check("image: camera.neck", &c.0["camera.neck"], &fx["image.neck"].data, &mut worst);

    // Camera → head over the three frames, exact temporal fusion.
    engine.reset_sequence();
    let range = StageRange::new(Stage::Camera, Stage::Head).expect("range");
    for f in 0..3 {
        let get = |n: &str| &fx[&format!("f{f}.{n}")];
        let points = radar_points(get("radar.points"));
        let m = pose(get("ego.pose"));
        let inputs = FrameInputs {
            radar_points: Some(&points),
            camera_neck: Some(&get("camera.neck").data),
            ego_pose: Some(m),
            ..FrameInputs::default()
        };
        let mut c = Collect(BTreeMap::new(), Vec::new());
        engine.run(&inputs, range, &mut c).expect("run");
        // Every output the fixture holds for this frame (its inputs excluded): the front
        // stages for each frame, pooling to head for the last.
        let prefix = format!("f{f}.");
        let mut compared = 0;
        for (key, want) in fx.iter().filter(|(k, _)| k.starts_with(&prefix)) {
            let name = &key[prefix.len()..];
            if ["camera.neck", "radar.points", "ego.pose"].contains(&name) {
                continue;
            }
            let got = c.0.get(name).unwrap_or_else(|| panic!("{name} not produced"));
            check(key, got, &want.data, &mut worst);
            compared += 1;
        }
        assert_eq!(compared, if f == 2 { 14 } else { 5 }, "frame {f}: fixture outputs compared");
    }
    println!("worst relative L2: {worst:.2e}");
    // The fixture must carry real signal (not all zeros) for the comparison to mean anything.
    assert!(fx["f2.head.heatmap"].data.iter().any(|&v| v != 0.0));
}

/// A frame's `radar.points` (P, 7) as engine radar points.
fn radar_points(t: &crn_harness::Tensor) -> Vec<RadarPoint> {
    t.data
        .chunks_exact(7)
        .map(|r| {
            let mut p = [0.0f32; 7];
            p.copy_from_slice(r);
            p
        })
        .collect()
}

/// A frame's 4×4 `ego.pose` widened to f64.
fn pose(t: &crn_harness::Tensor) -> [[f64; 4]; 4] {
    let mut m = [[0.0f64; 4]; 4];
    for (i, v) in t.data.iter().enumerate() {
        m[i / 4][i % 4] = f64::from(*v);
    }
    m
}

#[test]
fn trained_engine_equals_the_pytorch_twin_on_validation_frames() {
    let fx = read("fixtures/torch/tiny-trained-val.safetensors");
    let cfg = TINY;
    // The fixture names the weights it was written with; they must be the shipped ones.
    let meta_path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/torch/tiny-trained-val.safetensors");
    let meta = crn_harness::tensor::read_safetensors_metadata(&std::fs::read(meta_path).unwrap()).unwrap();
    assert_eq!(meta["weights"], "weights/tiny.safetensors", "the fixture was written with other weights");
    let sd = read("../weights/tiny.safetensors");
    let blob = AlignedBuf::new(&checkpoint::convert(&cfg, &sd).expect("convert the trained weights"));
    let mut arena = AlignedBuf::zeroed(plan(&cfg).arena_bytes);
    let mut engine = Engine::new(&cfg, blob.as_bytes(), arena.as_bytes_mut()).expect("engine");
    let calib = inputs::calib_from_inputs(&cfg, &fx).expect("calibration");
    engine.set_calibration(&calib).expect("set calibration");
    let (h, w) = (cfg.image_h, cfg.image_w);
    let range = StageRange::new(Stage::Image, Stage::Decode).expect("range");
    let mut worst = 0.0f64;
    let mut last = Vec::new();
    for f in 0..3 {
        let get = |n: &str| &fx[&format!("f{f}.{n}")];
        // The pixels the engine reads: rows crop_top .. crop_top + image_h of camera.pixels.
        let px: Vec<u8> = get("camera.pixels_crop").data.iter().map(|&v| v as u8).collect();
        let mut image = vec![0.0f32; cfg.cameras * 3 * h * w];
        for (cam, dst) in image.chunks_exact_mut(3 * h * w).enumerate() {
            crn_core::stages::image::normalize(&px[cam * h * w * 3..(cam + 1) * h * w * 3], h, w, dst)
                .expect("normalize");
        }
        let points = radar_points(get("radar.points"));
        let inputs = FrameInputs {
            radar_points: Some(&points),
            ego_pose: Some(pose(get("ego.pose"))),
            ..FrameInputs::default()
        };
        let mut c = Collect(BTreeMap::new(), Vec::new());
        engine.run_with_images(&inputs, Some(ImageInput::Normalised(&image)), range, &mut c).expect("run");
        let prefix = format!("f{f}.");
        let mut compared = 0;
        for (key, want) in fx.iter().filter(|(k, _)| k.starts_with(&prefix)) {
            let name = &key[prefix.len()..];
            if ["camera.pixels_crop", "radar.points", "ego.pose", "detections"].contains(&name) {
                continue;
            }
            let got = c.0.get(name).unwrap_or_else(|| panic!("{name} not produced"));
            check(key, got, &want.data, &mut worst);
            compared += 1;
        }
        assert_eq!(compared, if f == 2 { 15 } else { 6 }, "frame {f}: fixture outputs compared");
        last = c.1;
    }
    println!("worst relative L2: {worst:.2e}");

    // The same boxes in the same order (x, y, z bottom, l, w, h, yaw, vx, vy, score, label).
    let want = &fx["f2.detections"];
    let boxes: Vec<&Detection> = last.iter().filter(|d| d.score > 0.1).collect();
    assert_eq!(boxes.len(), want.shape[0], "detections above 0.1");
    assert!(boxes.len() > 20, "a trained network finds objects: {}", boxes.len());
    for (d, r) in boxes.iter().zip(want.data.chunks_exact(11)) {
        let got = [
            d.center_m[0],
            d.center_m[1],
            d.center_m[2],
            d.size_m[0],
            d.size_m[1],
            d.size_m[2],
            d.yaw_rad,
            d.velocity_mps[0],
            d.velocity_mps[1],
            d.score,
        ];
        for (k, (a, b)) in got.iter().zip(r).enumerate() {
            let tol = if k == 6 { 1e-3 } else { 1e-4 };
            assert!((a - b).abs() <= tol, "detection column {k}: engine {a} vs PyTorch {b}");
        }
        assert_eq!(f32::from(d.label), r[10], "label");
    }
}
