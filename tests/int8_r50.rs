//! The int8 ResNet-50 image backbone and neck (`docs/int8-contract.md` §21) on `tiny-r50`
//! (`tiny` with Bottleneck blocks): the int8 model against the f32 model at `camera.neck`,
//! `camera.context` and `camera.depth` (synthetic sequence seed 0, raw images; the int8 blob is
//! calibrated by default on seed 1); one Bottleneck's conv3 fused with its residual sum
//! against an independent i64 evaluation from the contract; the zero-point chain, bad
//! multipliers, missing entries and corrupted blobs; the int8 plan.

use crn_core::config::{ModelConfig, TINY, TINY_R50};
use crn_core::pipeline::{
    Engine, FrameInputs, ImageInput, Observer, Stage, StageRange, TensorData, TensorName,
};
use crn_core::plan::{buffers_for, plan_for, BufferId, DType};
use crn_core::quant::QParams;
use crn_core::stages::head::{add_name, layer_name};
use crn_core::stages::image::{has_downsample, layer_hw, layer_mid, layer_out};
use crn_core::weights::blob::{self, Precision};
use crn_core::weights::manifest::LayerId;
use crn_harness::checkpoint;
use crn_harness::fidelity::compare_tensor;
use crn_harness::images::normalised_images;
use crn_harness::int8::{convert_with_default_calibration, Int8Options};
use crn_harness::sequence::{run_sequence, SequenceRun};
use crn_harness::synthetic_weights::synthetic_state_dict;
use std::collections::BTreeMap;
use std::sync::OnceLock;

fn f32_blob() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| checkpoint::convert(&TINY_R50, &synthetic_state_dict(&TINY_R50, 0)).expect("convert"))
}

fn int8_blob() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let sd = synthetic_state_dict(&TINY_R50, 0);
        convert_with_default_calibration(&TINY_R50, &sd, None, 0, Int8Options::default())
            .expect("int8 convert")
    })
}

/// The int8 layer outputs of image-stage runs: codes and parameters, all cameras in order.
#[derive(Default)]
struct Codes {
    int8: BTreeMap<String, (Vec<i8>, QParams)>,
    f32: BTreeMap<String, Vec<f32>>,
    neck: Vec<f32>,
}

impl Observer for Codes {
    fn stage_output(&mut self, name: TensorName, _: Option<usize>, data: TensorData<'_>) {
        if name.name() == "camera.neck" {
            self.neck.extend(data.iter());
        }
    }
    fn wants_layers(&self) -> bool {
        true
    }
    fn layer_output(&mut self, name: &str, data: &[f32]) {
        self.f32.entry(name.to_string()).or_default().extend_from_slice(data);
    }
    fn layer_output_i8(&mut self, name: &str, data: &[i8], q: QParams) {
        self.int8.entry(name.to_string()).or_insert_with(|| (Vec::new(), q)).0.extend_from_slice(data);
    }
}

/// The image stage of `blob` alone on the normalised images of `seed`.
fn run_image(blob: &[u8], seed: u64) -> crn_core::Result<Codes> {
    let cfg = &TINY_R50;
    let aligned = checkpoint::AlignedBlob::new(blob);
    // The f32 plan is the largest of the three precisions.
    let mut arena = crn_harness::aligned::AlignedBuf::zeroed(plan_for(cfg, Precision::F32).arena_bytes);
    let mut e = Engine::new(cfg, aligned.as_bytes(), arena.as_bytes_mut())?;
    let images = normalised_images(cfg, seed);
    let mut c = Codes::default();
    let range = StageRange::new(Stage::Image, Stage::Image)?;
    e.run_with_images(&FrameInputs::default(), Some(ImageInput::Normalised(&images)), range, &mut c)?;
    Ok(c)
}

fn block(layer: u8, block: u8, conv: u8) -> LayerId {
    LayerId::ImgBlock { layer, block, conv }
}

