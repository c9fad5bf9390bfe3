//! `crn dataset --preview`: one picture of a keyframe — the six camera images (two rows in model
//! order: FRONT_LEFT, FRONT, FRONT_RIGHT / BACK_LEFT, BACK, BACK_RIGHT) and, on the right, the
//! bird's-eye view with the ground materials, the ground-truth boxes (class colours of
//! [`crn_harness::bev_png::CLASS_COLORS`], a heading line to the front edge), the radar points
//! (white for sweep 0, fading to grey for older sweeps) and the ego (white box), with the
//! configuration's BEV range as a yellow square.
//!
//! BEV orientation as `crn run --bev-png`: ego +x to the right, +y up.

use std::path::Path;

use crn_core::ModelConfig;
use crn_harness::bev_png::{self, BevPngConfig, HeatmapView, RgbImage, CLASS_COLORS};
use crn_harness::nuscenes::{DetectionBox, CLASS_NAMES};
use crn_harness::scene::CAMERA_NAMES;

use crate::dataset::{rig, DatasetError};
use crate::geom::{mat_mul, widen};
use crate::gt::GtBox;
use crate::radar::{simulate_radar, RadarOptions};
use crate::render::{render_camera, CameraView, RenderOptions};
use crate::road::Material;
use crate::sensors::{camera_time, keyframe_ego_pose, keyframe_time};
use crate::world::WorldScene;

/// An RGB picture.
#[derive(Clone, Debug, PartialEq)]
pub struct Picture {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// RGB, h × w × 3.
    pub rgb: Vec<u8>,
}

impl Picture {
    fn new(width: usize, height: usize, fill: [u8; 3]) -> Picture {
        Picture { width, height, rgb: fill.iter().copied().cycle().take(width * height * 3).collect() }
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
        let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 10_000);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.put((a[0] + t * (b[0] - a[0])).floor() as i64, (a[1] + t * (b[1] - a[1])).floor() as i64, c);
        }
    }

    fn blit(&mut self, x0: usize, y0: usize, w: usize, h: usize, rgb: &[u8]) {
        for y in 0..h.min(self.height.saturating_sub(y0)) {
            for x in 0..w.min(self.width.saturating_sub(x0)) {
                let s = (y * w + x) * 3;
                let d = ((y0 + y) * self.width + x0 + x) * 3;
                self.rgb[d..d + 3].copy_from_slice(&rgb[s..s + 3]);
            }
        }
    }

    /// Writes the picture as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> Result<(), DatasetError> {
        let f = std::fs::File::create(path).map_err(|e| DatasetError::Io(path.to_path_buf(), e))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| DatasetError::Format(e.to_string()))?;
        w.write_image_data(&self.rgb).map_err(|e| DatasetError::Format(e.to_string()))
    }
}

impl From<Picture> for RgbImage {
    fn from(p: Picture) -> RgbImage {
        RgbImage { width: p.width, height: p.height, pixels: p.rgb }
    }
}

/// Cameras per row of [`camera_mosaic`].
pub const MOSAIC_COLUMNS: usize = 3;

/// The camera images (each `w × h` RGB) in rows of [`MOSAIC_COLUMNS`], in model order
/// (FRONT_LEFT, FRONT, FRONT_RIGHT / BACK_LEFT, BACK, BACK_RIGHT for the six cameras).
pub fn camera_mosaic(w: usize, h: usize, cameras: &[&[u8]]) -> Picture {
    let rows = cameras.len().div_ceil(MOSAIC_COLUMNS).max(1);
    let mut pic = Picture::new(MOSAIC_COLUMNS * w, rows * h, [0, 0, 0]);
    for (i, img) in cameras.iter().enumerate() {
        pic.blit((i % MOSAIC_COLUMNS) * w, (i / MOSAIC_COLUMNS) * h, w, h, img);
    }
    pic
}

