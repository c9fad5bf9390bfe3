//! The int8 converter (host): folded f32 weights plus a calibration file → an int8 blob
//! (`docs/int8-contract.md` §14).
//!
//! - Layers [`int8_layer`] names (the reduce_conv and the head) are quantized: weights symmetric per output channel
//!   (`s_w[oc] = max |w[oc]| / 127`, a zero channel gets `s_w = 1`), biases to i32 at
//!   `s_x · s_w[oc]`, one (M, shift) pair per output channel for `s_x · s_w[oc] / s_y`, and the
//!   input and output activation parameters of every layer from the calibrated range of the
//!   tensor ([`qparams_from_range`]). Every other layer is stored in f16.
//! - A layer's input parameters are its producer's output parameters ([`input_key`]), so the
//!   engine's zero-point chain check holds. The four neck branches, concatenated into the shared
//!   conv's input, keep their own scales with one zero point: the shared conv's input scale is
//!   the largest, and the other branches' scale ratios are folded into its weights.
//! - Each BasicBlock's conv2 (a Bottleneck's conv3, §21) is fused with its residual sum (§16): its accumulators and the
//!   identity go to the block output in one rounding, [`residual_multipliers`] stored as
//!   `<conv2>.add` with the output parameters `<conv2>.add.output`.

use crate::calibration::{qparams_from_range, CalibrationFile};
use crate::checkpoint::{fold, BlobWriter};
use crate::TensorMap;
use crn_core::quant::residual::residual_multipliers;
use crn_core::quant::tables::ExpTable;
use crn_core::quant::{QParams, Requant, WeightScales};
use crn_core::stages::head::{add_name, layer_name};
use crn_core::stages::pool::BEV_HALF_NAMES;
use crn_core::weights::blob::{DType, Precision, Quant, Rounding};
use crn_core::weights::manifest::{layer_ids, layer_spec, LayerId, LayerKind, LayerSpec};
use crn_core::weights::model::{
    acc_output_layer, int8_image, int8_layer, real_output_layer, POOL_INPUT, POOL_OUTPUT, POOL_REQUANT,
};
use crn_core::ModelConfig;
use std::collections::BTreeMap;

/// Calibration key of the neck's concatenated output (the union of the four branches).
const NECK_UNION: &str = "(neck union)";
/// Calibration key of the image neck's concatenated output (`camera.neck` as the union of the
/// four branch ranges; DepthNet's reduce_conv input, both backbones).
const IMAGE_NECK_UNION: &str = "(image neck union)";

/// Options of [`convert_int8`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Int8Options {
    /// Requantization rounding rule written to the header.
    pub rounding: Rounding,
    /// Quantize to the calibrated percentile range instead of min/max (when recorded).
    pub use_percentile: bool,
}

impl Default for Int8Options {
    fn default() -> Self {
        Int8Options { rounding: Rounding::SingleTiesUp, use_percentile: false }
    }
}

/// The calibration key of an int8 layer's input tensor: the output of the layer (or residual
/// sum) that produces it, `temporal.bev` for the stem and neck branch 0, the stack
/// (`temporal.stack`) for the reduce_conv.
pub fn input_key(cfg: &ModelConfig, id: LayerId) -> String {
    if let Some(k) = crate::int8_mfa::input_key(cfg, id) {
        return k;
    }
    if let Some(k) = crate::int8_radar::input_key(cfg, id) {
        return k;
    }
    if let Some(k) = crate::int8_rvt::input_key(cfg, id) {
        return k;
    }
    let block_out =
        |layer: u8, block: u8| add_name(cfg, LayerId::HeadBlock { layer, block, conv: 1 }).to_string();
    match id {
        LayerId::HeadStem | LayerId::HeadNeck { branch: 0 } => "temporal.bev".to_string(),
        LayerId::HeadBlock { layer: 1, block: 0, conv: 0 } => layer_name(cfg, LayerId::HeadStem).to_string(),
        LayerId::HeadBlock { layer, block: 0, conv: 0 } | LayerId::HeadDownsample { layer } => {
            block_out(layer.saturating_sub(1), 1)
        }
        LayerId::HeadBlock { layer, block, conv: 0 } => block_out(layer, block.saturating_sub(1)),
        LayerId::HeadBlock { layer, block, .. } => {
            layer_name(cfg, LayerId::HeadBlock { layer, block, conv: 0 }).to_string()
        }
        LayerId::HeadNeck { branch } => block_out(branch, 1),
        LayerId::HeadShared => NECK_UNION.to_string(),
        LayerId::HeadTaskConv { .. } => layer_name(cfg, LayerId::HeadShared).to_string(),
        LayerId::HeadTaskOut { task, out } => {
            layer_name(cfg, LayerId::HeadTaskConv { task, out }).to_string()
        }
        LayerId::TemporalReduce => crn_core::stages::temporal::STACK_NAME.to_string(),
        LayerId::ImgStem => "camera.image".to_string(),
        // The max pool keeps the stem's parameters.
        LayerId::ImgBlock { layer: 0, block: 0, conv: 0 } | LayerId::ImgDownsample { layer: 0 } => {
            layer_name(cfg, LayerId::ImgStem).to_string()
        }
        LayerId::ImgBlock { layer, block: 0, conv: 0 } | LayerId::ImgDownsample { layer } => {
            image_layer_out(cfg, layer - 1)
        }
        LayerId::ImgBlock { layer, block, conv: 0 } => image_block_out(cfg, layer, block - 1),
        LayerId::ImgBlock { layer, block, conv } => {
            layer_name(cfg, LayerId::ImgBlock { layer, block, conv: conv - 1 }).to_string()
        }
        LayerId::ImgNeck { branch } => image_layer_out(cfg, branch),
        // DepthNet (§17): the reduce_conv reads the int8 image neck's branches on their own
        // grids (the union's scale, the others folded into its weights), or quantizes an f16
        // camera.neck at the stage boundary.
        LayerId::DepthReduce if int8_image(cfg) => IMAGE_NECK_UNION.to_string(),
        LayerId::DepthReduce => "camera.neck".to_string(),
        LayerId::DepthContextConv | LayerId::DepthBlock { block: 0, conv: 0 } => {
            layer_name(cfg, LayerId::DepthReduce).to_string()
        }
        LayerId::DepthContextOut => layer_name(cfg, LayerId::DepthContextConv).to_string(),
        LayerId::DepthBlock { block, conv: 0 } => depth_block_out(cfg, block - 1),
        LayerId::DepthBlock { block, .. } => {
            layer_name(cfg, LayerId::DepthBlock { block, conv: 0 }).to_string()
        }
        LayerId::DepthOut => depth_block_out(cfg, 2),
        other => layer_spec(cfg, other).name.to_string(),
    }
}

