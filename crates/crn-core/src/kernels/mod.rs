//! Kernels: one operation per file, scalar specification first.