/// The int8 ResNet-50 backbone and neck and the int8 DepthNet after it, end to end from the
/// raw images, against the f32 model (3 frames pooled). The bounds are the measured values
/// with margin (measured value next to each bound); the lower rel L2 bound fails if the f32
/// path ran.
#[test]
fn int8_r50_image_stream_against_f32() {
    let cfg = &TINY_R50;
    let b = blob::Blob::parse(checkpoint::AlignedBlob::new(int8_blob()).as_bytes(), cfg).map(|_| ());
    assert!(b.is_ok());
    let seq = SequenceRun { frames: 3, to: Stage::Camera, ..SequenceRun::default() };
    let reference = run_sequence(cfg, f32_blob(), &seq, |_| {}).expect("f32");
    let got = run_sequence(cfg, int8_blob(), &seq, |_| {}).expect("int8");
    // (name, rel L2 bound, cosine bound): measured values in the comments.
    let bounds = [
        // Measured rel L2 2.171e-2, cosine 0.999764 (the f16 neck of the ResNet-50 before it
        // was int8: 1.0e-3 / 0.999999).
        ("camera.neck", 3.0e-2, 0.99960),
        // Measured 1.920e-2 / 0.999816 (f16 neck: 8.4e-3 / 0.999965).
        ("camera.context", 2.7e-2, 0.99970),
        // Measured 4.741e-2 / 0.998876 (f16 neck: 3.12e-2 / 0.999514).
        ("camera.depth", 6.5e-2, 0.9982),
    ];
    for (name, rel, cos) in bounds {
        let (x, y): (Vec<f32>, Vec<f32>) = reference
            .iter()
            .zip(&got)
            .flat_map(|(r, c)| r.tensors[name].iter().copied().zip(c.tensors[name].iter().copied()))
            .unzip();
        let c = compare_tensor(&x, &y, None).expect("compare");
        println!("tiny-r50 int8 {name:<15} rel L2 {:.3e} cosine {:.6}", c.rel_l2, c.cosine);
        assert!(c.rel_l2 < rel && c.cosine > cos && c.rel_l2 > 1e-3, "{name}: {c:?}");
    }
    // camera.neck: each branch's slice is its int8 output on its own grid, `(q − z)·s`.
    let aligned = checkpoint::AlignedBlob::new(int8_blob());
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let slice = cfg.feat_pixels() * cfg.image.neck_branch_channels;
    for f in &got {
        for (i, chunk) in f.tensors["camera.neck"].chunks_exact(slice).enumerate() {
            let id = LayerId::ImgNeck { branch: (i % 4) as u8 };
            let p = b.qparams(&format!("{}.output", layer_name(cfg, id))).expect("neck branch output");
            for &v in chunk {
                let q = p.quantize(v);
                assert_eq!(((q as i32 - p.zero_point) as f32 * p.scale).to_bits(), v.to_bits(), "branch {i}");
            }
        }
    }
}

