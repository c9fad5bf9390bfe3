//! Bird's-eye-view picture of one frame (host debugging aid for CRN-SPEC §8 head/decode output):
//! class-max heatmap underneath, a metric grid, radar points, detection boxes with heading lines
//! and an ego marker, rasterised in plain Rust and written as 8-bit RGB PNG.
//!
//! Orientation: ego **+x points right, +y points up** (nuScenes ego frame: x forward, y left, so
//! the car drives to the right and its left side is up). The square region
//! `[bev_min_m, bev_max_m]²` fills the image; image column `c` covers ego
//! `x ∈ [min + c/ppm, min + (c+1)/ppm)` and image row `r` covers `y ∈ (max − (r+1)/ppm, max − r/ppm]`
//! (ppm = [`BevPngConfig::px_per_m`]). A point maps to the pixel `floor((x − min)·ppm)`,
//! `floor((max − y)·ppm)`; points outside the image are clipped.
//!
//! Heatmap input is `[y][x]` row-major (row index = ego y cell, cell (0, 0) at
//! `(bev_min_m, bev_min_m)`, as `head.heatmap` is laid out). Because +y is drawn up, heatmap row
//! `iy` appears at image rows counted from the bottom: the rows are flipped.
//!
//! Boxes are rotated rectangles: the length `size_m[0]` lies along the heading `yaw_rad` and the
//! width `size_m[1]` across it (the network's dim channels are (l, w, h), see
//! [`crate::nuscenes`]); a heading line runs from the centre to the middle of the front edge.

use std::fmt;
use std::path::Path;

use crate::nuscenes::DetectionBox;

pub mod font;

/// Largest image side accepted, pixels.
pub const MAX_SIDE_PX: usize = 8192;

/// Background colour (cells with heat 0).
pub const BACKGROUND: [u8; 3] = [16, 16, 24];
/// Grid line colour.
pub const GRID: [u8; 3] = [70, 70, 96];
/// Radar point colour.
pub const RADAR: [u8; 3] = [0, 255, 255];
/// Ego marker colour.
pub const EGO: [u8; 3] = [255, 255, 255];

/// Per-class colours in CRN's global label order (matplotlib tab10, assigned as the nuScenes
/// devkit's `DETECTION_COLORS` assigns C0..C9 by class name).
pub const CLASS_COLORS: [[u8; 3]; 10] = [
    [0x1f, 0x77, 0xb4], // car C0
    [0xff, 0x7f, 0x0e], // truck C1
    [0x94, 0x67, 0xbd], // construction_vehicle C4
    [0x2c, 0xa0, 0x2c], // bus C2
    [0xd6, 0x27, 0x28], // trailer C3
    [0x17, 0xbe, 0xcf], // barrier C9
    [0xe3, 0x77, 0xc2], // motorcycle C6
    [0x7f, 0x7f, 0x7f], // bicycle C7
    [0x8c, 0x56, 0x4b], // pedestrian C5
    [0xbc, 0xbd, 0x22], // traffic_cone C8
];

/// Colour of labels past the ten classes.
pub const UNKNOWN_CLASS: [u8; 3] = [255, 0, 255];

/// Drawing parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BevPngConfig {
    /// Lower edge of the square region in ego x and y, metres.
    pub bev_min_m: f32,
    /// Upper edge of the square region in ego x and y, metres.
    pub bev_max_m: f32,
    /// Scale, pixels per metre.
    pub px_per_m: f32,
    /// Grid spacing in metres (lines at multiples of it, including 0, at the rounded pixel
    /// boundary); 0 disables the grid.
    pub grid_step_m: f32,
    /// Radar point disc radius in pixels (0 = a single pixel).
    pub radar_radius_px: u32,
    /// Radar point colour ([`RADAR`] by default).
    pub radar_rgb: [u8; 3],
    /// Ego marker disc radius in pixels.
    pub ego_radius_px: u32,
}

