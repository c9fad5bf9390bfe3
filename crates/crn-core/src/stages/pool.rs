//! Voxel pooling to BEV (CRN-SPEC §4).
