//! The weight blob: one aligned, versioned, CRC-protected byte string holding every tensor the
//! engine needs, parsed in place (no copy, no allocation). The byte layout is specified in
//! `docs/blob-format.md`; the offsets below are that document's tables.
//!
//! [`Blob::parse`] validates every header and table field before anything is used, so the
//! accessors afterwards only slice ranges already proven to lie inside the blob. Nothing here
//! panics on any input: byte reads go through `get`, arithmetic on stored values is checked.
#![deny(
    clippy::indexing_slicing,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::arithmetic_side_effects
)]

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::weights::manifest::NAME_LEN;

/// First 8 bytes of every blob.
pub const MAGIC: [u8; 8] = *b"CRNBLOB\0";
/// Format version this engine reads and the host writes.
pub const VERSION: u32 = 1;
/// Bytes of the fixed header.
pub const HEADER_LEN: usize = 64;
/// Bytes of one tensor table entry.
pub const ENTRY_LEN: usize = 160;
/// Every tensor's data starts at a multiple of this many bytes from the blob start.
pub const DATA_ALIGN: usize = 64;
/// The blob itself must start at a multiple of this many bytes in memory (f32 views in place).
pub const BLOB_ALIGN: usize = 16;
/// The CRC32 trailer.
pub const CRC_LEN: usize = 4;
/// Largest tensor rank.
pub const MAX_RANK: usize = 4;

/// Header field offsets (bytes from the blob start).
pub mod header {
    /// `[u8; 8]` magic.
    pub const MAGIC: usize = 0;
    /// `u32` format version.
    pub const VERSION: usize = 8;
    /// `u32` header size (64).
    pub const HEADER_LEN: usize = 12;
    /// `u64` configuration fingerprint.
    pub const FINGERPRINT: usize = 16;
    /// `u8` precision.
    pub const PRECISION: usize = 24;
    /// `u8` rounding rule.
    pub const ROUNDING: usize = 25;
    /// `u16` reserved, zero.
    pub const RESERVED0: usize = 26;
    /// `u32` number of table entries.
    pub const TENSOR_COUNT: usize = 28;
    /// `u32` offset of the tensor table.
    pub const TABLE_OFFSET: usize = 32;
    /// `u32` size of one table entry (160).
    pub const ENTRY_LEN: usize = 36;
    /// `u32` offset of the data region (multiple of 64, at or after the table's end).
    pub const DATA_OFFSET: usize = 40;
    /// `u32` total blob size including the CRC trailer.
    pub const TOTAL_SIZE: usize = 44;
    /// `[u8; 16]` reserved, zero.
    pub const RESERVED1: usize = 48;
    /// End of the header.
    pub const END: usize = 64;
}

/// Table entry field offsets (bytes from the entry start).
pub mod entry {
    /// `[u8; NAME_LEN]` UTF-8 name, NUL-padded.
    pub const NAME: usize = 0;
    /// `u8` dtype.
    pub const DTYPE: usize = 96;
    /// `u8` rank 0..=4.
    pub const RANK: usize = 97;
    /// `u8` quantization kind.
    pub const QUANT: usize = 98;
    /// `u8` per-channel quantization axis.
    pub const QUANT_AXIS: usize = 99;
    /// `[u32; 4]` shape, dims past the rank zero.
    pub const SHAPE: usize = 100;
    /// `u32` data offset from the blob start.
    pub const DATA_OFFSET: usize = 116;
    /// `u32` data length in bytes.
    pub const BYTE_LEN: usize = 120;
    /// `f32` per-tensor scale.
    pub const SCALE: usize = 124;
    /// `i32` per-tensor zero point.
    pub const ZERO_POINT: usize = 128;
    /// `u32` per-channel parameter tensor (table index).
    pub const PARAMS: usize = 132;
    /// `[u8; 24]` reserved, zero.
    pub const RESERVED: usize = 136;
    /// End of the entry.
    pub const END: usize = 160;
}

