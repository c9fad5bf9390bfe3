//! Heap buffers whose start is aligned for the engine (arenas at 64 bytes, blobs at 16),
//! made without `unsafe` by over-allocating and using an aligned window.

/// Alignment of every [`AlignedBuf`] (the arena's [`crn_core::plan::ALIGN`]).
pub const BUF_ALIGN: usize = crn_core::plan::ALIGN;

/// A byte buffer whose slice starts on a [`BUF_ALIGN`] boundary (or a chosen number of bytes
/// past one, to test misalignment). The vector never grows, so the window never moves.
#[derive(Debug)]
pub struct AlignedBuf {
    storage: Vec<u8>,
    start: usize,
    len: usize,
}

impl AlignedBuf {
    /// `len` zero bytes.
    pub fn zeroed(len: usize) -> Self {
        Self::zeroed_with_shift(len, 0)
    }
    /// `len` zero bytes starting `shift` bytes past an aligned address.
    pub fn zeroed_with_shift(len: usize, shift: usize) -> Self {
        let storage = vec![0u8; len + BUF_ALIGN + shift];
        let start = storage.as_ptr().align_offset(BUF_ALIGN).min(BUF_ALIGN) + shift;
        AlignedBuf { storage, start, len }
    }
    /// An aligned copy of `bytes`.
    pub fn new(bytes: &[u8]) -> Self {
        Self::with_shift(bytes, 0)
    }
    /// A copy of `bytes` starting `shift` bytes past an aligned address.
    pub fn with_shift(bytes: &[u8], shift: usize) -> Self {
        let mut b = Self::zeroed_with_shift(bytes.len(), shift);
        b.as_bytes_mut().copy_from_slice(bytes);
        b
    }
    /// The bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.storage[self.start..self.start + self.len]
    }
    /// The bytes, mutable (length fixed).
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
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

impl Clone for AlignedBuf {
    fn clone(&self) -> Self {
        Self::with_shift(self.as_bytes(), self.as_bytes().as_ptr() as usize % BUF_ALIGN)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_and_sized() {
        for n in [0usize, 1, 63, 64, 1000] {
            let b = AlignedBuf::new(&vec![7u8; n]);
            assert_eq!(b.as_bytes().as_ptr() as usize % BUF_ALIGN, 0);
            assert_eq!(b.len(), n);
            assert!(b.as_bytes().iter().all(|&x| x == 7));
            let s = AlignedBuf::with_shift(&vec![7u8; n], 3);
            assert_eq!(s.as_bytes().as_ptr() as usize % BUF_ALIGN, 3);
            assert_eq!(s.clone().as_bytes().as_ptr() as usize % BUF_ALIGN, 3);
        }
    }
}
