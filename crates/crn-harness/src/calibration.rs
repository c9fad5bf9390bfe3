//! Calibration of the int8 path: per-tensor ranges of the f32 model over calibration scenes,
//! the `calibration.json` file that carries them to the converter, and the asymmetric int8
//! activation parameters (scale, zero point) of a range (docs/calibration.md; the int8 data
//! types are docs/int8-contract.md §1).
//!
//! - [`RangeCollector`] is a [`crn_core::pipeline::Observer`]: every `stage_output` call adds its
//!   values to the statistics of that tensor name. **All cameras of a per-camera tensor are
//!   pooled** (one range per tensor, as the int8 path quantizes activations per tensor), and all
//!   frames are pooled.
//! - Per tensor it keeps the count of finite values, min, max, the mean (f64 sum in call
//!   order), the count of non-finite values (NaN, ±∞: counted, never part of the range) and,
//!   when a percentile is asked for, a streaming histogram ([`StreamingHistogram`]) from which
//!   the two-sided percentiles `p_lo`, `p_hi` are read.
//! - [`CalibrationFile`] is the serde form of `calibration.json`; [`CalibrationFile::from_json`]
//!   validates every field and returns a typed [`CalibrationError`].
//! - [`qparams_from_range`] turns a range into [`QParams`].

use std::collections::BTreeMap;
use std::path::Path;

use crn_core::config::ModelConfig;
use crn_core::pipeline::{Observer, TensorData, TensorName, TENSORS};
use crn_core::quant::{QParams, QuantError};
use serde::{Deserialize, Serialize};

/// Bins of the streaming histogram (a power of two, divisible by 4).
pub const HISTOGRAM_BINS: usize = 1 << 16;

/// Smallest half-width the histogram starts with: 2^−64 (values below it in magnitude land in
/// the two central bins; they are far below any int8 step).
const MIN_EXPONENT: i32 = -64;

/// A histogram over `[−R, R]` with [`HISTOGRAM_BINS`] equal bins, `R = 2^e` the smallest power
/// of two (≥ 2^−64) with `R ≥ |x|` for every value added so far. When a value beyond `R`
/// arrives, `R` is doubled `k` times and bins are merged in aligned groups of `2^k` (old bin `i`
/// becomes bin `B/2 − B/2^(k+1) + ⌊i / 2^k⌋`): the edges of the new bins are edges of the old
/// ones, so the counts are exactly those of a histogram built over the final `R` from the start,
/// **whatever the order of the values**. Memory: `B` u64 counters (512 KiB), independent of the
/// number of values.
///
/// Bin `i` holds `x` with `⌊x / w⌋ = i − B/2`, `w = 2R/B` (bin `i` = `[(i − B/2)·w, (i − B/2 +
/// 1)·w)`; `x = R` goes to the last bin). `x / w` is exact in f64 (a power-of-two division of an
/// f32), so the binning has no rounding.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamingHistogram {
    exponent: i32,
    bins: Vec<u64>,
    total: u64,
}

impl Default for StreamingHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamingHistogram {
    /// An empty histogram over `[−2^−64, 2^−64]`.
    pub fn new() -> Self {
        StreamingHistogram { exponent: MIN_EXPONENT, bins: vec![0; HISTOGRAM_BINS], total: 0 }
    }

    /// `R`: the half-width of the covered range.
    pub fn half_width(&self) -> f64 {
        libm_exp2(self.exponent)
    }

    /// Width of one bin, `2R / B`: the largest error of a percentile read from it.
    pub fn bin_width(&self) -> f64 {
        2.0 * self.half_width() / HISTOGRAM_BINS as f64
    }

    /// Values added.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Grows `R` to `2^exponent` (no-op when it is already that wide).
    fn grow_to(&mut self, exponent: i32) {
        if exponent <= self.exponent {
            return;
        }
        let k = (exponent - self.exponent) as u32;
        let b = HISTOGRAM_BINS;
        let mut merged = vec![0u64; b];
        if k >= usize::BITS - 1 || (1usize << k) >= b {
            // Everything collapses into the two central bins (negative half, non-negative half).
            for (i, &n) in self.bins.iter().enumerate() {
                merged[if i < b / 2 { b / 2 - 1 } else { b / 2 }] += n;
            }
        } else {
            let base = b / 2 - (b >> (k + 1));
            for (i, &n) in self.bins.iter().enumerate() {
                merged[base + (i >> k)] += n;
            }
        }
        self.bins = merged;
        self.exponent = exponent;
    }

    /// Adds finite values (non-finite values are the caller's to count; they are skipped here).
    pub fn add(&mut self, values: &[f32]) {
        let max_abs = values.iter().filter(|v| v.is_finite()).fold(0.0f32, |m, v| m.max(v.abs()));
        if max_abs > 0.0 {
            self.grow_to(exponent_covering(max_abs as f64));
        }
        let inv_w = 1.0 / self.bin_width(); // a power of two: x · inv_w is exact
        let half = (HISTOGRAM_BINS / 2) as i64;
        for &v in values.iter().filter(|v| v.is_finite()) {
            let i = ((v as f64 * inv_w).floor() as i64 + half).clamp(0, HISTOGRAM_BINS as i64 - 1);
            self.bins[i as usize] += 1;
            self.total += 1;
        }
    }

