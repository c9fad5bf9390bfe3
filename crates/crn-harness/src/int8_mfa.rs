//! The int8 converter's MFA layers (`docs/int8-contract.md` §18): integer LayerNorm tables, the
//! linear layers per output row, the positional embedding folded into the offsets' and logits'
//! accumulator tables, the logits' exp table and the two residual sums.

use crate::checkpoint::BlobWriter;
use crate::TensorMap;
use crn_core::quant::add::AddI8;
use crn_core::quant::tables::{layer_norm_affine, layer_norm_eps_q, ExpTable};
use crn_core::quant::{QParams, Requant, WeightScales};
use crn_core::stages::mfa::input_name;
use crn_core::stages::mfa_i8::attn_residual_multipliers;
use crn_core::stages::mfa_sparse_i8::sparse_attn_multipliers;
use crn_core::weights::blob::{DType, Quant};
use crn_core::weights::manifest::{layer_spec, LayerId, LayerKind, MFA_LN_EPS};
use crn_core::ModelConfig;

/// Calibration key of Z: the union of the two input LayerNorms' output ranges (one grid for
/// `[Z_img | Z_rad]`, which `input_proj` reads as one vector).
pub const Z_UNION: &str = "(mfa z union)";

/// The calibration key of the query state that layer `l` reads (q0, or layer l − 1's LN2).
fn query_key(cfg: &ModelConfig, l: u8) -> String {
    if l == 0 {
        layer_spec(cfg, LayerId::MfaInputProj).name.to_string()
    } else {
        output_key(cfg, LayerId::MfaNorm2 { l: l - 1 })
    }
}

/// The calibration key of an int8 MFA layer's input (`None` for other layers).
pub fn input_key(cfg: &ModelConfig, id: LayerId) -> Option<String> {
    let name = |id| layer_spec(cfg, id).name.to_string();
    Some(match id {
        LayerId::MfaNormImg | LayerId::MfaNormPts | LayerId::MfaNorm1 { .. } | LayerId::MfaNorm2 { .. } => {
            input_name(cfg, id).to_string()
        }
        LayerId::MfaInputProj | LayerId::MfaValueImg { .. } | LayerId::MfaValuePts { .. } => {
            Z_UNION.to_string()
        }
        LayerId::MfaOffsets { l } | LayerId::MfaAttnWeights { l } => query_key(cfg, l),
        LayerId::MfaFfn1 { l } => name(LayerId::MfaNorm1 { l }),
        LayerId::MfaFfn2 { l } => name(LayerId::MfaFfn1 { l }),
        _ => return None,
    })
}

/// The calibration key of an int8 MFA layer's output: Z for the input LayerNorms, the temporal
/// stack's (`temporal.stack`) for the last layer's LN2 (so `mfa.out` is on the reduce_conv's
/// input grid), else the layer's name.
pub fn output_key(cfg: &ModelConfig, id: LayerId) -> String {
    match id {
        LayerId::MfaNormImg | LayerId::MfaNormPts => Z_UNION.to_string(),
        LayerId::MfaNorm2 { l } if l as usize + 1 == cfg.mfa_layers => {
            crn_core::stages::temporal::STACK_NAME.to_string()
        }
        _ => layer_spec(cfg, id).name.to_string(),
    }
}

/// Adds the Z union to `ranges` when both input LayerNorm ranges are present.
pub fn add_union(cfg: &ModelConfig, ranges: &mut std::collections::BTreeMap<String, (f32, f32)>) {
    let a = ranges.get(layer_spec(cfg, LayerId::MfaNormImg).name.as_str()).copied();
    let b = ranges.get(layer_spec(cfg, LayerId::MfaNormPts).name.as_str()).copied();
    if let (Some(a), Some(b)) = (a, b) {
        ranges.insert(Z_UNION.to_string(), (a.0.min(b.0), a.1.max(b.1)));
    }
}

