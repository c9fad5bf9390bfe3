//! Camera stream: DepthNet (CRN-SPEC §1).
