//! The only module with `unsafe` and assembly: the entry point, the exception vectors, the
//! console (PL011 UART), semihosting exit, the PMU counters, the stack scan and the one-time
//! hand-out of the static arena.
//!
//! Boot state (QEMU `virt`, `-kernel` ELF, no `secure`/`virtualization`): one core at EL1, MMU
//! and caches off. `_start` turns the MMU and caches on with an identity map (the RAM Normal
//! write-back memory, everything below it Device), as an application core of an ECU runs, so
//! unaligned accesses to RAM are allowed and `.cargo/config.toml` builds without the target's
//! default `strict-align` (with it, LLVM split every vector load it could not prove 16-byte
//! aligned into byte or word loads).

#![allow(unsafe_code)]

use core::arch::{asm, global_asm};
use core::fmt;
use core::ptr::{addr_of, addr_of_mut};

use crn_core::plan::plan_for;

use crate::config::{self, CFG};

/// Word painted over the whole stack before Rust runs; [`stack_used`] finds the deepest word
/// that was overwritten.
pub const STACK_PAINT: u64 = 0x5CA1_AB1E_DEAD_BEEF;

global_asm!(
    r#"
    .section .text.entry, "ax"
    .global _start
_start:
    adrp x0, __stack_top
    add  x0, x0, :lo12:__stack_top
    mov  sp, x0
    // Paint the stack (nothing lives on it yet).
    adrp x1, __stack_bottom
    add  x1, x1, :lo12:__stack_bottom
    ldr  x2, ={paint}
1:  cmp  x1, x0
    b.hs 2f
    str  x2, [x1], #8
    b    1b
    // Zero .bss (8-byte aligned bounds; plain stores, DC ZVA faults on Device memory).
2:  adrp x1, __bss_start
    add  x1, x1, :lo12:__bss_start
    adrp x0, __bss_end
    add  x0, x0, :lo12:__bss_end
3:  cmp  x1, x0
    b.hs 4f
    str  xzr, [x1], #8
    b    3b
    // The MMU on, identity-mapped, as an ECU's application core runs: one level-1 table of
    // 1 GiB blocks (4 KiB granule, 39-bit addresses). Block 0 (the UART, flash, GIC) is
    // Device-nGnRnE; block 1 (the RAM from 0x4000_0000) is Normal write-back memory, where
    // unaligned accesses are allowed, so the firmware is built without `strict-align`.
4:  adrp x0, __crn_page_table
    add  x0, x0, :lo12:__crn_page_table
    ldr  x1, ={device_block}
    str  x1, [x0]
    ldr  x1, ={ram_block}
    str  x1, [x0, #8]
    ldr  x1, ={mair}
    msr  mair_el1, x1
    ldr  x1, ={tcr}
    msr  tcr_el1, x1
    msr  ttbr0_el1, x0
    dsb  ish
    tlbi vmalle1
    dsb  ish
    isb
    mrs  x1, sctlr_el1
    ldr  x2, ={sctlr_set}
    orr  x1, x1, x2
    bic  x1, x1, #2          // A = 0: no alignment fault on Normal memory
    msr  sctlr_el1, x1
    isb
    // FP/SIMD at EL1 and EL0: CPACR_EL1.FPEN = 0b11. The compiler uses NEON registers freely.
    mov  x0, #(3 << 20)
    msr  cpacr_el1, x0
    adrp x0, __crn_vectors
    add  x0, x0, :lo12:__crn_vectors
    msr  vbar_el1, x0
    isb
    bl   crn_rust_start
5:  wfe
    b    5b

    // Every exception is fatal: report the vector slot, ESR, ELR and FAR, then exit.
    .macro CRN_VECTOR slot
    .balign 128
    mov  x0, #\slot
    b    __crn_exception
    .endm

    .section .text.vectors, "ax"
    .balign 2048
__crn_vectors:
    CRN_VECTOR 0
    CRN_VECTOR 1
    CRN_VECTOR 2
    CRN_VECTOR 3
    CRN_VECTOR 4
    CRN_VECTOR 5
    CRN_VECTOR 6
    CRN_VECTOR 7
    CRN_VECTOR 8
    CRN_VECTOR 9
    CRN_VECTOR 10
    CRN_VECTOR 11
    CRN_VECTOR 12
    CRN_VECTOR 13
    CRN_VECTOR 14
    CRN_VECTOR 15
__crn_exception:
    mrs  x1, esr_el1
    mrs  x2, elr_el1
    mrs  x3, far_el1
    bl   crn_exception
6:  wfe
    b    6b
    .section .bss.crn_page_table, "aw", %nobits
    .balign 4096
__crn_page_table:
    .space 4096
"#,
    paint = const STACK_PAINT,
    device_block = const BLOCK | AF | ATTR_DEVICE,
    ram_block = const 0x4000_0000 | BLOCK | AF | INNER_SHAREABLE | ATTR_NORMAL,
    mair = const MAIR,
    tcr = const TCR,
    sctlr_set = const SCTLR_M | SCTLR_C | SCTLR_I,
);

// Translation: level-1 block descriptors (bits [1:0] = 0b01), the access flag set, attribute
// index 0 = Device-nGnRnE, 1 = Normal inner/outer write-back read/write-allocate (MAIR_EL1).
const BLOCK: u64 = 0b01;
const AF: u64 = 1 << 10;
const INNER_SHAREABLE: u64 = 0b11 << 8;
const ATTR_DEVICE: u64 = 0 << 2;
const ATTR_NORMAL: u64 = 1 << 2;
const MAIR: u64 = 0xFF << 8;
// TCR_EL1: T0SZ = 25 (39-bit, walks start at level 1), table walks inner/outer write-back
// cacheable and inner shareable, 4 KiB granule, TTBR1 walks disabled (EPD1), 40-bit physical.
const TCR: u64 = 25 | (0b01 << 8) | (0b01 << 10) | (0b11 << 12) | (1 << 23) | (0b010 << 32);
const SCTLR_M: u64 = 1 << 0;
const SCTLR_C: u64 = 1 << 2;
const SCTLR_I: u64 = 1 << 12;

/// The arena, sized by the const plan; 64-byte aligned as [`crn_core::arena::Arena`] requires.
#[repr(C, align(64))]
struct ArenaStorage([u8; plan_for(&CFG, config::BLOB_PRECISION).arena_bytes]);

static mut ARENA: ArenaStorage = ArenaStorage([0; plan_for(&CFG, config::BLOB_PRECISION).arena_bytes]);

/// Called once by `_start` with the stack set up, `.bss` zeroed and FP enabled.
#[no_mangle]
extern "C" fn crn_rust_start() -> ! {
    // SAFETY: `_start` calls this function exactly once, on the only running core, with no
    // interrupts enabled, and nothing else names `ARENA`; so this is the only reference to it
    // that ever exists and it may be `'static` and exclusive.
    let arena: &'static mut [u8] = unsafe { &mut (*addr_of_mut!(ARENA)).0 };
    exit(crate::run(arena))
}

#[no_mangle]
extern "C" fn crn_exception(slot: u64, esr: u64, elr: u64, far: u64) -> ! {
    use fmt::Write;
    let _ = writeln!(Uart, "ERROR exception slot={slot} esr={esr:#x} elr={elr:#x} far={far:#x}");
    exit(3)
}

/// The PL011 UART of `virt` (`-nographic` connects it to stdout). QEMU needs no set-up.
pub struct Uart;

const UART_BASE: usize = 0x0900_0000;
const UART_DR: usize = UART_BASE;
const UART_FR: usize = UART_BASE + 0x18;
const UART_FR_TXFF: u32 = 1 << 5;

impl Uart {
    fn put(b: u8) {
        // SAFETY: UART_FR and UART_DR are the PL011's flag and data registers on `virt`,
        // 4-byte aligned MMIO; reading FR and writing DR have no effect beyond the UART.
        unsafe {
            while core::ptr::read_volatile(UART_FR as *const u32) & UART_FR_TXFF != 0 {}
            core::ptr::write_volatile(UART_DR as *mut u32, u32::from(b));
        }
    }
}

impl fmt::Write for Uart {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        s.bytes().for_each(Uart::put);
        Ok(())
    }
}