    /// Adds another histogram's counts (after growing both to the wider range).
    pub fn merge(&mut self, other: &StreamingHistogram) {
        let mut other = other.clone();
        let e = self.exponent.max(other.exponent);
        self.grow_to(e);
        other.grow_to(e);
        for (a, b) in self.bins.iter_mut().zip(&other.bins) {
            *a += b;
        }
        self.total += other.total;
    }

    /// Lower edge of bin `i`.
    fn lower_edge(&self, i: usize) -> f64 {
        (i as f64 - (HISTOGRAM_BINS / 2) as f64) * self.bin_width()
    }

    /// Bin holding the value of 1-based rank `rank` in ascending order (`1 ≤ rank ≤ total`).
    fn bin_of_rank(&self, rank: u64) -> usize {
        let mut seen = 0u64;
        for (i, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return i;
            }
        }
        HISTOGRAM_BINS - 1
    }

    /// The two-sided nearest-rank percentiles `(p_lo, p_hi)` of `percent ∈ (50, 100]`:
    /// with `n` values sorted ascending `x_(1) ≤ … ≤ x_(n)` and `k = ⌈percent/100 · n⌉`, the exact
    /// values are `p_hi = x_(k)` and `p_lo = x_(n+1−k)` (the k-th largest and the k-th smallest
    /// mirrored: negating the data swaps and negates them). The estimate is the **outer** edge of
    /// the bin holding that rank: `p_lo` its lower edge, `p_hi` its upper edge, so
    /// `exact p_lo − w < estimate p_lo ≤ exact p_lo` and `exact p_hi ≤ estimate p_hi < exact
    /// p_hi + w` with `w` the [`bin_width`](Self::bin_width). `None` when empty.
    pub fn percentiles(&self, percent: f64) -> Option<(f64, f64)> {
        let n = self.total;
        if n == 0 {
            return None;
        }
        let k = nearest_rank(percent, n);
        let lo_bin = self.bin_of_rank(n + 1 - k);
        let hi_bin = self.bin_of_rank(k);
        Some((self.lower_edge(lo_bin), self.lower_edge(hi_bin) + self.bin_width()))
    }
}

/// `k = ⌈percent/100 · n⌉` clamped to `1..=n`, computed exactly for percentages with few decimals
/// (`percent · n / 100` in f64, then a ceiling that forgives one part in 10^12 of rounding).
pub fn nearest_rank(percent: f64, n: u64) -> u64 {
    let x = percent / 100.0 * n as f64;
    let k = if (x - x.round()).abs() <= 1e-12 * x.abs().max(1.0) { x.round() } else { x.ceil() };
    (k as u64).clamp(1, n.max(1))
}

/// `2^e` exactly (e within f64's normal range).
fn libm_exp2(e: i32) -> f64 {
    f64::from_bits(((e + 1023) as u64) << 52)
}

/// Smallest `e ≥ MIN_EXPONENT` with `2^e ≥ x` (x > 0 finite).
fn exponent_covering(x: f64) -> i32 {
    let mut e = x.log2().ceil() as i32;
    while e > MIN_EXPONENT && libm_exp2(e - 1) >= x {
        e -= 1;
    }
    while libm_exp2(e) < x {
        e += 1;
    }
    e.max(MIN_EXPONENT)
}

/// Running statistics of one tensor name.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorStats {
    /// Finite values seen.
    pub count: u64,
    /// NaN and ±∞ values seen (not part of the range).
    pub nonfinite: u64,
    /// Smallest finite value (+∞ while `count = 0`).
    pub min: f32,
    /// Largest finite value (−∞ while `count = 0`).
    pub max: f32,
    /// Sum of the finite values in f64, in the order they were added.
    pub sum: f64,
    /// Histogram of the finite values, when percentiles are collected.
    pub histogram: Option<StreamingHistogram>,
}

impl TensorStats {
    /// Empty statistics; `with_histogram` keeps a [`StreamingHistogram`].
    pub fn new(with_histogram: bool) -> Self {
        TensorStats {
            count: 0,
            nonfinite: 0,
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
            sum: 0.0,
            histogram: with_histogram.then(StreamingHistogram::new),
        }
    }

    /// Adds values.
    pub fn add(&mut self, values: &[f32]) {
        for &v in values {
            if v.is_finite() {
                self.count += 1;
                self.min = self.min.min(v);
                self.max = self.max.max(v);
                self.sum += v as f64;
            } else {
                self.nonfinite += 1;
            }
        }
        if let Some(h) = &mut self.histogram {
            h.add(values);
        }
    }

