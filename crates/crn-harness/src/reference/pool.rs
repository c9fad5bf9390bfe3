//! Voxel pooling of the frustum columns into the BEV grid (CRN-SPEC §4, front-half rules
//! "Pooling"): each column with a valid cell adds `[rvt.frustum | radar.context]` (2C channels)
//! to its cell; the result is the mean over the columns of the cell (`sum / max(count, 1)`).

use super::geometry::Geometry;
use crn_core::config::ModelConfig;

/// Pools all cameras: returns `pool.bev` (2C, Y, X), channels [frustum | radar context].
/// Panics when an input has the wrong length (test-harness use).
pub fn pool(cfg: &ModelConfig, geom: &Geometry, frustum: &[f64], radar_context: &[f64]) -> Vec<f64> {
    let (n_cam, c_n, d_n, w_n) = (cfg.cameras, cfg.context_channels, cfg.depth_bins, cfg.feat_w());
    let cells = cfg.bev_cells();
    let cols = d_n * w_n;
    assert_eq!(frustum.len(), n_cam * c_n * cols, "pool: frustum size");
    assert_eq!(radar_context.len(), n_cam * c_n * cols, "pool: radar context size");
    assert_eq!(geom.cell.len(), n_cam * cols, "pool: geometry size");
    assert_eq!(geom.count.len(), cells, "pool: count size");
    let mut bev = vec![0.0; 2 * c_n * cells];
    for n in 0..n_cam {
        for col in 0..cols {
            let cell = geom.cell[n * cols + col];
            if cell < 0 {
                continue;
            }
            let cell = cell as usize;
            for c in 0..c_n {
                bev[c * cells + cell] += frustum[(n * c_n + c) * cols + col];
                bev[(c_n + c) * cells + cell] += radar_context[(n * c_n + c) * cols + col];
            }
        }
    }
    for c in 0..2 * c_n {
        for (v, &count) in bev[c * cells..(c + 1) * cells].iter_mut().zip(&geom.count) {
            *v /= count.max(1) as f64;
        }
    }
    bev
}

#[cfg(test)]
mod tests {
    use super::*;
    use crn_core::config::TINY;

    #[test]
    fn average_by_hand() {
        // Two cameras, C = 1, D = 2, W = 1 (image_w 16), 2×2 BEV.
        let c = ModelConfig {
            cameras: 2,
            context_channels: 1,
            depth_bins: 2,
            image_w: 16,
            bev_x: 2,
            bev_y: 2,
            ..TINY
        };
        // Columns (n, d): (0,0) → cell 3, (0,1) → cell 3, (1,0) → dropped, (1,1) → cell 1.
        let geom = Geometry {
            cell: vec![3, 3, -1, 1],
            v_mask: vec![],
            a_mask: vec![],
            count: vec![0, 1, 0, 2],
            points: vec![],
        };
        let frustum = [1.0, 2.0, 100.0, 7.0];
        let radar = [10.0, 30.0, 1000.0, -4.0];
        let bev = pool(&c, &geom, &frustum, &radar);
        // Channel 0 (frustum): cell 1 = 7, cell 3 = (1 + 2)/2; channel 1 (radar): −4, 20.
        assert_eq!(bev, vec![0.0, 7.0, 0.0, 1.5, 0.0, -4.0, 0.0, 20.0]);
    }

    #[test]
    fn pools_a_real_geometry() {
        let c = ModelConfig { cameras: 1, ..TINY };
        let geom = crate::reference::geometry(&c, &[crate::reference::geometry::tests::rig([0.0, 0.0, 1.6])])
            .unwrap();
        let n = c.context_channels * c.frustum_columns();
        let ones = vec![1.0; n];
        let twos = vec![2.0; n];
        let bev = pool(&c, &geom, &ones, &twos);
        let cells = c.bev_cells();
        // A mean of constant columns is that constant in every visited cell, 0 elsewhere.
        for cell in 0..cells {
            let (f, r) = (bev[cell], bev[c.context_channels * cells + cell]);
            if geom.count[cell] > 0 {
                assert_eq!((f, r), (1.0, 2.0));
            } else {
                assert_eq!((f, r), (0.0, 0.0));
            }
        }
        assert!(geom.count.iter().any(|&k| k > 1));
    }
}