/// What [`frame_picture`] draws: one frame's camera images, radar points, ground truth and
/// detections.
#[derive(Clone, Copy, Debug)]
pub struct FrameView<'a> {
    /// The camera images as a dataset stores them (`camera.pixels`: N × rows × cols × 3 RGB).
    pub pixels: &'a [u8],
    /// Rows of one camera image.
    pub rows: usize,
    /// Columns of one camera image.
    pub cols: usize,
    /// Radar points (ego x, y), metres.
    pub radar_xy_m: &'a [[f32; 2]],
    /// Ground-truth boxes (ego frame; `score` unused).
    pub ground_truth: &'a [DetectionBox],
    /// The detections drawn (already filtered by the caller).
    pub detections: &'a [DetectionBox],
    /// The class-max sigmoid heatmap under the detections, if any.
    pub heatmap: Option<HeatmapView<'a>>,
    /// The score threshold the detections were filtered with (printed in the panel title).
    pub min_score: f32,
    /// A title line (e.g. the sample token).
    pub title: &'a str,
}

/// Picture width the camera mosaic is enlarged towards (by an integer factor).
const FRAME_PICTURE_WIDTH: usize = 1100;
/// Text scale of the labels (5 × 7 font pixels → 10 × 14).
const TEXT_SCALE: usize = 2;
/// Height of a text strip.
const STRIP: usize = 22;
/// Gap between the two BEV panels.
const PANEL_GAP: usize = 8;
/// Background of the strips.
const STRIP_BG: [u8; 3] = [0, 0, 0];
/// Label colour.
const TEXT: [u8; 3] = [235, 235, 235];
/// Radar points in the panels: light grey, apart from the cyan of the barriers and the grey of
/// the bicycles.
const RADAR_GREY: [u8; 3] = [200, 200, 200];

/// Size (width, height) of [`frame_picture`] for cameras of `rows × cols` pixels: the camera
/// mosaic (enlarged by the largest integer factor that keeps it within 1100 px, at least 1)
/// under a title strip, then a strip of panel titles, the two square BEV panels side by side
/// and the legend strips.
pub fn frame_picture_size(cameras: usize, rows: usize, cols: usize) -> (usize, usize) {
    let l = FrameLayout::new(cameras, rows, cols);
    (l.width, l.height)
}

struct FrameLayout {
    up: usize,
    mosaic_h: usize,
    width: usize,
    side: usize,
    legend_rows: usize,
    height: usize,
}

impl FrameLayout {
    fn new(cameras: usize, rows: usize, cols: usize) -> FrameLayout {
        let mosaic_w = MOSAIC_COLUMNS * cols;
        let up = (FRAME_PICTURE_WIDTH / mosaic_w.max(1)).max(1);
        let width = up * mosaic_w;
        let mosaic_h = up * rows * cameras.div_ceil(MOSAIC_COLUMNS).max(1);
        let side = (width - PANEL_GAP.min(width)) / 2;
        let legend_rows = legend_items().len().div_ceil(legend_per_row(width)).max(1);
        let height = STRIP + mosaic_h + STRIP + side + legend_rows * STRIP;
        FrameLayout { up, mosaic_h, width, side, legend_rows, height }
    }
}

fn legend_items() -> Vec<(String, [u8; 3])> {
    let mut items: Vec<(String, [u8; 3])> =
        CLASS_NAMES.iter().zip(CLASS_COLORS).map(|(n, c)| (n.to_string(), c)).collect();
    items.push(("radar".into(), RADAR_GREY));
    items.push(("ego".into(), bev_png::EGO));
    items
}

/// Legend entries per row: a fixed cell of a swatch and the longest name.
fn legend_cell() -> usize {
    let longest = legend_items().iter().map(|(n, _)| n.len()).max().unwrap_or(0);
    14 + 6 + bev_png::text_width(&"m".repeat(longest), TEXT_SCALE) + 16
}

fn legend_per_row(width: usize) -> usize {
    (width / legend_cell()).max(1)
}

