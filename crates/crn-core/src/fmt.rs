//! Optional logging, mapped to `defmt` when the `defmt` feature is on and to nothing otherwise.

/// Logs a debug message through defmt when the feature is enabled; compiles to nothing else.
#[macro_export]
macro_rules! debug {
    ($($arg:tt)*) => {{
        #[cfg(feature = "defmt")]
        defmt::debug!($($arg)*);
    }};
}