const _: () = assert!(header::RESERVED1 + 16 == header::END && header::END == HEADER_LEN);
const _: () = assert!(entry::DTYPE == entry::NAME + NAME_LEN);
const _: () = assert!(entry::SHAPE + 4 * MAX_RANK == entry::DATA_OFFSET);
const _: () = assert!(entry::RESERVED + 24 == entry::END && entry::END == ENTRY_LEN);
const _: () = assert!(HEADER_LEN % DATA_ALIGN == 0 && DATA_ALIGN % BLOB_ALIGN == 0);
// f32 views are made in place from little-endian bytes.
const _: () = assert!(cfg!(target_endian = "little"));

/// Numeric precision of the engine path the blob was converted for.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Precision {
    /// f32 weights.
    F32 = 0,
    /// f16 weights, f32 arithmetic.
    F16 = 1,
    /// int8 weights, integer arithmetic.
    Int8 = 2,
}

impl Precision {
    /// The precision stored as `v`, if known.
    pub const fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Precision::F32),
            1 => Some(Precision::F16),
            2 => Some(Precision::Int8),
            _ => None,
        }
    }
}

/// Requantization rounding rule of the int8 path.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Rounding {
    /// One rounding of the i64 product, ties toward +∞.
    SingleTiesUp = 0,
    /// Two roundings (saturating rounding doubling high multiply, then rounding divide by a
    /// power of two), as TFLite and CMSIS-NN.
    Double = 1,
}

impl Rounding {
    /// The rule stored as `v`, if known.
    pub const fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Rounding::SingleTiesUp),
            1 => Some(Rounding::Double),
            _ => None,
        }
    }
}

/// Element type of one tensor.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum DType {
    /// IEEE binary32.
    F32 = 0,
    /// IEEE binary16.
    F16 = 1,
    /// Signed 8-bit.
    I8 = 2,
    /// Signed 32-bit.
    I32 = 3,
    /// Unsigned 8-bit.
    U8 = 4,
}

impl DType {
    /// The dtype stored as `v`, if known.
    pub const fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(DType::F32),
            1 => Some(DType::F16),
            2 => Some(DType::I8),
            3 => Some(DType::I32),
            4 => Some(DType::U8),
            _ => None,
        }
    }
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F16 => 2,
            DType::I8 | DType::U8 => 1,
        }
    }
}

/// Quantization parameters of one tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Quant {
    /// Not quantized (kind 0).
    None,
    /// One affine map for the whole tensor (kind 1): real = scale · (q − zero_point).
    PerTensor {
        /// Positive, finite scale.
        scale: f32,
        /// Zero point.
        zero_point: i32,
    },
    /// One set of parameters per index along `axis` (kind 2), held by the table entry `params`
    /// (its layout is defined by the int8 path that writes it).
    PerChannel {
        /// Channel axis, below the rank.
        axis: usize,
        /// Table index of the parameter tensor (another entry).
        params: usize,
    },
}

/// One tensor of the blob, borrowed from it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TensorEntry<'a> {
    /// Name (the reference's state_dict name after folding).
    pub name: &'a str,
    /// Element type.
    pub dtype: DType,
    /// Shape, outermost first; dims from `rank` on are 0.
    pub shape: [usize; MAX_RANK],
    /// Number of dims in use (0 = scalar).
    pub rank: usize,
    /// Quantization parameters.
    pub quant: Quant,
    /// Raw little-endian elements, `product(shape[..rank]) · dtype.size()` bytes, starting at a
    /// multiple of [`DATA_ALIGN`] from the blob start.
    pub data: &'a [u8],
}

impl TensorEntry<'_> {
    /// The shape as a slice of `rank` dims.
    pub fn dims(&self) -> &[usize] {
        self.shape.get(..self.rank).unwrap_or(&[])
    }
}

/// A validated weight blob borrowed in place.
#[derive(Clone, Copy)]
pub struct Blob<'a> {
    /// Exactly `total_size` bytes (the CRC trailer included).
    bytes: &'a [u8],
    precision: Precision,
    rounding: Rounding,
    fingerprint: u64,
    tensor_count: usize,
    table_offset: usize,
}

impl core::fmt::Debug for Blob<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Blob")
            .field("total_size", &self.bytes.len())
            .field("precision", &self.precision)
            .field("rounding", &self.rounding)
            .field("fingerprint", &self.fingerprint)
            .field("tensor_count", &self.tensor_count)
            .finish()
    }
}

