//! Geometry: calibration inversion and the frustum → BEV lookup tables (CRN-SPEC §4).
