//! Image stream (CRN-SPEC §1): Pillow-exact pre-processing against goldens made by real Pillow
//! 10.1 + mmcv's normalisation (`tests/fixtures/image/gen_pillow_fixture.py`), and the f32
//! backbone + neck against the independent f64 reference (relative L2 ≤ 1e-5).

use crn_core::config::{Backbone, ImageConfig, ModelConfig, CRN_R18_ONE_CAMERA, TINY};
use crn_core::pipeline::{FrameInputs, ImageInput, Stage, StageRange, TensorName as T};
use crn_core::stages::image::resize::{resize_rgb8, Resize, ResizeBuffers};
use crn_core::stages::image::{self, normalize};
use crn_core::weights::blob::crc32;
use crn_harness::images::{normalised_images, pattern_rgb, raw_images};
use crn_harness::reference as r;
use crn_tests::{assert_close, Setup};
use serde_json::Value;

const TOL: f64 = 1e-5;
const FIXTURE: &str = include_str!("fixtures/image/pillow_bicubic.json");

fn u(v: &Value, k: &str) -> usize {
    v[k].as_u64().unwrap_or_else(|| panic!("fixture field {k}")) as usize
}

/// Resizes like Pillow, producing rows `row0 .. row0 + rows`.
fn resize(src: &[u8], g: &Resize) -> Vec<u8> {
    let mut ch = vec![0i32; g.coeff_h_len()];
    let mut cv = vec![0i32; g.coeff_v_len()];
    let mut tmp = vec![0u8; g.tmp_len()];
    let mut out = vec![0u8; g.rows * g.dst_w * 3];
    let bufs = ResizeBuffers { coeff_h: &mut ch, coeff_v: &mut cv, tmp: &mut tmp };
    resize_rgb8(g, src, bufs, &mut out).expect("resize");
    out
}

fn f32_bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn resize_and_normalisation_equal_pillow_and_mmcv_bytes() {
    let fx: Value = serde_json::from_str(FIXTURE).expect("fixture json");
    assert_eq!(fx["pillow"], "10.1.0");
    let cases = fx["cases"].as_array().expect("cases");
    assert!(cases.len() >= 5);
    for c in cases {
        let (sw, sh, dw, dh) = (u(c, "src_w"), u(c, "src_h"), u(c, "dst_w"), u(c, "dst_h"));
        let raw = pattern_rgb(sw, sh, c["seed"].as_u64().expect("seed"));
        assert_eq!(
            u64::from(crc32(&raw)),
            c["raw_crc32"].as_u64().unwrap(),
            "{sw}x{sh}: pattern differs from Python"
        );
        let full = resize(&raw, &Resize { src_w: sw, src_h: sh, dst_w: dw, dst_h: dh, row0: 0, rows: dh });
        for (row, want) in c["rows"].as_object().expect("rows") {
            let y: usize = row.parse().expect("row index");
            let want: Vec<u8> = want.as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u8).collect();
            let got = &full[y * dw * 3..(y + 1) * dw * 3];
            let first = got.iter().zip(&want).position(|(a, b)| a != b);
            assert_eq!(first, None, "{sw}x{sh} → {dw}x{dh}, row {y}: first differing byte");
        }
        assert_eq!(
            u64::from(crc32(&full)),
            c["resized_crc32"].as_u64().unwrap(),
            "{sw}x{sh} → {dw}x{dh}: CRC"
        );
        if let Some(crop_h) = c.get("crop_h").and_then(Value::as_u64) {
            let (top, crop_h) = (u(c, "crop_top"), crop_h as usize);
            // Only the kept rows, as the engine does.
            let g = Resize { src_w: sw, src_h: sh, dst_w: dw, dst_h: dh, row0: top, rows: crop_h };
            let kept = resize(&raw, &g);
            assert_eq!(kept, full[top * dw * 3..(top + crop_h) * dw * 3], "cropped resize");
            let mut x = vec![0f32; 3 * crop_h * dw];
            normalize(&kept, crop_h, dw, &mut x).unwrap();
            let bits: Vec<u64> = x[..8].iter().map(|v| u64::from(v.to_bits())).collect();
            let want: Vec<u64> =
                c["image_bits_head"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
            assert_eq!(bits, want, "normalised head {:?} vs {}", &x[..8], c["image_head"]);
            assert_eq!(
                u64::from(crc32(&f32_bytes(&x))),
                c["image_crc32"].as_u64().unwrap(),
                "camera.image CRC"
            );
            println!(
                "{sw}x{sh} → {dw}x{dh} rows {top}..{}: resize and camera.image equal Pillow + mmcv",
                top + crop_h
            );
        } else {
            println!("{sw}x{sh} → {dw}x{dh}: equal to Pillow");
        }
    }
}

