//! Radar-assisted view transformation (CRN-SPEC §3).