    /// Adds another tensor's statistics (the sums add in `self`, `other` order). The result has
    /// a histogram only when both have one.
    pub fn merge(&mut self, other: &TensorStats) {
        self.count += other.count;
        self.nonfinite += other.nonfinite;
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
        self.sum += other.sum;
        match (&mut self.histogram, &other.histogram) {
            (Some(a), Some(b)) => a.merge(b),
            (h, _) => *h = None,
        }
    }

    /// Mean of the finite values (`None` when there is none).
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }

    /// The file record of this tensor; `p_lo`, `p_hi` from the histogram (clamped to
    /// `[min, max]`) when `percentile` is given and a histogram was kept.
    pub fn to_range(&self, name: &str, percentile: Option<f64>) -> TensorRange {
        let finite = self.count > 0;
        let p = match (percentile, &self.histogram) {
            (Some(p), Some(h)) if finite => h.percentiles(p).map(|(lo, hi)| {
                let (lo, hi) = (lo as f32, hi as f32); // bin edges are exact in f32
                (lo.clamp(self.min, self.max), hi.clamp(self.min, self.max))
            }),
            _ => None,
        };
        TensorRange {
            name: name.to_string(),
            count: self.count,
            nonfinite: self.nonfinite,
            min: finite.then_some(self.min),
            max: finite.then_some(self.max),
            mean: self.mean(),
            p_lo: p.map(|p| p.0),
            p_hi: p.map(|p| p.1),
            histogram_bin_width: match (&self.histogram, p) {
                (Some(h), Some(_)) => Some(h.bin_width()),
                _ => None,
            },
        }
    }
}

/// An [`Observer`] recording [`TensorStats`] per tensor name, all cameras and all frames pooled.
#[derive(Clone, Debug)]
pub struct RangeCollector {
    percentile: Option<f64>,
    stats: BTreeMap<String, TensorStats>,
    frame_seen: Vec<&'static str>,
}

impl RangeCollector {
    /// A collector; `percentile` (in (50, 100]) keeps a histogram per tensor.
    pub fn new(percentile: Option<f64>) -> Result<Self, CalibrationError> {
        if let Some(p) = percentile {
            check_percentile(p)?;
        }
        Ok(RangeCollector { percentile, stats: BTreeMap::new(), frame_seen: Vec::new() })
    }

    /// The percentile setting.
    pub fn percentile(&self) -> Option<f64> {
        self.percentile
    }

    /// Adds values of tensor `name` (any name: stage tensors through the observer, inputs by
    /// hand).
    pub fn add(&mut self, name: &str, values: &[f32]) {
        let with_histogram = self.percentile.is_some();
        self.stats.entry(name.to_string()).or_insert_with(|| TensorStats::new(with_histogram)).add(values);
    }

    /// Statistics per tensor name.
    pub fn stats(&self) -> &BTreeMap<String, TensorStats> {
        &self.stats
    }

    /// Stage tensors handed to [`Observer::stage_output`] since the last call (each name once,
    /// in first-seen order): a caller uses it to add the inputs a frame read but did not produce.
    pub fn take_frame_outputs(&mut self) -> Vec<&'static str> {
        std::mem::take(&mut self.frame_seen)
    }

    /// The records of every tensor seen: stage tensors in production order
    /// ([`crn_core::pipeline::TENSORS`]), then any other names alphabetically.
    pub fn ranges(&self) -> Vec<TensorRange> {
        let mut out: Vec<TensorRange> = TENSORS
            .iter()
            .filter_map(|t| self.stats.get(t.name()).map(|s| s.to_range(t.name(), self.percentile)))
            .collect();
        for (name, s) in &self.stats {
            if TensorName::from_name(name).is_none() {
                out.push(s.to_range(name, self.percentile));
            }
        }
        out
    }

    /// The calibration file of this collector's ranges.
    pub fn to_file(&self, cfg: &ModelConfig, frames: usize, source: &str) -> CalibrationFile {
        CalibrationFile {
            format: FORMAT_NAME.to_string(),
            version: FORMAT_VERSION,
            config: cfg.name.to_string(),
            fingerprint: Some(format!("{:016x}", cfg.fingerprint())),
            frames,
            source: source.to_string(),
            percentile: self.percentile,
            histogram_bins: self.percentile.map(|_| HISTOGRAM_BINS),
            tensors: self.ranges(),
        }
    }
}

impl Observer for RangeCollector {
    fn stage_output(&mut self, name: TensorName, _camera: Option<usize>, data: TensorData<'_>) {
        if !self.frame_seen.contains(&name.name()) {
            self.frame_seen.push(name.name());
        }
        match data {
            TensorData::F32(d) => self.add(name.name(), d),
            TensorData::I8(..) | TensorData::F16(_) => {
                self.add(name.name(), &data.iter().collect::<Vec<f32>>())
            }
        }
    }
    fn wants_layers(&self) -> bool {
        true
    }
    fn layer_output(&mut self, name: &str, data: &[f32]) {
        self.add(name, data);
    }
}