impl Default for BevPngConfig {
    /// CRN's ±51.2 m grid at 5 px/m (512 × 512 px), 10 m grid, 1 px radar discs.
    fn default() -> Self {
        BevPngConfig {
            bev_min_m: -51.2,
            bev_max_m: 51.2,
            px_per_m: 5.0,
            grid_step_m: 10.0,
            radar_radius_px: 1,
            radar_rgb: RADAR,
            ego_radius_px: 3,
        }
    }
}

impl BevPngConfig {
    /// The region of a model configuration (`bev_min_m` .. `bev_min_m + bev_x·bev_cell_m`) with
    /// the default drawing parameters.
    pub fn for_model(cfg: &crn_core::config::ModelConfig) -> Self {
        BevPngConfig {
            bev_min_m: cfg.bev_min_m,
            bev_max_m: cfg.bev_min_m + cfg.bev_x as f32 * cfg.bev_cell_m,
            ..BevPngConfig::default()
        }
    }

    /// Image side in pixels: `round((max − min)·ppm)`.
    pub fn side_px(&self) -> Result<usize, BevPngError> {
        let extent = self.bev_max_m - self.bev_min_m;
        let side = (extent * self.px_per_m).round();
        let finite = self.bev_min_m.is_finite() && self.bev_max_m.is_finite() && self.px_per_m.is_finite();
        if !finite || extent <= 0.0 || self.px_per_m <= 0.0 || !self.grid_step_m.is_finite() {
            return Err(BevPngError::BadConfig("region, scale and grid must be finite and positive"));
        }
        if !(1.0..=MAX_SIDE_PX as f32).contains(&side) {
            return Err(BevPngError::BadConfig("image side must be 1..=8192 px"));
        }
        Ok(side as usize)
    }

    /// Continuous pixel coordinates (column, row) of an ego point.
    pub fn to_px(&self, x_m: f32, y_m: f32) -> (f32, f32) {
        ((x_m - self.bev_min_m) * self.px_per_m, (self.bev_max_m - y_m) * self.px_per_m)
    }
}

/// A class-max sigmoid heatmap, `[y][x]` row-major with values in [0, 1] (clamped; NaN draws as 0).
#[derive(Clone, Copy, Debug)]
pub struct HeatmapView<'a> {
    /// `rows · cols` values.
    pub values: &'a [f32],
    /// Cells along ego y (Y).
    pub rows: usize,
    /// Cells along ego x (X).
    pub cols: usize,
}

/// Why a picture could not be made.
#[derive(Debug)]
pub enum BevPngError {
    /// Config out of range.
    BadConfig(&'static str),
    /// `values.len() != rows · cols` or an empty heatmap.
    HeatmapShape {
        /// Values given.
        len: usize,
        /// Rows given.
        rows: usize,
        /// Columns given.
        cols: usize,
    },
    /// PNG encoder failure.
    Encode(png::EncodingError),
    /// File write failure.
    Io(std::io::Error),
}

impl fmt::Display for BevPngError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BevPngError::BadConfig(why) => write!(f, "bad BEV picture config: {why}"),
            BevPngError::HeatmapShape { len, rows, cols } => {
                write!(f, "heatmap has {len} values, expected {rows}×{cols} (non-empty)")
            }
            BevPngError::Encode(e) => write!(f, "PNG encoding failed: {e}"),
            BevPngError::Io(e) => write!(f, "writing the PNG failed: {e}"),
        }
    }
}

impl std::error::Error for BevPngError {}

/// An 8-bit RGB raster, row-major from the top-left pixel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width · height · 3` bytes.
    pub pixels: Vec<u8>,
}

impl RgbImage {
    /// A `width × height` image filled with `rgb`.
    pub fn new(width: usize, height: usize, rgb: [u8; 3]) -> Self {
        RgbImage { width, height, pixels: rgb.repeat(width * height) }
    }

