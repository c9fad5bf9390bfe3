//! Stack high-water mark. cortex-m-rt (`paint-stack`) fills the stack region
//! `[_stack_end, _stack_start)` with [`cortex_m_rt::STACK_PAINT_VALUE`] before `main`; the
//! lowest word no longer holding it bounds the deepest stack use.

extern "C" {
    /// Initial stack pointer (top of the stack region), from cortex-m-rt's `link.x`.
    static _stack_start: u32;
    /// Lowest address of the stack region (the end of static RAM), from `link.x`.
    static _stack_end: u32;
}

/// Stack use of the program so far.
#[derive(Clone, Copy, Debug)]
pub struct StackUse {
    /// Bytes from the top of the stack down to the deepest word written.
    pub used: usize,
    /// Bytes of the whole stack region.
    pub total: usize,
}

/// Scans the painted stack region from its bottom up.
pub fn measure() -> StackUse {
    let top = (&raw const _stack_start) as usize;
    let bottom = (&raw const _stack_end) as usize;
    let mut addr = bottom;
    while addr < top {
        #[allow(unsafe_code)]
        // SAFETY: `addr` is word-aligned (link.x aligns both ends to 4) and inside the stack
        // region, which is RAM reserved for the stack; the words below the current stack
        // pointer belong to no live object, and a volatile read of plain RAM has no side effect.
        let word = unsafe { core::ptr::read_volatile(addr as *const u32) };
        if word != cortex_m_rt::STACK_PAINT_VALUE {
            break;
        }
        addr += 4;
    }
    StackUse { used: top - addr, total: top - bottom }
}