/// `format` of a calibration file.
pub const FORMAT_NAME: &str = "crn-calibration";
/// `version` this harness writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// One tensor's record in `calibration.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TensorRange {
    /// Tensor name (`camera.context`, `pool.bev`, …).
    pub name: String,
    /// Finite values seen (all cameras, all frames).
    pub count: u64,
    /// Non-finite values seen (not part of the range).
    pub nonfinite: u64,
    /// Smallest finite value (`null` when `count = 0`).
    pub min: Option<f32>,
    /// Largest finite value (`null` when `count = 0`).
    pub max: Option<f32>,
    /// Mean of the finite values (`null` when `count = 0`).
    pub mean: Option<f64>,
    /// Lower percentile estimate (`null` without a percentile setting or values).
    pub p_lo: Option<f32>,
    /// Upper percentile estimate (`null` without a percentile setting or values).
    pub p_hi: Option<f32>,
    /// Bin width of the histogram the percentiles were read from: their largest error.
    pub histogram_bin_width: Option<f64>,
}

impl TensorRange {
    /// The range to quantize: `[p_lo, p_hi]` when present and `use_percentile`, else
    /// `[min, max]`; `None` when the tensor had no finite value.
    pub fn range(&self, use_percentile: bool) -> Option<(f32, f32)> {
        match (use_percentile, self.p_lo, self.p_hi) {
            (true, Some(lo), Some(hi)) => Some((lo, hi)),
            _ => Some((self.min?, self.max?)),
        }
    }
}

/// `calibration.json` (docs/calibration.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// [`FORMAT_VERSION`].
    pub version: u32,
    /// Configuration name.
    pub config: String,
    /// `ModelConfig::fingerprint` as 16 hex digits, of the configuration the ranges were
    /// measured with (top-k and temporal mode applied).
    pub fingerprint: Option<String>,
    /// Frames run.
    pub frames: usize,
    /// Where the frames came from (free text: `synthetic seed 0`, an input directory, …).
    pub source: String,
    /// Percentile setting in (50, 100], or `null` for min/max only.
    pub percentile: Option<f64>,
    /// Histogram bins per tensor ([`HISTOGRAM_BINS`]) when a percentile was collected.
    pub histogram_bins: Option<usize>,
    /// One record per tensor, stage tensors in production order.
    pub tensors: Vec<TensorRange>,
}

/// Errors of reading, validating and using a calibration file.
#[derive(Debug)]
pub enum CalibrationError {
    /// File system error.
    Io(std::io::Error),
    /// Not valid JSON, or not the shape of a calibration file.
    Json(String),
    /// `format` is not [`FORMAT_NAME`].
    Format(String),
    /// A `version` this harness does not read.
    Version(u32),
    /// A percentile setting outside (50, 100] or not finite.
    Percentile(f64),
    /// The same tensor name twice.
    DuplicateTensor(String),
    /// An empty tensor name.
    EmptyName,
    /// A record whose fields contradict each other.
    Invalid {
        /// Tensor name.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// The file was measured with another configuration.
    ConfigMismatch {
        /// Configuration (name, fingerprint) expected.
        expected: String,
        /// What the file says.
        found: String,
    },
    /// A tensor the caller needs is not in the file.
    MissingTensor(String),
    /// The range cannot be quantized (a scale that is not a positive finite f32).
    Quant(QuantError),
}

impl std::fmt::Display for CalibrationError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibrationError::Io(e) => write!(f, "{e}"),
            CalibrationError::Json(e) => write!(f, "not a calibration file: {e}"),
            CalibrationError::Format(s) => write!(f, "format {s:?}, expected {FORMAT_NAME:?}"),
            CalibrationError::Version(v) => {
                write!(f, "calibration format version {v}, this build reads {FORMAT_VERSION}")
            }
            CalibrationError::Percentile(p) => write!(f, "percentile {p}: expected a value in (50, 100]"),
            CalibrationError::DuplicateTensor(n) => write!(f, "tensor {n} appears twice"),
            CalibrationError::EmptyName => write!(f, "a tensor record has an empty name"),
            CalibrationError::Invalid { tensor, reason } => write!(f, "tensor {tensor}: {reason}"),
            CalibrationError::ConfigMismatch { expected, found } => {
                write!(f, "calibrated for {found}, expected {expected}")
            }
            CalibrationError::MissingTensor(n) => write!(f, "tensor {n} is not in the calibration file"),
            CalibrationError::Quant(e) => write!(f, "range not quantizable: {e:?}"),
        }
    }
}

impl std::error::Error for CalibrationError {}

/// Checks a percentile setting: finite, in (50, 100].
pub fn check_percentile(p: f64) -> Result<(), CalibrationError> {
    if p.is_finite() && p > 50.0 && p <= 100.0 {
        Ok(())
    } else {
        Err(CalibrationError::Percentile(p))
    }
}