/// CRC32 (IEEE 802.3, `CRC_32_ISO_HDLC`: reflected, polynomial 0x04C11DB7, init and xor-out
/// 0xFFFFFFFF) of `bytes`; the check value of `b"123456789"` is `0xCBF43926`.
pub fn crc32(bytes: &[u8]) -> u32 {
    const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    CRC.checksum(bytes)
}

fn field<const N: usize>(b: &[u8], at: usize) -> Result<[u8; N]> {
    let end = at.checked_add(N).ok_or(Error::BlobMalformed)?;
    b.get(at..end).and_then(|s| s.try_into().ok()).ok_or(Error::BlobTruncated)
}

fn u32_at(b: &[u8], at: usize) -> Result<u32> {
    field::<4>(b, at).map(u32::from_le_bytes)
}

fn usize_at(b: &[u8], at: usize) -> Result<usize> {
    usize::try_from(u32_at(b, at)?).map_err(|_| Error::BlobMalformed)
}

fn byte_at(b: &[u8], at: usize) -> Result<u8> {
    b.get(at).copied().ok_or(Error::BlobTruncated)
}

fn all_zero(b: &[u8]) -> bool {
    b.iter().all(|&x| x == 0)
}

impl<'a> Blob<'a> {
    /// Validates `bytes` as a blob for `cfg` and borrows it. Checks, in this order:
    /// length ≥ header ([`Error::BlobTruncated`]), magic ([`Error::BlobBadMagic`]), version
    /// ([`Error::BlobVersion`]), stated total size ≤ `bytes.len()` ([`Error::BlobTruncated`];
    /// bytes past the total, e.g. flash padding, are ignored), CRC ([`Error::BlobCrc`]),
    /// fingerprint ([`Error::BlobFingerprint`]), precision ([`Error::BlobPrecision`]), slice
    /// alignment ([`Error::BlobMisaligned`]), then every header and table field
    /// ([`Error::BlobMalformed`], or [`Error::BlobMisaligned`] for an unaligned data offset).
    pub fn parse(bytes: &'a [u8], cfg: &ModelConfig) -> Result<Self> {
        if bytes.len() < HEADER_LEN {
            return Err(Error::BlobTruncated);
        }
        if field::<8>(bytes, header::MAGIC)? != MAGIC {
            return Err(Error::BlobBadMagic);
        }
        let version = u32_at(bytes, header::VERSION)?;
        if version != VERSION {
            return Err(Error::BlobVersion { found: version });
        }
        let total = usize_at(bytes, header::TOTAL_SIZE)?;
        if total > bytes.len() {
            return Err(Error::BlobTruncated);
        }
        let crc_at = total.checked_sub(CRC_LEN).ok_or(Error::BlobMalformed)?;
        if crc_at < HEADER_LEN {
            return Err(Error::BlobMalformed);
        }
        let bytes = bytes.get(..total).ok_or(Error::BlobTruncated)?;
        let covered = bytes.get(..crc_at).ok_or(Error::BlobTruncated)?;
        if crc32(covered) != u32_at(bytes, crc_at)? {
            return Err(Error::BlobCrc);
        }
        let fingerprint = u64::from_le_bytes(field::<8>(bytes, header::FINGERPRINT)?);
        if fingerprint != cfg.fingerprint() {
            return Err(Error::BlobFingerprint);
        }
        let precision = Precision::from_u8(byte_at(bytes, header::PRECISION)?).ok_or(Error::BlobPrecision)?;
        if (bytes.as_ptr() as usize) % BLOB_ALIGN != 0 {
            return Err(Error::BlobMisaligned);
        }
        let rounding = Rounding::from_u8(byte_at(bytes, header::ROUNDING)?).ok_or(Error::BlobMalformed)?;
        if usize_at(bytes, header::HEADER_LEN)? != HEADER_LEN
            || usize_at(bytes, header::ENTRY_LEN)? != ENTRY_LEN
            || field::<2>(bytes, header::RESERVED0)? != [0; 2]
            || field::<16>(bytes, header::RESERVED1)? != [0; 16]
        {
            return Err(Error::BlobMalformed);
        }
        let tensor_count = usize_at(bytes, header::TENSOR_COUNT)?;
        let table_offset = usize_at(bytes, header::TABLE_OFFSET)?;
        let data_offset = usize_at(bytes, header::DATA_OFFSET)?;
        let table_end = tensor_count
            .checked_mul(ENTRY_LEN)
            .and_then(|n| n.checked_add(table_offset))
            .ok_or(Error::BlobMalformed)?;
        if table_offset < HEADER_LEN || table_end > data_offset || data_offset > crc_at {
            return Err(Error::BlobMalformed);
        }
        if data_offset % DATA_ALIGN != 0 {
            return Err(Error::BlobMisaligned);
        }
        let blob = Blob { bytes, precision, rounding, fingerprint, tensor_count, table_offset };
        let mut prev_end = data_offset;
        for i in 0..tensor_count {
            let e = blob.raw_entry(i)?;
            let start = usize_at(e, entry::DATA_OFFSET)?;
            let len = usize_at(e, entry::BYTE_LEN)?;
            if start % DATA_ALIGN != 0 {
                return Err(Error::BlobMisaligned);
            }
            // Data regions follow table order without overlap and end before the CRC.
            let end = start.checked_add(len).ok_or(Error::BlobMalformed)?;
            if start < prev_end || end > crc_at {
                return Err(Error::BlobMalformed);
            }
            prev_end = end;
            blob.entry(i)?;
        }
        Ok(blob)
    }

