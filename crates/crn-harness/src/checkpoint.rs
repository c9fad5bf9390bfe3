//! Host weight converter: checks a reference state_dict (CRN-SPEC §9 names) against the layer
//! manifest, folds BatchNorm into the preceding conv / linear (CRN-SPEC §10 eps), and writes the
//! engine's weight blob (`docs/blob-format.md`).

use crate::tensor::{Tensor, TensorMap};
use crn_core::weights::blob::{
    self, DType, Precision, Quant, Rounding, CRC_LEN, DATA_ALIGN, ENTRY_LEN, HEADER_LEN, MAGIC, MAX_RANK,
    VERSION,
};
use crn_core::weights::manifest::{layer_ids, layer_spec, LayerKind, LayerSpec, MFA_REF_2D, NAME_LEN};
use crn_core::ModelConfig;
use std::fmt;

/// What a state_dict tensor is to the layer that owns it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// `<conv>.weight`.
    Weight,
    /// `<conv>.bias` (only for layers with their own bias).
    Bias,
    /// `<bn>.weight` (γ).
    BnWeight,
    /// `<bn>.bias` (β).
    BnBias,
    /// `<bn>.running_mean`.
    BnMean,
    /// `<bn>.running_var`.
    BnVar,
    /// `<bn>.num_batches_tracked` (optional, unused).
    BnCount,
}

/// One tensor a reference checkpoint holds for a manifest layer.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpectedTensor {
    /// Reference state_dict name.
    pub name: String,
    /// Reference shape.
    pub shape: Vec<usize>,
    /// Its role in the layer.
    pub role: Role,
    /// The layer it belongs to.
    pub layer: LayerSpec,
}

/// Every tensor of the reference checkpoint that belongs to a manifest layer, in manifest order.
pub fn expected_tensors(cfg: &ModelConfig) -> Vec<ExpectedTensor> {
    let mut out = Vec::new();
    for id in layer_ids(cfg) {
        let spec = layer_spec(cfg, id);
        let (shape, rank) = spec.weight_shape();
        let mut push = |name: String, shape: Vec<usize>, role| {
            out.push(ExpectedTensor { name, shape, role, layer: spec.clone() });
        };
        push(format!("{}.weight", spec.name), shape[..rank].to_vec(), Role::Weight);
        if spec.has_bias {
            push(format!("{}.bias", spec.name), vec![spec.out_ch], Role::Bias);
        }
        if let Some(bn) = &spec.bn {
            let out_ch = vec![spec.out_ch];
            push(format!("{}.weight", bn.name), out_ch.clone(), Role::BnWeight);
            push(format!("{}.bias", bn.name), out_ch.clone(), Role::BnBias);
            push(format!("{}.running_mean", bn.name), out_ch.clone(), Role::BnMean);
            push(format!("{}.running_var", bn.name), out_ch, Role::BnVar);
            push(format!("{}.num_batches_tracked", bn.name), vec![], Role::BnCount);
        }
    }
    out
}

/// Names and shapes of [`expected_tensors`].
pub fn expected_state_dict(cfg: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    expected_tensors(cfg).into_iter().map(|t| (t.name, t.shape)).collect()
}

/// Result of checking a state_dict against the manifest.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CheckReport {
    /// Required tensors not in the state_dict, with the shape expected.
    pub missing: Vec<(String, Vec<usize>)>,
    /// Tensors no manifest layer uses (allowed: image backbone, MFA, head, buffers).
    pub unexpected: Vec<String>,
    /// Tensors with another shape: (name, expected, got).
    pub misshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// Tensors whose values cannot be converted (non-finite values, negative running_var, a
    /// folded value that overflows f32, a name or shape the blob cannot hold), with the reason.
    pub invalid: Vec<(String, String)>,
}

impl CheckReport {
    /// True when the state_dict converts: nothing missing, mis-shaped or invalid.
    pub fn is_ok(&self) -> bool {
        self.missing.is_empty() && self.misshaped.is_empty() && self.invalid.is_empty()
    }
}