/// `crn run --bev-png` on a frame with ground truth: the six camera images on top (enlarged,
/// each with its name), below them two BEV panels of `cfg`'s range at the same scale — ground
/// truth (left) and the detections over the heatmap (right), both with the radar points (grey),
/// the 10 m grid and the ego, drawn by [`crn_harness::bev_png::render`] — and a legend of the
/// class colours. Orientation as the BEV picture: ego +x right, +y up.
pub fn frame_picture(cfg: &ModelConfig, v: &FrameView<'_>) -> Result<RgbImage, DatasetError> {
    let n = v.pixels.len() / (3 * v.rows * v.cols).max(1);
    if n == 0 || v.pixels.len() != n * v.rows * v.cols * 3 {
        return Err(DatasetError::Format(format!(
            "camera pixels: {} bytes is not a whole number of {}×{} RGB images",
            v.pixels.len(),
            v.rows,
            v.cols
        )));
    }
    let l = FrameLayout::new(n, v.rows, v.cols);
    let mut img = RgbImage::new(l.width, l.height, STRIP_BG);
    let s = TEXT_SCALE;
    let text_row = |strip_top: usize| (strip_top + (STRIP - bev_png::text_height(s)) / 2) as i64;
    img.text(4, text_row(0), v.title, s, TEXT);

    // Cameras, enlarged by an integer factor, each labelled with its name.
    let per = v.rows * v.cols * 3;
    let views: Vec<&[u8]> = v.pixels.chunks_exact(per).collect();
    let mosaic = camera_mosaic(v.cols, v.rows, &views);
    let mut big = RgbImage::new(mosaic.width * l.up, mosaic.height * l.up, STRIP_BG);
    for r in 0..big.height {
        for c in 0..big.width {
            let i = 3 * ((r / l.up) * mosaic.width + c / l.up);
            big.set(c as i64, r as i64, [mosaic.rgb[i], mosaic.rgb[i + 1], mosaic.rgb[i + 2]]);
        }
    }
    for i in 0..n {
        let name = CAMERA_NAMES.get(i).map(|c| c.trim_start_matches("CAM_")).unwrap_or("?");
        let (x, y) = ((i % MOSAIC_COLUMNS) * v.cols * l.up, (i / MOSAIC_COLUMNS) * v.rows * l.up);
        let w = bev_png::text_width(name, s);
        big.fill_rect(x as i64, y as i64, w + 6, bev_png::text_height(s) + 6, STRIP_BG);
        big.text(x as i64 + 3, y as i64 + 3, name, s, TEXT);
    }
    img.blit(0, STRIP, &big);

    // The two BEV panels at one scale.
    let range = BevPngConfig::for_model(cfg);
    let extent = range.bev_max_m - range.bev_min_m;
    let bev =
        BevPngConfig { px_per_m: l.side as f32 / extent, ego_radius_px: 4, radar_rgb: RADAR_GREY, ..range };
    let panel_err = |e: bev_png::BevPngError| DatasetError::Format(e.to_string());
    let gt = bev_png::render(&bev, None, v.radar_xy_m, v.ground_truth).map_err(panel_err)?;
    let det = bev_png::render(&bev, v.heatmap, v.radar_xy_m, v.detections).map_err(panel_err)?;
    let top = STRIP + l.mosaic_h;
    let right = l.width - l.side;
    // Counted in the BEV range (boxes across its edge are drawn clipped).
    let inside = |b: &&DetectionBox| {
        let r = bev.bev_min_m..bev.bev_max_m;
        r.contains(&b.center_m[0]) && r.contains(&b.center_m[1])
    };
    let gt_title = format!("ground truth: {} boxes", v.ground_truth.iter().filter(inside).count());
    let det_title =
        format!("detections, score >= {:.2}: {}", v.min_score, v.detections.iter().filter(inside).count());
    img.text(4, text_row(top), &gt_title, s, TEXT);
    img.text(right as i64 + 4, text_row(top), &det_title, s, TEXT);
    img.blit(0, top + STRIP, &gt);
    img.blit(right, top + STRIP, &det);

    // Legend: a swatch and the name of every class, the radar points and the ego.
    let legend_top = top + STRIP + l.side;
    let (cell, per_row) = (legend_cell(), legend_per_row(l.width));
    for (i, (name, colour)) in legend_items().iter().enumerate() {
        let (x, strip) = (4 + (i % per_row) * cell, legend_top + (i / per_row) * STRIP);
        img.fill_rect(x as i64, (strip + (STRIP - 14) / 2) as i64, 14, 14, *colour);
        img.text(x as i64 + 20, text_row(strip), name, s, TEXT);
    }
    debug_assert!(legend_top + l.legend_rows * STRIP == l.height);
    Ok(img)
}