/// Ends the QEMU run with `code` as its exit status (semihosting `SYS_EXIT_EXTENDED`,
/// reason `ADP_Stopped_ApplicationExit`). Needs `-semihosting-config enable=on`.
pub fn exit(code: u32) -> ! {
    const SYS_EXIT_EXTENDED: u64 = 0x20;
    const ADP_STOPPED_APPLICATION_EXIT: u64 = 0x2_0026;
    let block = [ADP_STOPPED_APPLICATION_EXIT, u64::from(code)];
    // SAFETY: the semihosting call reads the two-word block, which lives across the call;
    // with semihosting enabled QEMU exits here. Without it HLT traps to the vectors, which
    // report the exception and park the core.
    unsafe {
        asm!("hlt #0xf000", in("x0") SYS_EXIT_EXTENDED, in("x1") block.as_ptr(), options(nostack));
    }
    loop {
        // SAFETY: WFE only waits.
        unsafe { asm!("wfe", options(nomem, nostack)) };
    }
}

/// Performance Monitors Unit: cycle counter and event counter 0 = `INST_RETIRED` (0x08).
pub mod pmu {
    use core::arch::asm;

    const PMCR_E: u64 = 1 << 0;
    const PMCR_P: u64 = 1 << 1;
    const PMCR_C: u64 = 1 << 2;
    const PMCR_LC: u64 = 1 << 6;
    const INST_RETIRED: u64 = 0x08;
    const COUNTER0: u64 = 1 << 0;
    const CYCLE_COUNTER: u64 = 1 << 31;