fn dims(s: &[usize]) -> String {
    let d: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    format!("[{}]", d.join(", "))
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "state_dict check: {} missing, {} mis-shaped, {} invalid, {} unexpected (ignored)",
            self.missing.len(),
            self.misshaped.len(),
            self.invalid.len(),
            self.unexpected.len()
        )?;
        for (n, s) in &self.missing {
            writeln!(f, "  missing     {n} {}", dims(s))?;
        }
        for (n, e, g) in &self.misshaped {
            writeln!(f, "  mis-shaped  {n}: expected {}, got {}", dims(e), dims(g))?;
        }
        for (n, why) in &self.invalid {
            writeln!(f, "  invalid     {n}: {why}")?;
        }
        for n in &self.unexpected {
            writeln!(f, "  unexpected  {n}")?;
        }
        Ok(())
    }
}

impl std::error::Error for CheckReport {}

/// Checks `sd` against the manifest of `cfg`. Names are matched exactly (the reference's
/// `model.` keys, no prefix stripped). `num_batches_tracked` may be absent; when present it must
/// hold one element (PyTorch stores it with shape `[]`).
pub fn check_state_dict(cfg: &ModelConfig, sd: &TensorMap) -> CheckReport {
    let expected = expected_tensors(cfg);
    let mut report = CheckReport::default();
    for t in &expected {
        let Some(got) = sd.get(&t.name) else {
            if t.role != Role::BnCount {
                report.missing.push((t.name.clone(), t.shape.clone()));
            }
            continue;
        };
        let shape_ok = match t.role {
            Role::BnCount => got.len() == 1,
            _ => got.shape == t.shape,
        };
        if !shape_ok {
            report.misshaped.push((t.name.clone(), t.shape.clone(), got.shape.clone()));
            continue;
        }
        if t.role == Role::BnCount {
            continue;
        }
        let bad = got.data.iter().filter(|v| !v.is_finite()).count();
        if bad > 0 {
            report.invalid.push((t.name.clone(), format!("{bad} non-finite values")));
        } else if t.role == Role::BnVar && got.data.iter().any(|&v| v < 0.0) {
            report.invalid.push((t.name.clone(), "negative running variance".into()));
        }
    }
    if let Some(got) = sd.get(MFA_REF_2D) {
        check_ref_2d(cfg, got, &mut report);
    }
    let mut known: std::collections::BTreeSet<&str> = expected.iter().map(|t| t.name.as_str()).collect();
    known.insert(MFA_REF_2D);
    report.unexpected = sd.keys().filter(|k| !known.contains(k.as_str())).cloned().collect();
    report
}

/// Shape of the reference's `model.fuser.ref_2d` buffer: `[1, Y·X, 1, 1, 2]`.
pub fn ref_2d_shape(cfg: &ModelConfig) -> Vec<usize> {
    vec![1, cfg.bev_cells(), 1, 1, 2]
}

/// The reference points as the engine computes them (CRN-SPEC §13): query q = i·X + j holds
/// `(f32((j + 0.5) / X), f32((i + 0.5) / Y))`.
pub fn ref_2d_values(cfg: &ModelConfig) -> Vec<f32> {
    let mut v = Vec::with_capacity(2 * cfg.bev_cells());
    for i in 0..cfg.bev_y {
        for j in 0..cfg.bev_x {
            v.push(((j as f64 + 0.5) / cfg.bev_x as f64) as f32);
            v.push(((i as f64 + 0.5) / cfg.bev_y as f64) as f32);
        }
    }
    v
}

/// `model.fuser.ref_2d` is optional and not converted (the engine computes the points); when
/// present it must have the reference shape and hold the engine's points (to 1e-6), otherwise
/// the checkpoint was made for another grid and would silently disagree.
fn check_ref_2d(cfg: &ModelConfig, got: &Tensor, report: &mut CheckReport) {
    let shape = ref_2d_shape(cfg);
    if got.shape != shape {
        report.misshaped.push((MFA_REF_2D.into(), shape, got.shape.clone()));
        return;
    }
    let want = ref_2d_values(cfg);
    let far =
        |g: f32, w: f32| matches!((g - w).abs().partial_cmp(&1e-6), None | Some(std::cmp::Ordering::Greater));
    let bad = got.data.iter().zip(&want).filter(|(g, w)| far(**g, **w)).count();
    if bad > 0 {
        report.invalid.push((
            MFA_REF_2D.into(),
            format!("{bad} values differ from ((j + 0.5)/X, (i + 0.5)/Y), the points the engine uses"),
        ));
    }
}

