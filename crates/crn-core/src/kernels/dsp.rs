//! The one room with `unsafe` in crn-core (DESIGN.md "Unsafe stays in one room"): the
//! Armv7E-M DSP instructions the int8 kernels are built from, as inline assembly, each beside
//! its portable scalar twin.
//!
//! | operation | instruction | result |
//! |---|---|---|
//! | [`Dsp::smlad`] | `SMLAD d, a, b, acc` | `acc + a.lo·b.lo + a.hi·b.hi` (signed 16-bit lanes, wrapping i32 sum) |
//! | [`Dsp::sxtab16`] | `SXTAB16 d, add, x` | lanes `add.lo + sext(x.byte0)`, `add.hi + sext(x.byte2)` (wrapping 16-bit) |
//! | [`Dsp::sxtab16_ror8`] | `SXTAB16 d, add, x, ROR #8` | lanes `add.lo + sext(x.byte1)`, `add.hi + sext(x.byte3)` |
//! | [`Dsp::sxtb16`], [`Dsp::sxtb16_ror8`] | `SXTB16 d, x{, ROR #8}` | as `SXTAB16` with `add = 0` |
//!
//! A 32-bit word holds two signed 16-bit lanes, `lo` in bits 0–15 and `hi` in bits 16–31; a
//! word read from four int8 values `[b0, b1, b2, b3]` (little endian) has `byte0 = b0` and so
//! on.
//!
//! [`Native`] is the assembly on `target_arch = "arm"` with crn-core's cargo feature `dsp`
//! (for `thumbv7em-*`, Cortex-M4/M7, or Cortex-M33 with DSP: stable Rust has no
//! `target_feature = "dsp"` cfg on Arm, so the firmware states it; on a core without the
//! instructions the assembler rejects the build), and the portable twin [`Portable`] everywhere
//! else; kernels are generic over [`Dsp`], so the same kernel code runs either way. The
//! portable twin is the specification of each instruction (ARM DDI 0403E, A7.7.119 `SMLAD`,
//! A7.7.178 `SXTAB16`); on the target, `tests/targets.rs` checks that kernels built on
//! [`Native`] and on [`Portable`] produce the same bytes as the scalar kernel specifications.
//!
//! `SMLAD` also sets the sticky `Q` flag when the 32-bit addition overflows; nothing in
//! crn-core reads `Q`, and the kernels validate an accumulator bound under which no sum
//! overflows anyway.
//!
//! The second family is the block of the wide-tile int8 convolution (`conv2d_i8` off 32-bit
//! Arm), [`wide_block`]: 4 output channels × 8 output columns of i32 sums, each tap's 8 staged
//! inputs times its 4 packed weights. [`wide_block_portable`] is plain Rust (auto-vectorised on
//! x86-64); on AArch64 strides 1 and 2 run the NEON form — `LD1`/`LD2` the inputs, `SSHLL` them
//! to 16 bits, one 64-bit load of the 4 weights, 8 `SMLAL`/`SMLAL2` by element (32 MACs in 11
//! instructions) — with the accumulators in registers for the whole block. Both compute the
//! exact wrapping i32 sums, so their bytes are equal by construction; the host tests the
//! portable loop against the scalar specification and `tests/targets.rs` the AArch64
//! firmware's stage CRCs (`tiny@int8`, `tiny-sparse@int8`) against the host's.

/// The DSP operations of the int8 kernels (see the module table).
pub trait Dsp: Copy {
    /// `acc + a.lo·b.lo + a.hi·b.hi`, lanes signed 16-bit, the sum wrapping in i32.
    fn smlad(acc: i32, a: u32, b: u32) -> i32;
    /// Lanes `add.lo + sext(byte0 of x)` and `add.hi + sext(byte2 of x)`, wrapping in 16 bits.
    fn sxtab16(add: u32, x: u32) -> u32;
    /// Lanes `add.lo + sext(byte1 of x)` and `add.hi + sext(byte3 of x)`, wrapping in 16 bits.
    fn sxtab16_ror8(add: u32, x: u32) -> u32;
    /// `SXTB16`: lanes `sext(byte0 of x)` and `sext(byte2 of x)`.
    fn sxtb16(x: u32) -> u32;
    /// `SXTB16 …, ROR #8`: lanes `sext(byte1 of x)` and `sext(byte3 of x)`.
    fn sxtb16_ror8(x: u32) -> u32;

    /// The inner loop of the DSP convolution: for each group `j` of 4 weights
    /// `weight[4j..4j+4]` (one word `w`) and 8 column words `cols[8j..8j+8]`, for each pixel
    /// `p` of 4: `acc[p] = smlad(smlad(acc[p], sxtb16(w), cols[8j+2p]), sxtb16_ror8(w),
    /// cols[8j+2p+1])`. Runs `min(weight.len()/4, cols.len()/8)` groups.
    #[inline(always)]
    fn mac_groups_x4(acc: &mut [i32; 4], weight: &[i8], cols: &[u32]) {
        for (wq, c) in weight.chunks_exact(4).zip(cols.chunks_exact(8)) {
            let w = u32::from_le_bytes([wq[0] as u8, wq[1] as u8, wq[2] as u8, wq[3] as u8]);
            let (w02, w13) = (Self::sxtb16(w), Self::sxtb16_ror8(w));
            for (a, pair) in acc.iter_mut().zip(c.chunks_exact(2)) {
                *a = Self::smlad(Self::smlad(*a, w02, pair[0]), w13, pair[1]);
            }
        }
    }

    /// The inner loop of the DSP linear layer: for each group `j` of 4 inputs (column words
    /// `cols[2j]`, `cols[2j+1]`) and each row `r` of 2 with its 4 weights `w_r[4j..4j+4]` (one
    /// word `w`): `acc[r] = smlad(smlad(acc[r], sxtb16(w), cols[2j]), sxtb16_ror8(w),
    /// cols[2j+1])`. Runs `min(w0.len()/4, w1.len()/4, cols.len()/2)` groups.
    #[inline(always)]
    fn mac_rows_x2(acc: &mut [i32; 2], w0: &[i8], w1: &[i8], cols: &[u32]) {
        for ((q0, q1), c) in w0.chunks_exact(4).zip(w1.chunks_exact(4)).zip(cols.chunks_exact(2)) {
            for (a, q) in acc.iter_mut().zip([q0, q1]) {
                let w = u32::from_le_bytes([q[0] as u8, q[1] as u8, q[2] as u8, q[3] as u8]);
                *a = Self::smlad(Self::smlad(*a, Self::sxtb16(w), c[0]), Self::sxtb16_ror8(w), c[1]);
            }
        }
    }
}

/// Plain Rust: the specification of each operation, on every target.
#[derive(Clone, Copy, Debug)]
pub struct Portable;

/// Signed low and high 16-bit lanes of a word.
#[inline(always)]
fn lanes(x: u32) -> (i32, i32) {
    (x as u16 as i16 as i32, (x >> 16) as u16 as i16 as i32)
}

/// Two 16-bit lanes, each wrapping, into a word.
#[inline(always)]
fn word(lo: i32, hi: i32) -> u32 {
    (lo as u16 as u32) | ((hi as u16 as u32) << 16)
}