fn i32_bytes(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn push_q(w: &mut BlobWriter, name: &str, q: QParams) -> Result<(), String> {
    let quant = Quant::PerTensor { scale: q.scale, zero_point: q.zero_point };
    w.push(name, DType::I8, &[], quant, vec![q.zero_point as i8 as u8]).map_err(|e| e.to_string())
}

fn push_i32(w: &mut BlobWriter, name: &str, v: &[i32]) -> Result<(), String> {
    w.push(name, DType::I32, &[v.len()], Quant::None, i32_bytes(v)).map_err(|e| e.to_string())
}

/// The symmetric 16-bit grid of a LayerNorm input (§18) covering the calibrated int8 grid
/// `(s, z)`: scale `max(|s·(−128 − z)|, |s·(127 − z)|) / (2^15 − 1)` (f64, rounded once to
/// f32), zero point 0.
pub fn symmetric_i16(q: QParams) -> Result<QParams, crn_core::quant::QuantError> {
    let s = f64::from(q.scale);
    let (lo, hi) = (s * f64::from(-128 - q.zero_point), s * f64::from(127 - q.zero_point));
    QParams::new((lo.abs().max(hi.abs()) / 32767.0) as f32, 0)
}

/// Per output row `o`: `s_w[o] = max|w[o]| / 127` (1 for an all-zero row), §14.
fn row_scales(weight: &[f32], n_in: usize) -> Vec<f32> {
    weight
        .chunks_exact(n_in.max(1))
        .map(|row| {
            let m = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            if m > 0.0 {
                m / 127.0
            } else {
                1.0
            }
        })
        .collect()
}

fn round_i32(v: f64) -> i32 {
    (v + 0.5).floor().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

/// Writes the int8 tensors of MFA layer `id` (`folded`: the folded f32 weights; `get`: the
/// activation parameters by calibration key).
pub fn write_layer(
    cfg: &ModelConfig,
    folded: &TensorMap,
    id: LayerId,
    get: &dyn Fn(&str) -> Result<QParams, String>,
    w: &mut BlobWriter,
) -> Result<(), String> {
    let spec = layer_spec(cfg, id);
    let n = spec.name.as_str();
    let tensor = |suffix: &str, of: &str| {
        folded.get(&format!("{of}{suffix}")).ok_or_else(|| format!("folded weights lack {of}{suffix}"))
    };
    let weight = tensor(".weight", n)?;
    let bias = tensor(".bias", n)?;
    let input = get(&input_key(cfg, id).ok_or_else(|| format!("{n}: not an int8 MFA layer"))?)?;
    let err = |e: crn_core::quant::QuantError| format!("{n}: {e:?}");
    match spec.kind {
        LayerKind::LayerNorm => {
            let input = symmetric_i16(input).map_err(err)?;
            let output = get(&output_key(cfg, id))?;
            let c = spec.out_ch;
            let eps = layer_norm_eps_q(c, f64::from(MFA_LN_EPS), input.scale).map_err(err)?;
            let (mut g, mut b) = (vec![0i32; c], vec![0i64; c]);
            let aff = layer_norm_affine(&weight.data, &bias.data, output, &mut g, &mut b).map_err(err)?;
            let mut table = vec![aff.frac as i32, eps as u32 as i32, (eps >> 32) as u32 as i32];
            table.extend_from_slice(aff.gamma);
            for &v in aff.beta {
                table.push(v as u32 as i32);
                table.push((v >> 32) as i32);
            }
            push_i32(w, &format!("{n}.table"), &table)?;
            match id {
                LayerId::MfaNorm1 { l } if cfg.mfa_sparse() => {
                    // §18.1: (t, A_x, z_Z, z_x, 0, A_img[E], A_rad[E]).
                    let z = get(Z_UNION)?;
                    let x = get(&query_key(cfg, l))?;
                    let rows = [LayerId::MfaValueImg { l }, LayerId::MfaValuePts { l }].map(|v| {
                        let spec = layer_spec(cfg, v);
                        tensor(".weight", spec.name.as_str()).map(|t| row_scales(&t.data, spec.in_ch))
                    });
                    let [ri, rr] = rows;
                    let (ri, rr) = (ri?, rr?);
                    let e = cfg.mfa_embed;
                    let mut a = vec![0i32; 2 * e];
                    let (t, ax) =
                        sparse_attn_multipliers(z.scale, [&ri, &rr], x.scale, input.scale, |m, o, v| {
                            a[m * e + o] = v
                        })
                        .map_err(err)?;
                    let mut add = vec![t as i32, ax, z.zero_point, x.zero_point, input.zero_point];
                    add.extend_from_slice(&a);
                    push_i32(w, &format!("{n}.add"), &add)?;
                }
                LayerId::MfaNorm1 { l } => {
                    let vi = get(&output_key(cfg, LayerId::MfaValueImg { l }))?;
                    let vr = get(&output_key(cfg, LayerId::MfaValuePts { l }))?;
                    let x = get(&query_key(cfg, l))?;
                    let (t, a) =
                        attn_residual_multipliers(vi.scale, vr.scale, x.scale, input.scale).map_err(err)?;
                    let add = [
                        t as i32,
                        a[0],
                        a[1],
                        a[2],
                        vi.zero_point,
                        vr.zero_point,
                        x.zero_point,
                        input.zero_point,
                    ];
                    push_i32(w, &format!("{n}.add"), &add)?;
                }
                LayerId::MfaNorm2 { l } => {
                    let x1 = get(&output_key(cfg, LayerId::MfaNorm1 { l }))?;
                    let f = get(&output_key(cfg, LayerId::MfaFfn2 { l }))?;
                    let p = AddI8::from_qparams(x1, f, input, false).map_err(err)?;
                    let add = [
                        p.shift as i32,
                        p.a_multiplier,
                        p.b_multiplier,
                        p.a_zero_point,
                        p.b_zero_point,
                        p.output_zero_point,
                    ];
                    push_i32(w, &format!("{n}.add"), &add)?;
                }
                _ => {}
            }
            push_q(w, &format!("{n}.input"), input)?;
            push_q(w, &format!("{n}.output"), output)?;
        }
        LayerKind::Linear => {
            let (n_in, n_out) = (spec.in_ch, spec.out_ch);
            let offsets = matches!(id, LayerId::MfaOffsets { .. });
            let scales = row_scales(&weight.data, n_in);
            // §18.1: a sparse value projection has no requantization and no output grid.
            let value =
                cfg.mfa_sparse() && matches!(id, LayerId::MfaValueImg { .. } | LayerId::MfaValuePts { .. });
            let ws = WeightScales { scales: &scales };
            let wq: Vec<u8> =
                weight.data.iter().enumerate().map(|(i, &v)| ws.quantize(i / n_in, v) as u8).collect();
            let bq: Vec<i32> = bias.data.iter().enumerate().map(|(o, &b)| ws.bias(o, b, input)).collect();
            let output = if offsets || value { None } else { Some(get(&output_key(cfg, id))?) };
            let mut rq = Vec::with_capacity(2 * n_out);
            for (o, &sw) in scales.iter().enumerate().filter(|_| !value) {
                let r = match output {
                    Some(out) => ws.requant(o, input, out),
                    // Q.8 cells: one output unit is 1/256 cell.
                    None => Requant::from_scale(f64::from(input.scale) * f64::from(sw) * 256.0),
                }
                .map_err(err)?;
                rq.extend_from_slice(&[r.multiplier(), r.shift()]);
            }
            let params = w.entries.len() + 1;
            w.push(
                &format!("{n}.weight"),
                DType::I8,
                &weight.shape,
                Quant::PerChannel { axis: 0, params },
                wq,
            )
            .map_err(|e| e.to_string())?;
            if !value {
                w.push(&format!("{n}.requant"), DType::I32, &[n_out, 2], Quant::None, i32_bytes(&rq))
                    .map_err(|e| e.to_string())?;
            }
            w.push(&format!("{n}.bias"), DType::I32, &[n_out], Quant::None, i32_bytes(&bq))
                .map_err(|e| e.to_string())?;
            if offsets || matches!(id, LayerId::MfaAttnWeights { .. }) {
                // pos = col_embed[j] ‖ row_embed[i]: W·pos = W[:, ..E/2]·col[j] + W[:, E/2..]·row[i],
                // in accumulator units s_x·s_w[o] (f64, rounded once).
                let half = n_in / 2;
                let col = tensor(".weight", layer_spec(cfg, LayerId::MfaColEmbed).name.as_str())?;
                let row = tensor(".weight", layer_spec(cfg, LayerId::MfaRowEmbed).name.as_str())?;
                let mut table = Vec::with_capacity((cfg.bev_x + cfg.bev_y) * n_out + 256);
                for (emb, count, first) in [(col, cfg.bev_x, 0), (row, cfg.bev_y, half)] {
                    for p in 0..count {
                        let e = &emb.data[p * half..(p + 1) * half];
                        for (w_row, &sw) in weight.data.chunks_exact(n_in).zip(&scales) {
                            let wrow = &w_row[first..first + half];
                            let dot: f64 =
                                wrow.iter().zip(e).map(|(&a, &b)| f64::from(a) * f64::from(b)).sum();
                            table.push(round_i32(dot / (f64::from(input.scale) * f64::from(sw))));
                        }
                    }
                }
                if let Some(out) = output {
                    let exp = ExpTable::build(out.scale).map_err(err)?;
                    table.extend(exp.entries.iter().map(|&v| v as i32));
                }
                push_i32(w, &format!("{n}.table"), &table)?;
            }
            push_q(w, &format!("{n}.input"), input)?;
            if let Some(out) = output {
                push_q(w, &format!("{n}.output"), out)?;
            }
        }
        _ => return Err(format!("{n}: not an int8 MFA layer kind")),
    }
    Ok(())
}