/// The decimal eps the reference uses: its BN eps is a Python float literal (1e-5, 1e-3),
/// which the manifest stores as the nearest f32; the shortest decimal form recovers it.
fn reference_eps(eps: f32) -> f64 {
    eps.to_string().parse().unwrap_or(f64::from(eps))
}

/// Output channel of flat weight element `i` of `spec`: dim 0 for conv and linear, dim 1 for
/// a transposed conv (`[in, out, k, k]`).
fn out_channel(spec: &LayerSpec, i: usize) -> usize {
    let (shape, rank) = spec.weight_shape();
    let inner: usize = shape[1..rank].iter().product();
    match spec.kind {
        LayerKind::ConvTranspose2d { k } => (i / (k * k)) % spec.out_ch,
        LayerKind::Conv2d { .. } | LayerKind::Linear | LayerKind::LayerNorm => i / inner.max(1),
        // Never folded (no BN); the row index.
        LayerKind::Embedding => i / inner.max(1),
    }
}

fn lookup<'m>(sd: &'m TensorMap, module: &str, suffix: &str) -> Result<&'m Tensor, CheckReport> {
    let name = format!("{module}.{suffix}");
    sd.get(&name).ok_or_else(|| CheckReport { missing: vec![(name, Vec::new())], ..CheckReport::default() })
}

/// Folds every layer's BN into its weight and bias. In f64, rounded once to f32:
/// `s = γ / sqrt(var + eps)`, `w'[o, …] = w[o, …]·s[o]` (o on dim 1 for a transposed conv),
/// `b' = (b − mean)·s + β` (b = 0 when the conv has no bias). A layer without BN keeps its
/// tensors; LayerNorm (γ, β) and embeddings are copied unchanged. The result holds
/// `<name>.weight` and `<name>.bias` for every layer and nothing else (an embedding, which has
/// no bias, gets a zero `<name>.bias` the engine never reads; `model.fuser.ref_2d` is dropped).
pub fn fold(cfg: &ModelConfig, sd: &TensorMap) -> Result<TensorMap, CheckReport> {
    let mut report = check_state_dict(cfg, sd);
    if !report.is_ok() {
        return Err(report);
    }
    let mut out = TensorMap::new();
    for id in layer_ids(cfg) {
        let spec = layer_spec(cfg, id);
        // check_state_dict has proven every tensor present; `lookup` only keeps this total.
        let w = lookup(sd, &spec.name, "weight")?;
        let b = if spec.has_bias { Some(lookup(sd, &spec.name, "bias")?) } else { None };
        let bn = match &spec.bn {
            Some(bn) => Some((
                lookup(sd, &bn.name, "weight")?,
                lookup(sd, &bn.name, "bias")?,
                lookup(sd, &bn.name, "running_mean")?,
                lookup(sd, &bn.name, "running_var")?,
                reference_eps(bn.eps),
            )),
            None => None,
        };
        let bias = |o: usize| b.map_or(0.0, |b| f64::from(b.data[o]));
        let (weight, bias): (Vec<f64>, Vec<f64>) = match bn {
            None => (w.to_f64(), (0..spec.out_ch).map(bias).collect()),
            Some((gamma, beta, mean, var, eps)) => {
                let s: Vec<f64> = (0..spec.out_ch)
                    .map(|o| f64::from(gamma.data[o]) / (f64::from(var.data[o]) + eps).sqrt())
                    .collect();
                let weight = w
                    .data
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| f64::from(v) * s[out_channel(&spec, i)])
                    .collect();
                let bias = (0..spec.out_ch)
                    .map(|o| (bias(o) - f64::from(mean.data[o])) * s[o] + f64::from(beta.data[o]))
                    .collect();
                (weight, bias)
            }
        };
        for (suffix, shape, values) in
            [("weight", w.shape.clone(), weight), ("bias", vec![spec.out_ch], bias)]
        {
            let name = format!("{}.{suffix}", spec.name);
            let data: Vec<f32> = values.iter().map(|&v| v as f32).collect();
            if data.iter().any(|v| !v.is_finite()) {
                report.invalid.push((name.clone(), "folded value not finite in f32".into()));
            }
            out.insert(name, Tensor { shape, data });
        }
    }
    if report.is_ok() {
        Ok(out)
    } else {
        Err(report)
    }
}

