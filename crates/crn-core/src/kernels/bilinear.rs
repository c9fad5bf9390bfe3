//! Bilinear sampling of a BEV map at a normalised location, f32 (CRN-SPEC §5 "Sampling
//! semantics": MMCV `ms_deform_attn_im2col_bilinear` = `grid_sample(bilinear, zeros,
//! align_corners=False)`).
//!
//! [`corners`] resolves a location `(loc_x, loc_y)` on a `width × height` map:
//! 1. `w_im = loc_x·W − 0.5`, `h_im = loc_y·H − 0.5` (W, H as f32; one rounding per operation);
//! 2. unless `−1 < h_im < H` and `−1 < w_im < W` (strict; NaN fails) the sample contributes
//!    nothing: no corner, mass 0;
//! 3. `h_low = floorf(h_im)`, `w_low = floorf(w_im)`, `lh = h_im − h_low`, `lw = w_im − w_low`,
//!    `hh = 1 − lh`, `hw = 1 − lw`;
//! 4. corners in this order, each only if inside the map (`0 ≤ row < H`, `0 ≤ col < W`):
//!    (h_low, w_low) weight `hh·hw`, (h_low, w_low+1) `hh·lw`, (h_low+1, w_low) `lh·hw`,
//!    (h_low+1, w_low+1) `lh·lw`. Cell index = row·W + col.
//!
//! [`accumulate`] adds one sample of a cell-major map (`map[cell·stride + offset + c]`,
//! c < len) times an attention weight `a` into `acc`: per channel
//! `s = 0.0; s += w_i·v_i[c]` over the present corners in the order above, then
//! `acc[c] += a·s`. An out-of-range corner contributes no term, which for finite values is the
//! reference's zero value (up to the sign of a zero). The returned in-range mass is
//! `Σ w_i` over the present corners (from +0.0, same order), the β of CRN-SPEC §12.1.

use crate::error::{Error, Result};

/// The in-range neighbours of one sampling location.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Corners {
    /// `(cell index, weight)` of the present corners, in the order of the module docs.
    pub taps: [(usize, f32); 4],
    /// Number of present corners (0 when the location fails the in-bounds test; otherwise at
    /// least 1).
    pub count: usize,
}

impl Corners {
    /// The present corners.
    pub fn present(&self) -> &[(usize, f32)] {
        self.taps.get(..self.count).unwrap_or(&[])
    }
    /// Sum of the present corner weights, from +0.0 in corner order.
    pub fn mass(&self) -> f32 {
        let mut m = 0.0f32;
        for &(_, w) in self.present() {
            m += w;
        }
        m
    }
}

/// Resolves `(loc_x, loc_y)` (normalised, [0, 1] spans the map) on a `width × height` map.
pub fn corners(loc_x: f32, loc_y: f32, width: usize, height: usize) -> Corners {
    let mut out = Corners { taps: [(0, 0.0); 4], count: 0 };
    let (wf, hf) = (width as f32, height as f32);
    let w_im = loc_x * wf - 0.5;
    let h_im = loc_y * hf - 0.5;
    if !(h_im > -1.0 && w_im > -1.0 && h_im < hf && w_im < wf) {
        return out;
    }
    let h_low = libm::floorf(h_im);
    let w_low = libm::floorf(w_im);
    let lh = h_im - h_low;
    let lw = w_im - w_low;
    let hh = 1.0 - lh;
    let hw = 1.0 - lw;
    // In (−1, H): h_low ∈ [−1, H − 1], exactly representable as an integer.
    let (r0, c0) = (h_low as i64, w_low as i64);
    let (h, w) = (height as i64, width as i64);
    let taps = [(r0, c0, hh * hw), (r0, c0 + 1, hh * lw), (r0 + 1, c0, lh * hw), (r0 + 1, c0 + 1, lh * lw)];
    for (r, c, wt) in taps {
        if (0..h).contains(&r) && (0..w).contains(&c) {
            if let Some(slot) = out.taps.get_mut(out.count) {
                *slot = ((r * w + c) as usize, wt);
                out.count += 1;
            }
        }
    }
    out
}