/// Layer by layer (printed): each int8 Bottleneck output against the f32 model's on the same
/// images, the error accumulated up to it; the last block of each layer and the neck within
/// the measured values with margin.
#[test]
fn int8_r50_layer_by_layer_against_f32() {
    let cfg = &TINY_R50;
    let reference = run_image(f32_blob(), 0).expect("f32 image stage");
    let got = run_image(int8_blob(), 0).expect("int8 image stage");
    let rel = |name: &str| {
        let (q, p) = &got.int8[name];
        let x: Vec<f32> = q.iter().map(|&v| p.dequantize(v) as f32).collect();
        compare_tensor(&reference.f32[name], &x, None).expect("compare").rel_l2
    };
    let mut last = Vec::new();
    for (l, &n) in cfg.image.backbone.blocks().iter().enumerate() {
        for b in 0..n as u8 {
            let row: Vec<String> =
                (0..2u8).map(|c| format!("{:.3e}", rel(&layer_name(cfg, block(l as u8, b, c))))).collect();
            let sum = rel(&add_name(cfg, block(l as u8, b, 2)));
            println!("layer{}.{b}: conv1 {} conv2 {} sum {sum:.3e}", l + 1, row[0], row[1]);
            if b as usize + 1 == n {
                last.push(sum);
            }
        }
    }
    let neck = compare_tensor(&reference.neck, &got.neck, None).expect("compare").rel_l2;
    println!("camera.neck {neck:.3e}");
    // Relative L2 measured at the layer outputs 4.036e-2, 5.051e-2, 5.058e-2, 4.190e-2 and at
    // camera.neck 4.859e-2 (on these synthetic normalised images, which the calibration scenes'
    // raw images do not resemble: twice the neck's error on the sequence's images, 2.17e-2).
    for (l, (&e, bound)) in last.iter().zip([5.3e-2, 6.6e-2, 6.6e-2, 5.5e-2]).enumerate() {
        assert!(e < bound && e > 1e-3, "layer{} output: {e:.3e}", l + 1);
    }
    assert!(neck < 6.3e-2 && neck > 1e-3, "{neck:.3e}");
}

/// conv3 of a Bottleneck fused with its residual sum (§16, §21), evaluated here from the blob's
/// entries in plain i64 arithmetic: `acc = bias + Σ w·(t2 − z_in)` over conv2's int8 output
/// `t2`, `r = (acc·A[c] + (x − z_x)·B + 2^(t−1)) >> t`, `y = clamp(max(r + z_y, z_y), −128,
/// 127)`, with the identity `x` the downsample's int8 output (block 0) or the block input (the
/// previous block's sum). Checked on a downsampled block, a strided downsampled block and two
/// identity blocks; every element must equal the engine's.
#[test]
fn int8_bottleneck_conv3_fused_with_residual_equals_integer_evaluation() {
    let cfg = &TINY_R50;
    let good = int8_blob();
    let aligned = checkpoint::AlignedBlob::new(good);
    let b = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let codes = run_image(good, 3).expect("int8 image stage");
    let mut checked = 0usize;
    let mut clamped = 0usize;
    for (l, bl) in [(0u8, 0u8), (0, 2), (2, 0), (2, 5)] {
        let conv3 = block(l, bl, 2);
        let name = layer_name(cfg, conv3).to_string();
        let (mid, out) = (layer_mid(cfg, l as usize), layer_out(cfg, l as usize));
        let (h, w) = layer_hw(cfg, l as usize);
        let plane = h * w;
        let (t2, t2_q) = &codes.int8[layer_name(cfg, block(l, bl, 1)).as_str()];
        let identity_name = if bl == 0 {
            assert!(has_downsample(cfg, l as usize));
            layer_name(cfg, LayerId::ImgDownsample { layer: l }).to_string()
        } else {
            add_name(cfg, block(l, bl - 1, 2)).to_string()
        };
        let (x, x_q) = &codes.int8[identity_name.as_str()];
        let (y, y_q) = &codes.int8[add_name(cfg, conv3).as_str()];
        let weight = b.i8(&format!("{name}.weight"), &[out, mid, 1, 1]).expect("weight");
        let bias = b.i32(&format!("{name}.bias"), &[out]).expect("bias");
        let z_in = i64::from(b.qparams(&format!("{name}.input")).expect("input").zero_point);
        assert_eq!(z_in, i64::from(t2_q.zero_point), "conv3's input is conv2's output");
        let add = b.i32(&format!("{name}.add"), &[4 + out]).expect("add");
        let (zx, bm, t, zy) = (i64::from(add[0]), i64::from(add[1]), add[2] as u32, i64::from(add[3]));
        assert_eq!(zx, i64::from(x_q.zero_point));
        assert_eq!(zy, i64::from(y_q.zero_point));
        assert!(t > 0 && bm > 0);
        assert_eq!(t2.len(), cfg.cameras * mid * plane);
        assert_eq!(y.len(), cfg.cameras * out * plane);
        for cam in 0..cfg.cameras {
            let t2 = &t2[cam * mid * plane..(cam + 1) * mid * plane];
            let x = &x[cam * out * plane..(cam + 1) * out * plane];
            let y = &y[cam * out * plane..(cam + 1) * out * plane];
            for c in 0..out {
                let a = i64::from(add[4 + c]);
                for p in 0..plane {
                    let mut acc = i64::from(bias[c]);
                    for ic in 0..mid {
                        acc += i64::from(weight[c * mid + ic]) * (i64::from(t2[ic * plane + p]) - z_in);
                    }
                    let r = (acc * a + (i64::from(x[c * plane + p]) - zx) * bm + (1i64 << (t - 1))) >> t;
                    let want = (r + zy).max(zy).clamp(-128, 127);
                    assert_eq!(i64::from(y[c * plane + p]), want, "{name} cam {cam} c {c} p {p}");
                    clamped += usize::from(want == zy.max(-128));
                    checked += 1;
                }
            }
        }
    }
    println!("{checked} fused sums checked, {clamped} at the ReLU floor");
    assert!(checked > 10_000 && clamped > 0 && clamped < checked / 2, "{checked} / {clamped}");
}