/// Why a tensor cannot go into a blob.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlobWriteError {
    /// Tensor name.
    pub name: String,
    /// Reason.
    pub reason: String,
}

impl fmt::Display for BlobWriteError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "tensor {}: {}", self.name, self.reason)
    }
}

impl std::error::Error for BlobWriteError {}

/// One tensor queued in a [`BlobWriter`].
#[derive(Clone, Debug, PartialEq)]
pub struct WriterEntry {
    /// Name (1..=NAME_LEN bytes, no NUL).
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Shape (rank ≤ 4).
    pub shape: Vec<usize>,
    /// Quantization parameters, written as given (parse validates them).
    pub quant: Quant,
    /// Little-endian element bytes.
    pub data: Vec<u8>,
}

/// Low-level blob writer. The header fields are public so tests can forge blobs (wrong magic,
/// version, fingerprint, unknown precision); [`write_blob`] is the normal entry point.
#[derive(Clone, Debug, PartialEq)]
pub struct BlobWriter {
    /// Magic bytes.
    pub magic: [u8; 8],
    /// Format version.
    pub version: u32,
    /// Configuration fingerprint.
    pub fingerprint: u64,
    /// Raw precision byte ([`Precision`] as u8).
    pub precision: u8,
    /// Raw rounding byte ([`Rounding`] as u8).
    pub rounding: u8,
    /// Tensors in blob order.
    pub entries: Vec<WriterEntry>,
}

fn err(name: &str, reason: impl Into<String>) -> BlobWriteError {
    BlobWriteError { name: name.to_string(), reason: reason.into() }
}

fn u32_field(name: &str, v: usize, what: &str) -> Result<u32, BlobWriteError> {
    u32::try_from(v).map_err(|_| err(name, format!("{what} {v} does not fit in u32")))
}

fn align_up(v: usize, a: usize) -> usize {
    v.div_ceil(a) * a
}

impl BlobWriter {
    /// An empty blob for `cfg`.
    pub fn new(cfg: &ModelConfig, precision: Precision, rounding: Rounding) -> Self {
        BlobWriter {
            magic: MAGIC,
            version: VERSION,
            fingerprint: cfg.fingerprint(),
            precision: precision as u8,
            rounding: rounding as u8,
            entries: Vec::new(),
        }
    }

    /// Queues a tensor after checking what the format cannot represent.
    pub fn push(
        &mut self,
        name: &str,
        dtype: DType,
        shape: &[usize],
        quant: Quant,
        data: Vec<u8>,
    ) -> Result<(), BlobWriteError> {
        if name.is_empty() || name.len() > NAME_LEN || name.contains('\0') {
            return Err(err(name, format!("name must be 1..={NAME_LEN} bytes without NUL")));
        }
        if shape.len() > MAX_RANK {
            return Err(err(name, format!("rank {} above {MAX_RANK}", shape.len())));
        }
        let want = shape.iter().try_fold(dtype.size(), |n, &d| n.checked_mul(d));
        if want != Some(data.len()) {
            return Err(err(name, format!("{} data bytes for shape {}", data.len(), dims(shape))));
        }
        for &d in shape {
            u32_field(name, d, "dimension")?;
        }
        self.entries.push(WriterEntry { name: name.to_string(), dtype, shape: shape.to_vec(), quant, data });
        Ok(())
    }

    /// Queues an f32 tensor.
    pub fn push_f32(&mut self, name: &str, t: &Tensor) -> Result<(), BlobWriteError> {
        let data = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.push(name, DType::F32, &t.shape, Quant::None, data)
    }

    /// Queues an f16 tensor: every f32 value rounded once to the nearest f16 (ties to even;
    /// f32 → f16, never f64 → f16, DESIGN.md "Numbers").
    pub fn push_f16(&mut self, name: &str, t: &Tensor) -> Result<(), BlobWriteError> {
        let data = t.data.iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect();
        self.push(name, DType::F16, &t.shape, Quant::None, data)
    }

