//! Host tensors and safetensors I/O shared by the harness, the CLI and the tests.

use std::collections::BTreeMap;
use std::path::Path;

/// A dense row-major f32 tensor on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Elements, row-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor from a shape and data; `None` when the element count disagrees.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Option<Self> {
        (shape.iter().product::<usize>() == data.len()).then_some(Tensor { shape, data })
    }
    /// A zero tensor.
    pub fn zeros(shape: Vec<usize>) -> Self {
        let n = shape.iter().product();
        Tensor { shape, data: vec![0.0; n] }
    }
    /// Elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }
    /// True when it has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// Data widened to f64.
    pub fn to_f64(&self) -> Vec<f64> {
        self.data.iter().map(|&v| v as f64).collect()
    }
}

/// Named tensors, sorted by name (a safetensors file, a state_dict, a stage dump).
pub type TensorMap = BTreeMap<String, Tensor>;

/// Errors of safetensors I/O.
#[derive(Debug)]
pub enum IoError {
    /// File system error.
    Io(std::io::Error),
    /// The file is not valid safetensors.
    Format(String),
    /// A tensor has a dtype this harness does not read.
    Dtype {
        /// Tensor name.
        name: String,
        /// Its dtype as safetensors names it.
        dtype: String,
    },
}

impl std::fmt::Display for IoError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IoError::Io(e) => write!(f, "{e}"),
            IoError::Format(e) => write!(f, "invalid safetensors: {e}"),
            IoError::Dtype { name, dtype } => write!(f, "tensor {name}: unsupported dtype {dtype}"),
        }
    }
}

impl std::error::Error for IoError {}

impl From<std::io::Error> for IoError {
    fn from(e: std::io::Error) -> Self {
        IoError::Io(e)
    }
}

/// Parses safetensors bytes. F32 tensors are read as is; F16, BF16, F64 and integer tensors
/// are converted to f32 (checkpoints carry `num_batches_tracked` as I64).
pub fn read_safetensors_bytes(bytes: &[u8]) -> Result<TensorMap, IoError> {
    use safetensors::{Dtype, SafeTensors};
    let st = SafeTensors::deserialize(bytes).map_err(|e| IoError::Format(e.to_string()))?;
    let mut out = TensorMap::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            Dtype::F32 => raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            Dtype::F64 => raw
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            Dtype::F16 => {
                raw.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
            }
            Dtype::BF16 => {
                raw.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
            }
            Dtype::I64 => raw
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            Dtype::I32 => {
                raw.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect()
            }
            Dtype::U8 => raw.iter().map(|&v| f32::from(v)).collect(),
            other => {
                return Err(IoError::Dtype { name, dtype: format!("{other:?}") });
            }
        };
        out.insert(name, Tensor { shape: view.shape().to_vec(), data });
    }
    Ok(out)
}

/// Reads a safetensors file (see [`read_safetensors_bytes`]).
pub fn read_safetensors(path: &Path) -> Result<TensorMap, IoError> {
    let bytes = std::fs::read(path)?;
    read_safetensors_bytes(&bytes)
}

/// Serialises tensors as f32 safetensors.
pub fn write_safetensors_bytes(tensors: &TensorMap) -> Result<Vec<u8>, IoError> {
    use safetensors::tensor::TensorView;
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(n, t)| (n.clone(), t.data.iter().flat_map(|v| v.to_le_bytes()).collect(), t.shape.clone()))
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (n, b, s) in &bytes {
        let v = TensorView::new(safetensors::Dtype::F32, s.clone(), b)
            .map_err(|e| IoError::Format(e.to_string()))?;
        views.push((n.clone(), v));
    }
    safetensors::serialize(views, &None).map_err(|e| IoError::Format(e.to_string()))
}

/// Tensor data in one of the stored dtypes [`write_typed_safetensors_bytes`] writes.
#[derive(Clone, Debug, PartialEq)]
pub enum TypedData {
    /// 32-bit floats.
    F32(Vec<f32>),
    /// IEEE half floats.
    F16(Vec<half::f16>),
    /// Bytes (images, masks).
    U8(Vec<u8>),
    /// 32-bit integers (labels, ids).
    I32(Vec<i32>),
}