/// The calibration key of the identity of the residual sum fused with `id` (a block's last
/// conv): the downsample's output in a downsampled block, else the block's input.
pub fn identity_key(cfg: &ModelConfig, id: LayerId) -> String {
    match id {
        LayerId::HeadBlock { layer, block: 0, .. } if layer > 1 => {
            layer_name(cfg, LayerId::HeadDownsample { layer }).to_string()
        }
        LayerId::HeadBlock { layer, block, .. } => {
            input_key(cfg, LayerId::HeadBlock { layer, block, conv: 0 })
        }
        LayerId::ImgBlock { layer, block: 0, .. }
            if crn_core::stages::image::has_downsample(cfg, layer as usize) =>
        {
            layer_name(cfg, LayerId::ImgDownsample { layer }).to_string()
        }
        LayerId::ImgBlock { layer, block, .. } => input_key(cfg, LayerId::ImgBlock { layer, block, conv: 0 }),
        LayerId::DepthBlock { block, .. } => input_key(cfg, LayerId::DepthBlock { block, conv: 0 }),
        other => input_key(cfg, other),
    }
}

/// The output of DepthNet BasicBlock `block` (its residual sum), a calibration key.
fn depth_block_out(cfg: &ModelConfig, block: u8) -> String {
    add_name(cfg, LayerId::DepthBlock { block, conv: 1 }).to_string()
}

/// The output of image block `(layer, block)` (its residual sum), a calibration key.
fn image_block_out(cfg: &ModelConfig, layer: u8, block: u8) -> String {
    let last = cfg.image.backbone.convs_per_block() as u8 - 1;
    add_name(cfg, LayerId::ImgBlock { layer, block, conv: last }).to_string()
}

/// The output of image layer `layer` (its last block's sum).
fn image_layer_out(cfg: &ModelConfig, layer: u8) -> String {
    let blocks = cfg.image.backbone.blocks();
    let n = blocks.get(layer as usize).copied().unwrap_or(1).max(1);
    image_block_out(cfg, layer, n as u8 - 1)
}

/// The calibration key of an int8 layer's output (the reduce_conv's: `temporal.bev`).
pub fn output_key(cfg: &ModelConfig, id: LayerId) -> String {
    if crn_core::weights::model::int8_mfa_layer(cfg, id) {
        return crate::int8_mfa::output_key(cfg, id);
    }
    match id {
        LayerId::TemporalReduce => "temporal.bev".to_string(),
        _ => layer_name(cfg, id).to_string(),
    }
}

/// The shared conv's weights with the input channels of neck branch b scaled by `s_b / s_in`,
/// where `s_b` is the branch's output scale and `s_in` the shared conv's input scale (the
/// largest `s_b`): then `Σ w·s_b·(q − z) = s_in · Σ (w·s_b/s_in)·(q − z)` holds with one input
/// scale, so every branch keeps its own resolution. Needs one zero point for all branches (the
/// engine checks it; ReLU outputs calibrated from 0 all have −128).
/// `branches` are the four branch layers, each `nc` of the `4·nc` input channels (OIHW, 3×3).
fn fold_branch_scales(
    cfg: &ModelConfig,
    weight: &crate::Tensor,
    input: QParams,
    branches: [LayerId; 4],
    nc: usize,
    get: &dyn Fn(&str) -> Result<QParams, String>,
) -> Result<crate::Tensor, String> {
    let in_ch = 4 * nc;
    let per_ic = 9;
    let mut out = weight.clone();
    for (b, &branch) in branches.iter().enumerate() {
        let q = get(&output_key(cfg, branch))?;
        if q.zero_point != input.zero_point {
            return Err(format!("neck branch {b}: zero point {} ≠ {}", q.zero_point, input.zero_point));
        }
        let ratio = f64::from(q.scale) / f64::from(input.scale);
        for (i, v) in out.data.iter_mut().enumerate() {
            if (i / per_ic) % in_ch / nc == b {
                *v = (f64::from(*v) * ratio) as f32;
            }
        }
    }
    Ok(out)
}

