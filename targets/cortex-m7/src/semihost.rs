//! Output and exit over Arm semihosting (QEMU `-semihosting-config enable=on,target=native`).

use core::fmt::{self, Write};

use cortex_m_semihosting::hio;

/// Longest protocol line; longer lines are cut (the protocol's lines are all far shorter).
const LINE: usize = 160;

/// Writes one protocol line (the text of `args` and a newline) to the host's stdout in one
/// semihosting call.
pub fn write_line(args: fmt::Arguments<'_>) {
    let mut s: heapless::String<LINE> = heapless::String::new();
    // A line longer than LINE is cut at the capacity; the rest is dropped.
    let _ = s.write_fmt(args);
    if s.len() == LINE {
        s.pop();
    }
    let _ = s.push('\n');
    if let Ok(mut out) = hio::hstdout() {
        let _ = out.write_all(s.as_bytes());
    }
}

/// `line!("fmt", args…)`: one protocol line.
macro_rules! line {
    ($($arg:tt)*) => { $crate::semihost::write_line(format_args!($($arg)*)) };
}
pub(crate) use line;

/// `SYS_EXIT_EXTENDED` (semihosting v2): the host exits with the given status code.
const SYS_EXIT_EXTENDED: usize = 0x20;
/// `ADS_Stopped_ApplicationExit`: a normal application exit.
const ADP_STOPPED_APPLICATION_EXIT: usize = 0x20026;

/// Ends the program: QEMU exits with `status` (0 = success).
pub fn exit(status: u32) -> ! {
    let block = [ADP_STOPPED_APPLICATION_EXIT, status as usize];
    #[allow(unsafe_code)]
    // SAFETY: SYS_EXIT_EXTENDED reads a two-word parameter block (reason, subcode) through the
    // pointer in r1; `block` is exactly that and lives across the call. The call does not
    // return under QEMU; if a debugger resumes us we fall through to the loop below.
    unsafe {
        cortex_m_semihosting::syscall(SYS_EXIT_EXTENDED, &block);
    }
    loop {
        cortex_m::asm::bkpt();
    }
}