impl Dsp for Portable {
    #[inline(always)]
    fn smlad(acc: i32, a: u32, b: u32) -> i32 {
        let ((a0, a1), (b0, b1)) = (lanes(a), lanes(b));
        // Each product is at most 2^30 in magnitude, their sum at most 2^31: wrapping adds in
        // i32 give the instruction's 32-bit result.
        acc.wrapping_add((a0 * b0).wrapping_add(a1 * b1))
    }

    #[inline(always)]
    fn sxtab16(add: u32, x: u32) -> u32 {
        let (lo, hi) = lanes(add);
        word(lo + (x as u8 as i8 as i32), hi + ((x >> 16) as u8 as i8 as i32))
    }

    #[inline(always)]
    fn sxtab16_ror8(add: u32, x: u32) -> u32 {
        Self::sxtab16(add, x.rotate_right(8))
    }

    #[inline(always)]
    fn sxtb16(x: u32) -> u32 {
        Self::sxtab16(0, x)
    }

    #[inline(always)]
    fn sxtb16_ror8(x: u32) -> u32 {
        Self::sxtab16_ror8(0, x)
    }
}

/// The DSP instructions themselves (Armv7E-M); on other targets the same as [`Portable`].
#[derive(Clone, Copy, Debug)]
pub struct Native;

/// Whether [`Native`] is the DSP instructions in this build (`target_arch = "arm"` with the
/// cargo feature `dsp`) rather than the portable twin.
pub const NATIVE_IS_ASM: bool = cfg!(all(target_arch = "arm", feature = "dsp"));

/// One group of 4 terms for 4 pixels in the `mac_groups_x4` loop: load a weight word, widen
/// its lanes (SXTB16), SMLAD them with the pixels' packed column words (16 MACs in 15
/// instructions). The loop runs two groups per pass.
/// One group of 4 terms for 2 weight rows in the `mac_rows_x2` loop: load the packed input
/// words once, widen each row's weight word (SXTB16) and SMLAD (8 MACs in 11 instructions).
/// The loop runs two groups per pass.
#[cfg(all(target_arch = "arm", feature = "dsp"))]
macro_rules! mac_group_rows_x2 {
    () => {
        concat!(
            "ldrd   {x0}, {x1}, [{cp}], #8\n",
            "ldr    {w}, [{p0}], #4\n",
            "sxtb16 {lo}, {w}\n",
            "sxtb16 {w}, {w}, ror #8\n",
            "smlad  {a0}, {lo}, {x0}, {a0}\n",
            "smlad  {a0}, {w}, {x1}, {a0}\n",
            "ldr    {w}, [{p1}], #4\n",
            "sxtb16 {lo}, {w}\n",
            "sxtb16 {w}, {w}, ror #8\n",
            "smlad  {a1}, {lo}, {x0}, {a1}\n",
            "smlad  {a1}, {w}, {x1}, {a1}",
        )
    };
}

#[cfg(all(target_arch = "arm", feature = "dsp"))]
macro_rules! mac_group_x4 {
    () => {
        concat!(
            "ldr    {w}, [{wp}], #4\n",
            "ldrd   {x0}, {x1}, [{cp}], #8\n",
            "sxtb16 {lo}, {w}\n",
            "sxtb16 {w}, {w}, ror #8\n",
            "smlad  {a0}, {lo}, {x0}, {a0}\n",
            "smlad  {a0}, {w}, {x1}, {a0}\n",
            "ldrd   {x0}, {x1}, [{cp}], #8\n",
            "smlad  {a1}, {lo}, {x0}, {a1}\n",
            "smlad  {a1}, {w}, {x1}, {a1}\n",
            "ldrd   {x0}, {x1}, [{cp}], #8\n",
            "smlad  {a2}, {lo}, {x0}, {a2}\n",
            "smlad  {a2}, {w}, {x1}, {a2}\n",
            "ldrd   {x0}, {x1}, [{cp}], #8\n",
            "smlad  {a3}, {lo}, {x0}, {a3}\n",
            "smlad  {a3}, {w}, {x1}, {a3}",
        )
    };
}

#[cfg(all(target_arch = "arm", feature = "dsp"))]
impl Dsp for Native {
    #[inline(always)]
    fn smlad(acc: i32, a: u32, b: u32) -> i32 {
        let mut acc = acc;
        // SAFETY: SMLAD reads three registers and writes one; it touches no memory and no
        // stack, and exists on every Armv7E-M core (which the `dsp` feature declares). It sets
        // only the sticky Q flag, which is why `preserves_flags` is not claimed.
        unsafe {
            core::arch::asm!(
                "smlad {acc}, {a}, {b}, {acc}",
                acc = inout(reg) acc, a = in(reg) a, b = in(reg) b,
                options(pure, nomem, nostack),
            );
        }
        acc
    }