/// Activation parameters per calibration key, from `calib` (plus the neck union).
pub fn activation_params(
    cfg: &ModelConfig,
    calib: &CalibrationFile,
    use_percentile: bool,
) -> Result<BTreeMap<String, QParams>, String> {
    let mut ranges: BTreeMap<String, (f32, f32)> = BTreeMap::new();
    for t in &calib.tensors {
        if let Some(r) = t.range(use_percentile) {
            ranges.insert(t.name.clone(), r);
        }
    }
    // The shared conv's input: the widest branch range (every branch is a ReLU output from 0,
    // so this is the branch with the largest scale; fold_branch_scales rescales the others).
    let mut union: Option<(f32, f32)> = None;
    for b in 0..4u8 {
        let name = layer_name(cfg, LayerId::HeadNeck { branch: b }).to_string();
        let (lo, hi) = *ranges.get(&name).ok_or_else(|| missing(&name))?;
        union = Some(union.map_or((lo, hi), |(a, z)| (a.min(lo), z.max(hi))));
    }
    if let Some(u) = union {
        ranges.insert(NECK_UNION.to_string(), u);
    }
    // DepthNet's reduce_conv input when the image neck is int8. Without the image ranges (a
    // calibration without --images) there is no union; the image stem's missing range is then
    // the first error the converter reports.
    let image_branches: Option<Vec<(f32, f32)>> = (0..4u8)
        .map(|b| ranges.get(layer_name(cfg, LayerId::ImgNeck { branch: b }).as_str()).copied())
        .collect();
    if let (true, Some(b)) = (int8_image(cfg), image_branches) {
        let u = b.iter().fold(b[0], |(a, z), &(lo, hi)| (a.min(lo), z.max(hi)));
        ranges.insert(IMAGE_NECK_UNION.to_string(), u);
    }
    crate::int8_mfa::add_union(cfg, &mut ranges);
    crate::int8_radar::add_union(cfg, &mut ranges);
    crate::int8_rvt::add_union(&mut ranges);
    ranges
        .into_iter()
        .map(|(name, (lo, hi))| {
            let q = qparams_from_range(lo, hi).map_err(|e| format!("calibration of {name}: {e}"))?;
            Ok((name, q))
        })
        .collect()
}

fn missing(name: &str) -> String {
    let hint = if name == "camera.image" || name.starts_with("model.backbone_img") {
        " with --images (the int8 image backbone needs its ranges)"
    } else {
        ""
    };
    format!("calibration has no range for {name} (run `crn calibrate` with this configuration{hint})")
}

/// Checks, folds and writes the int8 blob of state dict `sd` with the activation ranges of
/// `calib` (which must be for `cfg` and contain every head layer output).
pub fn convert_int8(
    cfg: &ModelConfig,
    sd: &TensorMap,
    calib: &CalibrationFile,
    opts: Int8Options,
) -> Result<Vec<u8>, String> {
    if calib.config != cfg.name {
        return Err(format!("calibration is for configuration {}, not {}", calib.config, cfg.name));
    }
    let folded = fold(cfg, sd).map_err(|r| format!("checkpoint: {r}"))?;
    write_int8(cfg, &folded, calib, opts)
}

