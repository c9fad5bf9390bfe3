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
    fn roundtrip() {
        let mut m = TensorMap::new();
        m.insert("a.b".into(), Tensor::new(vec![2, 3], (0..6).map(|i| i as f32 * 0.5).collect()).unwrap());
        m.insert("c".into(), Tensor::new(vec![1], vec![-1.25]).unwrap());
        let bytes = write_safetensors_bytes(&m).unwrap();
        assert_eq!(read_safetensors_bytes(&bytes).unwrap(), m);
        assert!(read_safetensors_bytes(&bytes[..bytes.len() / 2]).is_err());
    }
}
