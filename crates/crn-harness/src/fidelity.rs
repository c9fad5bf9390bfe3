//! Fidelity of the f16 and int8 paths against the f32 path (DESIGN.md "Checking against
//! references"): per stage tensor relative L2, max-abs, cosine and, for int8, a histogram of the
//! errors in output LSBs; a detection matcher; a text and JSON rendering; the targets of the
//! issue as [`Thresholds`] with a [`Thresholds::check`] listing every violation.
//!
//! Everything is computed in f64. The reference is always the f32 path's tensor, the candidate
//! the f16 or int8 path's tensor dequantized to f32.

use std::collections::BTreeMap;

use crn_core::pipeline::TENSORS;
use crn_core::stages::decode::Detection;
use serde::Serialize;

use crate::metrics;
use crate::report::text_table;
use crate::tensor::TensorMap;

/// Lower bounds of the LSB histogram bins: `0, 1, 2, 3, 4–7, 8–15, ≥ 16`.
pub const LSB_BIN_EDGES: [u64; 7] = [0, 1, 2, 3, 4, 8, 16];
/// Labels of the LSB bins, in order.
pub const LSB_BIN_LABELS: [&str; 7] = ["0", "1", "2", "3", "4-7", "8-15", ">=16"];

/// Errors in units of the candidate's quantization step.
///
/// Each element's error `|a − r| / scale` (f64) is rounded to the nearest integer, ties up
/// (`⌊e + ½⌋`, so exactly ½ LSB counts as 1), and counted in the bin whose lower bound
/// ([`LSB_BIN_EDGES`]) is the largest not above it: `0`, `1`, `2`, `3`, `4–7`, `8–15`, `≥ 16`.
/// An error that is not finite (a NaN or ∞ in either tensor) is counted in `nonfinite`, in no bin.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LsbHistogram {
    /// The quantization step the errors are measured in.
    pub scale: f64,
    /// Counts per bin ([`LSB_BIN_LABELS`]).
    pub bins: [u64; 7],
    /// Errors that are not finite.
    pub nonfinite: u64,
    /// Largest rounded error in LSBs (finite errors only).
    pub max_lsb: u64,
}

impl LsbHistogram {
    /// An empty histogram for steps of `scale` (> 0, finite; anything else gives `None`).
    pub fn new(scale: f64) -> Option<Self> {
        (scale.is_finite() && scale > 0.0).then_some(LsbHistogram {
            scale,
            bins: [0; 7],
            nonfinite: 0,
            max_lsb: 0,
        })
    }

    /// The bin of a rounded error.
    pub fn bin_of(lsb: u64) -> usize {
        LSB_BIN_EDGES.iter().rposition(|&e| lsb >= e).unwrap_or(0)
    }

    /// Counts one absolute error.
    pub fn add(&mut self, abs_err: f64) {
        let e = abs_err / self.scale;
        if !e.is_finite() {
            self.nonfinite += 1;
            return;
        }
        let lsb = (e + 0.5).floor() as u64; // saturating cast: ≥ 2^64 LSB lands in ">=16"
        self.bins[Self::bin_of(lsb)] += 1;
        self.max_lsb = self.max_lsb.max(lsb);
    }
}

/// How far a candidate tensor is from the f32 reference.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TensorComparison {
    /// Elements compared.
    pub count: usize,
    /// `‖a − r‖₂ / ‖r‖₂`; `‖a − r‖₂` itself when the reference is all zero (so two zero tensors
    /// give 0 and a non-zero candidate against a zero reference gives its norm).
    pub rel_l2: f64,
    /// `max |a − r|` (NaN when any error is NaN).
    pub max_abs: f64,
    /// `a·r / (‖a‖‖r‖)`; 1 when both are all zero, 0 when exactly one is.
    pub cosine: f64,
    /// `‖r‖₂`.
    pub ref_norm: f64,
    /// The LSB histogram, when the candidate's scale was given.
    pub lsb: Option<LsbHistogram>,
}

/// Why a tensor could not be compared.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RowProblem {
    /// In the reference, not in the candidate.
    MissingInCandidate,
    /// In the candidate, not in the reference.
    MissingInReference,
    /// Shapes differ.
    ShapeMismatch {
        /// Reference shape.
        reference: Vec<usize>,
        /// Candidate shape.
        candidate: Vec<usize>,
    },
}