/// [`convert_int8`] on already folded tensors.
pub fn write_int8(
    cfg: &ModelConfig,
    folded: &TensorMap,
    calib: &CalibrationFile,
    opts: Int8Options,
) -> Result<Vec<u8>, String> {
    let act = activation_params(cfg, calib, opts.use_percentile)?;
    let get = |key: &str| act.get(key).copied().ok_or_else(|| missing(key));
    let mut w = BlobWriter::new(cfg, Precision::Int8, opts.rounding);
    let e = |e: crate::checkpoint::BlobWriteError| e.to_string();
    for id in layer_ids(cfg) {
        let spec = layer_spec(cfg, id);
        let wname = format!("{}.weight", spec.name);
        let bname = format!("{}.bias", spec.name);
        let weight = folded.get(&wname).ok_or_else(|| format!("folded weights lack {wname}"))?;
        let bias = folded.get(&bname).ok_or_else(|| format!("folded weights lack {bname}"))?;
        if !int8_layer(cfg, id) {
            w.push_f16(&wname, weight).map_err(e)?;
            w.push_f16(&bname, bias).map_err(e)?;
            continue;
        }
        if crn_core::weights::model::int8_mfa_layer(cfg, id) {
            crate::int8_mfa::write_layer(cfg, folded, id, &get, &mut w)?;
            continue;
        }
        let input = get(&input_key(cfg, id))?;
        // Accumulator-output layers (§15: real outputs; §16: fused with the residual sum) have
        // no output parameters of their own.
        let real = real_output_layer(id);
        let output = if acc_output_layer(cfg, id) { input } else { get(&output_key(cfg, id))? };
        let (axis, oc_of) = channel_layout(&spec)?;
        // The shared conv reads the four neck branches, each quantized with its own scale and
        // the common zero point: the branch's scale ratio is folded into its weights.
        // DepthNet's reduce_conv reads the image neck's four branches the same way when the
        // image stream is int8 (§17).
        let folded_weight;
        let weight = if id == LayerId::HeadShared {
            let branches = [0, 1, 2, 3].map(|branch| LayerId::HeadNeck { branch });
            folded_weight = fold_branch_scales(cfg, weight, input, branches, cfg.head.neck_channels, &get)?;
            &folded_weight
        } else if id == LayerId::DepthReduce && int8_image(cfg) {
            let branches = [0, 1, 2, 3].map(|branch| LayerId::ImgNeck { branch });
            let nb = cfg.image.neck_branch_channels;
            folded_weight = fold_branch_scales(cfg, weight, input, branches, nb, &get)?;
            &folded_weight
        } else if matches!(id, LayerId::RadarContextConv | LayerId::RadarOccupancyConv) {
            // §19: the radar FPN's three branches, each on its own grid.
            folded_weight = crate::int8_radar::fold_fpn_scales(cfg, weight, input, &get)?;
            &folded_weight
        } else {
            weight
        };
        let scales = channel_scales(&spec, weight)?;
        let ws = WeightScales { scales: &scales };
        let wq: Vec<u8> =
            weight.data.iter().enumerate().map(|(i, &v)| ws.quantize(oc_of(i), v) as u8).collect();
        let bq: Vec<u8> =
            bias.data.iter().enumerate().flat_map(|(oc, &b)| ws.bias(oc, b, input).to_le_bytes()).collect();
        // The per-channel parameters follow the weight, so their table index is the weight's + 1.
        let params = w.entries.len() + 1;
        w.push(&wname, DType::I8, &weight.shape, Quant::PerChannel { axis, params }, wq).map_err(e)?;
        let fused = acc_output_layer(cfg, id) && !real;
        if fused {
            // §16: the last conv's accumulators and the identity → the block output, one rounding.
            let identity = get(&identity_key(cfg, id))?;
            let sum = get(&add_name(cfg, id))?;
            let acc: Vec<f64> = scales.iter().map(|&sw| f64::from(input.scale) * f64::from(sw)).collect();
            let (a, b, t) = residual_multipliers(&acc, identity, sum)
                .map_err(|err| format!("{}: residual sum {err:?}", spec.name))?;
            let mut vals = vec![identity.zero_point, b, t as i32, sum.zero_point];
            vals.extend_from_slice(&a);
            let data = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
            w.push(&format!("{}.add", spec.name), DType::I32, &[vals.len()], Quant::None, data).map_err(e)?;
            let quant = Quant::PerTensor { scale: sum.scale, zero_point: sum.zero_point };
            w.push(
                &format!("{}.add.output", spec.name),
                DType::I8,
                &[],
                quant,
                vec![sum.zero_point as i8 as u8],
            )
            .map_err(e)?;
        } else if real {
            // One accumulator unit per channel, s_x · s_w[oc] in f64 rounded once to f32.
            let unit: Vec<u8> = scales
                .iter()
                .flat_map(|&sw| ((f64::from(input.scale) * f64::from(sw)) as f32).to_le_bytes())
                .collect();
            w.push(&format!("{}.scale", spec.name), DType::F32, &[spec.out_ch], Quant::None, unit)
                .map_err(e)?;
        } else {
            let mut rq = Vec::with_capacity(8 * spec.out_ch);
            for oc in 0..spec.out_ch {
                let r =
                    ws.requant(oc, input, output).map_err(|err| format!("{}: requant {err:?}", spec.name))?;
                rq.extend_from_slice(&r.multiplier().to_le_bytes());
                rq.extend_from_slice(&r.shift().to_le_bytes());
            }
            w.push(&format!("{}.requant", spec.name), DType::I32, &[spec.out_ch, 2], Quant::None, rq)
                .map_err(e)?;
        }
        w.push(&bname, DType::I32, &[spec.out_ch], Quant::None, bq).map_err(e)?;
        if id == LayerId::DepthOut {
            // §17: the depth softmax's exponential table for the logits' scale (§6).
            let table =
                ExpTable::build(output.scale).map_err(|err| format!("{}: exp table {err:?}", spec.name))?;
            let data = table.entries.iter().flat_map(|&v| v.to_le_bytes()).collect();
            w.push(&format!("{}.exp", spec.name), DType::I32, &[256], Quant::None, data).map_err(e)?;
        }
        if id == LayerId::RadarOccupancyOut {
            crate::int8_radar::push_sigmoid(&mut w, &spec.name, output)?;
        }
        let act = if real || fused {
            vec![(".input", input)]
        } else {
            vec![(".input", input), (".output", output)]
        };
        for (suffix, q) in act {
            let quant = Quant::PerTensor { scale: q.scale, zero_point: q.zero_point };
            w.push(&format!("{}{suffix}", spec.name), DType::I8, &[], quant, vec![q.zero_point as i8 as u8])
                .map_err(e)?;
        }
    }
    push_pool(&mut w, &get)?;
    if int8_layer(cfg, LayerId::ViewAggReduce) {
        crate::int8_rvt::push_rvt(&mut w, &get)?;
    }
    w.to_bytes().map_err(e)
}

