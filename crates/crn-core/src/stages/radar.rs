//! Radar stream (CRN-SPEC §2).