impl CalibrationFile {
    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Writes the file.
    pub fn write(&self, path: &Path) -> Result<(), CalibrationError> {
        std::fs::write(path, self.to_json() + "\n").map_err(CalibrationError::Io)
    }

    /// Parses and validates ([`CalibrationFile::validate`]).
    pub fn from_json(text: &str) -> Result<Self, CalibrationError> {
        let f: CalibrationFile =
            serde_json::from_str(text).map_err(|e| CalibrationError::Json(e.to_string()))?;
        f.validate()?;
        Ok(f)
    }

    /// Reads, parses and validates a file.
    pub fn read(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(CalibrationError::Io)?;
        Self::from_json(&text)
    }

    /// Every rule a written file satisfies: the format name and version; a valid percentile
    /// setting; unique non-empty names; per record: `count = 0` ⇔ min, max, mean are `null`;
    /// otherwise all finite with `min ≤ mean ≤ max` (mean within its f64 rounding); `p_lo`,
    /// `p_hi` present exactly when the file has a percentile and the record has values, then
    /// finite with `min ≤ p_lo ≤ p_hi ≤ max`.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        if self.format != FORMAT_NAME {
            return Err(CalibrationError::Format(self.format.clone()));
        }
        if self.version != FORMAT_VERSION {
            return Err(CalibrationError::Version(self.version));
        }
        if let Some(p) = self.percentile {
            check_percentile(p)?;
        }
        let mut names = std::collections::BTreeSet::new();
        for t in &self.tensors {
            if t.name.is_empty() {
                return Err(CalibrationError::EmptyName);
            }
            if !names.insert(t.name.as_str()) {
                return Err(CalibrationError::DuplicateTensor(t.name.clone()));
            }
            let bad =
                |reason: &str| CalibrationError::Invalid { tensor: t.name.clone(), reason: reason.into() };
            match (t.count, t.min, t.max, t.mean) {
                (0, None, None, None) => {
                    if t.p_lo.is_some() || t.p_hi.is_some() {
                        return Err(bad("percentiles without values"));
                    }
                    continue;
                }
                (0, ..) => return Err(bad("min/max/mean given for a tensor without finite values")),
                (_, Some(lo), Some(hi), Some(mean)) => {
                    if !(lo.is_finite() && hi.is_finite() && mean.is_finite()) {
                        return Err(bad("non-finite min, max or mean"));
                    }
                    if lo > hi {
                        return Err(bad("min > max"));
                    }
                    let slack = 1e-9 * (lo.abs().max(hi.abs()) as f64);
                    if mean < lo as f64 - slack || mean > hi as f64 + slack {
                        return Err(bad("mean outside [min, max]"));
                    }
                    match (self.percentile, t.p_lo, t.p_hi) {
                        (None, None, None) => {}
                        (Some(_), Some(pl), Some(ph)) => {
                            if !(pl.is_finite() && ph.is_finite()) {
                                return Err(bad("non-finite percentile"));
                            }
                            if !(lo <= pl && pl <= ph && ph <= hi) {
                                return Err(bad("percentiles not within min ≤ p_lo ≤ p_hi ≤ max"));
                            }
                        }
                        (None, ..) => return Err(bad("percentiles in a file without a percentile setting")),
                        (Some(_), ..) => return Err(bad("p_lo and p_hi must both be given")),
                    }
                }
                _ => return Err(bad("min, max and mean must all be given when count > 0")),
            }
        }
        Ok(())
    }

    /// Checks the file was measured for `cfg` (name and, when the file has one, fingerprint).
    pub fn check_config(&self, cfg: &ModelConfig) -> Result<(), CalibrationError> {
        let fp = format!("{:016x}", cfg.fingerprint());
        let name_ok = self.config == cfg.name;
        let fp_ok = self.fingerprint.as_deref().is_none_or(|f| f == fp);
        if name_ok && fp_ok {
            Ok(())
        } else {
            Err(CalibrationError::ConfigMismatch {
                expected: format!("{} (fingerprint {fp})", cfg.name),
                found: format!(
                    "{} (fingerprint {})",
                    self.config,
                    self.fingerprint.as_deref().unwrap_or("none")
                ),
            })
        }
    }

    /// The record of `name`.
    pub fn get(&self, name: &str) -> Option<&TensorRange> {
        self.tensors.iter().find(|t| t.name == name)
    }

    /// The int8 activation parameters of tensor `name` ([`qparams_from_range`] of
    /// [`TensorRange::range`]). A tensor without finite values gets the degenerate `[0, 0]`.
    pub fn qparams(&self, name: &str, use_percentile: bool) -> Result<QParams, CalibrationError> {
        let t = self.get(name).ok_or_else(|| CalibrationError::MissingTensor(name.to_string()))?;
        let (lo, hi) = t.range(use_percentile).unwrap_or((0.0, 0.0));
        qparams_from_range(lo, hi)
    }
}