    /// The blob bytes: header, table, data (each tensor at a multiple of 64), CRC32.
    pub fn to_bytes(&self) -> Result<Vec<u8>, BlobWriteError> {
        let table_end = HEADER_LEN + self.entries.len() * ENTRY_LEN;
        let data_offset = align_up(table_end, DATA_ALIGN);
        let mut offsets = Vec::with_capacity(self.entries.len());
        let mut cursor = data_offset;
        for e in &self.entries {
            let at = align_up(cursor, DATA_ALIGN);
            offsets.push(at);
            cursor = at + e.data.len();
        }
        let total = cursor + CRC_LEN;
        u32_field("(blob)", total, "total size")?;
        u32_field("(blob)", self.entries.len(), "tensor count")?;
        let mut b = vec![0u8; total];
        let put = |b: &mut [u8], at: usize, bytes: &[u8]| b[at..at + bytes.len()].copy_from_slice(bytes);
        put(&mut b, blob::header::MAGIC, &self.magic);
        put(&mut b, blob::header::VERSION, &self.version.to_le_bytes());
        put(&mut b, blob::header::HEADER_LEN, &(HEADER_LEN as u32).to_le_bytes());
        put(&mut b, blob::header::FINGERPRINT, &self.fingerprint.to_le_bytes());
        b[blob::header::PRECISION] = self.precision;
        b[blob::header::ROUNDING] = self.rounding;
        put(&mut b, blob::header::TENSOR_COUNT, &(self.entries.len() as u32).to_le_bytes());
        put(&mut b, blob::header::TABLE_OFFSET, &(HEADER_LEN as u32).to_le_bytes());
        put(&mut b, blob::header::ENTRY_LEN, &(ENTRY_LEN as u32).to_le_bytes());
        put(&mut b, blob::header::DATA_OFFSET, &(data_offset as u32).to_le_bytes());
        put(&mut b, blob::header::TOTAL_SIZE, &(total as u32).to_le_bytes());
        for (i, (e, &at)) in self.entries.iter().zip(&offsets).enumerate() {
            use blob::entry as f;
            let base = HEADER_LEN + i * ENTRY_LEN;
            put(&mut b, base + f::NAME, e.name.as_bytes());
            b[base + f::DTYPE] = e.dtype as u8;
            b[base + f::RANK] = e.shape.len() as u8;
            for (d, &dim) in e.shape.iter().enumerate() {
                put(&mut b, base + f::SHAPE + 4 * d, &(dim as u32).to_le_bytes());
            }
            put(&mut b, base + f::DATA_OFFSET, &(at as u32).to_le_bytes());
            put(&mut b, base + f::BYTE_LEN, &(e.data.len() as u32).to_le_bytes());
            match e.quant {
                Quant::None => {}
                Quant::PerTensor { scale, zero_point } => {
                    b[base + f::QUANT] = 1;
                    put(&mut b, base + f::SCALE, &scale.to_le_bytes());
                    put(&mut b, base + f::ZERO_POINT, &zero_point.to_le_bytes());
                }
                Quant::PerChannel { axis, params } => {
                    b[base + f::QUANT] = 2;
                    b[base + f::QUANT_AXIS] = u8::try_from(axis).map_err(|_| err(&e.name, "axis"))?;
                    put(&mut b, base + f::PARAMS, &u32_field(&e.name, params, "params")?.to_le_bytes());
                }
            }
            put(&mut b, at, &e.data);
        }
        reseal(&mut b);
        Ok(b)
    }
}

/// Recomputes the CRC trailer of a blob in place (at the header's total size − 4); for tests
/// that forge fields after writing. Does nothing when the header's total size does not fit.
pub fn reseal(bytes: &mut [u8]) {
    let at = blob::header::TOTAL_SIZE;
    let Some(total) = bytes.get(at..at + 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize)
    else {
        return;
    };
    if total < HEADER_LEN + CRC_LEN || total > bytes.len() {
        return;
    }
    let crc = blob::crc32(&bytes[..total - CRC_LEN]);
    bytes[total - CRC_LEN..total].copy_from_slice(&crc.to_le_bytes());
}