/// Compares `candidate` against `reference` (`None` when the lengths differ). The L2, max-abs
/// and cosine figures are [`metrics::compare`]'s, except the cosine of exactly one all-zero
/// vector, which is 0 here (there it is NaN).
pub fn compare_tensor(
    reference: &[f32],
    candidate: &[f32],
    lsb_scale: Option<f64>,
) -> Option<TensorComparison> {
    if reference.len() != candidate.len() {
        return None;
    }
    let r64: Vec<f64> = reference.iter().map(|&v| f64::from(v)).collect();
    let m = metrics::compare(candidate, &r64);
    let cand_zero = candidate.iter().all(|&v| v == 0.0);
    let ref_zero = m.ref_norm == 0.0;
    let cosine = if cand_zero != ref_zero { 0.0 } else { m.cosine };
    let lsb = lsb_scale.and_then(LsbHistogram::new).map(|mut h| {
        for (&a, &r) in candidate.iter().zip(reference) {
            h.add((f64::from(a) - f64::from(r)).abs());
        }
        h
    });
    Some(TensorComparison {
        count: m.len,
        rel_l2: m.rel_l2,
        max_abs: m.max_abs,
        cosine,
        ref_norm: m.ref_norm,
        lsb,
    })
}

/// One tensor of a fidelity report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StageRow {
    /// Tensor name.
    pub name: String,
    /// The comparison, or why there is none.
    pub result: Result<TensorComparison, RowProblem>,
}

/// Position of a tensor name in the stable report order: stage tensors in production order
/// ([`crn_core::pipeline::TENSORS`]), then every other name alphabetically.
fn stage_order(name: &str) -> (usize, &str) {
    match TENSORS.iter().position(|t| t.name() == name) {
        Some(i) => (i, ""),
        None => (TENSORS.len(), name),
    }
}

/// Compares every tensor of `reference` (f32 path) with the same name in `candidate`, plus a
/// row for each candidate tensor the reference lacks. `lsb_scales` maps a tensor name to the
/// candidate's quantization step (int8: the output scale); tensors without one get no LSB
/// histogram. Rows in the stable stage order.
pub fn compare_tensor_maps(
    reference: &TensorMap,
    candidate: &TensorMap,
    lsb_scales: Option<&BTreeMap<String, f64>>,
) -> Vec<StageRow> {
    let mut names: Vec<&str> = reference.keys().chain(candidate.keys()).map(String::as_str).collect();
    names.sort_by_key(|n| stage_order(n));
    names.dedup();
    names
        .into_iter()
        .map(|name| {
            let result = match (reference.get(name), candidate.get(name)) {
                (Some(r), Some(c)) if r.shape != c.shape || r.data.len() != c.data.len() => {
                    Err(RowProblem::ShapeMismatch { reference: r.shape.clone(), candidate: c.shape.clone() })
                }
                (Some(r), Some(c)) => {
                    let scale = lsb_scales.and_then(|m| m.get(name)).copied();
                    compare_tensor(&r.data, &c.data, scale).ok_or(RowProblem::ShapeMismatch {
                        reference: r.shape.clone(),
                        candidate: c.shape.clone(),
                    })
                }
                (Some(_), None) => Err(RowProblem::MissingInCandidate),
                _ => Err(RowProblem::MissingInReference),
            };
            StageRow { name: name.to_string(), result }
        })
        .collect()
}

/// The detection matching rule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MatchRule {
    /// Reference detections with `score > min_score` (strictly) are the ones to match.
    pub min_score: f32,
    /// Largest centre distance in the BEV plane, metres, inclusive.
    pub max_distance_m: f64,
}

impl Default for MatchRule {
    /// The rule: score > 0.3, within 0.5 m.
    fn default() -> Self {
        MatchRule { min_score: 0.3, max_distance_m: 0.5 }
    }
}

