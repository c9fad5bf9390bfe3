//! Heap buffers whose start is aligned for the engine (arenas at 64 bytes, blobs at 16),
//! made without `unsafe` by over-allocating and using an aligned window.

/// Alignment of every [`AlignedBuf`] (the arena's [`crn_core::plan::ALIGN`]).
pub const BUF_ALIGN: usize = crn_core::plan::ALIGN;

/// A byte buffer whose slice starts on a [`BUF_ALIGN`] boundary.
pub struct AlignedBuf {
    storage: Vec<u8>,
    start: usize,
    len: usize,
}

impl AlignedBuf {
    /// `len` zero bytes.
    pub fn zeroed(len: usize) -> Self {
        let storage = vec![0u8; len + BUF_ALIGN];
        let start = storage.as_ptr().align_offset(BUF_ALIGN).min(BUF_ALIGN);
        AlignedBuf { storage, start, len }
    }
    /// A copy of `bytes`.
    pub fn from_bytes(bytes: &[u8]) -> Self {
        let mut b = Self::zeroed(bytes.len());
        b.as_mut_slice().copy_from_slice(bytes);
        b
    }
    /// The aligned bytes.
    pub fn as_slice(&self) -> &[u8] {
        &self.storage[self.start..self.start + self.len]
    }
    /// The aligned bytes, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        &mut self.storage[self.start..self.start + self.len]
    }
    /// Length in bytes.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_and_sized() {
        for n in [0usize, 1, 63, 64, 1000] {
            let b = AlignedBuf::from_bytes(&vec![7u8; n]);
            assert_eq!(b.as_slice().as_ptr() as usize % BUF_ALIGN, 0);
            assert_eq!(b.len(), n);
            assert!(b.as_slice().iter().all(|&x| x == 7));
        }
    }
}