/// A bad blob is a typed error, never a panic: zero points that do not chain, a bad residual
/// shift or multiplier, a bad requantization pair, a missing residual entry.
#[test]
fn int8_r50_blob_consistency_is_checked() {
    let cfg = &TINY_R50;
    let good = int8_blob();
    run_image(good, 1).expect("the converter's blob runs");
    let aligned = checkpoint::AlignedBlob::new(good);
    let parsed = blob::Blob::parse(aligned.as_bytes(), cfg).expect("parse");
    let chain = Some(crn_core::Error::QuantChain);
    // Each conv's input zero point must be its producer's output zero point.
    for id in
        [block(0, 0, 0), block(1, 0, 1), block(2, 3, 2), block(3, 1, 0), LayerId::ImgDownsample { layer: 2 }]
    {
        let input = format!("{}.input", layer_name(cfg, id));
        let zp = parsed.qparams(&input).expect("input").zero_point;
        let bad = crn_tests::patched_zero_point(good, &input, if zp == 0 { 1 } else { 0 });
        assert_eq!(run_image(&bad, 1).err(), chain, "{input}");
    }
    // The identity zero point of a fused sum (field 0 of `<conv3>.add`): downsampled and
    // identity blocks.
    for id in [block(1, 0, 2), block(1, 2, 2)] {
        let at = crn_tests::blob_entry(good, &add_name(cfg, id)).at;
        let zx = i32::from_le_bytes(good[at..at + 4].try_into().unwrap());
        assert_eq!(run_image(&crn_tests::patched_i32(good, at, zx + 1), 1).err(), chain, "{id:?}");
    }
    let requant = Some(crn_core::Error::Quant(crn_core::quant::QuantError::RequantInvalid));
    let add = crn_tests::blob_entry(good, &add_name(cfg, block(2, 1, 2))).at;
    // Shift 63 (> 62), a negative B, a negative A[0].
    assert_eq!(run_image(&crn_tests::patched_i32(good, add + 8, 63), 1).err(), requant);
    assert_eq!(run_image(&crn_tests::patched_i32(good, add + 4, -1), 1).err(), requant);
    assert_eq!(run_image(&crn_tests::patched_i32(good, add + 16, -1), 1).err(), requant);
    // The fused sum's output zero point must be its `.add.output`'s.
    let bad = crn_tests::patched_i32(good, add + 12, 77);
    assert_eq!(run_image(&bad, 1).err(), chain);
    // conv2's (M, shift): a negative multiplier.
    let rq = crn_tests::blob_entry(good, &format!("{}.requant", layer_name(cfg, block(3, 0, 1)))).at;
    assert_eq!(run_image(&crn_tests::patched_i32(good, rq, -5), 1).err(), requant);
    // Missing entries.
    for suffix in [".add", ".add.output", ".requant"] {
        let conv = if suffix == ".requant" { block(0, 1, 1) } else { block(0, 1, 2) };
        let bad = crn_tests::renamed_entry(good, &format!("{}{suffix}", layer_name(cfg, conv)));
        assert_eq!(run_image(&bad, 1).err(), Some(crn_core::Error::WeightMissing), "{suffix}");
    }
}