/// `acc[c] += a · Σ_i w_i·map[cell_i·stride + offset + c]` for c < `acc.len()` (module docs
/// give the order); returns the in-range mass. [`Error::ShapeMismatch`] if a corner row does
/// not fit in `map`.
pub fn accumulate(
    map: &[f32],
    stride: usize,
    offset: usize,
    k: &Corners,
    a: f32,
    acc: &mut [f32],
) -> Result<f32> {
    let len = acc.len();
    let mut rows: [&[f32]; 4] = [&[]; 4];
    let mut weights = [0.0f32; 4];
    for (i, &(cell, w)) in k.present().iter().enumerate() {
        let start = cell * stride + offset;
        rows[i] = map
            .get(start..start + len)
            .ok_or(Error::ShapeMismatch { expected: start + len, got: map.len() })?;
        weights[i] = w;
    }
    if k.count == 4 {
        let [r0, r1, r2, r3] = rows;
        let [w0, w1, w2, w3] = weights;
        for ((((o, &v0), &v1), &v2), &v3) in acc.iter_mut().zip(r0).zip(r1).zip(r2).zip(r3) {
            let mut s = 0.0f32;
            s += w0 * v0;
            s += w1 * v1;
            s += w2 * v2;
            s += w3 * v3;
            *o += a * s;
        }
    } else {
        for (c, o) in acc.iter_mut().enumerate() {
            let mut s = 0.0f32;
            for (r, &w) in rows.iter().zip(&weights).take(k.count) {
                s += w * r[c];
            }
            *o += a * s;
        }
    }
    Ok(k.mass())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    /// Normalised coordinate of pixel coordinate `p` on an axis of `n` cells: (p + 0.5) / n.
    fn loc(p: f32, n: usize) -> f32 {
        (p + 0.5) / n as f32
    }

    #[test]
    fn centre_of_a_cell_is_that_cell() {
        let k = corners(loc(2.0, 4), loc(1.0, 3), 4, 3);
        // w_im = 2, h_im = 1 exactly: lh = lw = 0, so (1, 2) has weight 1 and the others 0.
        assert_eq!(k.count, 4);
        assert_eq!(k.taps[0], (4 + 2, 1.0));
        assert_eq!(k.taps[1], (4 + 3, 0.0));
        assert_eq!(k.taps[2], (2 * 4 + 2, 0.0));
        assert_eq!(k.mass(), 1.0);
    }

    #[test]
    fn halfway_between_four_cells() {
        // w_im = 1.5, h_im = 0.5 on 4×3: four weights of 1/4.
        let k = corners(loc(1.5, 4), loc(0.5, 3), 4, 3);
        assert_eq!(k.present(), &[(1, 0.25), (2, 0.25), (5, 0.25), (6, 0.25)]);
        let map: Vec<f32> = (0..12).map(|c| (c * 10) as f32).collect();
        let mut acc = [1.0f32];
        let mass = accumulate(&map, 1, 0, &k, 2.0, &mut acc).unwrap();
        // 1 + 2·(0.25·(10 + 20 + 50 + 60)) = 71.
        assert_eq!((acc[0], mass), (71.0, 1.0));
    }

    #[test]
    fn exactly_on_and_just_outside_the_border() {
        // w_im = −1 exactly (loc_x = −0.5 / W): fails the strict test → nothing.
        let (w, h) = (4usize, 4usize);
        let k = corners(-0.5 / w as f32, loc(1.0, h), w, h);
        assert_eq!((k.count, k.mass()), (0, 0.0));
        let mut acc = [5.0f32];
        assert_eq!(accumulate(&[1.0; 16], 1, 0, &k, 1.0, &mut acc).unwrap(), 0.0);
        assert_eq!(acc[0], 5.0);
        // w_im = −0.999: w_low = −1 is outside, w_low + 1 = 0 inside with weight lw = 0.001.
        let lx = (-0.999f32 + 0.5) / w as f32;
        let k = corners(lx, loc(1.0, h), w, h);
        let w_im = lx * 4.0 - 0.5;
        let lw = w_im - (-1.0);
        assert!((lw - 0.001).abs() < 1e-6);
        assert_eq!(k.count, 2, "{k:?}");
        assert_eq!(k.taps[0], (4, 1.0 * lw));
        assert_eq!(k.taps[1], (8, 0.0));
        // Upper edge: h_im = H exactly fails; h_im just below H keeps only row H − 1.
        assert_eq!(corners(loc(1.0, w), (h as f32 + 0.5) / h as f32, w, h).count, 0);
        let k = corners(loc(1.0, w), loc(3.5, h), w, h);
        assert_eq!(k.present(), &[(13, 0.5), (14, 0.0)]);
        // NaN and far-away locations contribute nothing.
        assert_eq!(corners(f32::NAN, 0.5, w, h).count, 0);
        assert_eq!(corners(0.5, 1e30, w, h).count, 0);
        assert_eq!(corners(0.5, -1e30, w, h).count, 0);
    }

    #[test]
    fn corner_weights_and_cell_order() {
        // w_im = 0.25, h_im = 1.75 on 3×3: lw = 0.25, lh = 0.75.
        let k = corners(loc(0.25, 3), loc(1.75, 3), 3, 3);
        assert_eq!(k.present(), &[(3, 0.25 * 0.75), (4, 0.25 * 0.25), (6, 0.75 * 0.75), (7, 0.75 * 0.25)]);
        // Cell-major map with stride 3: offset selects channels 1..3 of each cell.
        let map: Vec<f32> = (0..27).map(|i| i as f32).collect();
        let mut acc = [0.0f32; 2];
        accumulate(&map, 3, 1, &k, 1.0, &mut acc).unwrap();
        let want = |c: usize| {
            let v = |cell: usize| (cell * 3 + 1 + c) as f32;
            let mut s = 0.0f32;
            s += 0.1875 * v(3);
            s += 0.0625 * v(4);
            s += 0.5625 * v(6);
            s += 0.1875 * v(7);
            s
        };
        assert_eq!(acc, [want(0), want(1)]);
        assert!(accumulate(&map[..20], 3, 1, &k, 1.0, &mut acc).is_err());
    }
}
