//! The int8 converter's radar stream (`docs/int8-contract.md` §19): calibration keys of the
//! PillarFeatureNet, SECOND, the FPN branches and the heads, the FPN branches' scale ratios
//! folded into the two head trunks, and the occupancy sigmoid table.

use crate::checkpoint::BlobWriter;
use crn_core::quant::QParams;
use crn_core::stages::head::layer_name;
use crn_core::stages::radar::int8::SigmoidTable;
use crn_core::stages::radar::PFN_INPUT_NAME;
use crn_core::weights::blob::{DType, Quant};
use crn_core::weights::manifest::LayerId;
use crn_core::ModelConfig;
use std::collections::BTreeMap;

/// Calibration key of the concatenated radar FPN (the union of the three branch ranges: the
/// head trunks' input parameters).
pub const FPN_UNION: &str = "(radar fpn union)";

/// The last conv of SECOND stage `stage` (its output is the stage's).
fn second_out(cfg: &ModelConfig, stage: u8) -> String {
    let last = cfg.second_layers[usize::from(stage) % 3] as u8;
    layer_name(cfg, LayerId::Second { stage, conv: last }).to_string()
}

/// The calibration key of an int8 radar layer's input (`None` for other layers): PFN1 reads
/// the PFN input ([`PFN_INPUT_NAME`]), PFN2 PFN1's output (`[x, max]` on one grid), SECOND's
/// first conv the PFN2 output (the canvas), a stage's first conv the previous stage's output,
/// conv j conv j − 1, FPN branch b stage b's output, the trunks the FPN union, the output
/// convs their trunk.
pub fn input_key(cfg: &ModelConfig, id: LayerId) -> Option<String> {
    let name = |id| layer_name(cfg, id).to_string();
    Some(match id {
        LayerId::Pfn { i: 0 } => PFN_INPUT_NAME.to_string(),
        LayerId::Pfn { .. } => name(LayerId::Pfn { i: 0 }),
        LayerId::Second { stage: 0, conv: 0 } => name(LayerId::Pfn { i: 1 }),
        LayerId::Second { stage, conv: 0 } => second_out(cfg, stage - 1),
        LayerId::Second { stage, conv } => name(LayerId::Second { stage, conv: conv - 1 }),
        LayerId::RadarFpn { branch } => second_out(cfg, branch),
        LayerId::RadarContextConv | LayerId::RadarOccupancyConv => FPN_UNION.to_string(),
        LayerId::RadarContextOut => name(LayerId::RadarContextConv),
        LayerId::RadarOccupancyOut => name(LayerId::RadarOccupancyConv),
        _ => return None,
    })
}

/// Adds the FPN union to `ranges` when the three branch ranges are present.
pub fn add_union(cfg: &ModelConfig, ranges: &mut BTreeMap<String, (f32, f32)>) {
    let mut union: Option<(f32, f32)> = None;
    for branch in 0..3u8 {
        let Some(&(lo, hi)) = ranges.get(layer_name(cfg, LayerId::RadarFpn { branch }).as_str()) else {
            return;
        };
        union = Some(union.map_or((lo, hi), |(a, z)| (a.min(lo), z.max(hi))));
    }
    if let Some(u) = union {
        ranges.insert(FPN_UNION.to_string(), u);
    }
}

/// A head trunk's weights (OIHW 3×3, `3·fpn` input channels) with the input channels of FPN
/// branch b (`ic / fpn = b`) multiplied by `s_b / s_in` (f64, rounded to f32), where `s_b` is
/// the branch's output scale and `s_in` the trunk's input scale (the union's: the largest
/// `s_b`): `Σ w·s_b·(q − z) = s_in·Σ (w·s_b/s_in)·(q − z)`. The branches must share the
/// trunk's input zero point.
pub fn fold_fpn_scales(
    cfg: &ModelConfig,
    weight: &crate::Tensor,
    input: QParams,
    get: &dyn Fn(&str) -> Result<QParams, String>,
) -> Result<crate::Tensor, String> {
    let fpn = cfg.radar_fpn_channels;
    let in_ch = 3 * fpn;
    let mut out = weight.clone();
    for branch in 0..3u8 {
        let q = get(&layer_name(cfg, LayerId::RadarFpn { branch }))?;
        if q.zero_point != input.zero_point {
            return Err(format!(
                "radar FPN branch {branch}: zero point {} ≠ {}",
                q.zero_point, input.zero_point
            ));
        }
        let ratio = f64::from(q.scale) / f64::from(input.scale);
        for (i, v) in out.data.iter_mut().enumerate() {
            if (i / 9) % in_ch / fpn == usize::from(branch) {
                *v = (f64::from(*v) * ratio) as f32;
            }
        }
    }
    Ok(out)
}

/// Writes `<name>.sigmoid` (i32 `[256]`), the occupancy logits' Q0.15 sigmoid table for the
/// logits' parameters `logits` ([`SigmoidTable::build`]).
pub fn push_sigmoid(w: &mut BlobWriter, name: &str, logits: QParams) -> Result<(), String> {
    let table = SigmoidTable::build(logits).map_err(|err| format!("{name}: sigmoid table {err:?}"))?;
    let data = table.entries.iter().flat_map(|&v| i32::from(v).to_le_bytes()).collect();
    w.push(&format!("{name}.sigmoid"), DType::I32, &[256], Quant::None, data).map_err(|e| e.to_string())
}