fn material_colour(m: Material) -> [u8; 3] {
    match m {
        Material::Terrain => [34, 48, 30],
        Material::Asphalt => [58, 58, 62],
        Material::WhitePaint | Material::Crosswalk => [150, 150, 150],
        Material::YellowPaint => [150, 130, 40],
        Material::Sidewalk => [95, 92, 88],
        Material::Curb => [120, 120, 115],
        Material::Parking => [66, 64, 70],
    }
}

/// The preview of keyframe `k` of a scene for `cfg`, cameras rendered at `scale` × 1600×900.
pub fn preview(cfg: &ModelConfig, scene: &WorldScene, k: usize, scale: f64) -> Result<Picture, DatasetError> {
    let rig = rig(cfg)?;
    let ego = keyframe_ego_pose(scene, k, rig.len());
    let opts = RenderOptions { supersample: 2, ..RenderOptions::default() };
    let mut cams = Vec::with_capacity(rig.len());
    for (c, calib) in rig.iter().enumerate() {
        let t = camera_time(k, c);
        let cam_to_global = mat_mul(&scene.ego_pose(t).matrix(), &widen(&calib.cam_to_ego));
        let view = CameraView::from_calib(calib, cfg.raw_image_w, cfg.raw_image_h, scale, cam_to_global);
        cams.push(render_camera(scene, &scene.states_at(t), &view, &opts).0);
    }
    let (cw, ch) = cams.first().map(|c| (c.width, c.height)).unwrap_or((0, 0));
    let views: Vec<&[u8]> = cams.iter().map(|c| &c.rgb[..]).collect();
    let mosaic = camera_mosaic(cw, ch, &views);
    let cols = MOSAIC_COLUMNS;
    let bev = mosaic.height;
    let gap = 4;
    let mut pic = Picture::new(cols * cw + gap + bev, bev, [0, 0, 0]);
    pic.blit(0, 0, mosaic.width, mosaic.height, &mosaic.rgb);

    // Bird's-eye view.
    let range = f64::from(cfg.range_m());
    let view_m = (1.25 * range).max(25.0);
    // Drawn on a picture of its own (clipped there), then placed right of the cameras.
    let x0 = cols * cw + gap;
    let mut pic_cams = pic;
    let mut pic = Picture::new(bev, bev, [0, 0, 0]);
    let ppm = bev as f64 / (2.0 * view_m);
    let to_px = |p: [f64; 2]| [(p[0] + view_m) * ppm, (view_m - p[1]) * ppm];
    for py in 0..bev {
        for px in 0..bev {
            let e = [(px as f64 + 0.5) / ppm - view_m, view_m - (py as f64 + 0.5) / ppm];
            let g = ego.apply(e);
            pic.put(px as i64, py as i64, material_colour(scene.ground.material_at(g)));
        }
    }
    let t_key = keyframe_time(k);
    let radar = simulate_radar(scene, t_key, ego, &RadarOptions::default(), scene.seed ^ ((k as u64) << 32));
    for p in radar.points.iter().rev() {
        let grey = (255.0 - 25.0 * f64::from(p[6])).clamp(80.0, 255.0) as u8;
        let [x, y] = to_px([f64::from(p[0]), f64::from(p[1])]);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            pic.put(x as i64 + dx, y as i64 + dy, [grey, grey, grey]);
        }
    }
    for s in scene.states_at(t_key) {
        let b = GtBox::from_state(&s, &ego);
        if b.center_ego[0].abs() > view_m + 10.0 || b.center_ego[1].abs() > view_m + 10.0 {
            continue;
        }
        let colour = CLASS_COLORS[b.class.index()];
        let (sy, cy) = b.yaw_ego.sin_cos();
        let corner = |a: f64, w: f64| {
            let (hl, hw) = (0.5 * b.size[0] * a, 0.5 * b.size[1] * w);
            to_px([b.center_ego[0] + cy * hl - sy * hw, b.center_ego[1] + sy * hl + cy * hw])
        };
        let c = [corner(1.0, 1.0), corner(-1.0, 1.0), corner(-1.0, -1.0), corner(1.0, -1.0)];
        for i in 0..4 {
            pic.line(c[i], c[(i + 1) % 4], colour);
        }
        pic.line(to_px([b.center_ego[0], b.center_ego[1]]), corner(1.0, 0.0), colour);
    }
    // Ego body and the configuration's BEV range.
    let e = [to_px([-1.0, 0.95]), to_px([3.9, 0.95]), to_px([3.9, -0.95]), to_px([-1.0, -0.95])];
    for i in 0..4 {
        pic.line(e[i], e[(i + 1) % 4], [255, 255, 255]);
    }
    let r = [to_px([-range, range]), to_px([range, range]), to_px([range, -range]), to_px([-range, -range])];
    for i in 0..4 {
        pic.line(r[i], r[(i + 1) % 4], [230, 200, 40]);
    }
    pic_cams.blit(x0, 0, bev, bev, &pic.rgb);
    Ok(pic_cams)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::WorldParams;
    use crn_core::config::TINY;

    #[test]
    fn preview_has_cameras_and_bev() {
        let scene = WorldScene::generate(21, &WorldParams::default());
        let pic = preview(&TINY, &scene, 0, 0.1).unwrap();
        // 3 × 160 camera columns, 4 px gap, a square BEV of two camera rows (2 × 90).
        assert_eq!((pic.width, pic.height), (3 * 160 + 4 + 180, 180));
        assert_eq!(pic.rgb.len(), pic.width * pic.height * 3);
        // The ego box is drawn in white at the BEV centre row.
        let row = pic.height / 2;
        let white = (3 * 160 + 4..pic.width)
            .filter(|&x| pic.rgb[(row * pic.width + x) * 3..][..3] == [255, 255, 255])
            .count();
        assert!(white >= 2, "{white}");
    }

    #[test]
    fn frame_picture_puts_cameras_over_two_panels() {
        // Six 176 × 99 cameras (tiny's stored pixels): mosaic 528 × 198, enlarged × 2.
        let (rows, cols) = (99, 176);
        let mut pixels = vec![0u8; 6 * rows * cols * 3];
        let corner = 3 * (98 * cols + 175); // FRONT_LEFT's bottom-right pixel
        pixels[corner..corner + 3].copy_from_slice(&[200, 10, 10]);
        let gt = DetectionBox {
            label: 0,
            score: 1.0,
            center_m: [5.0, 0.0, 0.0],
            size_m: [4.0, 2.0, 1.5],
            yaw_rad: 0.0,
            velocity_mps: [0.0; 2],
        };
        let v = FrameView {
            pixels: &pixels,
            rows,
            cols,
            radar_xy_m: &[],
            ground_truth: &[gt],
            detections: &[],
            heatmap: None,
            min_score: 0.3,
            title: "val-1000000000-000",
        };
        let img = frame_picture(&TINY, &v).unwrap();
        let (w, h) = frame_picture_size(6, rows, cols);
        assert_eq!((img.width, img.height), (w, h));
        assert_eq!(w, 1056);
        let side = (1056 - 8) / 2;
        let legend = (legend_items().len()).div_ceil(legend_per_row(w));
        assert_eq!(h, 22 + 2 * 198 + 22 + side + 22 * legend);
        // The enlarged camera pixel and the car's box in the left panel in the car colour; the
        // right panel has no box there.
        for (c, r) in [(350, 22 + 196), (351, 22 + 197)] {
            assert_eq!(img.get(c, r), Some([200, 10, 10]));
        }
        assert_eq!(img.get(352, 22 + 197), Some([0, 0, 0]));
        let panel_top = 22 + 396 + 22;
        let ppm = side as f32 / 25.6;
        let front = ((12.8 + 7.0) * ppm) as usize; // the box's front edge at x = 7 m
        let rows_lit =
            (panel_top..panel_top + side).filter(|&r| img.get(front, r) == Some(CLASS_COLORS[0])).count();
        assert!(rows_lit > 10, "{rows_lit}");
        let right = w - side;
        assert!((panel_top..panel_top + side).all(|r| img.get(right + front, r) != Some(CLASS_COLORS[0])));
        assert!(frame_picture(&TINY, &FrameView { pixels: &pixels[1..], ..v }).is_err());
    }
}