/// The int8 pooling's entries (`docs/int8-contract.md` §9): per half the column parameters
/// (from the ranges of `rvt.frustum` and `radar.context`), the `pool.bev` half's parameters
/// and the (M, shift) pair of `s_in / s_out`.
fn push_pool(w: &mut BlobWriter, get: &dyn Fn(&str) -> Result<QParams, String>) -> Result<(), String> {
    let e = |e: crate::checkpoint::BlobWriteError| e.to_string();
    let inputs = [get("rvt.frustum")?, get("radar.context")?];
    let outputs = [get(BEV_HALF_NAMES[0])?, get(BEV_HALF_NAMES[1])?];
    let mut rq = Vec::with_capacity(16);
    for (name, q) in POOL_INPUT.iter().zip(inputs).chain(POOL_OUTPUT.iter().zip(outputs)) {
        let quant = Quant::PerTensor { scale: q.scale, zero_point: q.zero_point };
        w.push(name, DType::I8, &[], quant, vec![q.zero_point as i8 as u8]).map_err(e)?;
    }
    for (i, o) in inputs.iter().zip(&outputs) {
        let r = Requant::from_scale(f64::from(i.scale) / f64::from(o.scale))
            .map_err(|err| format!("pool requant {err:?}"))?;
        rq.extend_from_slice(&r.multiplier().to_le_bytes());
        rq.extend_from_slice(&r.shift().to_le_bytes());
    }
    w.push(POOL_REQUANT, DType::I32, &[2, 2], Quant::None, rq).map_err(e)
}

/// Output-channel axis of an int8 layer's weight (0: conv and linear, OIHW / `[out][in]`; 1:
/// transposed conv, IOHW) and the output channel of each flat weight index.
fn channel_layout(spec: &LayerSpec) -> Result<(usize, impl Fn(usize) -> usize + '_), String> {
    // Elements per (input, output) channel pair.
    let (axis, kk) = match spec.kind {
        LayerKind::Conv2d { k, .. } => (0, k * k),
        LayerKind::ConvTranspose2d { k } => (1, k * k),
        LayerKind::Linear => (0, 1),
        _ => return Err(format!("{}: int8 layers are convolutions or linear", spec.name)),
    };
    let oc_of = move |i: usize| if axis == 0 { i / (spec.in_ch * kk) } else { (i / kk) % spec.out_ch };
    Ok((axis, oc_of))
}

/// The §14 weight scales of an int8 layer: `s_w[oc] = max |w[oc]| / 127` in f32 (1 for a
/// channel of zeros), per output channel.
fn channel_scales(spec: &LayerSpec, weight: &crate::tensor::Tensor) -> Result<Vec<f32>, String> {
    let (_, oc_of) = channel_layout(spec)?;
    let mut max_abs = vec![0f32; spec.out_ch];
    for (i, &v) in weight.data.iter().enumerate() {
        let m = max_abs.get_mut(oc_of(i)).ok_or_else(|| format!("{}: weight shape", spec.name))?;
        *m = m.max(v.abs());
    }
    Ok(max_abs.iter().map(|&m| if m > 0.0 { m / 127.0 } else { 1.0 }).collect())
}

/// The stage that runs int8 layer `id` (`None` for a layer the int8 model keeps in f16 or
/// for a layer that is not a convolution or linear: LayerNorms, embeddings).
pub fn layer_stage(cfg: &ModelConfig, id: LayerId) -> Option<crn_core::pipeline::Stage> {
    use crn_core::pipeline::Stage;
    use crn_core::weights::model::{int8_mfa_layer, int8_radar_layer};
    let spec = layer_spec(cfg, id);
    if !int8_layer(cfg, id)
        || !matches!(
            spec.kind,
            LayerKind::Conv2d { .. } | LayerKind::ConvTranspose2d { .. } | LayerKind::Linear
        )
    {
        return None;
    }
    Some(match id {
        LayerId::ImgStem
        | LayerId::ImgBlock { .. }
        | LayerId::ImgDownsample { .. }
        | LayerId::ImgNeck { .. } => Stage::Image,
        LayerId::DepthReduce
        | LayerId::DepthContextConv
        | LayerId::DepthContextOut
        | LayerId::DepthBlock { .. }
        | LayerId::DepthOut => Stage::Camera,
        LayerId::ViewAggReduce | LayerId::ViewAggConv { .. } | LayerId::ViewAggOut => Stage::Rvt,
        LayerId::TemporalReduce => Stage::Temporal,
        _ if int8_radar_layer(id) => Stage::Radar,
        _ if int8_mfa_layer(cfg, id) => Stage::Mfa,
        _ => Stage::Head,
    })
}