/// The outcome of [`match_detections`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DetectionMatch {
    /// Reference detections above the score threshold.
    pub total: usize,
    /// Of those, matched by a candidate.
    pub matched: usize,
    /// `matched / total`; 1 when `total = 0` (nothing to miss).
    pub ratio: f64,
    /// `(reference index, candidate index, distance m)` of every match, in matching order.
    pub pairs: Vec<(usize, usize, f64)>,
    /// Reference indices above the threshold left unmatched.
    pub unmatched: Vec<usize>,
    /// How far the unmatched references are from the nearest candidate of their label (used
    /// or not): a diagnostic of why they were missed.
    pub misses: MissDistances,
}

/// The unmatched references counted by the distance to the nearest candidate of the same
/// label (any candidate, also one matched to another reference): a near miss (just beyond the
/// rule's distance) points at centre errors, `farther` at missing or relabelled boxes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct MissDistances {
    /// Nearest same-label candidate within 2× the rule's distance (1 m for the rule).
    pub near: usize,
    /// Within 4× (2 m), beyond 2×.
    pub within_4x: usize,
    /// Beyond 4×, or no candidate of the label.
    pub farther: usize,
}

impl MissDistances {
    /// Adds `other`'s counts.
    pub fn add(&mut self, other: &MissDistances) {
        self.near += other.near;
        self.within_4x += other.within_4x;
        self.farther += other.farther;
    }
}

/// Matches reference (f32) detections to candidate (f16 / int8) detections.
///
/// The reference detections with `score > rule.min_score` are taken in descending score (ties:
/// lower index first); each takes the nearest still-unused candidate of the **same label**
/// whose centre is within `rule.max_distance_m` (inclusive) in the BEV plane, i.e. the distance
/// of `(x, y)` only — `center_m[2]` (box-bottom z) does not count. Ties in distance go to the
/// lower candidate index. Greedy one to one: a candidate matches at most one reference.
/// Candidates are not filtered by score (any detection the candidate path output counts).
/// Distances are computed in f64; a NaN centre or score matches nothing.
pub fn match_detections(
    reference: &[Detection],
    candidate: &[Detection],
    rule: &MatchRule,
) -> DetectionMatch {
    let mut order: Vec<usize> =
        (0..reference.len()).filter(|&i| reference[i].score > rule.min_score).collect();
    order.sort_by(|&a, &b| reference[b].score.total_cmp(&reference[a].score).then(a.cmp(&b)));
    let mut used = vec![false; candidate.len()];
    let (mut pairs, mut unmatched) = (Vec::new(), Vec::new());
    for &ri in &order {
        let r = &reference[ri];
        let mut best: Option<(usize, f64)> = None;
        for (ci, c) in candidate.iter().enumerate() {
            if used[ci] || c.label != r.label {
                continue;
            }
            let d = centre_distance(r, c);
            if d <= rule.max_distance_m && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((ci, d));
            }
        }
        match best {
            Some((ci, d)) => {
                used[ci] = true;
                pairs.push((ri, ci, d));
            }
            None => unmatched.push(ri),
        }
    }
    let mut misses = MissDistances::default();
    for &ri in &unmatched {
        let r = &reference[ri];
        let nearest = candidate
            .iter()
            .filter(|c| c.label == r.label)
            .map(|c| centre_distance(r, c))
            .filter(|d| !d.is_nan())
            .fold(f64::INFINITY, f64::min);
        if nearest <= 2.0 * rule.max_distance_m {
            misses.near += 1;
        } else if nearest <= 4.0 * rule.max_distance_m {
            misses.within_4x += 1;
        } else {
            misses.farther += 1;
        }
    }
    let total = order.len();
    let matched = pairs.len();
    let ratio = if total == 0 { 1.0 } else { matched as f64 / total as f64 };
    DetectionMatch { total, matched, ratio, pairs, unmatched, misses }
}

/// Distance of two detections' centres in the BEV plane (x, y), f64.
fn centre_distance(a: &Detection, b: &Detection) -> f64 {
    let dx = f64::from(b.center_m[0]) - f64::from(a.center_m[0]);
    let dy = f64::from(b.center_m[1]) - f64::from(a.center_m[1]);
    (dx * dx + dy * dy).sqrt()
}

/// The reduced-precision path a report is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Half precision storage.
    F16,
    /// Integer path.
    Int8,
}

impl Precision {
    /// `f16` or `int8`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F16 => "f16",
            Precision::Int8 => "int8",
        }
    }
}