    /// Colour at (column, row), `None` outside.
    pub fn get(&self, col: usize, row: usize) -> Option<[u8; 3]> {
        if col >= self.width || row >= self.height {
            return None;
        }
        let i = 3 * (row * self.width + col);
        Some([self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]])
    }

    /// Set (column, row) to `rgb`; coordinates outside the image are ignored.
    pub fn set(&mut self, col: i64, row: i64, rgb: [u8; 3]) {
        if col < 0 || row < 0 || col as usize >= self.width || row as usize >= self.height {
            return;
        }
        let i = 3 * (row as usize * self.width + col as usize);
        self.pixels[i..i + 3].copy_from_slice(&rgb);
    }

    /// Bresenham line between two pixels, both ends included.
    pub fn line(&mut self, from: (i64, i64), to: (i64, i64), rgb: [u8; 3]) {
        let (mut x, mut y) = from;
        let dx = (to.0 - x).abs();
        let dy = -(to.1 - y).abs();
        let sx = if x < to.0 { 1 } else { -1 };
        let sy = if y < to.1 { 1 } else { -1 };
        let mut err = dx + dy;
        // Bounded: a line never has more than dx + |dy| + 1 pixels.
        for _ in 0..=(dx - dy) {
            self.set(x, y, rgb);
            if (x, y) == to {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Filled disc of pixels whose centre offset (dx, dy) has dx² + dy² ≤ r².
    pub fn disc(&mut self, centre: (i64, i64), radius_px: u32, rgb: [u8; 3]) {
        let r = i64::from(radius_px);
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    self.set(centre.0 + dx, centre.1 + dy, rgb);
                }
            }
        }
    }

    /// Filled rectangle of `w × h` pixels from (column, row), clipped.
    pub fn fill_rect(&mut self, col: i64, row: i64, w: usize, h: usize, rgb: [u8; 3]) {
        for r in 0..h as i64 {
            for c in 0..w as i64 {
                self.set(col + c, row + r, rgb);
            }
        }
    }

    /// Copies `src` with its top-left pixel at (column, row), clipped.
    pub fn blit(&mut self, col: usize, row: usize, src: &RgbImage) {
        let w = src.width.min(self.width.saturating_sub(col));
        for r in 0..src.height.min(self.height.saturating_sub(row)) {
            let s = 3 * r * src.width;
            let d = 3 * ((row + r) * self.width + col);
            self.pixels[d..d + 3 * w].copy_from_slice(&src.pixels[s..s + 3 * w]);
        }
    }

    /// Draws `text` in the 5 × 7 [`font`] with its top-left corner at (column, row), each font
    /// pixel `scale × scale` pixels, one font pixel between characters; returns the width drawn
    /// ([`text_width`]).
    pub fn text(&mut self, col: i64, row: i64, text: &str, scale: usize, rgb: [u8; 3]) -> usize {
        let step = (font::GLYPH_W + 1) * scale;
        for (i, ch) in text.chars().enumerate() {
            let x0 = col + (i * step) as i64;
            for (r, bits) in font::glyph(ch).iter().enumerate() {
                for c in 0..font::GLYPH_W {
                    if bits & (1 << (font::GLYPH_W - 1 - c)) != 0 {
                        let (x, y) = (x0 + (c * scale) as i64, row + (r * scale) as i64);
                        self.fill_rect(x, y, scale, scale, rgb);
                    }
                }
            }
        }
        text_width(text, scale)
    }

    /// Encode as an 8-bit RGB PNG.
    pub fn to_png(&self) -> Result<Vec<u8>, BevPngError> {
        let mut out = Vec::new();
        {
            let (w, h) = (self.width as u32, self.height as u32);
            let mut enc = png::Encoder::new(&mut out, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(BevPngError::Encode)?;
            writer.write_image_data(&self.pixels).map_err(BevPngError::Encode)?;
        }
        Ok(out)
    }
}