/// Asymmetric int8 parameters (`real = scale·(q − zero_point)`, int8-contract §1) covering
/// `[lo, hi]`. The contract fixes the representation, not this choice; the rule here
/// (docs/calibration.md, TFLite's scheme with this crate's rounding) is:
///
/// 1. widen the range to hold 0: `lo' = min(lo, 0)`, `hi' = max(hi, 0)` (real 0 must be a grid
///    point: zero padding reads the zero point, ReLU clamps at it);
/// 2. `scale = (hi' − lo') / 255` in f64, rounded to f32; a degenerate range (`hi' = lo' = 0`)
///    gets `scale = 1` (every value is 0 and quantizes to the zero point);
/// 3. `zero_point = clamp(⌊−128 − lo'/scale + ½⌋, −128, 127)` in f64 with the f32 scale (ties
///    toward +∞, as every host rounding of the contract).
///
/// So an all-positive range has zero point −128, an all-negative one 127. Errors: a bound that
/// is not finite or `lo > hi` ([`CalibrationError::Invalid`]), a scale that is not a positive
/// finite f32 ([`CalibrationError::Quant`]; ranges beyond ~8.7·10^40 or below ~3·10^−43 wide).
pub fn qparams_from_range(lo: f32, hi: f32) -> Result<QParams, CalibrationError> {
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return Err(CalibrationError::Invalid {
            tensor: String::new(),
            reason: format!("range [{lo}, {hi}] is not a finite interval"),
        });
    }
    let (lo, hi) = (f64::from(lo.min(0.0)), f64::from(hi.max(0.0)));
    let scale = if hi > lo { ((hi - lo) / 255.0) as f32 } else { 1.0 };
    let zp = (-128.0 - lo / f64::from(scale) + 0.5).floor().clamp(-128.0, 127.0) as i32;
    QParams::new(scale, zp).map_err(CalibrationError::Quant)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact nearest-rank percentiles by sorting (the definition the histogram estimates).
    fn exact(values: &[f32], percent: f64) -> (f32, f32) {
        let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f32::total_cmp);
        let n = v.len() as u64;
        let k = nearest_rank(percent, n) as usize;
        (v[v.len() - k], v[k - 1])
    }

    #[test]
    fn nearest_rank_by_hand() {
        assert_eq!(nearest_rank(100.0, 10), 10);
        assert_eq!(nearest_rank(90.0, 10), 9); // 9.0 exactly, not 10
        assert_eq!(nearest_rank(95.0, 10), 10); // 9.5 → 10
        assert_eq!(nearest_rank(99.99, 10_000), 9999);
        assert_eq!(nearest_rank(99.99, 10_001), 10_000); // ⌈9999.9999⌉
        assert_eq!(nearest_rank(60.0, 1), 1);
    }

    #[test]
    fn stats_min_max_mean_and_nonfinite() {
        let mut s = TensorStats::new(false);
        s.add(&[1.0, -2.0, f32::NAN, 4.0]);
        s.add(&[f32::INFINITY, 0.5, f32::NEG_INFINITY]);
        assert_eq!((s.count, s.nonfinite, s.min, s.max), (4, 3, -2.0, 4.0));
        assert_eq!(s.mean(), Some(3.5 / 4.0));
        let r = s.to_range("t", None);
        assert_eq!((r.min, r.max, r.p_lo, r.p_hi), (Some(-2.0), Some(4.0), None, None));
        // Only non-finite values: no range, no poisoning.
        let mut z = TensorStats::new(true);
        z.add(&[f32::NAN, f32::INFINITY]);
        let r = z.to_range("z", Some(99.0));
        assert_eq!((r.count, r.nonfinite, r.min, r.max, r.mean, r.p_lo), (0, 2, None, None, None, None));
    }

    #[test]
    fn histogram_percentiles_bracket_the_exact_values() {
        // 1..=100: p_hi of 90 % is x_(90) = 90, p_lo is x_(11) = 11.
        let v: Vec<f32> = (1..=100).map(|i| i as f32).collect();
        assert_eq!(exact(&v, 90.0), (11.0, 90.0));
        let mut h = StreamingHistogram::new();
        h.add(&v);
        // R = 128, w = 256 / 65536 = 2^-8: the integers sit on bin edges, so the lower edge
        // is exact and the upper edge is one bin above.
        assert_eq!(h.half_width(), 128.0);
        assert_eq!(h.bin_width(), 1.0 / 256.0);
        assert_eq!(h.percentiles(90.0), Some((11.0, 90.0 + 1.0 / 256.0)));
        assert_eq!(h.percentiles(100.0), Some((1.0, 100.0 + 1.0 / 256.0)));
        // Clamped to [min, max] in the record.
        let mut s = TensorStats::new(true);
        s.add(&v);
        let r = s.to_range("v", Some(100.0));
        assert_eq!((r.p_lo, r.p_hi), (Some(1.0), Some(100.0)));
        let r = s.to_range("v", Some(90.0));
        assert_eq!((r.p_lo, r.p_hi), (Some(11.0), Some(90.0 + 1.0 / 256.0)));
        assert_eq!(r.histogram_bin_width, Some(1.0 / 256.0));
    }

    #[test]
    fn histogram_negative_values_and_small_magnitudes() {
        // A tiny negative value must fall below zero, not into the bin [0, w).
        let mut h = StreamingHistogram::new();
        h.add(&[-1e-30, 1.0]);
        let (lo, hi) = h.percentiles(100.0).unwrap();
        assert!(lo < 0.0 && lo >= -h.bin_width(), "{lo}");
        assert_eq!(hi, 1.0); // x = R goes to the last bin, upper edge R
                             // Zeros only: R stays 2^-64, percentiles bracket 0.
        let mut z = StreamingHistogram::new();
        z.add(&[0.0; 5]);
        let (lo, hi) = z.percentiles(99.0).unwrap();
        assert!(lo == 0.0 && hi > 0.0 && hi <= z.bin_width());
    }

    #[test]
    fn histogram_growth_is_order_independent_and_merges() {
        let mut rng = crate::rng::Rng::new(7);
        let a: Vec<f32> = (0..5000).map(|_| (rng.normal() * 0.01) as f32).collect();
        let b: Vec<f32> = (0..5000).map(|_| (rng.normal() * 30.0) as f32).collect();
        let (mut h1, mut h2, mut h3, mut h4) = (
            StreamingHistogram::new(),
            StreamingHistogram::new(),
            StreamingHistogram::new(),
            StreamingHistogram::new(),
        );
        h1.add(&a);
        h1.add(&b); // grows after a
        h2.add(&b);
        h2.add(&a); // no growth
        h3.add(&a);
        h4.add(&b);
        h3.merge(&h4);
        assert_eq!(h1, h2);
        assert_eq!(h1, h3);
        let all: Vec<f32> = a.iter().chain(&b).copied().collect();
        for p in [99.99, 99.9, 99.0, 90.0, 75.0, 100.0] {
            let (elo, ehi) = exact(&all, p);
            let (lo, hi) = h1.percentiles(p).unwrap();
            let w = h1.bin_width();
            assert!(lo <= elo as f64 && lo > elo as f64 - w, "p {p}: lo {lo} vs exact {elo}");
            assert!(hi >= ehi as f64 && hi < ehi as f64 + w, "p {p}: hi {hi} vs exact {ehi}");
        }
    }

    #[test]
    fn collector_pools_cameras_and_calls() {
        let mut c = RangeCollector::new(Some(100.0)).unwrap();
        c.stage_output(TensorName::CameraDepth, Some(0), [0.25, 0.5][..].into());
        c.stage_output(TensorName::CameraDepth, Some(1), [-1.0, 0.75][..].into());
        c.stage_output(TensorName::PoolBev, None, [3.0][..].into());
        assert_eq!(c.take_frame_outputs(), vec!["camera.depth", "pool.bev"]);
        c.stage_output(TensorName::CameraDepth, Some(0), [2.0, f32::NAN][..].into());
        c.add("camera.neck", &[7.0]);
        let r = c.ranges();
        let names: Vec<_> = r.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["camera.neck", "camera.depth", "pool.bev"]); // production order
        let d = &r[1];
        assert_eq!((d.count, d.nonfinite, d.min, d.max), (5, 1, Some(-1.0), Some(2.0)));
        assert_eq!(d.mean, Some((0.25 + 0.5 - 1.0 + 0.75 + 2.0) / 5.0));
        assert_eq!((d.p_lo, d.p_hi), (Some(-1.0), Some(2.0)));
        assert!(RangeCollector::new(Some(50.0)).is_err());
        assert!(RangeCollector::new(Some(100.5)).is_err());
        assert!(RangeCollector::new(Some(f64::NAN)).is_err());
    }

    #[test]
    fn stats_merge_equals_one_pass() {
        let (x, y) = ([1.0f32, -3.0, 2.5], [f32::NAN, 10.0, -0.5]);
        let (mut a, mut b, mut ab) = (TensorStats::new(true), TensorStats::new(true), TensorStats::new(true));
        a.add(&x);
        b.add(&y);
        ab.add(&x);
        ab.add(&y);
        a.merge(&b);
        assert_eq!(a, ab);
    }

    fn sample_file() -> CalibrationFile {
        let mut c = RangeCollector::new(Some(99.0)).unwrap();
        c.stage_output(TensorName::PoolBev, None, [0.0, 1.0, 2.0, -4.0][..].into());
        c.stage_output(TensorName::MfaOut, None, [f32::NAN][..].into());
        c.to_file(&crn_core::config::TINY, 1, "test")
    }

    #[test]
    fn json_round_trip() {
        let f = sample_file();
        let back = CalibrationFile::from_json(&f.to_json()).unwrap();
        assert_eq!(back, f);
        assert_eq!(back.get("mfa.out").unwrap().min, None);
        back.check_config(&crn_core::config::TINY).unwrap();
        assert!(matches!(
            back.check_config(&crn_core::config::CRN_R18),
            Err(CalibrationError::ConfigMismatch { .. })
        ));
        let path = std::env::temp_dir().join(format!("crn-calib-{}.json", std::process::id()));
        f.write(&path).unwrap();
        assert_eq!(CalibrationFile::read(&path).unwrap(), f);
        std::fs::remove_file(&path).ok();
    }

    #[test]
    fn validation_errors_are_typed() {
        let check = |edit: &dyn Fn(&mut CalibrationFile)| {
            let mut f = sample_file();
            edit(&mut f);
            CalibrationFile::from_json(&f.to_json()).unwrap_err()
        };
        assert!(matches!(check(&|f| f.format = "x".into()), CalibrationError::Format(_)));
        assert!(matches!(check(&|f| f.version = 2), CalibrationError::Version(2)));
        assert!(matches!(check(&|f| f.percentile = Some(40.0)), CalibrationError::Percentile(_)));
        assert!(matches!(
            check(&|f| f.tensors.push(f.tensors[0].clone())),
            CalibrationError::DuplicateTensor(n) if n == "pool.bev"
        ));
        assert!(matches!(check(&|f| f.tensors[0].name.clear()), CalibrationError::EmptyName));
        let invalid = |edit: &dyn Fn(&mut CalibrationFile)| match check(edit) {
            CalibrationError::Invalid { reason, .. } => reason,
            e => panic!("expected Invalid, got {e:?}"),
        };
        invalid(&|f| f.tensors[0].min = Some(5.0));
        invalid(&|f| f.tensors[0].mean = Some(100.0));
        invalid(&|f| f.tensors[0].p_hi = None);
        invalid(&|f| f.tensors[0].p_lo = Some(-10.0));
        invalid(&|f| f.tensors[0].max = None);
        invalid(&|f| f.tensors[1].min = Some(0.0)); // count 0 with a min
        invalid(&|f| f.percentile = None); // records still carry percentiles
        assert!(matches!(CalibrationFile::from_json("{"), Err(CalibrationError::Json(_))));
        assert!(matches!(CalibrationFile::from_json("{\"format\": 1}"), Err(CalibrationError::Json(_))));
    }

    #[test]
    fn qparams_hand_worked() {
        // [−1, 3]: scale 4/255; −128 + 1/(4/255) = −64.25 → −64.
        let q = qparams_from_range(-1.0, 3.0).unwrap();
        assert_eq!((q.scale, q.zero_point), ((4.0f64 / 255.0) as f32, -64));
        assert_eq!(q.quantize(0.0), -64);
        assert_eq!(q.quantize(3.0), 127);
        assert_eq!(q.quantize(-1.0), -128); // −63.75 → −64 steps below the zero point
                                            // [0, 0]: degenerate, scale 1, zero at −128.
        let q = qparams_from_range(0.0, 0.0).unwrap();
        assert_eq!((q.scale, q.zero_point), (1.0, -128));
        // All positive: widened to [0, hi]; zero point −128.
        let q = qparams_from_range(0.5, 2.55).unwrap();
        assert_eq!((q.scale, q.zero_point), ((2.55f64 / 255.0) as f32, -128));
        assert_eq!(qparams_from_range(0.0, 2.55).unwrap(), q);
        // All negative: zero point 127.
        let q = qparams_from_range(-2.0, -1.0).unwrap();
        assert_eq!((q.scale, q.zero_point), ((2.0f64 / 255.0) as f32, 127));
        // A tie: [−1, 509] has scale 2 exactly and −128 + 0.5 = −127.5 → −127 (toward +∞).
        let q = qparams_from_range(-1.0, 509.0).unwrap();
        assert_eq!((q.scale, q.zero_point), (2.0, -127));
        // Symmetric [−127.5, 127.5]: scale 1, −128 + 127.5 = −0.5 → 0 (toward +∞).
        let q = qparams_from_range(-127.5, 127.5).unwrap();
        assert_eq!((q.scale, q.zero_point), (1.0, 0));
        assert!(qparams_from_range(1.0, -1.0).is_err());
        assert!(qparams_from_range(f32::NAN, 1.0).is_err());
        assert!(matches!(qparams_from_range(0.0, 1e-44), Err(CalibrationError::Quant(_))));
    }

    #[test]
    fn file_qparams_uses_percentiles_when_asked() {
        let f = sample_file();
        let t = f.get("pool.bev").unwrap();
        assert_eq!(t.range(false), Some((-4.0, 2.0)));
        let q = f.qparams("pool.bev", false).unwrap();
        assert_eq!(q, qparams_from_range(-4.0, 2.0).unwrap());
        assert_eq!(f.qparams("mfa.out", true).unwrap(), qparams_from_range(0.0, 0.0).unwrap());
        assert!(matches!(f.qparams("nope", false), Err(CalibrationError::MissingTensor(_))));
    }
}