/// Writes every tensor of `tensors` in the float type of `precision` (F32, or F16 rounded once
/// from the folded f32 values): the manifest's `<conv>.weight`, `<conv>.bias` first, in layer
/// order, then any other tensors sorted by name. An int8 blob needs calibration and is not
/// written here (an error).
pub fn write_blob(
    cfg: &ModelConfig,
    precision: Precision,
    rounding: Rounding,
    tensors: &TensorMap,
) -> Result<Vec<u8>, BlobWriteError> {
    let push = match precision {
        Precision::F32 => BlobWriter::push_f32,
        Precision::F16 => BlobWriter::push_f16,
        Precision::Int8 => return Err(err("(blob)", "an int8 blob is not written by write_blob")),
    };
    let mut w = BlobWriter::new(cfg, precision, rounding);
    let mut layer_names = Vec::new();
    for id in layer_ids(cfg) {
        let spec = layer_spec(cfg, id);
        layer_names.push(format!("{}.weight", spec.name));
        layer_names.push(format!("{}.bias", spec.name));
    }
    for n in &layer_names {
        if let Some(t) = tensors.get(n) {
            push(&mut w, n, t)?;
        }
    }
    for (n, t) in tensors {
        if !layer_names.contains(n) {
            push(&mut w, n, t)?;
        }
    }
    w.to_bytes()
}

/// Check, fold and write an F32 blob (rounding field: [`Rounding::SingleTiesUp`]).
pub fn convert(cfg: &ModelConfig, sd: &TensorMap) -> Result<Vec<u8>, CheckReport> {
    convert_to(cfg, sd, Precision::F32)
}

/// Check, fold (in f64, stored f32) and write a blob of a float `precision` (F32 or F16).
pub fn convert_to(cfg: &ModelConfig, sd: &TensorMap, precision: Precision) -> Result<Vec<u8>, CheckReport> {
    let folded = fold(cfg, sd)?;
    write_blob(cfg, precision, Rounding::SingleTiesUp, &folded)
        .map_err(|e| CheckReport { invalid: vec![(e.name, e.reason)], ..CheckReport::default() })
}

/// The f32 blob of `sd` with every folded tensor rounded to its f16 value (nearest even, as
/// [`BlobWriter::push_f16`] stores it) and widened back: the f16 model's weights, run with
/// f32 activations. A run of it shows what the f16 weights alone cost
/// (`crn report fidelity --precision f16 --weight-rounding`).
pub fn f32_blob_with_f16_weights(cfg: &ModelConfig, sd: &TensorMap) -> Result<Vec<u8>, CheckReport> {
    let mut folded = fold(cfg, sd)?;
    for t in folded.values_mut() {
        for v in &mut t.data {
            *v = half::f16::from_f32(*v).to_f32();
        }
    }
    write_blob(cfg, Precision::F32, Rounding::SingleTiesUp, &folded)
        .map_err(|e| CheckReport { invalid: vec![(e.name, e.reason)], ..CheckReport::default() })
}

/// Aligned host bytes for [`blob::Blob::parse`] (the harness-wide aligned buffer).
pub use crate::aligned::AlignedBuf as AlignedBlob;

#[cfg(test)]
mod tests {
    use super::*;

    /// `Blob::find` compares the raw name fields before it parses an entry: names that are
    /// prefixes of each other, a name of the field's full length, and absent names.
    #[test]
    fn blob_lookup_by_name_is_exact() {
        let long = "n".repeat(NAME_LEN);
        let names = ["a.b", "a", "a.bc", "ab", long.as_str()];
        let mut w = BlobWriter::new(&crn_core::config::TINY, Precision::F32, Rounding::SingleTiesUp);
        for (i, name) in names.iter().enumerate() {
            w.push_f32(name, &Tensor { shape: vec![1], data: vec![i as f32] }).expect("push");
        }
        let bytes = crate::aligned::AlignedBuf::new(&w.to_bytes().expect("bytes"));
        let blob =
            crn_core::weights::blob::Blob::parse(bytes.as_bytes(), &crn_core::config::TINY).expect("parse");
        for (i, name) in names.iter().enumerate() {
            assert_eq!(blob.f32(name, &[1]), Ok(&[i as f32][..]), "{name}");
        }
        let too_long = "n".repeat(NAME_LEN + 1);
        for absent in ["", "a.", "a.bcd", "b", "a\0", &long[1..], too_long.as_str()] {
            assert!(blob.find(absent).is_none(), "{absent:?}");
        }
    }
}