/// Width in pixels of `text` drawn by [`RgbImage::text`] at `scale` (no spacing after the last
/// character).
pub fn text_width(text: &str, scale: usize) -> usize {
    let n = text.chars().count();
    (n * (font::GLYPH_W + 1)).saturating_sub(1) * scale
}

/// Height in pixels of a line of text at `scale`.
pub fn text_height(scale: usize) -> usize {
    font::GLYPH_H * scale
}

/// Colour of a heat value: a linear ramp from [`BACKGROUND`] to (255, 230, 140).
pub fn heat_color(v: f32) -> [u8; 3] {
    const HOT: [u8; 3] = [255, 230, 140];
    let t = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    let mut c = [0u8; 3];
    for ((out, lo), hi) in c.iter_mut().zip(BACKGROUND).zip(HOT) {
        let (lo, hi) = (f32::from(lo), f32::from(hi));
        *out = (lo + (hi - lo) * t).round() as u8;
    }
    c
}

/// Colour of a class label.
pub fn class_color(label: u8) -> [u8; 3] {
    CLASS_COLORS.get(usize::from(label)).copied().unwrap_or(UNKNOWN_CLASS)
}

/// Integer pixel of an ego point (floor of [`BevPngConfig::to_px`]), saturating far outside.
fn pixel(cfg: &BevPngConfig, x_m: f32, y_m: f32) -> (i64, i64) {
    let (c, r) = cfg.to_px(x_m, y_m);
    // `as` saturates; NaN becomes 0, which only draws a stray pixel for garbage input.
    (c.floor() as i64, r.floor() as i64)
}

/// Corners of a box in ego metres, in order front-left, front-right, rear-right, rear-left.
pub fn box_corners(b: &DetectionBox) -> [[f32; 2]; 4] {
    let (s, c) = b.yaw_rad.sin_cos();
    let half_l = 0.5 * b.size_m[0];
    let half_w = 0.5 * b.size_m[1];
    let [x, y, _] = b.center_m;
    let at = |along: f32, across: f32| [x + along * c - across * s, y + along * s + across * c];
    [at(half_l, half_w), at(half_l, -half_w), at(-half_l, -half_w), at(-half_l, half_w)]
}

/// Draw the picture: heatmap (if any), grid, radar points, boxes with heading lines, ego marker,
/// in that order (later layers paint over earlier ones).
pub fn render(
    cfg: &BevPngConfig,
    heatmap: Option<HeatmapView<'_>>,
    radar_xy_m: &[[f32; 2]],
    boxes: &[DetectionBox],
) -> Result<RgbImage, BevPngError> {
    let side = cfg.side_px()?;
    let mut img = RgbImage::new(side, side, BACKGROUND);

    if let Some(h) = heatmap {
        if h.rows == 0 || h.cols == 0 || h.values.len() != h.rows * h.cols {
            return Err(BevPngError::HeatmapShape { len: h.values.len(), rows: h.rows, cols: h.cols });
        }
        // Cell of each pixel centre; image row r (top = max y) shows heatmap row rows−1−⌊…⌋.
        for row in 0..side {
            let from_top = ((row as f64 + 0.5) * h.rows as f64 / side as f64) as usize;
            let iy = h.rows - 1 - from_top.min(h.rows - 1);
            for col in 0..side {
                let ix = (((col as f64 + 0.5) * h.cols as f64 / side as f64) as usize).min(h.cols - 1);
                img.set(col as i64, row as i64, heat_color(h.values[iy * h.cols + ix]));
            }
        }
    }

    if cfg.grid_step_m > 0.0 {
        let first = (cfg.bev_min_m / cfg.grid_step_m).ceil() as i64;
        let last = (cfg.bev_max_m / cfg.grid_step_m).floor() as i64;
        let end = side as i64 - 1;
        for k in first..=last {
            let m = k as f32 * cfg.grid_step_m;
            // Grid lines sit on exact pixel boundaries: round, so 10 m at 5 px/m is col 306 even
            // when (10 + 51.2)·5 comes out as 305.99998 in f32.
            let (c, r) = cfg.to_px(m, m);
            let (col, row) = (c.round() as i64, r.round() as i64);
            img.line((col, 0), (col, end), GRID);
            img.line((0, row), (end, row), GRID);
        }
    }

    for p in radar_xy_m {
        if p[0].is_finite() && p[1].is_finite() {
            img.disc(pixel(cfg, p[0], p[1]), cfg.radar_radius_px, cfg.radar_rgb);
        }
    }

    for b in boxes {
        let finite = b.center_m.iter().chain(&b.size_m).chain([&b.yaw_rad]).all(|v| v.is_finite());
        if !finite {
            continue;
        }
        let rgb = class_color(b.label);
        let corners = box_corners(b).map(|[x, y]| pixel(cfg, x, y));
        for i in 0..4 {
            img.line(corners[i], corners[(i + 1) % 4], rgb);
        }
        let (s, c) = b.yaw_rad.sin_cos();
        let half_l = 0.5 * b.size_m[0];
        let front = pixel(cfg, b.center_m[0] + half_l * c, b.center_m[1] + half_l * s);
        img.line(pixel(cfg, b.center_m[0], b.center_m[1]), front, rgb);
    }

    let ego = pixel(cfg, 0.0, 0.0);
    img.disc(ego, cfg.ego_radius_px, EGO);
    let nose = pixel(cfg, 0.0 + 2.0 * cfg.ego_radius_px as f32 / cfg.px_per_m, 0.0);
    img.line(ego, nose, EGO);
    Ok(img)
}