    /// Resets and starts both counters (counting at EL1 and EL0).
    pub fn start() {
        // SAFETY: PMU configuration registers are accessible at EL1 and only change what the
        // counters count; nothing else in the firmware uses the PMU.
        unsafe {
            asm!(
                "msr pmevtyper0_el0, {ev}",
                "msr pmcr_el0, {cr}",
                "msr pmcntenset_el0, {en}",
                "isb",
                ev = in(reg) INST_RETIRED,
                cr = in(reg) PMCR_E | PMCR_P | PMCR_C | PMCR_LC,
                en = in(reg) COUNTER0 | CYCLE_COUNTER,
                options(nostack),
            );
        }
    }

    /// `(instructions retired mod 2^32, cycles)`.
    pub fn read() -> (u32, u64) {
        let (insns, cycles): (u64, u64);
        // SAFETY: reading the PMU counters has no side effects. The ISB keeps the reads after
        // the preceding instructions.
        unsafe {
            asm!(
                "isb",
                "mrs {i}, pmevcntr0_el0",
                "mrs {c}, pmccntr_el0",
                i = out(reg) insns,
                c = out(reg) cycles,
                options(nomem, nostack),
            );
        }
        // PMEVCNTR0_EL0 is 32 bits wide on this PMU (no PMUv3p5 long event counters).
        (insns as u32, cycles)
    }

    /// Instructions retired as a 64-bit count, from the 32-bit `INST_RETIRED` counter.
    ///
    /// The event counter wraps every 2^32 instructions, faster than one full-size stage runs. The
    /// number of wraps since the previous sample is taken from the 64-bit cycle counter: under
    /// `-icount shift=0` QEMU advances one cycle per instruction, so the cycle delta is the
    /// instruction delta up to the few cycles between the two register reads, and the nearest
    /// value congruent to the 32-bit delta is exact.
    pub struct InstructionCounter {
        last: (u32, u64),
        total: u64,
    }

    impl InstructionCounter {
        pub fn start() -> Self {
            start();
            InstructionCounter { last: read(), total: 0 }
        }

        /// Instructions retired since [`InstructionCounter::start`].
        pub fn now(&mut self) -> u64 {
            let (insns, cycles) = read();
            let low = u64::from(insns.wrapping_sub(self.last.0));
            let cycles_elapsed = cycles.wrapping_sub(self.last.1);
            let wraps = (cycles_elapsed.saturating_sub(low) + (1 << 31)) >> 32;
            self.total += low + (wraps << 32);
            self.last = (insns, cycles);
            self.total
        }
    }
}

/// `(used, total)` bytes of the stack: from its top down to the deepest word that no longer
/// holds [`STACK_PAINT`].
pub fn stack_used() -> (usize, usize) {
    extern "C" {
        static __stack_bottom: u64;
        static __stack_top: u64;
    }
    let bottom = addr_of!(__stack_bottom) as usize;
    let top = addr_of!(__stack_top) as usize;
    let mut p = bottom;
    // SAFETY: [__stack_bottom, __stack_top) is the stack region of the linker script, 16-byte
    // aligned RAM; every word in it is readable. Words below the live stack pointer are only
    // read (volatile, so the compiler does not assume their contents).
    while p < top && unsafe { core::ptr::read_volatile(p as *const u64) } == STACK_PAINT {
        p += 8;
    }
    (top - p, top - bottom)
}