#[test]
fn engine_preprocessing_of_tiny_equals_pillow() {
    // Fixture case: 1600×900 seed 5 → 176×99, rows 35..99 = TINY's pre-processing.
    let fx: Value = serde_json::from_str(FIXTURE).unwrap();
    let c = fx["cases"].as_array().unwrap().iter().find(|c| c["dst_w"] == 176).expect("tiny case").clone();
    let cfg = &TINY;
    assert_eq!((u(&c, "crop_top"), u(&c, "crop_h")), (cfg.image.crop_top, cfg.image_h));
    let one = pattern_rgb(1600, 900, 5);
    let raw: Vec<u8> = (0..cfg.cameras).flat_map(|_| one.iter().copied()).collect();
    let s = Setup::new(cfg, 3);
    let range = StageRange::new(Stage::Image, Stage::Image).unwrap();
    let (out, _) = s.run_with_images(&FrameInputs::default(), Some(ImageInput::Raw(&raw)), range).unwrap();
    let img = out.get(T::CameraImage);
    let per = image::image_len(cfg);
    for n in 0..cfg.cameras {
        let crc = crc32(&f32_bytes(&img[n * per..(n + 1) * per]));
        assert_eq!(u64::from(crc), c["image_crc32"].as_u64().unwrap(), "camera {n}");
    }
}

/// Runs the image stage from `camera.image` and compares `camera.neck` with the reference.
fn check_neck(s: &Setup, images: &[f32]) -> f64 {
    let range = StageRange::new(Stage::Image, Stage::Image).unwrap();
    let (out, _) =
        s.run_with_images(&FrameInputs::default(), Some(ImageInput::Normalised(images)), range).unwrap();
    assert!(
        !out.tensors.contains_key("camera.image"),
        "camera.image is only observed when pre-processing ran"
    );
    let neck = out.get(T::CameraNeck);
    let reference = r::image_neck(&s.cfg, &s.state_dict, images).expect("reference");
    let c = assert_close(&format!("{} camera.neck", s.cfg.name), neck, &reference, TOL);
    let max = reference.iter().fold(0f64, |m, v| m.max(v.abs()));
    println!("  |neck| max {max:.3}, MACs per frame {}", image::macs(&s.cfg));
    assert!(max > 0.1 && max < 1e4, "neck activations out of a sane range: {max}");
    c.rel_l2
}

#[test]
fn tiny_r18_neck_matches_reference() {
    let s = Setup::new(&TINY, 21);
    check_neck(&s, &normalised_images(&TINY, 21));
}

/// TINY with a ResNet-50 (Bottleneck) backbone of base width 8: C2..C5 = 32, 64, 128, 256
/// (narrower than `config::TINY_R50`, which keeps TINY's width).
const TINY_R50_W8: ModelConfig = ModelConfig {
    name: "tiny-r50-w8",
    image: ImageConfig { backbone: Backbone::ResNet50, base_width: 8, neck_branch_channels: 8, ..TINY.image },
    ..TINY
};

#[test]
fn tiny_r50_neck_matches_reference() {
    assert!(TINY_R50_W8.check().is_ok());
    let s = Setup::new(&TINY_R50_W8, 22);
    check_neck(&s, &normalised_images(&TINY_R50_W8, 22));
}

#[test]
fn full_size_r18_camera_neck_matches_reference() {
    let cfg = &CRN_R18_ONE_CAMERA;
    let s = Setup::new(cfg, 23);
    check_neck(&s, &normalised_images(cfg, 23));
}

#[test]
fn from_camera_with_the_engines_neck_gives_identical_bytes() {
    let cfg = &TINY;
    let s = Setup::new(cfg, 24);
    let raw = raw_images(cfg, 24);
    let range = StageRange::new(Stage::Image, Stage::Pool).unwrap();
    let (a, _) = s.run_with_images(&s.inputs(), Some(ImageInput::Raw(&raw)), range).unwrap();
    let neck = a.get(T::CameraNeck).to_vec();
    let inputs = FrameInputs { camera_neck: Some(&neck), ..s.inputs() };
    let (b, _) = s.run(&inputs, StageRange::FRONT_HALF).unwrap();
    assert!(!b.tensors.contains_key("camera.neck"));
    let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    for t in [T::CameraContext, T::CameraDepth, T::RadarContext, T::RadarOccupancy, T::RvtFrustum, T::PoolBev]
    {
        assert_eq!(bits(a.get(t)), bits(b.get(t)), "{}", t.name());
    }
    // The raw path also reaches the neck through the same backbone as a given camera.image.
    let img = a.get(T::CameraImage).to_vec();
    let range = StageRange::new(Stage::Image, Stage::Image).unwrap();
    let (c, _) =
        s.run_with_images(&FrameInputs::default(), Some(ImageInput::Normalised(&img)), range).unwrap();
    assert_eq!(bits(c.get(T::CameraNeck)), bits(&neck));
}

#[test]
fn missing_or_mis_sized_images_are_errors() {
    use crn_core::error::{Error, InputName};
    let s = Setup::new(&TINY, 25);
    let range = StageRange::new(Stage::Image, Stage::Camera).unwrap();
    let e = s.run(&FrameInputs::default(), range).err();
    assert_eq!(e, Some(Error::MissingInput(InputName::Tensor(T::CameraImage))));
    let short = vec![0u8; 10];
    let e = s.run_with_images(&FrameInputs::default(), Some(ImageInput::Raw(&short)), range).err();
    assert!(matches!(e, Some(Error::ShapeMismatch { .. })), "{e:?}");
}