/// [`render`] then encode as PNG bytes.
pub fn render_png(
    cfg: &BevPngConfig,
    heatmap: Option<HeatmapView<'_>>,
    radar_xy_m: &[[f32; 2]],
    boxes: &[DetectionBox],
) -> Result<Vec<u8>, BevPngError> {
    render(cfg, heatmap, radar_xy_m, boxes)?.to_png()
}

/// [`render_png`] and write the file.
pub fn write_png(
    path: &Path,
    cfg: &BevPngConfig,
    heatmap: Option<HeatmapView<'_>>,
    radar_xy_m: &[[f32; 2]],
    boxes: &[DetectionBox],
) -> Result<(), BevPngError> {
    let bytes = render_png(cfg, heatmap, radar_xy_m, boxes)?;
    std::fs::write(path, bytes).map_err(BevPngError::Io)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decode PNG bytes with the png crate (independent of [`RgbImage`]).
    fn decode(bytes: &[u8]) -> RgbImage {
        let decoder = png::Decoder::new(bytes);
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        buf.truncate(info.buffer_size());
        RgbImage { width: info.width as usize, height: info.height as usize, pixels: buf }
    }

    fn no_grid() -> BevPngConfig {
        BevPngConfig { grid_step_m: 0.0, ..BevPngConfig::default() }
    }

    fn car(x: f32, y: f32, yaw: f32) -> DetectionBox {
        DetectionBox {
            label: 0,
            score: 0.9,
            center_m: [x, y, -1.0],
            size_m: [4.0, 2.0, 1.5],
            yaw_rad: yaw,
            velocity_mps: [0.0; 2],
        }
    }

    #[test]
    fn size_matches_region_and_scale() {
        let img = decode(&render_png(&BevPngConfig::default(), None, &[], &[]).unwrap());
        assert_eq!((img.width, img.height), (512, 512));
        let cfg = BevPngConfig { px_per_m: 2.0, ..BevPngConfig::default() };
        let img = decode(&render_png(&cfg, None, &[], &[]).unwrap());
        assert_eq!((img.width, img.height), (205, 205)); // round(102.4 · 2)
        assert!(render(&BevPngConfig { px_per_m: 0.0, ..cfg }, None, &[], &[]).is_err());
        assert!(render(&BevPngConfig { px_per_m: 100.0, ..cfg }, None, &[], &[]).is_err());
    }

    #[test]
    fn box_edge_and_heading_pixels_yaw_zero() {
        // Centre (10.1, 0.1) at 5 px/m from −51.2: col (61.3·5 = 306.5) → 306, row (51.1·5) → 255.
        // Front edge x = 12.1 → col 316 (316.5); its ends y = 1.1 → row 250, y = −0.9 → row 260.
        // Rear edge x = 8.1 → col 296.
        let cfg = no_grid();
        let img = decode(&render_png(&cfg, None, &[], &[car(10.1, 0.1, 0.0)]).unwrap());
        let blue = CLASS_COLORS[0];
        for row in [250, 253, 260] {
            assert_eq!(img.get(316, row), Some(blue), "front edge row {row}");
            assert_eq!(img.get(296, row), Some(blue), "rear edge row {row}");
        }
        assert_eq!(img.get(300, 250), Some(blue), "left side (y = 1.1, up)");
        assert_eq!(img.get(300, 260), Some(blue), "right side");
        assert_eq!(img.get(311, 255), Some(blue), "heading line");
        assert_eq!(img.get(300, 253), Some(BACKGROUND), "inside, off the heading line");
        assert_eq!(img.get(317, 255), Some(BACKGROUND), "past the front edge");
    }

    #[test]
    fn box_yaw_half_pi_points_up() {
        // Truck at (−20.1, 15.1), yaw +90°: length along +y (up). Front edge y = 17.1 → row
        // (34.1·5 = 170.5) → 170, spanning x −21.1..−19.1 → cols 150 (150.5) .. 160 (160.5).
        // Centre col (31.1·5 = 155.5) → 155, row (36.1·5 = 180.5) → 180.
        let cfg = no_grid();
        let truck = DetectionBox { label: 1, ..car(-20.1, 15.1, std::f32::consts::FRAC_PI_2) };
        let img = decode(&render_png(&cfg, None, &[], &[truck]).unwrap());
        let orange = CLASS_COLORS[1];
        for col in [150, 155, 160] {
            assert_eq!(img.get(col, 170), Some(orange), "front edge col {col}");
            assert_eq!(img.get(col, 190), Some(orange), "rear edge col {col}"); // y = 13.1 → 190.5
        }
        assert_eq!(img.get(155, 175), Some(orange), "heading line");
        assert_eq!(img.get(155, 185), Some(BACKGROUND), "behind the centre: no heading line");
    }

    #[test]
    fn heatmap_rows_are_flipped() {
        // 128×128 cells of 0.8 m at 5 px/m: 4 px per cell. Max at (iy 100, ix 20): cols 80..84,
        // image rows from the top (127 − 100)·4 = 108..112.
        let mut values = vec![0.1f32; 128 * 128];
        values[100 * 128 + 20] = 1.0;
        let heat = HeatmapView { values: &values, rows: 128, cols: 128 };
        let img = decode(&render_png(&no_grid(), Some(heat), &[], &[]).unwrap());
        let hot = img.get(82, 110).unwrap();
        assert_eq!(hot, heat_color(1.0));
        assert!(hot.iter().all(|&c| c >= 140), "{hot:?}");
        for (c, r) in [(80, 108), (83, 111)] {
            assert_eq!(img.get(c, r), Some(hot), "inside the cell at ({c}, {r})");
        }
        for (c, r) in [(79, 110), (84, 110), (82, 107), (82, 112), (82, 402)] {
            assert_eq!(img.get(c, r), Some(heat_color(0.1)), "outside the cell at ({c}, {r})");
        }
        let bad = HeatmapView { values: &values[1..], rows: 128, cols: 128 };
        assert!(render(&no_grid(), Some(bad), &[], &[]).is_err());
    }

    #[test]
    fn radar_point_lands_at_its_pixel() {
        // (30.3, −20.3): col 81.5·5 = 407.5 → 407; row 71.5·5 = 357.5 → 357.
        let cfg = BevPngConfig { radar_radius_px: 0, ..no_grid() };
        let img = decode(&render_png(&cfg, None, &[[30.3, -20.3]], &[]).unwrap());
        assert_eq!(img.get(407, 357), Some(RADAR));
        for (c, r) in [(406, 357), (408, 357), (407, 356), (407, 358)] {
            assert_eq!(img.get(c, r), Some(BACKGROUND));
        }
        let cfg = BevPngConfig { radar_radius_px: 1, ..cfg };
        let img = decode(&render_png(&cfg, None, &[[30.3, -20.3], [1e9, f32::NAN]], &[]).unwrap());
        for (c, r) in [(406, 357), (408, 357), (407, 356), (407, 358)] {
            assert_eq!(img.get(c, r), Some(RADAR));
        }
        assert_eq!(img.get(406, 356), Some(BACKGROUND), "disc corner");
    }

    #[test]
    fn grid_and_ego_marker() {
        let img = decode(&render_png(&BevPngConfig::default(), None, &[], &[]).unwrap());
        // Ego at (256, 256); grid x = 10 m → col 306, y = −10 m → row 306; x = −50 → col 6.
        assert_eq!(img.get(256, 256), Some(EGO));
        assert_eq!(img.get(261, 256), Some(EGO), "nose, 2·radius ahead (+x = right)");
        assert_eq!(img.get(306, 100), Some(GRID));
        assert_eq!(img.get(100, 306), Some(GRID));
        assert_eq!(img.get(6, 100), Some(GRID));
        assert_eq!(img.get(100, 101), Some(BACKGROUND));
    }

    #[test]
    fn bresenham_diagonal_and_clipping() {
        let mut img = RgbImage::new(8, 8, [0; 3]);
        img.line((-3, -3), (10, 10), [9; 3]);
        for i in 0..8 {
            assert_eq!(img.get(i, i), Some([9; 3]));
        }
        assert_eq!(img.get(1, 0), Some([0; 3]));
        let mut img = RgbImage::new(8, 8, [0; 3]);
        img.line((0, 0), (7, 2), [9; 3]);
        let lit: Vec<(usize, usize)> = (0..8)
            .flat_map(|r| (0..8).map(move |c| (c, r)))
            .filter(|&(c, r)| img.get(c, r) == Some([9; 3]))
            .collect();
        assert_eq!(lit, [(0, 0), (1, 0), (2, 1), (3, 1), (4, 1), (5, 1), (6, 2), (7, 2)]);
    }

    #[test]
    fn text_blit_and_rectangles() {
        let mut img = RgbImage::new(40, 20, [0; 3]);
        // "I" at scale 2: top bar 3 font pixels wide (cols 1..4 → pixels 2..8), a stem below.
        let w = img.text(0, 0, "Ii", 2, [9; 3]);
        assert_eq!(w, text_width("II", 2));
        assert_eq!(w, (2 * 6 - 1) * 2);
        assert_eq!(img.get(2, 0), Some([9; 3]));
        assert_eq!(img.get(1, 0), Some([0; 3]));
        assert_eq!(img.get(4, 6), Some([9; 3]), "stem");
        assert_eq!(img.get(12 + 4, 6), Some([9; 3]), "lower case drawn as upper case");
        assert_eq!(text_height(2), 14);
        let mut small = RgbImage::new(3, 2, [1; 3]);
        small.fill_rect(2, 1, 5, 5, [7; 3]);
        assert_eq!(small.get(2, 1), Some([7; 3]));
        img.blit(38, 19, &small);
        assert_eq!((img.get(38, 19), img.get(39, 19)), (Some([1; 3]), Some([1; 3])));
        // Every glyph of the font fits its 5 columns.
        for c in (' '..='~').chain(['≥']) {
            assert!(font::glyph(c).iter().all(|&row| row < 32), "{c}");
        }
    }
}
