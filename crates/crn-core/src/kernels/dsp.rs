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

/// Both 16-bit lanes set to `v` (wrapping), e.g. the offset `−z_x` for [`Dsp::sxtab16`].
#[inline(always)]
pub const fn splat16(v: i32) -> u32 {
    (v as u16 as u32) * 0x0001_0001
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