/// One precision against f32: the per-tensor rows and, when detections were compared, the
/// match.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FidelityReport {
    /// Which path.
    pub precision: Precision,
    /// Scenes / frames the figures cover (free text, e.g. `tiny, synthetic seed 0, 3 frames`).
    pub scenes: String,
    /// Per tensor, in stage order.
    pub rows: Vec<StageRow>,
    /// Detections of the path matched against the f32 detections.
    pub detections: Option<DetectionMatch>,
}

/// A figure in the table: three significant decimals, exponent form.
fn fmt_e(v: f64) -> String {
    format!("{v:.3e}")
}

impl FidelityReport {
    /// An aligned text table (one row per tensor) and a detection line.
    pub fn to_text(&self) -> String {
        let with_lsb = self.rows.iter().any(|r| matches!(&r.result, Ok(c) if c.lsb.is_some()));
        let mut headers = vec!["tensor", "n", "rel L2", "max abs", "cosine"];
        if with_lsb {
            headers.extend(LSB_BIN_LABELS.iter().map(|l| match *l {
                "0" => "LSB 0",
                l => l,
            }));
            headers.push("max LSB");
        }
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| match &r.result {
                Ok(c) => {
                    let mut row = vec![
                        r.name.clone(),
                        c.count.to_string(),
                        fmt_e(c.rel_l2),
                        fmt_e(c.max_abs),
                        format!("{:.6}", c.cosine),
                    ];
                    if with_lsb {
                        match &c.lsb {
                            Some(h) => {
                                row.extend(h.bins.iter().map(u64::to_string));
                                row.push(h.max_lsb.to_string());
                            }
                            None => row.extend(std::iter::repeat_n(String::new(), 8)),
                        }
                    }
                    row
                }
                Err(p) => vec![r.name.clone(), problem_text(p)],
            })
            .collect();
        let mut out = format!("{} vs f32 ({})\n", self.precision.name(), self.scenes);
        out += &text_table(&headers, &rows);
        if let Some(d) = &self.detections {
            out += &format!(
                "detections: {} of {} f32 detections matched ({:.2} %)\n",
                d.matched,
                d.total,
                100.0 * d.ratio
            );
            let m = &d.misses;
            if d.total > d.matched {
                out += &format!(
                    "unmatched, by the nearest candidate of the same class: {} within 2× the match distance, {} within 4×, {} farther or none\n",
                    m.near, m.within_4x, m.farther
                );
            }
        }
        out
    }

    /// Pretty JSON (NaN figures become `null`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

fn problem_text(p: &RowProblem) -> String {
    match p {
        RowProblem::MissingInCandidate => "missing in the candidate".into(),
        RowProblem::MissingInReference => "missing in the reference".into(),
        RowProblem::ShapeMismatch { reference, candidate } => {
            format!("shape {candidate:?}, reference {reference:?}")
        }
    }
}

/// The targets on the built-in synthetic scenes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Thresholds {
    /// f16: relative L2 at most this at every tensor.
    pub f16_rel_l2_max: f64,
    /// int8: cosine at least this at the tensors of `int8_cosine_tensors`.
    pub int8_cosine_min: f64,
    /// Names (a trailing `*` matches any suffix) the int8 cosine applies to; each pattern must
    /// match at least one compared tensor.
    pub int8_cosine_tensors: Vec<String>,
    /// int8: fraction of f32 detections matched, at least this.
    pub int8_detection_match_min: f64,
    /// The matching rule of the detection target.
    pub match_rule: MatchRule,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            f16_rel_l2_max: 1e-3,
            int8_cosine_min: 0.99,
            int8_cosine_tensors: vec!["pool.bev".into(), "mfa.out".into(), "head.heatmap*".into()],
            int8_detection_match_min: 0.95,
            match_rule: MatchRule::default(),
        }
    }
}

/// One violated threshold.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Violation {
    /// Which path.
    pub precision: Precision,
    /// Tensor name or pattern (`None` for the detection target).
    pub tensor: Option<String>,
    /// `rel_l2`, `cosine`, `detection_match`, or `missing` (a tensor or the detections were not
    /// compared).
    pub metric: &'static str,
    /// The measured value (NaN when missing).
    pub value: f64,
    /// The limit it violates.
    pub limit: f64,
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = self.tensor.as_deref().unwrap_or("detections");
        match self.metric {
            "missing" => write!(f, "{}: {what} was not compared", self.precision.name()),
            "rel_l2" => {
                write!(f, "{}: {what} rel L2 {:.3e} > {:.1e}", self.precision.name(), self.value, self.limit)
            }
            m => write!(f, "{}: {what} {m} {:.6} < {}", self.precision.name(), self.value, self.limit),
        }
    }
}