/// The f32 blob of state dict `sd` with the weights of every int8 layer of the stages that
/// `select` picks ([`layer_stage`]) replaced by their int8 grid values `s_w[oc] · w_q` (§14's
/// weight rule on the folded weights: `s_w[oc] = max |w[oc]| / 127`, `w_q = clamp(⌊w / s_w +
/// ½⌋, −127, 127)`; the product in f32). Biases, every other tensor and the activations stay
/// f32, so a run of it shows what the int8 weights alone cost. Not included: the converter's
/// input-channel folds of the neck, image-neck and radar-FPN unions (activation-dependent
/// rescalings of some input channels before the rounding), and the biases' i32 rounding.
pub fn weights_on_int8_grid(
    cfg: &ModelConfig,
    sd: &TensorMap,
    select: impl Fn(crn_core::pipeline::Stage) -> bool,
) -> Result<Vec<u8>, String> {
    let mut folded = fold(cfg, sd).map_err(|r| format!("checkpoint: {r}"))?;
    for id in layer_ids(cfg) {
        if !layer_stage(cfg, id).is_some_and(&select) {
            continue;
        }
        let spec = layer_spec(cfg, id);
        let wname = format!("{}.weight", spec.name);
        let weight = folded.get_mut(&wname).ok_or_else(|| format!("folded weights lack {wname}"))?;
        let scales = channel_scales(&spec, weight)?;
        let (_, oc_of) = channel_layout(&spec)?;
        let ws = WeightScales { scales: &scales };
        for (i, v) in weight.data.iter_mut().enumerate() {
            let oc = oc_of(i);
            *v = f32::from(ws.quantize(oc, *v)) * scales[oc];
        }
    }
    crate::checkpoint::write_blob(cfg, Precision::F32, Rounding::SingleTiesUp, &folded)
        .map_err(|e| e.to_string())
}

/// One row of [`weight_rounding_budget`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct WeightRoundingRow {
    /// `all`, or the stage whose int8 layers' weights alone are rounded.
    pub stages: &'static str,
    /// Int8 layers rounded.
    pub layers: usize,
    /// f32 detections matched by the run with those weights (f32 activations).
    pub matched: crate::sequence::BudgetMatch,
}

/// What the int8 weights alone cost in detections: the f32 model run over `run` with the
/// weights of every int8 layer on their int8 grid ([`weights_on_int8_grid`]; activations,
/// biases and every other value f32), then with only one stage's int8 layers rounded, each
/// matched with the plain f32 run by the rule. No int8 activation grid is involved,
/// so the first row bounds what any activation precision can reach with these weights.
pub fn weight_rounding_budget(
    cfg: &ModelConfig,
    sd: &TensorMap,
    run: &crate::sequence::SequenceRun,
    mut progress: impl FnMut(&str),
) -> Result<Vec<WeightRoundingRow>, String> {
    use crate::sequence::{match_sequence, run_sequence};
    use crn_core::pipeline::{Stage, STAGES};
    if run.to != Stage::Decode {
        return Err(format!(
            "the weight rounding budget matches detections: run through decode, not {}",
            run.to.name()
        ));
    }
    let f32_blob = crate::checkpoint::convert(cfg, sd).map_err(|r| format!("checkpoint: {r}"))?;
    progress("weights: f32");
    let reference = run_sequence(cfg, &f32_blob, run, |_| {})?;
    let from = if run.images { Stage::Image } else { Stage::Camera };
    let counts = |pick: &dyn Fn(Stage) -> bool| {
        layer_ids(cfg).into_iter().filter(|&id| layer_stage(cfg, id).is_some_and(pick)).count()
    };
    let mut rows = Vec::new();
    let mut row = |name: &'static str, pick: &dyn Fn(Stage) -> bool| -> Result<(), String> {
        progress(&format!("weights: {name}"));
        let blob = weights_on_int8_grid(cfg, sd, pick)?;
        let got = run_sequence(cfg, &blob, run, |_| {})?;
        rows.push(WeightRoundingRow {
            stages: name,
            layers: counts(pick),
            matched: (&match_sequence(&reference, &got)).into(),
        });
        Ok(())
    };
    let in_run = |s: Stage| s >= from && s <= run.to;
    row("all", &|s| in_run(s))?;
    for s in STAGES {
        if in_run(s) && counts(&|t| t == s) > 0 {
            row(s.name(), &|t| t == s)?;
        }
    }
    Ok(rows)
}

/// [`weight_rounding_budget`] as an aligned text table.
pub fn weight_rounding_text(rows: &[WeightRoundingRow]) -> String {
    let table: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            let m = &r.matched;
            vec![
                r.stages.to_string(),
                r.layers.to_string(),
                format!("{:.2} % ({}/{})", 100.0 * m.ratio, m.matched, m.total),
            ]
        })
        .collect();
    format!(
        "weight rounding: f32 detections matched by f32 runs whose int8 layers' weights are on their int8 grid (f32 activations)\n{}",
        crate::report::text_table(&["weights rounded", "layers", "detections matched"], &table)
    )
}