    #[inline(always)]
    fn sxtab16(add: u32, x: u32) -> u32 {
        let d: u32;
        // SAFETY: SXTAB16 reads two registers and writes one, with no memory, stack or flag
        // effect; it exists on every Armv7E-M core (`dsp` feature).
        unsafe {
            core::arch::asm!(
                "sxtab16 {d}, {add}, {x}",
                d = lateout(reg) d, add = in(reg) add, x = in(reg) x,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        d
    }

    #[inline(always)]
    fn sxtab16_ror8(add: u32, x: u32) -> u32 {
        let d: u32;
        // SAFETY: as `sxtab16`; the rotation is part of the instruction's operand.
        unsafe {
            core::arch::asm!(
                "sxtab16 {d}, {add}, {x}, ror #8",
                d = lateout(reg) d, add = in(reg) add, x = in(reg) x,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        d
    }

    #[inline(always)]
    fn sxtb16(x: u32) -> u32 {
        let d: u32;
        // SAFETY: as `sxtab16` (one register in, one out).
        unsafe {
            core::arch::asm!(
                "sxtb16 {d}, {x}",
                d = lateout(reg) d, x = in(reg) x,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        d
    }

    #[inline(always)]
    fn mac_groups_x4(acc: &mut [i32; 4], weight: &[i8], cols: &[u32]) {
        let groups = (weight.len() / 4).min(cols.len() / 8);
        let pairs = groups / 2;
        let [mut a0, mut a1, mut a2, mut a3] = *acc;
        if pairs > 0 {
            // SAFETY: the loop runs `pairs ≥ 1` times (count tested before the loop, decremented
            // at its end) and reads 8 bytes at `wp` and 64 bytes at `cp` per pass, so it reads
            // `weight[..8·pairs]` and `cols[..16·pairs]`, inside both slices (`2·pairs ≤
            // groups`). `LDR` may be unaligned on Armv7-M (the weights are bytes); `LDRD` needs
            // word alignment, which `cols` (a `u32` slice) has. It writes only its register
            // operands (the pointers and the counter are scratch copies) and the condition flags
            // (`subs`); no stack.
            unsafe {
                core::arch::asm!(
                    "2:",
                    mac_group_x4!(),
                    mac_group_x4!(),
                    "subs   {n}, {n}, #1",
                    "bne    2b",
                    a0 = inout(reg) a0, a1 = inout(reg) a1, a2 = inout(reg) a2, a3 = inout(reg) a3,
                    wp = inout(reg) weight.as_ptr() => _, cp = inout(reg) cols.as_ptr() => _,
                    n = inout(reg) pairs => _,
                    w = out(reg) _, lo = out(reg) _, x0 = out(reg) _, x1 = out(reg) _,
                    options(nostack, readonly),
                );
            }
        }
        if groups % 2 == 1 {
            // The last (odd) group, on the single instructions.
            let j = groups - 1;
            if let (Some(q), Some(c)) = (weight.get(4 * j..4 * j + 4), cols.get(8 * j..8 * j + 8)) {
                let w = u32::from_le_bytes([q[0] as u8, q[1] as u8, q[2] as u8, q[3] as u8]);
                let (w02, w13) = (Self::sxtb16(w), Self::sxtb16_ror8(w));
                for (a, pair) in [&mut a0, &mut a1, &mut a2, &mut a3].into_iter().zip(c.chunks_exact(2)) {
                    *a = Self::smlad(Self::smlad(*a, w02, pair[0]), w13, pair[1]);
                }
            }
        }
        *acc = [a0, a1, a2, a3];
    }

    #[inline(always)]
    fn mac_rows_x2(acc: &mut [i32; 2], w0: &[i8], w1: &[i8], cols: &[u32]) {
        let groups = (w0.len() / 4).min(w1.len() / 4).min(cols.len() / 2);
        let pairs = groups / 2;
        let [mut a0, mut a1] = *acc;
        if pairs > 0 {
            // SAFETY: the loop runs `pairs ≥ 1` times (count tested before the loop, decremented
            // at its end) and reads 8 bytes at each of `p0`, `p1` and 16 bytes at `cp` per pass,
            // so it reads `w0[..8·pairs]`, `w1[..8·pairs]` and `cols[..4·pairs]`, inside the
            // slices (`2·pairs ≤ groups`). `LDR` may be unaligned on Armv7-M; `LDRD` needs word
            // alignment, which `cols` (a `u32` slice) has. It writes only its register operands
            // (pointers and counter are scratch copies) and the condition flags; no stack.
            unsafe {
                core::arch::asm!(
                    "2:",
                    mac_group_rows_x2!(),
                    mac_group_rows_x2!(),
                    "subs   {n}, {n}, #1",
                    "bne    2b",
                    a0 = inout(reg) a0, a1 = inout(reg) a1,
                    p0 = inout(reg) w0.as_ptr() => _, p1 = inout(reg) w1.as_ptr() => _,
                    cp = inout(reg) cols.as_ptr() => _, n = inout(reg) pairs => _,
                    w = out(reg) _, lo = out(reg) _, x0 = out(reg) _, x1 = out(reg) _,
                    options(nostack, readonly),
                );
            }
        }
        if groups % 2 == 1 {
            let j = groups - 1;
            if let (Some(q0), Some(q1), Some(c)) =
                (w0.get(4 * j..4 * j + 4), w1.get(4 * j..4 * j + 4), cols.get(2 * j..2 * j + 2))
            {
                for (a, q) in [&mut a0, &mut a1].into_iter().zip([q0, q1]) {
                    let w = u32::from_le_bytes([q[0] as u8, q[1] as u8, q[2] as u8, q[3] as u8]);
                    *a = Self::smlad(Self::smlad(*a, Self::sxtb16(w), c[0]), Self::sxtb16_ror8(w), c[1]);
                }
            }
        }
        *acc = [a0, a1];
    }

    #[inline(always)]
    fn sxtb16_ror8(x: u32) -> u32 {
        let d: u32;
        // SAFETY: as `sxtab16` (one register in, one out; the rotation is part of the operand).
        unsafe {
            core::arch::asm!(
                "sxtb16 {d}, {x}, ror #8",
                d = lateout(reg) d, x = in(reg) x,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        d
    }
}

#[cfg(not(all(target_arch = "arm", feature = "dsp")))]
impl Dsp for Native {
    #[inline(always)]
    fn smlad(acc: i32, a: u32, b: u32) -> i32 {
        Portable::smlad(acc, a, b)
    }

    #[inline(always)]
    fn sxtab16(add: u32, x: u32) -> u32 {
        Portable::sxtab16(add, x)
    }

    #[inline(always)]
    fn sxtab16_ror8(add: u32, x: u32) -> u32 {
        Portable::sxtab16_ror8(add, x)
    }

    #[inline(always)]
    fn sxtb16(x: u32) -> u32 {
        Portable::sxtb16(x)
    }

    #[inline(always)]
    fn sxtb16_ror8(x: u32) -> u32 {
        Portable::sxtb16_ror8(x)
    }
}

/// Output channels of one [`wide_block`] tile.
pub const WIDE_OC: usize = 4;
/// Output columns of one [`wide_block`] tile.
pub const WIDE_OX: usize = 8;

/// One tap's weights of the 4 output channels of a [`wide_block`] tile, aligned to
/// 8 bytes so the NEON form loads them in one 64-bit load (the AArch64 target is built with
/// strict alignment: a 2-aligned vector load would be split into four).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(8))]
pub struct Taps(pub [i16; WIDE_OC]);

/// True when a [`wide_block`] of `rows` staged rows, `k` taps per row and column
/// stride `s`, whose loads read `bytes` bytes from each tap's first input, stays inside
/// `stage_len` staged bytes and `packed_len` taps (every index checked for overflow).
#[inline(always)]
fn wide_in_bounds(
    stage_len: usize,
    packed_len: usize,
    (sw, rows, k, c0, s): (usize, usize, usize, usize, usize),
    bytes: usize,
) -> bool {
    if rows == 0 || k == 0 {
        return true;
    }
    let reach = (|| {
        (rows - 1).checked_mul(sw)?.checked_add(c0.checked_mul(s)?)?.checked_add(k - 1)?.checked_add(bytes)
    })();
    reach.is_some_and(|e| e <= stage_len) && rows.checked_mul(k).is_some_and(|t| t <= packed_len)
}

/// The portable block for column stride `s` (a constant when the caller's is: the
/// [`Portable`] twin; a run-time stride for the strides other than 1 and 2).
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the tile, its staged rows and its geometry
pub fn wide_block_portable(
    acc: &mut [[i32; WIDE_OX]; WIDE_OC],
    stage: &[i8],
    sw: usize,
    rows: usize,
    k: usize,
    s: usize,
    c0: usize,
    packed: &[Taps],
) -> bool {
    let used = (WIDE_OX - 1) * s + 1;
    if !wide_in_bounds(stage.len(), packed.len(), (sw, rows, k, c0, s), used) {
        return false;
    }
    for r in 0..rows {
        let srow = &stage[r * sw + c0 * s..];
        for (kx, wv) in packed[r * k..(r + 1) * k].iter().enumerate() {
            let xs = &srow[kx..kx + used];
            let x: [i16; WIDE_OX] = core::array::from_fn(|j| xs[j * s] as i16);
            for (a, &wv) in acc.iter_mut().zip(&wv.0) {
                for (a, &xv) in a.iter_mut().zip(&x) {
                    // |w·x| ≤ 127·128 < 2^15: the i16 product is exact.
                    *a = a.wrapping_add(i32::from(wv * xv));
                }
            }
        }
    }
    true
}

/// The block of the wide-tile int8 convolution (module docs):
/// `acc[o][j] += Σ_{r < rows, kx < k} packed[r·k + kx][o] · stage[r·sw + c0·S + kx + j·S]`
/// (wrapping i32; each product is at most 2^14 in magnitude, so it is exact in i16) for the
/// column stride `S`. On AArch64, strides 1 and 2 run on NEON when every 8- or 16-byte load
/// lies inside `stage`; everything else is [`wide_block_portable`]. Rows or taps outside the
/// slices are not read: when any would be (a caller bug), nothing is added and the result is
/// `false`.
#[inline(always)]
pub fn wide_block<const S: usize>(
    acc: &mut [[i32; WIDE_OX]; WIDE_OC],
    stage: &[i8],
    (sw, rows, k, c0): (usize, usize, usize, usize),
    packed: &[Taps],
) -> bool {
    #[cfg(target_arch = "aarch64")]
    {
        // Stride 1 loads 8 bytes (`LD1`), stride 2 loads 16 and keeps the even ones (`LD2`).
        let bytes = if S == 1 { 8 } else { 16 };
        if (S == 1 || S == 2) && wide_in_bounds(stage.len(), packed.len(), (sw, rows, k, c0, S), bytes) {
            // SAFETY: `wide_in_bounds` bounds every input load: row `r < rows`, tap `kx < k`
            // reads `bytes` bytes from `r·sw + c0·S + kx`, whose end is at most the checked
            // reach `≤ stage.len()`; the weight loads read `packed[r·k + kx]` (8 bytes,
            // 8-aligned) with `r·k + kx < rows·k ≤ packed.len()`; the accumulator loads and
            // stores are the 32 elements of `acc`. NEON is part of the AArch64 base
            // architecture (the target enables it); the instructions have no other memory or
            // flag effect.
            unsafe { neon::wide_block::<S>(acc, stage.as_ptr(), sw, rows, k, c0, packed.as_ptr()) };
            return true;
        }
    }
    wide_block_portable(acc, stage, sw, rows, k, S, c0, packed)
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::{Taps, WIDE_OC, WIDE_OX};
    use core::arch::aarch64::*;

    /// [`super::wide_block`] on NEON.
    ///
    /// # Safety
    /// `x` must be readable for every load of the block (`S = 1`: 8 bytes, `S = 2`: 16 bytes
    /// at `r·sw + c0·S + kx` for `r < rows`, `kx < k`) and `w` for `rows·k` taps.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)] // the tile, its staged rows and its geometry
    pub(super) unsafe fn wide_block<const S: usize>(
        acc: &mut [[i32; WIDE_OX]; WIDE_OC],
        x: *const i8,
        sw: usize,
        rows: usize,
        k: usize,
        c0: usize,
        w: *const Taps,
    ) {
        let p = acc.as_mut_ptr().cast::<i32>();
        // a[2o] holds columns 0–3 of channel o, a[2o + 1] columns 4–7.
        let mut a: [int32x4_t; 8] = core::array::from_fn(|i| ld1_4s(p.add(4 * i)));
        for r in 0..rows {
            let row = x.add(r * sw + c0 * S);
            let wr = w.add(r * k).cast::<u64>();
            for kx in 0..k {
                let v = if S == 1 { ld1_8b(row.add(kx)) } else { vld2_s8(row.add(kx)).0 };
                let v = vmovl_s8(v);
                // `Taps` is 8 bytes, 8-aligned: one 64-bit load.
                let (lo, wt) = (vget_low_s16(v), vcreate_s16(wr.add(kx).read()));
                a[0] = vmlal_lane_s16::<0>(a[0], lo, wt);
                a[1] = vmlal_high_lane_s16::<0>(a[1], v, wt);
                a[2] = vmlal_lane_s16::<1>(a[2], lo, wt);
                a[3] = vmlal_high_lane_s16::<1>(a[3], v, wt);
                a[4] = vmlal_lane_s16::<2>(a[4], lo, wt);
                a[5] = vmlal_high_lane_s16::<2>(a[5], v, wt);
                a[6] = vmlal_lane_s16::<3>(a[6], lo, wt);
                a[7] = vmlal_high_lane_s16::<3>(a[7], v, wt);
            }
        }
        for (i, v) in a.iter().enumerate() {
            st1_4s(p.add(4 * i), *v);
        }
    }

    // The target is built with strict alignment, and LLVM then splits a vector load or store
    // through a pointer of smaller alignment into byte or word accesses (an unaligned `vld1_s8`
    // became 8 `LDRB` and 7 `ORR`). `LD1` / `ST1` need only element alignment, so these name
    // the instructions.

    /// [`super::dot_i8`] over `chunks` blocks of 16 bytes.
    ///
    /// # Safety
    /// `w` and `x` must be readable for `16·chunks` bytes.
    #[inline(always)]
    pub(super) unsafe fn dot_i8(w: *const i8, x: *const i8, chunks: usize) -> (i32, i32) {
        let (mut d0, mut d1, mut s) = (vdupq_n_s32(0), vdupq_n_s32(0), vdupq_n_s32(0));
        for c in 0..chunks {
            let (wv, xv) = (ld1_16b(w.add(16 * c)), ld1_16b(x.add(16 * c)));
            d0 = vpadalq_s16(d0, vmull_s8(vget_low_s8(wv), vget_low_s8(xv)));
            d1 = vpadalq_s16(d1, vmull_high_s8(wv, xv));
            s = vpadalq_s16(s, vpaddlq_s8(wv));
        }
        (vaddvq_s32(vaddq_s32(d0, d1)), vaddvq_s32(s))
    }

    /// [`super::dot2_i8`] over `chunks` blocks of 16 bytes.
    ///
    /// # Safety
    /// `w0`, `w1` and `x` must be readable for `16·chunks` bytes.
    #[inline(always)]
    pub(super) unsafe fn dot2_i8(
        w0: *const i8,
        w1: *const i8,
        x: *const i8,
        chunks: usize,
    ) -> [(i32, i32); 2] {
        let z = vdupq_n_s32(0);
        let (mut a0, mut a1, mut b0, mut b1, mut s0, mut s1) = (z, z, z, z, z, z);
        for c in 0..chunks {
            let xv = ld1_16b(x.add(16 * c));
            let (u, v) = (ld1_16b(w0.add(16 * c)), ld1_16b(w1.add(16 * c)));
            let xl = vget_low_s8(xv);
            a0 = vpadalq_s16(a0, vmull_s8(vget_low_s8(u), xl));
            a1 = vpadalq_s16(a1, vmull_high_s8(u, xv));
            b0 = vpadalq_s16(b0, vmull_s8(vget_low_s8(v), xl));
            b1 = vpadalq_s16(b1, vmull_high_s8(v, xv));
            s0 = vpadalq_s16(s0, vpaddlq_s8(u));
            s1 = vpadalq_s16(s1, vpaddlq_s8(v));
        }
        [(vaddvq_s32(vaddq_s32(a0, a1)), vaddvq_s32(s0)), (vaddvq_s32(vaddq_s32(b0, b1)), vaddvq_s32(s1))]
    }

    /// [`super::dot4_i8`] over `chunks` blocks of 16 bytes, in one assembly loop.
    ///
    /// # Safety
    /// Each `w[r]` and `x` must be readable for `16·chunks` bytes.
    #[inline(always)]
    pub(super) unsafe fn dot4_i8(w: [*const i8; 4], x: *const i8, chunks: usize) -> [i32; 4] {
        let z = vdupq_n_s32(0);
        let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
        if chunks > 0 {
            core::arch::asm!(
                "2:",
                "ld1 {{v16.16b}}, [{x}], #16",
                "ld1 {{v17.16b}}, [{w0}], #16",
                "ld1 {{v18.16b}}, [{w1}], #16",
                "ld1 {{v19.16b}}, [{w2}], #16",
                "ld1 {{v20.16b}}, [{w3}], #16",
                "smull v21.8h, v17.8b, v16.8b",
                "smull2 v17.8h, v17.16b, v16.16b",
                "smull v22.8h, v18.8b, v16.8b",
                "smull2 v18.8h, v18.16b, v16.16b",
                "smull v23.8h, v19.8b, v16.8b",
                "smull2 v19.8h, v19.16b, v16.16b",
                "smull v24.8h, v20.8b, v16.8b",
                "smull2 v20.8h, v20.16b, v16.16b",
                "sadalp {a0:v}.4s, v21.8h",
                "sadalp {a1:v}.4s, v22.8h",
                "sadalp {a2:v}.4s, v23.8h",
                "sadalp {a3:v}.4s, v24.8h",
                "sadalp {a0:v}.4s, v17.8h",
                "sadalp {a1:v}.4s, v18.8h",
                "sadalp {a2:v}.4s, v19.8h",
                "sadalp {a3:v}.4s, v20.8h",
                "subs {n}, {n}, #1",
                "b.ne 2b",
                x = inout(reg) x => _,
                w0 = inout(reg) w[0] => _,
                w1 = inout(reg) w[1] => _,
                w2 = inout(reg) w[2] => _,
                w3 = inout(reg) w[3] => _,
                n = inout(reg) chunks => _,
                a0 = inout(vreg) a0,
                a1 = inout(vreg) a1,
                a2 = inout(vreg) a2,
                a3 = inout(vreg) a3,
                out("v16") _, out("v17") _, out("v18") _, out("v19") _, out("v20") _,
                out("v21") _, out("v22") _, out("v23") _, out("v24") _,
                options(readonly, nostack),
            );
        }
        [vaddvq_s32(a0), vaddvq_s32(a1), vaddvq_s32(a2), vaddvq_s32(a3)]
    }

    /// `[Σ w·d0, Σ w·d1, Σ w·d2]` over `chunks` blocks of 8 lanes: int8 `w` widened to 16
    /// bits (`SSHLL`/`SSHLL2`), `SMLAL`/`SMLAL2` with each digit's i16 lanes into 32-bit lanes,
    /// reduced once at the end. Two blocks per step in one assembly loop (post-indexed `LD1`,
    /// two registers per digit load: 20 instructions per 48 MACs), an odd last block in
    /// intrinsics. Exact while every sum fits i32 (the caller's block bound,
    /// [`super::WIDE_DIGIT_BLOCK`]).
    ///
    /// # Safety
    /// `w` must be readable for `8·chunks` bytes and each `d[k]` for `8·chunks` i16, 2-aligned.
    #[inline(always)]
    pub(super) unsafe fn dot_digits(w: *const i8, d: [*const i16; 3], chunks: usize) -> [i32; 3] {
        let z = vdupq_n_s32(0);
        let (mut a0, mut a1, mut a2) = (z, z, z);
        let pairs = chunks / 2;
        if pairs > 0 {
            core::arch::asm!(
                "2:",
                "ld1 {{v16.16b}}, [{pw}], #16",
                "sshll v17.8h, v16.8b, #0",
                "sshll2 v16.8h, v16.16b, #0",
                "ld1 {{v18.8h, v19.8h}}, [{p0}], #32",
                "ld1 {{v20.8h, v21.8h}}, [{p1}], #32",
                "ld1 {{v22.8h, v23.8h}}, [{p2}], #32",
                "smlal {a0:v}.4s, v18.4h, v17.4h",
                "smlal {a1:v}.4s, v20.4h, v17.4h",
                "smlal {a2:v}.4s, v22.4h, v17.4h",
                "smlal2 {a0:v}.4s, v18.8h, v17.8h",
                "smlal2 {a1:v}.4s, v20.8h, v17.8h",
                "smlal2 {a2:v}.4s, v22.8h, v17.8h",
                "smlal {a0:v}.4s, v19.4h, v16.4h",
                "smlal {a1:v}.4s, v21.4h, v16.4h",
                "smlal {a2:v}.4s, v23.4h, v16.4h",
                "smlal2 {a0:v}.4s, v19.8h, v16.8h",
                "smlal2 {a1:v}.4s, v21.8h, v16.8h",
                "smlal2 {a2:v}.4s, v23.8h, v16.8h",
                "subs {n}, {n}, #1",
                "b.ne 2b",
                pw = inout(reg) w => _,
                p0 = inout(reg) d[0] => _,
                p1 = inout(reg) d[1] => _,
                p2 = inout(reg) d[2] => _,
                n = inout(reg) pairs => _,
                a0 = inout(vreg) a0,
                a1 = inout(vreg) a1,
                a2 = inout(vreg) a2,
                out("v16") _, out("v17") _, out("v18") _, out("v19") _,
                out("v20") _, out("v21") _, out("v22") _, out("v23") _,
                options(readonly, nostack),
            );
        }
        if chunks % 2 == 1 {
            let c = chunks - 1;
            let wl = vmovl_s8(ld1_8b(w.add(8 * c)));
            for (acc, &p) in [&mut a0, &mut a1, &mut a2].into_iter().zip(&d) {
                let x0 = ld1_8h(p.add(8 * c));
                *acc = vmlal_s16(*acc, vget_low_s16(wl), vget_low_s16(x0));
                *acc = vmlal_high_s16(*acc, wl, x0);
            }
        }
        [vaddvq_s32(a0), vaddvq_s32(a1), vaddvq_s32(a2)]
    }

    /// `LD1 {v.8h}`: 8 halfwords from a 2-aligned `p`.
    ///
    /// # Safety
    /// `p` must be 2-aligned and readable for 16 bytes.
    #[inline(always)]
    unsafe fn ld1_8h(p: *const i16) -> int16x8_t {
        let v: int16x8_t;
        core::arch::asm!("ld1 {{{v:v}.8h}}, [{p}]", v = lateout(vreg) v, p = in(reg) p,
            options(pure, readonly, nostack, preserves_flags));
        v
    }

    /// `LD1 {v.8b}`: 8 bytes from `p` (any alignment).
    ///
    /// # Safety
    /// `p` must be readable for 8 bytes.
    #[inline(always)]
    pub(super) unsafe fn ld1_8b(p: *const i8) -> int8x8_t {
        let v: int8x8_t;
        core::arch::asm!("ld1 {{{v:v}.8b}}, [{p}]", v = lateout(vreg) v, p = in(reg) p,
            options(pure, readonly, nostack, preserves_flags));
        v
    }

    /// `LD1 {v.16b}`: 16 bytes from `p` (any alignment).
    ///
    /// # Safety
    /// `p` must be readable for 16 bytes.
    #[inline(always)]
    pub(super) unsafe fn ld1_16b(p: *const i8) -> int8x16_t {
        let v: int8x16_t;
        core::arch::asm!("ld1 {{{v:v}.16b}}, [{p}]", v = lateout(vreg) v, p = in(reg) p,
            options(pure, readonly, nostack, preserves_flags));
        v
    }

    /// `ST1 {v.16b}`: 16 bytes to `p` (any alignment).
    ///
    /// # Safety
    /// `p` must be writable for 16 bytes.
    #[inline(always)]
    pub(super) unsafe fn st1_16b(p: *mut i8, v: int8x16_t) {
        core::arch::asm!("st1 {{{v:v}.16b}}, [{p}]", v = in(vreg) v, p = in(reg) p,
            options(nostack, preserves_flags));
    }

    /// `LD1 {v.4s}`: 4 words from a 4-aligned `p`.
    ///
    /// # Safety
    /// `p` must be 4-aligned and readable for 16 bytes.
    #[inline(always)]
    unsafe fn ld1_4s(p: *const i32) -> int32x4_t {
        let v: int32x4_t;
        core::arch::asm!("ld1 {{{v:v}.4s}}, [{p}]", v = lateout(vreg) v, p = in(reg) p,
            options(pure, readonly, nostack, preserves_flags));
        v
    }

    /// `ST1 {v.4s}`: 4 words to a 4-aligned `p`.
    ///
    /// # Safety
    /// `p` must be 4-aligned and writable for 16 bytes.
    #[inline(always)]
    unsafe fn st1_4s(p: *mut i32, v: int32x4_t) {
        core::arch::asm!("st1 {{{v:v}.4s}}, [{p}]", v = in(vreg) v, p = in(reg) p,
            options(nostack, preserves_flags));
    }
}

/// `(Σ w[i]·x[i], Σ w[i])` over the common length of `w` and `x`, in wrapping i32 (exact while
/// the sums fit: `n ≤ 2^16` inputs keep `|Σ w·x| ≤ 2^16·127·128 < 2^31`). On AArch64 16 inputs
/// at a time on NEON (`SMULL`/`SMULL2` of the bytes into 16-bit products, `|w·x| ≤ 127·128`
/// fits, `SADALP` into 32-bit lanes; `SADDLP`/`SADALP` for the weight sum), the tail in plain
/// Rust; elsewhere [`dot_i8_portable`]. The zero-point fold of an int8 linear layer:
/// `Σ w·(x − z) = Σ w·x − z·Σ w`.
#[inline(always)]
pub fn dot_i8(w: &[i8], x: &[i8]) -> (i32, i32) {
    #[cfg(target_arch = "aarch64")]
    {
        let n = w.len().min(x.len());
        let whole = n / 16 * 16;
        // SAFETY: the NEON loop reads `whole ≤ n` bytes from each slice, 16 at a time from
        // offsets below `whole`; byte loads need no alignment.
        let (d, sw) = unsafe { neon::dot_i8(w.as_ptr(), x.as_ptr(), whole / 16) };
        let (td, ts) = dot_i8_portable(&w[whole..n], &x[whole..n]);
        return (d.wrapping_add(td), sw.wrapping_add(ts));
    }
    #[allow(unreachable_code)]
    dot_i8_portable(w, x)
}

/// [`dot_i8`] of two weight rows against one input: `[(Σ w0·x, Σ w0), (Σ w1·x, Σ w1)]` (the
/// input vector is loaded once for both rows on NEON). Every slice is cut to the shortest.
#[inline(always)]
pub fn dot2_i8(w0: &[i8], w1: &[i8], x: &[i8]) -> [(i32, i32); 2] {
    #[cfg(target_arch = "aarch64")]
    {
        let n = w0.len().min(w1.len()).min(x.len());
        let whole = n / 16 * 16;
        // SAFETY: the NEON loop reads `whole ≤ n` bytes from each of the three slices, 16 at a
        // time from offsets below `whole`; byte loads need no alignment.
        let r = unsafe { neon::dot2_i8(w0.as_ptr(), w1.as_ptr(), x.as_ptr(), whole / 16) };
        let (t0, t1) =
            (dot_i8_portable(&w0[whole..n], &x[whole..n]), dot_i8_portable(&w1[whole..n], &x[whole..n]));
        return [
            (r[0].0.wrapping_add(t0.0), r[0].1.wrapping_add(t0.1)),
            (r[1].0.wrapping_add(t1.0), r[1].1.wrapping_add(t1.1)),
        ];
    }
    #[allow(unreachable_code)]
    [dot_i8_portable(w0, x), dot_i8_portable(w1, x)]
}

/// `[Σ w[r][i]·x[i]]` for four weight rows against one input, in wrapping i32 over the
/// shortest slice (exact while `n ≤ 2^17`: `|w·x| ≤ 2^14`), without the weight sums of
/// [`dot_i8`] (the int8 linear layer whose zero-point fold is done once,
/// [`super::linear_i8::linear_i8_folded`]). On AArch64 16 inputs at a time in one assembly loop
/// (post-indexed `LD1` of the input and the four rows, `SMULL`/`SMULL2` into 16-bit products,
/// `SADALP` into 32-bit lanes: 23 instructions per 64 MACs), the tail in plain Rust; elsewhere
/// plain Rust.
#[inline(always)]
pub fn dot4_i8(w: [&[i8]; 4], x: &[i8]) -> [i32; 4] {
    let n = w.iter().fold(x.len(), |n, r| n.min(r.len()));
    #[cfg(target_arch = "aarch64")]
    let (done, mut acc) = {
        let chunks = n / 16;
        // SAFETY: the loop reads `16·chunks ≤ n` bytes from each of the five slices.
        let a = unsafe {
            neon::dot4_i8([w[0].as_ptr(), w[1].as_ptr(), w[2].as_ptr(), w[3].as_ptr()], x.as_ptr(), chunks)
        };
        (16 * chunks, a)
    };
    #[cfg(not(target_arch = "aarch64"))]
    let (done, mut acc) = (0, [0i32; 4]);
    for (a, r) in acc.iter_mut().zip(w) {
        *a = a.wrapping_add(dot_i8_portable(&r[done..n], &x[done..n]).0);
    }
    acc
}

/// Magnitude bound of the wide sums [`split_wide`] takes: `|s| < 2^43`.
pub const WIDE_SUM_BOUND: i64 = 1 << 43;

/// Bits of one digit of [`split_wide`].
pub const WIDE_DIGIT_BITS: u32 = 15;

/// Inputs of one exact i32 block of [`dot_i8_split`]: `512·128·(2^15 − 1) < 2^31`, so the
/// products of one block with any digit (`|w| ≤ 128`, `|digit| < 2^15`) sum exactly in i32.
pub const WIDE_DIGIT_BLOCK: usize = 512;

/// Splits wide sums for [`dot_i8_split`] into three 15-bit digits:
/// `s[i] = d[0][i] + d[1][i]·2^15 + d[2][i]·2^30` with `d[0][i], d[1][i] ∈ [0, 2^15)` and
/// `d[2][i] = s[i] >> 30` (arithmetic), so `|d[2][i]| ≤ 2^13` and every digit is an i16.
/// `false` (nothing written) when a value is not below [`WIDE_SUM_BOUND`] in magnitude or a
/// digit slice is shorter than `s`.
pub fn split_wide(s: &[i64], d: [&mut [i16]; 3]) -> bool {
    // A fold without early exit (vectorised), not `any`.
    let over = s.iter().fold(false, |o, v| o | (v.unsigned_abs() >= WIDE_SUM_BOUND as u64));
    if d.iter().any(|x| x.len() < s.len()) || over {
        return false;
    }
    let [d0, d1, d2] = d;
    let mask = (1i64 << WIDE_DIGIT_BITS) - 1;
    for (((a, b), c), &v) in d0.iter_mut().zip(d1.iter_mut()).zip(d2.iter_mut()).zip(s) {
        *a = (v & mask) as i16;
        *b = ((v >> WIDE_DIGIT_BITS) & mask) as i16;
        *c = (v >> (2 * WIDE_DIGIT_BITS)) as i16;
    }
    true
}

/// `Σ w[i]·(d[0][i] + d[1][i]·2^15 + d[2][i]·2^30)` in wrapping i64 over the common length: the
/// int8 weights against wide sums split by [`split_wide`] (the sparse MFA's value projection of
/// its sampled sums, `docs/int8-contract.md` §18.1) — the same integer as `Σ w·s`. Each digit's
/// products are summed in i32 over blocks of [`WIDE_DIGIT_BLOCK`] inputs (exact: the bound of
/// that constant), the block sums combined in i64. On AArch64 16 lanes at a time on NEON
/// (`SSHLL` the weights to 16 bits, `SMLAL`/`SMLAL2` with each digit's 16-bit lanes into 32-bit
/// lanes), then 8 lanes, the tail in plain Rust; elsewhere plain Rust.
#[inline(always)]
pub fn dot_i8_split(w: &[i8], d: [&[i16]; 3]) -> i64 {
    let n = w.len().min(d[0].len()).min(d[1].len()).min(d[2].len());
    let mut sums = [0i64; 3];
    let mut start = 0;
    while start < n {
        let end = n.min(start + WIDE_DIGIT_BLOCK);
        // The NEON part: whole blocks of 8 lanes (none elsewhere).
        #[cfg(target_arch = "aarch64")]
        let (done, mut block) = {
            let chunks = (end - start) / 8;
            let p = |x: &[i16]| x[start..].as_ptr();
            // SAFETY: the loop reads `8·chunks ≤ end − start` bytes of `w` and as many i16 of
            // each digit slice (2-aligned) from `start`; `end ≤ n` bounds every slice.
            let b = unsafe { neon::dot_digits(w[start..].as_ptr(), [p(d[0]), p(d[1]), p(d[2])], chunks) };
            (start + 8 * chunks, b)
        };
        #[cfg(not(target_arch = "aarch64"))]
        let (done, mut block) = (start, [0i32; 3]);
        for (k, b) in block.iter_mut().enumerate() {
            for (&wv, &x) in w[done..end].iter().zip(&d[k][done..end]) {
                *b = b.wrapping_add(i32::from(wv) * i32::from(x));
            }
        }
        for (s, b) in sums.iter_mut().zip(block) {
            *s = s.wrapping_add(i64::from(b));
        }
        start = end;
    }
    sums[0]
        .wrapping_add(sums[1].wrapping_mul(1 << WIDE_DIGIT_BITS))
        .wrapping_add(sums[2].wrapping_mul(1 << (2 * WIDE_DIGIT_BITS)))
}

/// `Σ w[i]·s[i]` in wrapping i64 (the plain form of [`dot_i8_split`]).
#[inline(always)]
pub fn dot_i8_i64(w: &[i8], s: &[i64]) -> i64 {
    w.iter().zip(s).fold(0i64, |a, (&w, &v)| a.wrapping_add(i64::from(w).wrapping_mul(v)))
}

/// The portable [`dot_i8`].
#[inline(always)]
pub fn dot_i8_portable(w: &[i8], x: &[i8]) -> (i32, i32) {
    w.iter().zip(x).fold((0i32, 0i32), |(d, s), (&w, &x)| {
        (d.wrapping_add(i32::from(w) * i32::from(x)), s.wrapping_add(i32::from(w)))
    })
}

/// `dst.copy_from_slice(src)` for byte rows (`dst` and `src` of equal length, else nothing is
/// copied and the result is `false`). On AArch64 in 16-byte `LD1` / `ST1` pieces (the
/// strict-alignment build's `memcpy` copies unaligned rows byte by byte), elsewhere
/// `copy_from_slice`.
#[inline(always)]
pub fn copy_bytes(dst: &mut [i8], src: &[i8]) -> bool {
    if dst.len() != src.len() {
        return false;
    }
    #[cfg(target_arch = "aarch64")]
    {
        let n = dst.len();
        if n >= 16 {
            // 16-byte pieces from the start, then the last 16 bytes (overlapping the previous
            // piece, with the same values): no byte tail.
            let (d, s) = (dst.as_mut_ptr(), src.as_ptr());
            let mut at = 0;
            while at + 16 <= n {
                // SAFETY: `at + 16 ≤ n`: the 16 bytes at `at` lie inside both slices; LD1/ST1
                // of bytes need no alignment.
                unsafe { neon::st1_16b(d.add(at), neon::ld1_16b(s.add(at))) };
                at += 16;
            }
            if at < n {
                // SAFETY: `n ≥ 16`: the last 16 bytes start at `n − 16 ≥ 0`.
                unsafe { neon::st1_16b(d.add(n - 16), neon::ld1_16b(s.add(n - 16))) };
            }
            return true;
        }
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = s;
        }
        return true;
    }
    #[allow(unreachable_code)]
    {
        dst.copy_from_slice(src);
        true
    }
}

/// Both 16-bit lanes set to `v` (wrapping), e.g. the offset `−z_x` for [`Dsp::sxtab16`].
#[inline(always)]
pub const fn splat16(v: i32) -> u32 {
    (v as u16 as u32) * 0x0001_0001
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wide block against the sum written out, for strides 1 and 2, rows wider than the
    /// tile, extreme values; and the refusals when a read would leave the slices.
    #[test]
    fn wide_block_sums_and_bounds() {
        let (sw, rows, k, c0) = (40usize, 5usize, 3usize, 2usize);
        let mut seed = 7u32;
        let mut next = move || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 24) as u8 as i8
        };
        let mut stage: std::vec::Vec<i8> = (0..sw * rows).map(|_| next()).collect();
        stage[3] = -128;
        stage[4] = 127;
        let mut packed: std::vec::Vec<Taps> =
            (0..rows * k).map(|_| Taps(core::array::from_fn(|_| next() as i16))).collect();
        packed[0] = Taps([-128, 127, -127, 0]);
        fn check<const S: usize>(
            block: impl Fn(&mut [[i32; WIDE_OX]; WIDE_OC], &[i8], &[Taps]) -> bool,
            stage: &[i8],
            packed: &[Taps],
            sw: usize,
            rows: usize,
            k: usize,
            c0: usize,
        ) {
            let start: [[i32; WIDE_OX]; WIDE_OC] =
                core::array::from_fn(|o| core::array::from_fn(|j| (o * 8 + j) as i32 - 9));
            let mut want = start;
            for r in 0..rows {
                for kx in 0..k {
                    for (o, row) in want.iter_mut().enumerate() {
                        for (j, v) in row.iter_mut().enumerate() {
                            let x = stage[r * sw + c0 * S + kx + j * S] as i32;
                            *v += packed[r * k + kx].0[o] as i32 * x;
                        }
                    }
                }
            }
            let mut acc = start;
            assert!(block(&mut acc, stage, packed));
            assert_eq!(acc, want, "stride {S}");
            // One tap too few, or the last row's reads past the staged bytes: nothing added.
            let mut acc = start;
            assert!(!block(&mut acc, stage, &packed[..rows * k - 1]));
            let end = (rows - 1) * sw + c0 * S + (k - 1) + (WIDE_OX - 1) * S;
            assert!(!block(&mut acc, &stage[..end], packed));
            assert_eq!(acc, start);
            // Exactly the bytes read is enough.
            assert!(block(&mut acc, &stage[..end + 1], packed));
        }
        let geo = (sw, rows, k, c0);
        for s in [1, 2, 3] {
            let portable =
                |a: &mut _, st: &[i8], p: &[Taps]| wide_block_portable(a, st, sw, rows, k, s, c0, p);
            match s {
                1 => check::<1>(portable, &stage, &packed, sw, rows, k, c0),
                2 => check::<2>(portable, &stage, &packed, sw, rows, k, c0),
                _ => check::<3>(portable, &stage, &packed, sw, rows, k, c0),
            }
        }
        check::<1>(|a, st, p| wide_block::<1>(a, st, geo, p), &stage, &packed, sw, rows, k, c0);
        check::<2>(|a, st, p| wide_block::<2>(a, st, geo, p), &stage, &packed, sw, rows, k, c0);
        // No rows: nothing to add, nothing read.
        let mut acc = [[5i32; WIDE_OX]; WIDE_OC];
        assert!(wide_block::<1>(&mut acc, &[], (sw, 0, k, c0), &[]));
        assert_eq!(acc, [[5; WIDE_OX]; WIDE_OC]);
    }

    #[test]
    fn portable_twin_hand_worked() {
        // lanes (−3, 7)·(100, −2) + 5 = −300 − 14 + 5
        assert_eq!(Portable::smlad(5, word(-3, 7), word(100, -2)), -309);
        // extremes: (−32768)·(−32768)·2 = 2^31 wraps to i32::MIN; + (−1)
        assert_eq!(Portable::smlad(-1, word(-32768, -32768), word(-32768, -32768)), i32::MAX);
        let x = u32::from_le_bytes([0x80, 0x7f, 0xff, 0x01]); // −128, 127, −1, 1
        assert_eq!(lanes(Portable::sxtab16(splat16(10), x)), (-118, 9));
        assert_eq!(lanes(Portable::sxtab16_ror8(splat16(-10), x)), (117, -9));
        assert_eq!(lanes(Portable::sxtab16(word(32767, 0), 0x0000_0001)), (-32768, 0));
        assert_eq!(splat16(-3), 0xfffd_fffd);
    }

    #[test]
    fn split_dot_of_long_rows_sums_exact_blocks() {
        // Extreme operands over 1500 inputs (two whole blocks of 512, then 476 with a tail of
        // 4): every block's digit sums are at the edge of i32, the total needs i64.
        let b = WIDE_SUM_BOUND - 1;
        for (n, wv, v) in [(1500usize, -128i8, b), (1500, 127, -b), (1029, -128, -b), (7, 3, b)] {
            let w = std::vec![wv; n];
            let s = std::vec![v; n];
            let mut dg = [std::vec![0i16; n], std::vec![0i16; n], std::vec![0i16; n]];
            let [d0, d1, d2] = &mut dg;
            assert!(split_wide(&s, [d0, d1, d2]));
            let want = i128::from(wv) * i128::from(v) * n as i128;
            assert_eq!(i128::from(dot_i8_split(&w, [&dg[0], &dg[1], &dg[2]])), want, "n = {n}");
        }
        // Mismatched lengths: the common length counts; a short digit slice refuses the split.
        let (w, s) = ([1i8, 2, 3], [5i64, -7, 1 << 40]);
        let mut dg = [[0i16; 3]; 3];
        let [d0, d1, d2] = &mut dg;
        assert!(split_wide(&s, [d0, d1, d2]));
        assert_eq!(dot_i8_split(&w[..2], [&dg[0], &dg[1], &dg[2]]), 5 - 14);
        let mut short = [0i16; 2];
        let [d0, d1, _] = &mut dg;
        assert!(!split_wide(&s, [d0, d1, &mut short]));
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(400))]

        /// The dot products against the sums written out in i64/i128: `dot_i8`, `dot2_i8` (odd
        /// lengths, tails, extreme bytes), and `dot_i8_split` after `split_wide` on sums up to
        /// ±(2^43 − 1), which must equal `Σ w·s`; `split_wide` refuses 2^43.
        #[test]
        fn dot_products_equal_the_sums(
            w0 in proptest::collection::vec(proptest::prelude::any::<i8>(), 0..90),
            seed in proptest::prelude::any::<u64>(),
        ) {
            let n = w0.len();
            let mut st = seed | 1;
            let mut next = move || { st ^= st << 13; st ^= st >> 7; st ^= st << 17; st };
            let pick = |r: u64| match r % 5 { 0 => -128i8, 1 => 127, _ => r as i8 };
            let w1: std::vec::Vec<i8> = (0..n).map(|_| pick(next())).collect();
            let x: std::vec::Vec<i8> = (0..n).map(|_| pick(next())).collect();
            let want = |w: &[i8]| {
                let d: i64 = w.iter().zip(&x).map(|(&a, &b)| i64::from(a) * i64::from(b)).sum();
                let s: i64 = w.iter().map(|&a| i64::from(a)).sum();
                (d as i32, s as i32)
            };
            proptest::prop_assert_eq!(dot_i8(&w0, &x), want(&w0));
            proptest::prop_assert_eq!(dot2_i8(&w0, &w1, &x), [want(&w0), want(&w1)]);
            let b = WIDE_SUM_BOUND - 1;
            let wide: std::vec::Vec<i64> = (0..n)
                .map(|_| match next() % 4 { 0 => b, 1 => -b, _ => (next() % (2 * b as u64)) as i64 - b })
                .collect();
            let exact: i128 = w0.iter().zip(&wide).map(|(&a, &v)| i128::from(a) * i128::from(v)).sum();
            let mut dg = [std::vec![0i16; n], std::vec![0i16; n], std::vec![0i16; n]];
            {
                let [a, b, c] = &mut dg;
                proptest::prop_assert!(split_wide(&wide, [a, b, c]));
            }
            for (i, &v) in wide.iter().enumerate() {
                let (a, b, c) = (i64::from(dg[0][i]), i64::from(dg[1][i]), i64::from(dg[2][i]));
                proptest::prop_assert!((0..1 << 15).contains(&a) && (0..1 << 15).contains(&b));
                proptest::prop_assert!(c.abs() <= 1 << 13 && a + (b << 15) + (c << 30) == v);
            }
            proptest::prop_assert_eq!(i128::from(dot_i8_split(&w0, [&dg[0], &dg[1], &dg[2]])), exact);
            proptest::prop_assert_eq!(i128::from(dot_i8_i64(&w0, &wide)), exact);
            if n > 0 {
                let mut over = wide.clone();
                over[n - 1] = WIDE_SUM_BOUND;
                let [a, b, c] = &mut dg;
                proptest::prop_assert!(!split_wide(&over, [a, b, c]));
            }
        }
    }
}