    /// Precision the blob was converted for.
    pub fn precision(&self) -> Precision {
        self.precision
    }
    /// Requantization rounding rule.
    pub fn rounding(&self) -> Rounding {
        self.rounding
    }
    /// Fingerprint of the configuration it was converted for.
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }
    /// Number of tensors.
    pub fn tensor_count(&self) -> usize {
        self.tensor_count
    }
    /// The validated bytes (exactly the header's total size, CRC trailer included).
    pub fn as_bytes(&self) -> &'a [u8] {
        self.bytes
    }

    fn raw_entry(&self, i: usize) -> Result<&'a [u8]> {
        let start = i
            .checked_mul(ENTRY_LEN)
            .and_then(|o| o.checked_add(self.table_offset))
            .ok_or(Error::BlobMalformed)?;
        let end = start.checked_add(ENTRY_LEN).ok_or(Error::BlobMalformed)?;
        self.bytes.get(start..end).ok_or(Error::BlobMalformed)
    }

    /// Table entry `i` ([`Error::WeightMissing`] when `i ≥ tensor_count`).
    pub fn entry(&self, i: usize) -> Result<TensorEntry<'a>> {
        if i >= self.tensor_count {
            return Err(Error::WeightMissing);
        }
        let e = self.raw_entry(i)?;
        let name_field = e.get(entry::NAME..entry::DTYPE).ok_or(Error::BlobMalformed)?;
        let name_len = name_field.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
        let (name, padding) = name_field.split_at(name_len);
        if name.is_empty() || !all_zero(padding) {
            return Err(Error::BlobMalformed);
        }
        let name = core::str::from_utf8(name).map_err(|_| Error::BlobMalformed)?;
        let dtype = DType::from_u8(byte_at(e, entry::DTYPE)?).ok_or(Error::BlobMalformed)?;
        let rank = usize::from(byte_at(e, entry::RANK)?);
        if rank > MAX_RANK {
            return Err(Error::BlobMalformed);
        }
        let mut shape = [0usize; MAX_RANK];
        let mut elements: usize = 1;
        for (d, dim) in shape.iter_mut().enumerate() {
            let at = d.checked_mul(4).and_then(|o| o.checked_add(entry::SHAPE));
            let v = usize_at(e, at.ok_or(Error::BlobMalformed)?)?;
            if d < rank {
                elements = elements.checked_mul(v).ok_or(Error::BlobMalformed)?;
            } else if v != 0 {
                return Err(Error::BlobMalformed);
            }
            *dim = v;
        }
        let start = usize_at(e, entry::DATA_OFFSET)?;
        let len = usize_at(e, entry::BYTE_LEN)?;
        if elements.checked_mul(dtype.size()) != Some(len) {
            return Err(Error::BlobMalformed);
        }
        let end = start.checked_add(len).ok_or(Error::BlobMalformed)?;
        let data = self.bytes.get(start..end).ok_or(Error::BlobMalformed)?;
        let quant = self.quant(e, i, rank)?;
        if !all_zero(e.get(entry::RESERVED..entry::END).ok_or(Error::BlobMalformed)?) {
            return Err(Error::BlobMalformed);
        }
        Ok(TensorEntry { name, dtype, shape, rank, quant, data })
    }

    fn quant(&self, e: &[u8], index: usize, rank: usize) -> Result<Quant> {
        let axis = usize::from(byte_at(e, entry::QUANT_AXIS)?);
        let scale = f32::from_bits(u32_at(e, entry::SCALE)?);
        let zero_point = i32::from_le_bytes(field::<4>(e, entry::ZERO_POINT)?);
        let params = usize_at(e, entry::PARAMS)?;
        let ok_unused = |scale_unused: bool, zp_unused: bool, params_unused: bool| {
            (!scale_unused || scale.to_bits() == 0)
                && (!zp_unused || zero_point == 0)
                && (!params_unused || params == 0)
        };
        let q = match byte_at(e, entry::QUANT)? {
            0 if axis == 0 && ok_unused(true, true, true) => Quant::None,
            1 if axis == 0 && ok_unused(false, false, true) && scale.is_finite() && scale > 0.0 => {
                Quant::PerTensor { scale, zero_point }
            }
            2 if axis < rank
                && params < self.tensor_count
                && params != index
                && ok_unused(true, true, false) =>
            {
                Quant::PerChannel { axis, params }
            }
            _ => return Err(Error::BlobMalformed),
        };
        Ok(q)
    }

    /// The first tensor called `name`. The raw name fields are compared first, so only a
    /// candidate entry is parsed (a model's load looks up every layer: a full parse of every
    /// entry per lookup made it quadratic in the tensor count).
    pub fn find(&self, name: &str) -> Option<TensorEntry<'a>> {
        let n = name.as_bytes();
        let named = |i: usize| {
            let field = self.raw_entry(i).ok().and_then(|e| e.get(entry::NAME..entry::DTYPE));
            field.is_some_and(|f| f.starts_with(n) && f.get(n.len()).is_none_or(|&b| b == 0))
        };
        (0..self.tensor_count)
            .filter(|&i| named(i))
            .filter_map(|i| self.entry(i).ok())
            .find(|e| e.name == name)
    }

    /// The f32 tensor `name` with exactly `shape` (rank = `shape.len()`), viewed in place.
    /// [`Error::WeightMissing`] if absent, [`Error::WeightShape`] if its dtype is not F32 or its
    /// shape differs.
    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<&'a [f32]> {
        let e = self.find(name).ok_or(Error::WeightMissing)?;
        if e.dtype != DType::F32 || e.dims() != shape {
            return Err(Error::WeightShape);
        }
        bytemuck::try_cast_slice(e.data).map_err(|_| Error::BlobMisaligned)
    }
    /// The f16 tensor `name` with exactly `shape`, viewed in place (as [`Blob::f32`]).
    pub fn f16(&self, name: &str, shape: &[usize]) -> Result<&'a [half::f16]> {
        let e = self.find(name).ok_or(Error::WeightMissing)?;
        if e.dtype != DType::F16 || e.dims() != shape {
            return Err(Error::WeightShape);
        }
        let bits: &[u16] = bytemuck::try_cast_slice(e.data).map_err(|_| Error::BlobMisaligned)?;
        Ok(bytemuck::cast_slice(bits))
    }

    /// The float tensor `name` of the blob's precision: f32 in an f32 blob, f16 in an f16 blob
    /// and in an int8 blob (whose layers that are not int8 yet are stored in f16:
    /// `docs/int8-contract.md` §14); [`Error::WeightShape`] for another dtype.
    pub fn float(&self, name: &str, shape: &[usize]) -> Result<super::model::Wt<'a>> {
        match self.precision {
            Precision::F32 => self.f32(name, shape).map(super::model::Wt::F32),
            Precision::F16 | Precision::Int8 => self.f16(name, shape).map(super::model::Wt::F16),
        }
    }

    /// The i8 tensor `name` with exactly `shape`, viewed in place (as [`Blob::f32`]).
    pub fn i8(&self, name: &str, shape: &[usize]) -> Result<&'a [i8]> {
        let e = self.find(name).ok_or(Error::WeightMissing)?;
        if e.dtype != DType::I8 || e.dims() != shape {
            return Err(Error::WeightShape);
        }
        Ok(bytemuck::cast_slice(e.data))
    }

    /// The i32 tensor `name` with exactly `shape`, viewed in place (as [`Blob::f32`]).
    pub fn i32(&self, name: &str, shape: &[usize]) -> Result<&'a [i32]> {
        let e = self.find(name).ok_or(Error::WeightMissing)?;
        if e.dtype != DType::I32 || e.dims() != shape {
            return Err(Error::WeightShape);
        }
        bytemuck::try_cast_slice(e.data).map_err(|_| Error::BlobMisaligned)
    }

    /// The activation parameters held by the per-tensor quantization fields of the scalar
    /// (rank 0) i8 tensor `name` (`docs/int8-contract.md` §14): [`Error::WeightShape`] if it is
    /// not such a tensor, [`Error::Quant`] if the scale or zero point is out of range.
    pub fn qparams(&self, name: &str) -> Result<crate::quant::QParams> {
        let e = self.find(name).ok_or(Error::WeightMissing)?;
        match (e.dtype, e.rank, e.quant) {
            (DType::I8, 0, Quant::PerTensor { scale, zero_point }) => {
                Ok(crate::quant::QParams::new(scale, zero_point)?)
            }
            _ => Err(Error::WeightShape),
        }
    }
}