/// The calibration run [`convert_with_default_calibration`] uses when no calibration file is
/// given: the synthetic sequence of `seed + 1` (other scenes than the default evaluation
/// sequence of `seed`), 4 keyframes, raw images through the head. (Measured on `tiny`: 2
/// keyframes leave the trunk's last residual sum saturating on the evaluation scenes and match
/// 86.5 % of the f32 detections, 4 keyframes 91.0 %; `docs/int8-contract.md` §14.)
pub fn default_calibration_run(seed: u64) -> crate::sequence::SequenceRun {
    crate::sequence::SequenceRun {
        seed: seed.wrapping_add(1),
        frames: 4,
        images: true,
        to: crn_core::pipeline::Stage::Head,
    }
}

/// Converts `sd` to an int8 blob, calibrated with `calib` or, when `None`, by running its f32
/// blob over [`default_calibration_run`]`(seed)`.
pub fn convert_with_default_calibration(
    cfg: &ModelConfig,
    sd: &TensorMap,
    calib: Option<&CalibrationFile>,
    seed: u64,
    opts: Int8Options,
) -> Result<Vec<u8>, String> {
    let own;
    let calib = match calib {
        Some(c) => c,
        None => {
            let f32_blob = crate::checkpoint::convert(cfg, sd).map_err(|r| format!("checkpoint: {r}"))?;
            let run = default_calibration_run(seed);
            own = crate::sequence::calibrate_sequence(cfg, &f32_blob, &run, None)?;
            &own
        }
    };
    convert_int8(cfg, sd, calib, opts)
}

/// One int8 layer output compared with the f32 model's (the head run alone on the same
/// `temporal.bev`), pooled over frames: [`layer_report`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct LayerRow {
    /// Layer (or residual sum) name, as calibrated.
    pub name: String,
    /// The int8 output against the f32 output, with the LSB histogram in the output's step
    /// (real-output layers: no histogram).
    pub comparison: crate::fidelity::TensorComparison,
    /// Relative L2 of the f32 output rounded onto the int8 grid (the layer's own rounding and
    /// saturation, without what earlier layers added); `None` for real-output layers.
    pub own_rounding: Option<f64>,
    /// Share of f32 output values outside the int8 grid's range (they saturate).
    pub saturated: Option<f64>,
}

/// Layer outputs of one head run, f32 or int8 (dequantized, with the parameters).
#[derive(Default)]
struct Layers {
    f32: BTreeMap<String, Vec<f32>>,
    int8: BTreeMap<String, (Vec<f32>, QParams)>,
}

impl crn_core::pipeline::Observer for Layers {
    fn stage_output(
        &mut self,
        _: crn_core::pipeline::TensorName,
        _: Option<usize>,
        _: crn_core::pipeline::TensorData<'_>,
    ) {
    }
    fn wants_layers(&self) -> bool {
        true
    }
    fn layer_output(&mut self, name: &str, data: &[f32]) {
        self.f32.entry(name.to_string()).or_default().extend_from_slice(data);
    }
    fn layer_output_i8(&mut self, name: &str, data: &[i8], q: QParams) {
        let e = self.int8.entry(name.to_string()).or_insert_with(|| (Vec::new(), q));
        e.0.extend(data.iter().map(|&v| q.dequantize(v) as f32));
    }
}

/// Runs the head of `blob` alone on each `temporal.bev` of `bevs`, collecting its layer outputs.
fn head_layers(cfg: &ModelConfig, blob: &[u8], bevs: &[&[f32]]) -> Result<Layers, String> {
    use crn_core::pipeline::{Engine, FrameInputs, Stage, StageRange};
    let mut arena = crate::aligned::AlignedBuf::zeroed(crn_core::plan::plan(cfg).arena_bytes);
    let blob = crate::aligned::AlignedBuf::new(blob);
    let mut e = Engine::new(cfg, blob.as_bytes(), arena.as_bytes_mut()).map_err(|e| e.to_string())?;
    let range = StageRange::new(Stage::Head, Stage::Head).map_err(|e| e.to_string())?;
    let mut layers = Layers::default();
    for bev in bevs {
        let inputs = FrameInputs { temporal_bev: Some(bev), ..FrameInputs::default() };
        e.run(&inputs, range, &mut layers).map_err(|e| e.to_string())?;
    }
    Ok(layers)
}

