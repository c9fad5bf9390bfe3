//! The int8 converter's RVT entries (`docs/int8-contract.md` §20): F's per-tensor parameters
//! (the calibrated range of `camera.context`), the ViewAggregation input grid (the union of
//! the two halves' ranges) and the two (M, shift) pairs that requantize the depth and radar
//! sums (units `s_F·2^−15`) onto it. The four ViewAggregation convs are ordinary int8 layers
//! of `crn_harness::int8` (keys from [`input_key`]).

use crate::checkpoint::BlobWriter;
use crn_core::quant::{QParams, Requant};
use crn_core::stages::head::layer_name;
use crn_core::stages::rvt::INPUT_HALF_NAMES;
use crn_core::stages::rvt_i8::{CONTEXT_INPUT, Q15_ONE, REQUANT};
use crn_core::weights::blob::{DType, Quant};
use crn_core::weights::manifest::LayerId;
use crn_core::ModelConfig;
use std::collections::BTreeMap;

/// Calibration key of the ViewAggregation input: the union of the two halves' ranges
/// ([`INPUT_HALF_NAMES`]), one grid for `RvtIn`.
pub const INPUT_UNION: &str = "(rvt input union)";
/// Calibration key of F's range (the stage tensor `camera.context`).
pub const CONTEXT_KEY: &str = "camera.context";

/// The calibration key of a ViewAggregation layer's input (`None` for other layers).
pub fn input_key(cfg: &ModelConfig, id: LayerId) -> Option<String> {
    let name = |id| layer_name(cfg, id).to_string();
    Some(match id {
        LayerId::ViewAggReduce => INPUT_UNION.to_string(),
        LayerId::ViewAggConv { i: 0 } => name(LayerId::ViewAggReduce),
        LayerId::ViewAggConv { i } => name(LayerId::ViewAggConv { i: i - 1 }),
        LayerId::ViewAggOut => name(LayerId::ViewAggConv { i: 1 }),
        _ => return None,
    })
}

/// Adds [`INPUT_UNION`] to `ranges` when both halves' ranges are present.
pub fn add_union(ranges: &mut BTreeMap<String, (f32, f32)>) {
    let a = ranges.get(INPUT_HALF_NAMES[0]).copied();
    let b = ranges.get(INPUT_HALF_NAMES[1]).copied();
    if let (Some(a), Some(b)) = (a, b) {
        ranges.insert(INPUT_UNION.to_string(), (a.0.min(b.0), a.1.max(b.1)));
    }
}

/// The (M, shift) pair of one RVT sum: `from_scale(s_F / 2^15 / s_in)` (f64).
pub fn sum_requant(context: QParams, input: QParams) -> Result<Requant, String> {
    let s = f64::from(context.scale) / f64::from(Q15_ONE) / f64::from(input.scale);
    Requant::from_scale(s).map_err(|e| format!("rvt requant {e:?}"))
}

/// Writes `rvt.context.input` and `rvt.requant` (both paths on the one input grid).
pub fn push_rvt(w: &mut BlobWriter, get: &dyn Fn(&str) -> Result<QParams, String>) -> Result<(), String> {
    let e = |e: crate::checkpoint::BlobWriteError| e.to_string();
    let context = get(CONTEXT_KEY)?;
    let input = get(INPUT_UNION)?;
    let quant = Quant::PerTensor { scale: context.scale, zero_point: context.zero_point };
    w.push(CONTEXT_INPUT, DType::I8, &[], quant, vec![context.zero_point as i8 as u8]).map_err(e)?;
    let r = sum_requant(context, input)?;
    let mut rq = Vec::with_capacity(16);
    for _ in 0..2 {
        rq.extend_from_slice(&r.multiplier().to_le_bytes());
        rq.extend_from_slice(&r.shift().to_le_bytes());
    }
    w.push(REQUANT, DType::I32, &[2, 2], Quant::None, rq).map_err(e)
}