impl TypedData {
    fn bytes(&self) -> (safetensors::Dtype, Vec<u8>) {
        use safetensors::Dtype;
        match self {
            TypedData::F32(v) => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            TypedData::F16(v) => (Dtype::F16, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            TypedData::U8(v) => (Dtype::U8, v.clone()),
            TypedData::I32(v) => (Dtype::I32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        }
    }
}

/// Named tensors of mixed dtypes: shape and data.
pub type TypedTensorMap = BTreeMap<String, (Vec<usize>, TypedData)>;

/// Serialises tensors of mixed dtypes with optional string metadata (the safetensors
/// `__metadata__` header entry). [`read_safetensors_bytes`] reads every dtype written here.
pub fn write_typed_safetensors_bytes(
    tensors: &TypedTensorMap,
    metadata: Option<&BTreeMap<String, String>>,
) -> Result<Vec<u8>, IoError> {
    use safetensors::tensor::TensorView;
    let bytes: Vec<(String, safetensors::Dtype, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(n, (shape, data))| {
            let (dtype, b) = data.bytes();
            (n.clone(), dtype, b, shape.clone())
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (n, dtype, b, s) in &bytes {
        let v = TensorView::new(*dtype, s.clone(), b).map_err(|e| IoError::Format(format!("{n}: {e}")))?;
        views.push((n.clone(), v));
    }
    let meta = metadata.map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
    let mut out = safetensors::serialize(views, &meta).map_err(|e| IoError::Format(e.to_string()))?;
    if let Some(m) = metadata {
        sort_metadata(&mut out, m);
    }
    Ok(out)
}

/// Rewrites the `__metadata__` object of serialised safetensors bytes with its keys in sorted
/// order. `safetensors::serialize` takes the metadata as a `HashMap`, so its key order (and the
/// file's bytes) would change from process to process; the sorted object has the same entries
/// and length, so nothing else moves. Left unchanged if the header is not laid out as expected.
fn sort_metadata(bytes: &mut [u8], meta: &BTreeMap<String, String>) {
    const START: &[u8] = b"{\"__metadata__\":";
    let Some(len) = bytes.get(..8).map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as usize)
    else {
        return;
    };
    let Ok(sorted) = serde_json::to_vec(meta) else { return };
    let (from, to) = (8 + START.len(), 8 + START.len() + sorted.len());
    if to > 8 + len.min(bytes.len() - 8) || !bytes[8..].starts_with(START) {
        return;
    }
    match serde_json::from_slice::<BTreeMap<String, String>>(&bytes[from..to]) {
        Ok(m) if &m == meta => bytes[from..to].copy_from_slice(&sorted),
        _ => {}
    }
}

/// The `__metadata__` entries of safetensors bytes (empty when there are none).
pub fn read_safetensors_metadata(bytes: &[u8]) -> Result<BTreeMap<String, String>, IoError> {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| IoError::Format(e.to_string()))?;
    Ok(meta
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default())
}

/// Writes tensors to a safetensors file.
pub fn write_safetensors(path: &Path, tensors: &TensorMap) -> Result<(), IoError> {
    let bytes = write_safetensors_bytes(tensors)?;
    std::fs::write(path, bytes)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typed_bytes_with_metadata_are_deterministic() {
        let mut t = TypedTensorMap::new();
        t.insert("x".into(), (vec![2], TypedData::F32(vec![1.0, 2.0])));
        let meta: BTreeMap<String, String> = ["token", "scene", "frame", "timestamp_us", "a"]
            .iter()
            .map(|k| (k.to_string(), format!("v-{k}\"")))
            .collect();
        let first = write_typed_safetensors_bytes(&t, Some(&meta)).unwrap();
        for _ in 0..20 {
            assert_eq!(write_typed_safetensors_bytes(&t, Some(&meta)).unwrap(), first);
        }
        let text = String::from_utf8_lossy(&first);
        assert!(text.contains(r#"{"__metadata__":{"a":"v-a\"","frame":"#), "{text}");
        assert_eq!(read_safetensors_metadata(&first).unwrap(), meta);
        assert_eq!(read_safetensors_bytes(&first).unwrap()["x"].data, vec![1.0, 2.0]);
    }

    #[test]
    fn roundtrip() {
        let mut m = TensorMap::new();
        m.insert("a.b".into(), Tensor::new(vec![2, 3], (0..6).map(|i| i as f32 * 0.5).collect()).unwrap());
        m.insert("c".into(), Tensor::new(vec![1], vec![-1.25]).unwrap());
        let bytes = write_safetensors_bytes(&m).unwrap();
        assert_eq!(read_safetensors_bytes(&bytes).unwrap(), m);
        assert!(read_safetensors_bytes(&bytes[..bytes.len() / 2]).is_err());
    }

    #[test]
    fn typed_tensors_and_metadata_roundtrip() {
        let mut m = TypedTensorMap::new();
        m.insert("img".into(), (vec![2, 2], TypedData::U8(vec![0, 7, 200, 255])));
        m.insert(
            "d".into(),
            (
                vec![3],
                TypedData::F16(vec![half::f16::from_f32(1.5), half::f16::ZERO, half::f16::from_f32(-2.25)]),
            ),
        );
        m.insert("id".into(), (vec![2], TypedData::I32(vec![-3, 70000])));
        m.insert("x".into(), (vec![1], TypedData::F32(vec![0.1])));
        let mut meta = BTreeMap::new();
        meta.insert("scene".to_string(), "val-000012".to_string());
        let bytes = write_typed_safetensors_bytes(&m, Some(&meta)).unwrap();
        let back = read_safetensors_bytes(&bytes).unwrap();
        assert_eq!(back["img"].data, vec![0.0, 7.0, 200.0, 255.0]);
        assert_eq!(back["d"].data, vec![1.5, 0.0, -2.25]);
        assert_eq!(back["id"].data, vec![-3.0, 70000.0]);
        assert_eq!(back["x"].data, vec![0.1]);
        assert_eq!(read_safetensors_metadata(&bytes).unwrap(), meta);
        // A shape that disagrees with the data is an error, not a panic.
        m.insert("bad".into(), (vec![5], TypedData::U8(vec![1, 2])));
        assert!(write_typed_safetensors_bytes(&m, None).is_err());
    }
}