/// Corrupting any byte of the image stream's int8 tensors other than weights (requant pairs,
/// zero points, residual multipliers and shifts, biases; CRC resealed) never panics.
#[test]
fn corrupted_int8_r50_image_tensors_never_panic() {
    let good = int8_blob();
    let regions: Vec<_> = crn_tests::blob_regions(good)
        .into_iter()
        .filter(|r| r.name.starts_with("model.backbone_img.img_") && !r.name.ends_with(".weight"))
        .collect();
    assert!(regions.len() > 100, "{}", regions.len());
    assert!(regions.iter().any(|r| r.name.ends_with(".add")));
    let (_, err) = crn_tests::corrupt_and_run(good, &regions, 120, 0x9e37_79b9_7f4a_7c15, |bad| {
        run_image(bad, 1).is_ok()
    });
    assert!(err > 4, "corruption should often be caught ({err})");
}

/// The int8 plan of a ResNet-50 configuration holds the image activations in i8 and conv3's
/// accumulators in i32 (as ResNet-18's); its f32 and f16 plans, and ResNet-18's int8 plan, are
/// unchanged (arena sizes as before the int8 Bottleneck, pinned).
#[test]
fn int8_r50_plan_puts_the_image_activations_in_i8() {
    for cfg in [&TINY_R50, &crn_core::config::CRN_R50, &TINY] {
        let specs = buffers_for(cfg, Precision::Int8);
        for id in [BufferId::ImgStem, BufferId::ImgA, BufferId::ImgB, BufferId::ImgD] {
            assert_eq!(specs[id as usize].dtype, DType::I8, "{} {id:?}", cfg.name);
        }
        assert_eq!(specs[BufferId::ImgC as usize].dtype, DType::I32, "{}", cfg.name);
        assert!(specs[BufferId::ImgInputQ as usize].shape[0] == 3, "{}", cfg.name);
        for p in [Precision::F32, Precision::F16] {
            let f = buffers_for(cfg, p);
            for id in [BufferId::ImgStem, BufferId::ImgA, BufferId::ImgB, BufferId::ImgC, BufferId::ImgD] {
                assert_eq!(f[id as usize].dtype, DType::F32, "{} {p:?} {id:?}", cfg.name);
            }
            assert_eq!(f[BufferId::ImgInputQ as usize].shape[0], 0);
        }
    }
    let bytes = |cfg: &ModelConfig, p| plan_for(cfg, p).arena_bytes;
    let got = [
        bytes(&TINY, Precision::Int8),
        bytes(&TINY, Precision::F32),
        bytes(&TINY_R50, Precision::F32),
        bytes(&crn_core::config::CRN_R50, Precision::F32),
        bytes(&TINY_R50, Precision::Int8),
        bytes(&crn_core::config::CRN_R50, Precision::Int8),
    ];
    println!("arena bytes {got:?}");
    // tiny int8, tiny f32, tiny-r50 f32, crn-r50 f32 (as before the int8 Bottleneck), tiny-r50
    // int8, crn-r50 int8 (before, with the image buffers f32: 0.73 MiB and 77.41 MiB).
    assert_eq!(got, [528_064, 1_739_584, 1_739_584, 164_821_888, 560_320, 55_215_488]);
}