fn matches_pattern(pattern: &str, name: &str) -> bool {
    match pattern.strip_suffix('*') {
        Some(prefix) => name.starts_with(prefix),
        None => name == pattern,
    }
}

impl Thresholds {
    /// Every violated threshold of `report` (empty: all targets met). A NaN figure violates its
    /// threshold. f16: every row must be compared with `rel_l2 ≤ f16_rel_l2_max`. int8: every
    /// row matching a pattern of `int8_cosine_tensors` must be compared with `cosine ≥
    /// int8_cosine_min` (a pattern matching no row is a `missing` violation), and the
    /// detections must have been compared with `ratio ≥ int8_detection_match_min` (not compared:
    /// `missing`). int8 rows outside the patterns are reported, not checked.
    pub fn check(&self, report: &FidelityReport) -> Vec<Violation> {
        let p = report.precision;
        let mut out = Vec::new();
        let missing = |tensor: Option<String>, limit: f64| Violation {
            precision: p,
            tensor,
            metric: "missing",
            value: f64::NAN,
            limit,
        };
        match p {
            Precision::F16 => {
                for r in &report.rows {
                    match &r.result {
                        Ok(c) if c.rel_l2 <= self.f16_rel_l2_max => {}
                        Ok(c) => out.push(Violation {
                            precision: p,
                            tensor: Some(r.name.clone()),
                            metric: "rel_l2",
                            value: c.rel_l2,
                            limit: self.f16_rel_l2_max,
                        }),
                        Err(_) => out.push(missing(Some(r.name.clone()), self.f16_rel_l2_max)),
                    }
                }
            }
            Precision::Int8 => {
                for pat in &self.int8_cosine_tensors {
                    let rows: Vec<&StageRow> =
                        report.rows.iter().filter(|r| matches_pattern(pat, &r.name)).collect();
                    if rows.is_empty() {
                        out.push(missing(Some(pat.clone()), self.int8_cosine_min));
                    }
                    for r in rows {
                        match &r.result {
                            Ok(c) if c.cosine >= self.int8_cosine_min => {}
                            Ok(c) => out.push(Violation {
                                precision: p,
                                tensor: Some(r.name.clone()),
                                metric: "cosine",
                                value: c.cosine,
                                limit: self.int8_cosine_min,
                            }),
                            Err(_) => out.push(missing(Some(r.name.clone()), self.int8_cosine_min)),
                        }
                    }
                }
                match &report.detections {
                    Some(d) if d.ratio >= self.int8_detection_match_min => {}
                    Some(d) => out.push(Violation {
                        precision: p,
                        tensor: None,
                        metric: "detection_match",
                        value: d.ratio,
                        limit: self.int8_detection_match_min,
                    }),
                    None => out.push(missing(None, self.int8_detection_match_min)),
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::Tensor;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * b.abs().max(1.0)
    }

    #[test]
    fn metrics_hand_worked() {
        // r = (3, 4), a = (3, 5): ‖a − r‖ = 1, ‖r‖ = 5, cos = (9 + 20) / (5·√34).
        let c = compare_tensor(&[3.0, 4.0], &[3.0, 5.0], None).unwrap();
        assert!(close(c.rel_l2, 0.2));
        assert_eq!((c.max_abs, c.count, c.ref_norm), (1.0, 2, 5.0));
        assert!(close(c.cosine, 29.0 / (5.0 * 34f64.sqrt())));
        // Opposite vectors: cosine −1, rel L2 2.
        let c = compare_tensor(&[1.0, -2.0], &[-1.0, 2.0], None).unwrap();
        assert!(close(c.cosine, -1.0) && close(c.rel_l2, 2.0));
        // A scaled candidate: cosine 1, rel L2 = |k − 1|.
        let c = compare_tensor(&[1.0, 2.0, 3.0], &[1.5, 3.0, 4.5], None).unwrap();
        assert!(close(c.cosine, 1.0) && close(c.rel_l2, 0.5) && close(c.max_abs, 1.5));
    }

    #[test]
    fn zero_vectors() {
        let c = compare_tensor(&[0.0; 3], &[0.0; 3], None).unwrap();
        assert_eq!((c.rel_l2, c.max_abs, c.cosine), (0.0, 0.0, 1.0));
        // Zero reference: rel L2 is the candidate's norm; cosine 0.
        let c = compare_tensor(&[0.0, 0.0], &[3.0, 4.0], None).unwrap();
        assert_eq!((c.rel_l2, c.cosine), (5.0, 0.0));
        // Zero candidate: rel L2 1, cosine 0.
        let c = compare_tensor(&[3.0, 4.0], &[0.0, 0.0], None).unwrap();
        assert_eq!((c.rel_l2, c.cosine), (1.0, 0.0));
        assert!(compare_tensor(&[1.0], &[1.0, 2.0], None).is_none());
    }

    #[test]
    fn lsb_binning_edges() {
        let bins: Vec<usize> =
            [0, 1, 2, 3, 4, 7, 8, 15, 16, 1000].iter().map(|&l| LsbHistogram::bin_of(l)).collect();
        assert_eq!(bins, [0, 1, 2, 3, 4, 4, 5, 5, 6, 6]);
        // Scale 0.5: errors 0.24 (0.48 LSB → 0), 0.25 (0.5 LSB → 1, ties up), 0.74 (1.48 → 1),
        // 1.75 (3.5 → 4), 3.5 (7 → 7), 4.0 (8), 100 (200), NaN.
        let r = [0.0f32; 8];
        let a = [0.24f32, -0.25, 0.74, 1.75, -3.5, 4.0, 100.0, f32::NAN];
        let c = compare_tensor(&r, &a, Some(0.5)).unwrap();
        let h = c.lsb.unwrap();
        // 0.24 and 0.74 are not exact in f32: 0.24f32 < 0.24 and 0.74f32 > 0.74 keep them in
        // their bins all the same.
        assert_eq!(h.bins, [1, 2, 0, 0, 2, 1, 1]);
        assert_eq!((h.nonfinite, h.max_lsb), (1, 200));
        // No or invalid scale: no histogram.
        assert!(compare_tensor(&r, &a, None).unwrap().lsb.is_none());
        assert!(compare_tensor(&r, &a, Some(0.0)).unwrap().lsb.is_none());
    }

    fn map(entries: &[(&str, Vec<usize>, Vec<f32>)]) -> TensorMap {
        entries
            .iter()
            .map(|(n, s, d)| (n.to_string(), Tensor { shape: s.clone(), data: d.clone() }))
            .collect()
    }

    #[test]
    fn maps_in_stage_order_with_problems() {
        let reference = map(&[
            ("zzz.extra", vec![1], vec![1.0]),
            ("mfa.out", vec![2], vec![1.0, 2.0]),
            ("camera.depth", vec![2], vec![0.5, 0.5]),
            ("pool.bev", vec![2], vec![1.0, 1.0]),
        ]);
        let candidate = map(&[
            ("mfa.out", vec![2], vec![1.0, 2.0]),
            ("camera.depth", vec![1, 2], vec![0.5, 0.5]),
            ("head.heatmap", vec![1], vec![0.0]),
        ]);
        let scales: BTreeMap<String, f64> = [("mfa.out".to_string(), 0.1)].into_iter().collect();
        let rows = compare_tensor_maps(&reference, &candidate, Some(&scales));
        let names: Vec<_> = rows.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["camera.depth", "pool.bev", "mfa.out", "head.heatmap", "zzz.extra"]);
        assert!(matches!(rows[0].result, Err(RowProblem::ShapeMismatch { .. })));
        assert_eq!(rows[1].result, Err(RowProblem::MissingInCandidate));
        let mfa = rows[2].result.as_ref().unwrap();
        assert_eq!((mfa.rel_l2, mfa.lsb.as_ref().unwrap().bins[0]), (0.0, 2));
        assert!(close(mfa.cosine, 1.0));
        assert_eq!(rows[3].result, Err(RowProblem::MissingInReference));
        let text = FidelityReport { precision: Precision::Int8, scenes: "t".into(), rows, detections: None }
            .to_text();
        assert!(text.contains("missing in the candidate") && text.contains("LSB 0"), "{text}");
    }

    fn det(label: u8, score: f32, x: f32, y: f32) -> Detection {
        Detection {
            label,
            score,
            center_m: [x, y, 0.0],
            size_m: [1.0; 3],
            yaw_rad: 0.0,
            velocity_mps: [0.0; 2],
        }
    }

    #[test]
    fn matcher_rules() {
        let rule = MatchRule::default();
        // Empty lists: nothing to match, ratio 1.
        let m = match_detections(&[], &[], &rule);
        assert_eq!((m.total, m.matched, m.ratio), (0, 0, 1.0));
        // Exactly 0.5 m matches (inclusive); the next f32 beyond does not; z does not count.
        let r = [det(1, 0.9, 0.0, 0.0)];
        let mut c = det(1, 0.1, 0.5, 0.0);
        c.center_m[2] = 10.0;
        assert_eq!(match_detections(&r, &[c], &rule).matched, 1);
        let beyond = det(1, 0.9, f32::from_bits(0.5f32.to_bits() + 1), 0.0);
        assert_eq!(match_detections(&r, &[beyond], &rule).matched, 0);
        // The distance is Euclidean in (x, y): 0.5 m along y matches, (0.375, 0.375) (0.53 m)
        // does not although each component is below 0.5 m.
        assert_eq!(match_detections(&r, &[det(1, 0.5, 0.0, -0.5)], &rule).matched, 1);
        assert_eq!(match_detections(&r, &[det(1, 0.5, 0.375, 0.375)], &rule).matched, 0);
        // Class mismatch.
        let m = match_detections(&r, &[det(2, 0.9, 0.0, 0.0)], &rule);
        assert_eq!((m.total, m.matched, m.ratio, m.unmatched.clone()), (1, 0, 0.0, vec![0]));
        // Scores at or below 0.3 are not to be matched.
        let m = match_detections(&[det(1, 0.3, 0.0, 0.0), det(1, 0.1, 5.0, 5.0)], &[], &rule);
        assert_eq!((m.total, m.ratio), (0, 1.0));
    }

    #[test]
    fn unmatched_references_are_counted_by_their_nearest_same_label_candidate() {
        let rule = MatchRule::default();
        let r =
            [det(0, 0.9, 0.0, 0.0), det(1, 0.8, 10.0, 0.0), det(2, 0.7, 20.0, 0.0), det(3, 0.6, 30.0, 0.0)];
        let c = [
            det(0, 0.9, 0.0, 1.0),  // 1 m: near (2× inclusive)
            det(1, 0.9, 11.5, 0.0), // 1.5 m: within 4×
            det(2, 0.9, 22.5, 0.0), // 2.5 m: farther
            det(0, 0.9, 30.0, 0.1), // label 0 beside the label-3 reference: it has none
        ];
        let m = match_detections(&r, &c, &rule);
        assert_eq!(m.matched, 0);
        assert_eq!(m.misses, MissDistances { near: 1, within_4x: 1, farther: 2 });
        // A candidate already matched to another reference still counts as the nearest.
        let r = [det(0, 0.9, 0.0, 0.0), det(0, 0.8, 0.6, 0.0)];
        let m = match_detections(&r, &[det(0, 0.9, 0.1, 0.0)], &rule);
        assert_eq!((m.matched, m.misses), (1, MissDistances { near: 1, within_4x: 0, farther: 0 }));
    }

    #[test]
    fn matcher_is_greedy_one_to_one_by_score_then_distance() {
        let rule = MatchRule::default();
        // Two references near one candidate: the higher score takes it, the other is unmatched.
        let r = [det(0, 0.5, 0.0, 0.0), det(0, 0.8, 0.2, 0.0)];
        let m = match_detections(&r, &[det(0, 0.9, 0.1, 0.0)], &rule);
        assert_eq!((m.matched, m.unmatched.clone()), (1, vec![0]));
        assert_eq!((m.pairs[0].0, m.pairs[0].1), (1, 0));
        // The nearest candidate is taken; the second reference gets the remaining one.
        let c = [det(0, 0.2, 0.4, 0.0), det(0, 0.2, 0.25, 0.0)];
        let m = match_detections(&r, &c, &rule);
        assert_eq!(m.matched, 2);
        assert_eq!(m.pairs.iter().map(|p| (p.0, p.1)).collect::<Vec<_>>(), [(1, 1), (0, 0)]);
        assert_eq!(m.ratio, 1.0);
        // NaN positions match nothing.
        let m = match_detections(&r, &[det(0, 0.9, f32::NAN, 0.0)], &rule);
        assert_eq!(m.matched, 0);
    }

    fn row(name: &str, rel_l2: f64, cosine: f64) -> StageRow {
        StageRow {
            name: name.into(),
            result: Ok(TensorComparison { count: 1, rel_l2, max_abs: 0.0, cosine, ref_norm: 1.0, lsb: None }),
        }
    }

    #[test]
    fn check_lists_every_violation() {
        let t = Thresholds::default();
        let f16 = FidelityReport {
            precision: Precision::F16,
            scenes: "t".into(),
            rows: vec![
                row("camera.depth", 1e-3, 1.0),
                row("pool.bev", 1.1e-3, 1.0),
                row("mfa.out", f64::NAN, 1.0),
                StageRow { name: "head.heatmap".into(), result: Err(RowProblem::MissingInCandidate) },
            ],
            detections: None,
        };
        let v = t.check(&f16);
        let got: Vec<_> = v.iter().map(|v| (v.tensor.as_deref().unwrap(), v.metric)).collect();
        assert_eq!(got, [("pool.bev", "rel_l2"), ("mfa.out", "rel_l2"), ("head.heatmap", "missing")]);
        assert!(v[0].to_string().contains("pool.bev"), "{}", v[0]);

        let dm = |matched: usize| DetectionMatch {
            total: 20,
            matched,
            ratio: matched as f64 / 20.0,
            pairs: vec![],
            unmatched: vec![],
            misses: MissDistances::default(),
        };
        let mut int8 = FidelityReport {
            precision: Precision::Int8,
            scenes: "t".into(),
            rows: vec![
                row("camera.depth", 0.5, 0.5), // not checked for int8
                row("pool.bev", 0.5, 0.99),
                row("mfa.out", 0.5, 0.9899),
                row("head.heatmap", 0.5, 0.995),
            ],
            detections: Some(dm(19)), // 0.95 exactly: met
        };
        let v = t.check(&int8);
        assert_eq!(v.len(), 1);
        assert_eq!((v[0].tensor.as_deref(), v[0].metric), (Some("mfa.out"), "cosine"));
        int8.detections = Some(dm(18));
        int8.rows.retain(|r| r.name != "head.heatmap");
        let v = t.check(&int8);
        let got: Vec<_> = v.iter().map(|v| (v.tensor.clone(), v.metric)).collect();
        assert_eq!(
            got,
            [
                (Some("mfa.out".to_string()), "cosine"),
                (Some("head.heatmap*".to_string()), "missing"),
                (None, "detection_match")
            ]
        );
        int8.detections = None;
        assert!(t.check(&int8).iter().any(|v| v.tensor.is_none() && v.metric == "missing"));
        // All met.
        let ok = FidelityReport {
            precision: Precision::Int8,
            scenes: "t".into(),
            rows: vec![
                row("pool.bev", 0.1, 0.999),
                row("mfa.out", 0.1, 0.999),
                row("head.heatmap", 0.1, 1.0),
            ],
            detections: Some(dm(20)),
        };
        assert!(t.check(&ok).is_empty());
    }

    #[test]
    fn json_rendering() {
        let rep = FidelityReport {
            precision: Precision::F16,
            scenes: "tiny".into(),
            rows: vec![row("pool.bev", 1e-4, 1.0)],
            detections: None,
        };
        let v: serde_json::Value = serde_json::from_str(&rep.to_json()).unwrap();
        assert_eq!(v["precision"], "f16");
        assert_eq!(v["rows"][0]["name"], "pool.bev");
        assert_eq!(v["rows"][0]["result"]["Ok"]["rel_l2"], 1e-4);
        assert!(rep.to_text().contains("1.000e-4"), "{}", rep.to_text());
    }
}