/// Every int8 layer of the head against the f32 model's, layer by layer: both heads run alone
/// on the f32 run's `temporal.bev` of every frame of `run`, so each row shows the error
/// accumulated up to that layer, next to the layer's own rounding and saturation. Rows in
/// calibration-name order.
pub fn layer_report(
    cfg: &ModelConfig,
    f32_blob: &[u8],
    int8_blob: &[u8],
    run: &crate::sequence::SequenceRun,
) -> Result<Vec<LayerRow>, String> {
    use crate::fidelity::compare_tensor;
    let to_temporal = crate::sequence::SequenceRun { to: crn_core::pipeline::Stage::Temporal, ..*run };
    let frames = crate::sequence::run_sequence(cfg, f32_blob, &to_temporal, |_| {})?;
    let bevs: Vec<&[f32]> = frames
        .iter()
        .map(|f| f.tensors.get("temporal.bev").map(Vec::as_slice).ok_or("no temporal.bev".to_string()))
        .collect::<Result<_, _>>()?;
    let reference = head_layers(cfg, f32_blob, &bevs)?;
    let candidate = head_layers(cfg, int8_blob, &bevs)?;
    let mut rows = Vec::new();
    for (name, r) in &reference.f32 {
        let (data, q) = match (candidate.int8.get(name), candidate.f32.get(name)) {
            (Some((d, q)), _) => (d, Some(*q)),
            (None, Some(d)) => (d, None),
            (None, None) => continue,
        };
        let comparison = compare_tensor(r, data, q.map(|q| f64::from(q.scale)))
            .ok_or_else(|| format!("{name}: {} f32 values, {} int8", r.len(), data.len()))?;
        let (own_rounding, saturated) = match q {
            Some(q) => {
                let own: Vec<f32> = r.iter().map(|&v| q.dequantize(q.quantize(v)) as f32).collect();
                let own = compare_tensor(r, &own, None).map(|c| c.rel_l2);
                let (lo, hi) = (
                    q.dequantize(-128) - 0.5 * f64::from(q.scale),
                    q.dequantize(127) + 0.5 * f64::from(q.scale),
                );
                let out = r.iter().filter(|&&v| f64::from(v) < lo || f64::from(v) > hi).count();
                (own, Some(out as f64 / r.len().max(1) as f64))
            }
            None => (None, None),
        };
        rows.push(LayerRow { name: name.clone(), comparison, own_rounding, saturated });
    }
    Ok(rows)
}

/// The rows of [`layer_report`] as a text table (errors in LSBs of each layer's output).
pub fn layer_report_text(rows: &[LayerRow]) -> String {
    use std::fmt::Write;
    let mut s = String::from(
        "int8 head layers alone on the f32 temporal.bev (error accumulated up to each layer)\n\
         layer                                          rel L2    cosine  own round  saturated   LSB 0      1      2    >=3\n",
    );
    for r in rows {
        let c = &r.comparison;
        let opt = |v: Option<f64>, f: &dyn Fn(f64) -> String| v.map_or("—".to_string(), f);
        let own = opt(r.own_rounding, &|v| format!("{v:.2e}"));
        let sat = opt(r.saturated, &|v| format!("{:.4}%", 100.0 * v));
        let lsb = c.lsb.as_ref().map_or(String::new(), |h| {
            let rest: u64 = h.bins[3..].iter().sum();
            format!("{:>7} {:>6} {:>6} {:>6}", h.bins[0], h.bins[1], h.bins[2], rest)
        });
        let name = r.name.strip_prefix("model.head.").unwrap_or(&r.name);
        let _ = writeln!(s, "{name:<44} {:>9.3e} {:>9.6} {own:>10} {sat:>10} {lsb}", c.rel_l2, c.cosine);
    }
    s
}

/// The output step (LSB) of every stage tensor an int8 blob computes in int8 and hands on as
/// its grid values: `temporal.bev` (the reduce_conv's output scale), `pool.bev` (the smaller of
/// its two halves' output scales), `mfa.out` (dense MFA: the last LN2's output scale) and, when
/// the image stream
/// is int8, `camera.neck` (the smallest of the four branches' output scales, so an error is
/// never understated in LSBs). Empty for a float blob.
pub fn stage_output_lsb(cfg: &ModelConfig, blob_bytes: &[u8]) -> Result<BTreeMap<String, f64>, String> {
    let aligned = crate::aligned::AlignedBuf::new(blob_bytes);
    let blob = crn_core::weights::blob::Blob::parse(aligned.as_bytes(), cfg).map_err(|e| e.to_string())?;
    let mut out = BTreeMap::new();
    if blob.precision() != Precision::Int8 {
        return Ok(out);
    }
    let scale = |id: LayerId| -> Result<f64, String> {
        let q =
            blob.qparams(&format!("{}.output", layer_name(cfg, id))).map_err(|e| format!("{id:?}: {e}"))?;
        Ok(f64::from(q.scale))
    };
    out.insert("temporal.bev".to_string(), scale(LayerId::TemporalReduce)?);
    // pool.bev: the smaller of its two halves' output steps (§9).
    let half =
        |name: &str| blob.qparams(name).map(|q| f64::from(q.scale)).map_err(|e| format!("{name}: {e}"));
    out.insert("pool.bev".to_string(), half(POOL_OUTPUT[0])?.min(half(POOL_OUTPUT[1])?));
    if crn_core::weights::model::int8_mfa_layer(cfg, LayerId::MfaInputProj) {
        // The last LN2's output grid (the temporal stack's input parameters, §18).
        let last = LayerId::MfaNorm2 { l: (cfg.mfa_layers - 1) as u8 };
        out.insert("mfa.out".to_string(), scale(last)?);
    }
    if int8_layer(cfg, LayerId::ImgStem) {
        let mut lsb = f64::INFINITY;
        for branch in 0..4u8 {
            lsb = lsb.min(scale(LayerId::ImgNeck { branch })?);
        }
        out.insert("camera.neck".to_string(), lsb);
    }
    Ok(out)
}