#[cfg(test)]
#[allow(clippy::indexing_slicing, clippy::unwrap_used, clippy::arithmetic_side_effects)]
mod tests {
    use super::*;
    use crate::config::TINY;

    #[test]
    fn crc_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[repr(align(64))]
    struct Aligned([u8; 320]);

    /// A hand-built blob: header, one entry `w` (f32 [2]) at 64..224, data at 256, CRC at 264.
    fn hand_built(a: &mut Aligned, entry_data_offset: u32) -> usize {
        let total = 256 + 8 + 4;
        let buf = &mut a.0;
        buf.fill(0);
        buf[..8].copy_from_slice(&MAGIC);
        buf[8..12].copy_from_slice(&VERSION.to_le_bytes());
        buf[12..16].copy_from_slice(&64u32.to_le_bytes());
        buf[16..24].copy_from_slice(&TINY.fingerprint().to_le_bytes());
        buf[28..32].copy_from_slice(&1u32.to_le_bytes());
        buf[32..36].copy_from_slice(&64u32.to_le_bytes());
        buf[36..40].copy_from_slice(&160u32.to_le_bytes());
        buf[40..44].copy_from_slice(&256u32.to_le_bytes());
        buf[44..48].copy_from_slice(&(total as u32).to_le_bytes());
        let e = &mut buf[64..224];
        e[0] = b'w';
        e[97] = 1;
        e[100..104].copy_from_slice(&2u32.to_le_bytes());
        e[116..120].copy_from_slice(&entry_data_offset.to_le_bytes());
        e[120..124].copy_from_slice(&8u32.to_le_bytes());
        buf[256..260].copy_from_slice(&1.5f32.to_le_bytes());
        buf[260..264].copy_from_slice(&(-2.0f32).to_le_bytes());
        let crc = crc32(&buf[..total - 4]);
        buf[total - 4..total].copy_from_slice(&crc.to_le_bytes());
        total
    }

    #[test]
    fn hand_built_blob_parses() {
        let mut a = Aligned([0; 320]);
        let total = hand_built(&mut a, 256);
        let b = Blob::parse(&a.0, &TINY).unwrap();
        assert_eq!(b.as_bytes().len(), total);
        assert_eq!(b.tensor_count(), 1);
        assert_eq!(b.precision(), Precision::F32);
        assert_eq!(b.f32("w", &[2]).unwrap(), &[1.5, -2.0]);
        assert_eq!(b.f32("w", &[1, 2]), Err(Error::WeightShape));
        assert_eq!(b.f32("v", &[2]), Err(Error::WeightMissing));
        assert_eq!(b.entry(1), Err(Error::WeightMissing));
    }

    #[test]
    fn data_inside_the_table_is_malformed() {
        let mut a = Aligned([0; 320]);
        hand_built(&mut a, 192);
        assert_eq!(Blob::parse(&a.0, &TINY).unwrap_err(), Error::BlobMalformed);
    }
}
