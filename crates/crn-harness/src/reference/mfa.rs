//! MFA — multi-modal deformable cross attention (CRN-SPEC §5) and sparse top-k aggregation
//! (CRN-SPEC §12.1), independent f64 reference.
//!
//! Written from CRN-SPEC §5, §9, §10, §12.1 and §13 only. Per frame, on `pool.bev` (2C, Y, X)
//! (channels [image | radar]):
//! 1. `Z_img = LN_img(X_img)`, `Z_rad = LN_pts(X_rad)` per cell over the C channels (eps 1e-5,
//!    biased variance, affine; an all-zero cell gives β).
//! 2. `q0 = input_proj(concat(Z_img, Z_rad))`.
//! 3. `pos[q] = concat(col_embed[j], row_embed[i])` for query `q = i·X + j` (row i = y).
//! 4. Reference point `(f32((j + 0.5)/X), f32((i + 0.5)/Y))` (the f32 buffer `ref_2d`, §13),
//!    shared by both modalities.
//! 5. Per layer (post-norm), `qp = x + pos`; offsets = Linear(qp) in order
//!    (head, modality, point, xy); logits = Linear(qp) in order (head, modality, point), softmax
//!    per head jointly over the M·K entries; location = ref + (off_x/X, off_y/Y);
//!    `V_m = value_proj_m(Z_m)` per cell, head h = channels h·E/heads..; `out[h] =
//!    Σ_m Σ_k w·bilinear(V_m[h], loc)`; no output projection; `x = LN1(x + out)`,
//!    `x = LN2(x + W2·ReLU(W1·x + b1) + b2)`.
//!
//! Modality 0 is the image (`value_proj_img`, `norm_img`), modality 1 the radar
//! (`value_proj_pts`, `norm_pts`), as the value memory order [img cells | radar cells] of §5.
//!
//! **Sampling** (§5 "Sampling semantics", MMCV `ms_deform_attn_im2col_bilinear`):
//! `w_im = loc_x·W − 0.5`, `h_im = loc_y·H − 0.5`; the sample is 0 unless `−1 < h_im < H` and
//! `−1 < w_im < W` (strict); otherwise the corners (floor, floor + 1) with weights
//! (1−lh)(1−lw), (1−lh)lw, lh(1−lw), lh·lw, out-of-range corners reading 0. Here W = X and
//! H = Y for both modalities (both maps are the BEV grid).
//!
//! Weight names (all from CRN-SPEC §9 plus the standard PyTorch `.weight`/`.bias` suffixes of
//! `nn.Linear`, `nn.LayerNorm`, `nn.Embedding`; linear weights are (out, in)):
//! - `model.fuser.norm_img.{weight,bias}` \[C\], `model.fuser.norm_pts.{weight,bias}` \[C\];
//! - `model.fuser.input_proj.{weight [E, 2C], bias [E]}`;
//! - `model.fuser.positional_encoding.row_embed.weight` [Y, E/2] and `.col_embed.weight`
//!   [X, E/2] (§9 gives [128, 64] for the 128² grid; which table has Y and which X rows is
//!   inferred from mmdet `LearnedPositionalEncoding`: the row table is indexed by the row i);
//! - per layer i: `model.fuser.attn_layers.{i}.sampling_offsets` [heads·M·K·2, E] + [heads·M·K·2],
//!   `.attention_weights` [heads·M·K, E] + [heads·M·K], `.value_proj_img` and `.value_proj_pts`
//!   \[E, C\] + \[E\]; `model.fuser.ffn_layers.{i}.layers.0.0` \[F, E\] + \[F\],
//!   `model.fuser.ffn_layers.{i}.layers.1` \[E, F\] + \[E\]; `model.fuser.norm_layers1.{i}` and
//!   `model.fuser.norm_layers2.{i}` `{weight,bias}` \[E\].
//! - `model.fuser.ref_2d` is not read: the reference points are recomputed (§13).
//!
//! Layouts: `pool.bev` (2C, Y, X) and `mfa.out` (E, Y, X) are channel-major; the per-query
//! results of [`mfa_queries`] are query-major (cells.len() × E); internal maps (Z, V) are
//! cell-major (cells × channels) like the value memory of §5.

use super::geometry::Geometry;
use super::nn::{linear, relu};
use super::{check_len, Weights};
use crate::tensor::TensorMap;
use crn_core::config::ModelConfig;

/// LayerNorm eps of every MFA LayerNorm (input LNs and post-norms; CRN-SPEC §5, §10).
pub const LN_EPS: f64 = 1e-5;
/// Modalities M (image, radar).
pub const MODALITIES: usize = 2;
const PREFIX: &str = "model.fuser";

/// MFA dimensions (explicit, independent of `ModelConfig`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MfaDims {
    /// C: channels per modality (80).
    pub channels: usize,
    /// E: embedding width (128).
    pub embed: usize,
    /// Attention heads (4).
    pub heads: usize,
    /// K: sampling points per head and modality (4).
    pub points: usize,
    /// Layers (6).
    pub layers: usize,
    /// FFN hidden width F (256).
    pub ffn: usize,
    /// X: BEV columns.
    pub bev_x: usize,
    /// Y: BEV rows.
    pub bev_y: usize,
}

impl MfaDims {
    /// The released CRN MFA (CRN-SPEC §5) on a `bev_x` × `bev_y` grid.
    pub const fn crn(bev_x: usize, bev_y: usize) -> Self {
        MfaDims { channels: 80, embed: 128, heads: 4, points: 4, layers: 6, ffn: 256, bev_x, bev_y }
    }
    /// BEV cells X·Y (= queries of the dense MFA).
    pub const fn cells(&self) -> usize {
        self.bev_x * self.bev_y
    }
    /// Channels per head E / heads.
    pub const fn head_dim(&self) -> usize {
        self.embed / self.heads
    }
    /// Sampling entries per head M·K (the softmax group).
    pub const fn entries_per_head(&self) -> usize {
        MODALITIES * self.points
    }
    fn check(&self) -> Result<(), String> {
        let d = self;
        if d.channels == 0 || d.embed == 0 || d.heads == 0 || d.points == 0 || d.ffn == 0 {
            return Err(format!("MFA dims: zero size in {d:?}"));
        }
        if d.bev_x == 0 || d.bev_y == 0 {
            return Err(format!("MFA dims: empty BEV grid in {d:?}"));
        }
        if d.embed % d.heads != 0 {
            return Err(format!("MFA dims: embed {} not divisible by heads {}", d.embed, d.heads));
        }
        if d.embed % 2 != 0 {
            return Err(format!("MFA dims: embed {} is odd (positional encoding needs E/2)", d.embed));
        }
        Ok(())
    }
}

/// Every MFA tensor name with its shape, in load order (for fixtures and random weights).
pub fn mfa_weight_shapes(d: &MfaDims) -> Vec<(String, Vec<usize>)> {
    let (c, e, f) = (d.channels, d.embed, d.ffn);
    let hmk = d.heads * d.entries_per_head();
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let mut lin = |name: String, o: usize, i: usize| {
        v.push((format!("{name}.weight"), vec![o, i]));
        v.push((format!("{name}.bias"), vec![o]));
    };
    lin(format!("{PREFIX}.input_proj"), e, 2 * c);
    for i in 0..d.layers {
        let a = format!("{PREFIX}.attn_layers.{i}");
        lin(format!("{a}.sampling_offsets"), 2 * hmk, e);
        lin(format!("{a}.attention_weights"), hmk, e);
        lin(format!("{a}.value_proj_img"), e, c);
        lin(format!("{a}.value_proj_pts"), e, c);
        lin(format!("{PREFIX}.ffn_layers.{i}.layers.0.0"), f, e);
        lin(format!("{PREFIX}.ffn_layers.{i}.layers.1"), e, f);
    }
    for (name, n) in [("norm_img".to_string(), c), ("norm_pts".to_string(), c)].into_iter().chain(
        (0..d.layers).flat_map(|i| [(format!("norm_layers1.{i}"), e), (format!("norm_layers2.{i}"), e)]),
    ) {
        v.push((format!("{PREFIX}.{name}.weight"), vec![n]));
        v.push((format!("{PREFIX}.{name}.bias"), vec![n]));
    }
    v.push((format!("{PREFIX}.positional_encoding.row_embed.weight"), vec![d.bev_y, e / 2]));
    v.push((format!("{PREFIX}.positional_encoding.col_embed.weight"), vec![d.bev_x, e / 2]));
    v
}

// ---------------------------------------------------------------------------------------------
// Parameters

struct Lin {
    w: Vec<f64>,
    b: Vec<f64>,
    out: usize,
    inp: usize,
}

impl Lin {
    fn load(wt: &Weights, name: &str, out: usize, inp: usize) -> Result<Self, String> {
        Ok(Lin {
            w: wt.get(&format!("{name}.weight"), &[out, inp])?,
            b: wt.get(&format!("{name}.bias"), &[out])?,
            out,
            inp,
        })
    }
    fn apply(&self, x: &[f64]) -> Vec<f64> {
        debug_assert_eq!(x.len(), self.inp);
        linear(x, &self.w, Some(&self.b), self.out)
    }
}

struct Affine {
    gamma: Vec<f64>,
    beta: Vec<f64>,
}

impl Affine {
    fn load(wt: &Weights, name: &str, n: usize) -> Result<Self, String> {
        Ok(Affine {
            gamma: wt.get(&format!("{name}.weight"), &[n])?,
            beta: wt.get(&format!("{name}.bias"), &[n])?,
        })
    }
    fn apply(&self, x: &[f64]) -> Vec<f64> {
        layer_norm(x, &self.gamma, &self.beta, LN_EPS)
    }
}

struct Layer {
    offsets: Lin,
    attn: Lin,
    /// [image, radar].
    value: [Lin; 2],
    ffn1: Lin,
    ffn2: Lin,
    norm1: Affine,
    norm2: Affine,
}

struct Params {
    /// [norm_img, norm_pts].
    norm: [Affine; 2],
    input_proj: Lin,
    /// Y × E/2.
    row_embed: Vec<f64>,
    /// X × E/2.
    col_embed: Vec<f64>,
    layers: Vec<Layer>,
}

fn load(d: &MfaDims, w: &TensorMap) -> Result<Params, String> {
    d.check()?;
    let wt = Weights(w);
    let (c, e, f) = (d.channels, d.embed, d.ffn);
    let hmk = d.heads * d.entries_per_head();
    let mut layers = Vec::with_capacity(d.layers);
    for i in 0..d.layers {
        let a = format!("{PREFIX}.attn_layers.{i}");
        layers.push(Layer {
            offsets: Lin::load(&wt, &format!("{a}.sampling_offsets"), 2 * hmk, e)?,
            attn: Lin::load(&wt, &format!("{a}.attention_weights"), hmk, e)?,
            value: [
                Lin::load(&wt, &format!("{a}.value_proj_img"), e, c)?,
                Lin::load(&wt, &format!("{a}.value_proj_pts"), e, c)?,
            ],
            ffn1: Lin::load(&wt, &format!("{PREFIX}.ffn_layers.{i}.layers.0.0"), f, e)?,
            ffn2: Lin::load(&wt, &format!("{PREFIX}.ffn_layers.{i}.layers.1"), e, f)?,
            norm1: Affine::load(&wt, &format!("{PREFIX}.norm_layers1.{i}"), e)?,
            norm2: Affine::load(&wt, &format!("{PREFIX}.norm_layers2.{i}"), e)?,
        });
    }
    Ok(Params {
        norm: [
            Affine::load(&wt, &format!("{PREFIX}.norm_img"), c)?,
            Affine::load(&wt, &format!("{PREFIX}.norm_pts"), c)?,
        ],
        input_proj: Lin::load(&wt, &format!("{PREFIX}.input_proj"), e, 2 * c)?,
        row_embed: wt.get(&format!("{PREFIX}.positional_encoding.row_embed.weight"), &[d.bev_y, e / 2])?,
        col_embed: wt.get(&format!("{PREFIX}.positional_encoding.col_embed.weight"), &[d.bev_x, e / 2])?,
        layers,
    })
}

// ---------------------------------------------------------------------------------------------
// Building blocks

/// LayerNorm over one vector: `(x − mean)/sqrt(var + eps)·γ + β`, biased variance
/// (`Σ(x − mean)²/n`). An all-zero input gives β exactly.
pub fn layer_norm(x: &[f64], gamma: &[f64], beta: &[f64], eps: f64) -> Vec<f64> {
    assert!(gamma.len() == x.len() && beta.len() == x.len(), "layer_norm: size");
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    let sd = (var + eps).sqrt();
    x.iter().zip(gamma).zip(beta).map(|((v, g), b)| (v - mean) / sd * g + b).collect()
}

/// Per-cell LayerNorm of both modalities of `pool.bev` (2C, Y, X): returns `[Z_img, Z_rad]`,
/// each cell-major (cells × C).
pub fn normalized_maps(d: &MfaDims, w: &TensorMap, bev: &[f64]) -> Result<[Vec<f64>; 2], String> {
    let p = load(d, w)?;
    normalize(d, &p, bev)
}

fn normalize(d: &MfaDims, p: &Params, bev: &[f64]) -> Result<[Vec<f64>; 2], String> {
    let (c, cells) = (d.channels, d.cells());
    check_len("pool.bev", bev.len(), 2 * c * cells)?;
    let mut z = [Vec::with_capacity(cells * c), Vec::with_capacity(cells * c)];
    for (m, zm) in z.iter_mut().enumerate() {
        for cell in 0..cells {
            let x: Vec<f64> = (0..c).map(|ch| bev[(m * c + ch) * cells + cell]).collect();
            zm.extend(p.norm[m].apply(&x));
        }
    }
    Ok(z)
}

/// Reference point of cell `cell` (row i = cell / X, column j = cell % X):
/// `(f32((j + 0.5)/X), f32((i + 0.5)/Y))`, computed as the f32 buffer `ref_2d` is (an exact
/// f32 `j + 0.5` divided in f32, i.e. correctly rounded; CRN-SPEC §13).
pub fn reference_point(d: &MfaDims, cell: usize) -> (f64, f64) {
    let (i, j) = (cell / d.bev_x, cell % d.bev_x);
    let x = (j as f32 + 0.5) / d.bev_x as f32;
    let y = (i as f32 + 0.5) / d.bev_y as f32;
    (x as f64, y as f64)
}

/// Normalised sampling location `ref + (off_x / X, off_y / Y)` (offsets in BEV-cell units).
pub fn sampling_location(d: &MfaDims, reference: (f64, f64), off_x: f64, off_y: f64) -> (f64, f64) {
    (reference.0 + off_x / d.bev_x as f64, reference.1 + off_y / d.bev_y as f64)
}

/// Softmax of the attention logits (heads·M·K, order (head, modality, point)) per head,
/// jointly over the M·K entries: `exp(l − max)/Σ exp(l − max)`.
pub fn attention_softmax(logits: &[f64], per_head: usize) -> Vec<f64> {
    assert!(per_head > 0 && logits.len() % per_head == 0, "attention_softmax: size");
    let mut out = Vec::with_capacity(logits.len());
    for group in logits.chunks(per_head) {
        let max = group.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = group.iter().map(|l| (l - max).exp()).collect();
        let sum: f64 = e.iter().sum();
        out.extend(e.iter().map(|v| v / sum));
    }
    out
}

/// How one sample relates to the map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleKind {
    /// Fails the strict test `−1 < h_im < H`, `−1 < w_im < W`: contributes 0.
    Off,
    /// Passes, but at least one of the four corners lies outside the map (reads 0).
    Partial,
    /// All four corners inside the map.
    Inside,
}

/// Bilinear sample as MMCV `ms_deform_attn_im2col_bilinear`: adds `scale · sample` of channels
/// `ch0..ch0 + acc.len()` of the cell-major map (`cells × stride`, W × H cells) at the
/// normalised location into `acc`.
#[allow(clippy::too_many_arguments)]
fn im2col_bilinear(
    map: &[f64],
    stride: usize,
    ch0: usize,
    width: usize,
    height: usize,
    loc: (f64, f64),
    scale: f64,
    acc: &mut [f64],
) -> SampleKind {
    let w_im = loc.0 * width as f64 - 0.5;
    let h_im = loc.1 * height as f64 - 0.5;
    // NaN fails every comparison and is therefore Off.
    let inside = h_im > -1.0 && w_im > -1.0 && h_im < height as f64 && w_im < width as f64;
    if !inside {
        return SampleKind::Off;
    }
    let h_low = h_im.floor();
    let w_low = w_im.floor();
    let (lh, lw) = (h_im - h_low, w_im - w_low);
    let (hh, hw) = (1.0 - lh, 1.0 - lw);
    let (h_low, w_low) = (h_low as isize, w_low as isize);
    let (h_high, w_high) = (h_low + 1, w_low + 1);
    let (hm, wm) = (height as isize - 1, width as isize - 1);
    let at = |y: isize, x: isize| (y as usize * width + x as usize) * stride + ch0;
    let taps = [
        (h_low >= 0 && w_low >= 0, hh * hw, h_low, w_low),
        (h_low >= 0 && w_high <= wm, hh * lw, h_low, w_high),
        (h_high <= hm && w_low >= 0, lh * hw, h_high, w_low),
        (h_high <= hm && w_high <= wm, lh * lw, h_high, w_high),
    ];
    let len = acc.len();
    let mut all = true;
    for (ok, wt, y, x) in taps {
        if !ok {
            all = false;
            continue;
        }
        let base = at(y, x);
        for (a, v) in acc.iter_mut().zip(&map[base..base + len]) {
            *a += scale * wt * v;
        }
    }
    if all {
        SampleKind::Inside
    } else {
        SampleKind::Partial
    }
}

/// Bilinear sample of all `channels` of a cell-major map (W × H cells) at a normalised
/// location, with the semantics of CRN-SPEC §5 (zeros when off the map).
pub fn bilinear(map: &[f64], channels: usize, width: usize, height: usize, loc: (f64, f64)) -> Vec<f64> {
    assert_eq!(map.len(), channels * width * height, "bilinear: map size");
    let mut acc = vec![0.0; channels];
    im2col_bilinear(map, channels, 0, width, height, loc, 1.0, &mut acc);
    acc
}

/// The in-range corners `(cell, weight)` of a bilinear sample at a normalised location; empty
/// when the strict test fails. Written independently of the im2col form (loops over the
/// 2 × 2 neighbourhood); its weights sum to the in-bounds mass used by the rewrite.
pub fn bilinear_corners(width: usize, height: usize, loc: (f64, f64)) -> Vec<(usize, f64)> {
    let px = loc.0 * width as f64 - 0.5;
    let py = loc.1 * height as f64 - 0.5;
    if !(-1.0 < px && px < width as f64 && -1.0 < py && py < height as f64) {
        return Vec::new();
    }
    let (x0, y0) = (px.floor(), py.floor());
    let (fx, fy) = (px - x0, py - y0);
    let mut out = Vec::with_capacity(4);
    for (dy, wy) in [(0isize, 1.0 - fy), (1, fy)] {
        for (dx, wx) in [(0isize, 1.0 - fx), (1, fx)] {
            let (y, x) = (y0 as isize + dy, x0 as isize + dx);
            if (0..height as isize).contains(&y) && (0..width as isize).contains(&x) {
                out.push((y as usize * width + x as usize, wy * wx));
            }
        }
    }
    out
}

/// Offsets and attention weights of one query and layer: (offsets (heads·M·K·2), weights
/// (heads·M·K)).
fn offsets_and_weights(d: &MfaDims, layer: &Layer, qp: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let off = layer.offsets.apply(qp);
    let w = attention_softmax(&layer.attn.apply(qp), d.entries_per_head());
    (off, w)
}

/// Sample counters of the direct path (every head, modality, point, layer and query).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SampleStats {
    /// Samples taken.
    pub samples: u64,
    /// Samples failing the strict in-map test (contribute 0).
    pub off_map: u64,
    /// Samples inside the test with at least one corner off the map.
    pub partial: u64,
}

/// Deformable attention of one query (direct form): `out[h] = Σ_m Σ_k w·bilinear(V_m[h], loc)`
/// with V_m cell-major (cells × E).
fn attend_direct(
    d: &MfaDims,
    off: &[f64],
    weights: &[f64],
    reference: (f64, f64),
    values: [&[f64]; 2],
    stats: &mut SampleStats,
) -> Vec<f64> {
    let (dh, k_n) = (d.head_dim(), d.points);
    let mut out = vec![0.0; d.embed];
    for h in 0..d.heads {
        for (m, v) in values.iter().enumerate() {
            for k in 0..k_n {
                let e = (h * MODALITIES + m) * k_n + k;
                let loc = sampling_location(d, reference, off[2 * e], off[2 * e + 1]);
                let kind = im2col_bilinear(
                    v,
                    d.embed,
                    h * dh,
                    d.bev_x,
                    d.bev_y,
                    loc,
                    weights[e],
                    &mut out[h * dh..(h + 1) * dh],
                );
                stats.samples += 1;
                match kind {
                    SampleKind::Off => stats.off_map += 1,
                    SampleKind::Partial => stats.partial += 1,
                    SampleKind::Inside => {}
                }
            }
        }
    }
    out
}

/// Positional encoding of a cell: `concat(col_embed[j], row_embed[i])`.
fn positional(d: &MfaDims, p: &Params, cell: usize) -> Vec<f64> {
    let (i, j, half) = (cell / d.bev_x, cell % d.bev_x, d.embed / 2);
    let mut pos = p.col_embed[j * half..(j + 1) * half].to_vec();
    pos.extend_from_slice(&p.row_embed[i * half..(i + 1) * half]);
    pos
}

fn initial_query(p: &Params, z: &[Vec<f64>; 2], c: usize, cell: usize) -> Vec<f64> {
    let mut x = z[0][cell * c..(cell + 1) * c].to_vec();
    x.extend_from_slice(&z[1][cell * c..(cell + 1) * c]);
    p.input_proj.apply(&x)
}

/// Residual + LN1, FFN + residual + LN2.
fn post(layer: &Layer, x: &[f64], attn: &[f64]) -> Vec<f64> {
    let r: Vec<f64> = x.iter().zip(attn).map(|(a, b)| a + b).collect();
    let x = layer.norm1.apply(&r);
    let mut hidden = layer.ffn1.apply(&x);
    relu(&mut hidden);
    let f = layer.ffn2.apply(&hidden);
    let r: Vec<f64> = x.iter().zip(&f).map(|(a, b)| a + b).collect();
    layer.norm2.apply(&r)
}

fn check_cells(d: &MfaDims, cells: &[usize]) -> Result<(), String> {
    match cells.iter().find(|&&c| c >= d.cells()) {
        Some(c) => Err(format!("MFA query cell {c} outside the {}×{} grid", d.bev_x, d.bev_y)),
        None => Ok(()),
    }
}

// ---------------------------------------------------------------------------------------------
// Public entry points

/// MFA at the query cells `cells` (any order, duplicates allowed): returns cells.len() × E,
/// query-major. Samples read the full LayerNorm-ed maps. Direct form: the value maps
/// `V_m = value_proj_m(Z_m)` are projected over the whole grid per layer, then sampled.
pub fn mfa_queries(d: &MfaDims, w: &TensorMap, bev: &[f64], cells: &[usize]) -> Result<Vec<f64>, String> {
    mfa_queries_with_stats(d, w, bev, cells).map(|(out, _)| out)
}

/// [`mfa_queries`] plus the sample counters (fraction of samples off the map, ...).
pub fn mfa_queries_with_stats(
    d: &MfaDims,
    w: &TensorMap,
    bev: &[f64],
    cells: &[usize],
) -> Result<(Vec<f64>, SampleStats), String> {
    let p = load(d, w)?;
    check_cells(d, cells)?;
    let z = normalize(d, &p, bev)?;
    let (c, e, n_cells) = (d.channels, d.embed, d.cells());
    let mut xs: Vec<Vec<f64>> = cells.iter().map(|&cell| initial_query(&p, &z, c, cell)).collect();
    let pos: Vec<Vec<f64>> = cells.iter().map(|&cell| positional(d, &p, cell)).collect();
    let mut stats = SampleStats::default();
    for layer in &p.layers {
        let mut v = [Vec::with_capacity(n_cells * e), Vec::with_capacity(n_cells * e)];
        for (m, vm) in v.iter_mut().enumerate() {
            for cell in 0..n_cells {
                vm.extend(layer.value[m].apply(&z[m][cell * c..(cell + 1) * c]));
            }
        }
        for ((x, &cell), pos) in xs.iter_mut().zip(cells).zip(&pos) {
            let qp: Vec<f64> = x.iter().zip(pos).map(|(a, b)| a + b).collect();
            let (off, wts) = offsets_and_weights(d, layer, &qp);
            let attn = attend_direct(d, &off, &wts, reference_point(d, cell), [&v[0], &v[1]], &mut stats);
            *x = post(layer, x, &attn);
        }
    }
    Ok((xs.concat(), stats))
}

/// Exact sample-then-project rewrite (CRN-SPEC §12.1), a second f64 path: per query, head h
/// and modality m, `S = Σ_k w_k·bilinear(Z_m, loc_k)` over the C LayerNorm-ed channels and
/// `β = Σ_k w_k·(sum of the in-range corner weights at loc_k)`, then
/// `out[h] = Σ_m W_m[h]·S_{h,m} + b_m[h]·β_{h,m}` (`W_m[h]` = rows h·E/heads.. of value_proj_m).
/// Never forms the value maps. Same result layout as [`mfa_queries`].
pub fn mfa_queries_rewrite(
    d: &MfaDims,
    w: &TensorMap,
    bev: &[f64],
    cells: &[usize],
) -> Result<Vec<f64>, String> {
    let p = load(d, w)?;
    check_cells(d, cells)?;
    let z = normalize(d, &p, bev)?;
    let (c, e, dh, k_n) = (d.channels, d.embed, d.head_dim(), d.points);
    let mut result = Vec::with_capacity(cells.len() * e);
    for &cell in cells {
        let reference = reference_point(d, cell);
        let pos = positional(d, &p, cell);
        let mut x = initial_query(&p, &z, c, cell);
        for layer in &p.layers {
            let qp: Vec<f64> = x.iter().zip(&pos).map(|(a, b)| a + b).collect();
            let (off, wts) = offsets_and_weights(d, layer, &qp);
            let mut attn = vec![0.0; e];
            for h in 0..d.heads {
                for (m, (zm, vp)) in z.iter().zip(&layer.value).enumerate() {
                    let mut s = vec![0.0; c];
                    let mut beta = 0.0;
                    for k in 0..k_n {
                        let idx = (h * MODALITIES + m) * k_n + k;
                        let loc = sampling_location(d, reference, off[2 * idx], off[2 * idx + 1]);
                        for (corner, cw) in bilinear_corners(d.bev_x, d.bev_y, loc) {
                            let wk = wts[idx] * cw;
                            beta += wk;
                            for (sv, zv) in s.iter_mut().zip(&zm[corner * c..(corner + 1) * c]) {
                                *sv += wk * zv;
                            }
                        }
                    }
                    // Rows h·dh.. of W_m and b_m.
                    for (o, a) in attn.iter_mut().enumerate().skip(h * dh).take(dh) {
                        let row = &vp.w[o * c..(o + 1) * c];
                        *a += row.iter().zip(&s).map(|(a, b)| a * b).sum::<f64>() + vp.b[o] * beta;
                    }
                }
            }
            x = post(layer, &x, &attn);
        }
        result.extend(x);
    }
    Ok(result)
}

/// Dense MFA over every cell: `mfa.out` (E, Y, X), channel-major.
pub fn mfa_dense(d: &MfaDims, w: &TensorMap, bev: &[f64]) -> Result<Vec<f64>, String> {
    let cells: Vec<usize> = (0..d.cells()).collect();
    mfa_sparse(d, w, bev, &cells)
}

/// Sparse MFA (CRN-SPEC §12.1): the dense result at the selected `cells`, zero elsewhere,
/// as (E, Y, X). Selected queries still sample the full maps.
pub fn mfa_sparse(d: &MfaDims, w: &TensorMap, bev: &[f64], cells: &[usize]) -> Result<Vec<f64>, String> {
    let q = mfa_queries(d, w, bev, cells)?;
    let (e, n) = (d.embed, d.cells());
    let mut out = vec![0.0; e * n];
    for (r, &cell) in cells.iter().enumerate() {
        for ch in 0..e {
            out[ch * n + cell] = q[r * e + ch];
        }
    }
    Ok(out)
}

/// Confidence map of CRN-SPEC §12.1 (Y·X): per frustum column (n, d, w)
/// `p_img = max_h V[n,d,h,w]·P[n,d,h,w]` and `p_rad = O_R[n,d,w]`, both pooled with the
/// feature pooling's cell table and mean (`sum / max(count, 1)`, columns added camera 0..N,
/// then d, then w); `c = max(P̄, Ō)`, and 0 for an empty cell (count 0).
///
/// `camera_depth` is N·D·H·W (softmax over D), `radar_occupancy` N·D·W, `geom` the frame's
/// tables (`v_mask` N·D·H·W, `cell` N·D·W, `count` Y·X).
pub fn confidence_map(
    cfg: &ModelConfig,
    geom: &Geometry,
    camera_depth: &[f64],
    radar_occupancy: &[f64],
) -> Result<Vec<f64>, String> {
    let (n_cam, d_n, h_n, w_n) = (cfg.cameras, cfg.depth_bins, cfg.feat_h(), cfg.feat_w());
    let cells = cfg.bev_cells();
    check_len("camera depth", camera_depth.len(), n_cam * d_n * h_n * w_n)?;
    check_len("radar occupancy", radar_occupancy.len(), n_cam * d_n * w_n)?;
    check_len("geometry V mask", geom.v_mask.len(), n_cam * d_n * h_n * w_n)?;
    check_len("geometry cell table", geom.cell.len(), n_cam * d_n * w_n)?;
    check_len("geometry count", geom.count.len(), cells)?;
    let mut p_sum = vec![0.0; cells];
    let mut o_sum = vec![0.0; cells];
    for n in 0..n_cam {
        for d in 0..d_n {
            for w in 0..w_n {
                let col = (n * d_n + d) * w_n + w;
                let cell = geom.cell[col];
                if cell < 0 {
                    continue;
                }
                let cell = cell as usize;
                if cell >= cells {
                    return Err(format!("geometry cell table: cell {cell} outside the grid"));
                }
                let p_img = (0..h_n)
                    .map(|h| {
                        let i = ((n * d_n + d) * h_n + h) * w_n + w;
                        if geom.v_mask[i] {
                            camera_depth[i]
                        } else {
                            0.0
                        }
                    })
                    .fold(0.0, f64::max);
                p_sum[cell] += p_img;
                o_sum[cell] += radar_occupancy[col];
            }
        }
    }
    Ok((0..cells)
        .map(|cell| {
            let count = geom.count[cell];
            if count == 0 {
                0.0
            } else {
                let k = count as f64;
                (p_sum[cell] / k).max(o_sum[cell] / k)
            }
        })
        .collect())
}

/// The `k` cells of highest confidence, in (descending confidence, ascending cell index)
/// order, ties broken by the lower index; all cells when `k ≥ conf.len()`.
///
/// Comparison: −0.0 counts as +0.0; other values by IEEE total order (a NaN, never produced by
/// [`confidence_map`] from finite inputs, would rank above +∞). Empty cells have confidence 0
/// and tie with non-empty cells of confidence 0, so they ARE selected (lowest indices first)
/// when `k` exceeds the number of cells with positive confidence: an engine that only ever
/// selects non-empty cells must still return exactly these cells (same set, same order), i.e.
/// pad with zero-confidence cells by ascending index. Selecting an empty cell is harmless: its
/// query is computed exactly like any other (its LayerNorm-ed input is β).
pub fn top_k(conf: &[f64], k: usize) -> Vec<usize> {
    let key = |v: f64| if v == 0.0 { 0.0 } else { v };
    let mut idx: Vec<usize> = (0..conf.len()).collect();
    idx.sort_by(|&a, &b| key(conf[b]).total_cmp(&key(conf[a])).then(a.cmp(&b)));
    idx.truncate(k);
    idx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::test_weights::set;
    use crate::rng::Rng;
    use crn_core::config::TINY;

    const TINY_DIMS: MfaDims =
        MfaDims { channels: 3, embed: 8, heads: 2, points: 2, layers: 2, ffn: 16, bev_x: 6, bev_y: 5 };

    /// Random weights with the reference names. Linear weights N(0, 1/fan_in), biases
    /// N(0, 0.1²); offsets N(0, off_w²) weights and N(0, off_b²) biases (BEV cells); LN γ in
    /// [0.5, 1.5), β N(0, 0.1²); embeddings N(0, 1).
    fn random_weights(d: &MfaDims, seed: u64, off_w: f64, off_b: f64) -> TensorMap {
        let mut m = TensorMap::new();
        let mut rng = Rng::new(seed);
        for (name, shape) in mfa_weight_shapes(d) {
            let n: usize = shape.iter().product();
            let is_offsets = name.contains("sampling_offsets");
            let is_norm = name.contains("norm");
            let data: Vec<f32> = (0..n)
                .map(|_| {
                    let v = if name.contains("embed") {
                        rng.normal()
                    } else if is_norm && name.ends_with(".weight") {
                        rng.uniform(0.5, 1.5)
                    } else if is_offsets && name.ends_with(".weight") {
                        rng.normal() * off_w
                    } else if is_offsets {
                        rng.normal() * off_b
                    } else if name.ends_with(".weight") {
                        rng.normal() / (shape[1] as f64).sqrt()
                    } else {
                        rng.normal() * 0.1
                    };
                    v as f32
                })
                .collect();
            set(&mut m, &name, &shape, data);
        }
        m
    }

    /// Random `pool.bev` (2C, Y, X) with every third cell all zero (empty).
    fn random_bev(d: &MfaDims, seed: u64) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        let n = d.cells();
        let mut bev: Vec<f64> = (0..2 * d.channels * n).map(|_| rng.normal() * 2.0 + 0.5).collect();
        for ch in 0..2 * d.channels {
            for cell in (0..n).step_by(3) {
                bev[ch * n + cell] = 0.0;
            }
        }
        bev
    }

    fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn layer_norm_by_hand() {
        // x = (1, 2, 3): mean 2, biased var 2/3, normalised (−1, 0, 1)/sqrt(2/3 + 1e-5).
        let (g, b) = ([1.0, 2.0, 3.0], [0.5, 0.0, -1.0]);
        let y = layer_norm(&[1.0, 2.0, 3.0], &g, &b, LN_EPS);
        let s = (2.0f64 / 3.0 + 1e-5).sqrt();
        let expect = [-1.0 / s + 0.5, 0.0, 3.0 / s - 1.0];
        assert!(max_abs_diff(&y, &expect) < 1e-15, "{y:?}");
        // Unbiased variance (1) would give −1/sqrt(1 + 1e-5) + 0.5 ≈ −0.5: distinguishable.
        assert!((y[0] - (-0.5)).abs() > 0.2);
        // All-zero cell: exactly β.
        assert_eq!(layer_norm(&[0.0; 3], &g, &b, LN_EPS), b.to_vec());

        // Through the MFA input: cell 0 of random_bev is empty → Z = β of each modality.
        let d = TINY_DIMS;
        let w = random_weights(&d, 1, 0.5, 1.0);
        let bev = random_bev(&d, 2);
        let z = normalized_maps(&d, &w, &bev).unwrap();
        for (m, name) in ["norm_img", "norm_pts"].iter().enumerate() {
            let beta = w[&format!("model.fuser.{name}.bias")].to_f64();
            assert_eq!(&z[m][0..3], &beta[..]);
            // A non-empty cell (1) is normalised over its own 3 channels of modality m.
            let x: Vec<f64> = (0..3).map(|c| bev[(m * 3 + c) * d.cells() + 1]).collect();
            let gamma = w[&format!("model.fuser.{name}.weight")].to_f64();
            assert_eq!(&z[m][3..6], &layer_norm(&x, &gamma, &beta, LN_EPS)[..]);
        }
    }

    /// 4 × 2 map (W = 4, H = 2), 2 channels: cell value (10·cell, −cell).
    fn sample_map() -> Vec<f64> {
        (0..8).flat_map(|c| [10.0 * c as f64, -(c as f64)]).collect()
    }

    /// Location whose pixel coordinates are (w_im, h_im) on the 4 × 2 map.
    fn at(w_im: f64, h_im: f64) -> (f64, f64) {
        ((w_im + 0.5) / 4.0, (h_im + 0.5) / 2.0)
    }

    fn mass(loc: (f64, f64)) -> f64 {
        bilinear_corners(4, 2, loc).iter().map(|c| c.1).sum()
    }

    #[test]
    fn bilinear_by_hand() {
        let map = sample_map();
        let s = |loc| bilinear(&map, 2, 4, 2, loc);
        // Exactly at the centre of cell (x 2, y 1) = cell 6.
        assert_eq!(s(((2.0 + 0.5) / 4.0, (1.0 + 0.5) / 2.0)), vec![60.0, -6.0]);
        assert_eq!(mass(at(2.0, 1.0)), 1.0);
        // Halfway between cells 5 and 6 (horizontal) and between 1 and 5 (vertical): means.
        assert_eq!(s(at(1.5, 1.0)), vec![55.0, -5.5]);
        assert_eq!(s(at(1.0, 0.5)), vec![30.0, -3.0]);
        // Centre of the 2×2 block of cells 1, 2, 5, 6.
        assert_eq!(s(at(1.5, 0.5)), vec![35.0, -3.5]);
        // Strict test: w_im exactly −1 or W = 4, h_im exactly −1 or H = 2 → 0 (and no mass).
        for (wi, hi) in [(-1.0, 0.0), (4.0, 0.0), (1.0, -1.0), (1.0, 2.0), (-1.5, 0.0), (9.0, 9.0)] {
            assert_eq!(s(at(wi, hi)), vec![0.0, 0.0], "({wi}, {hi})");
            assert!(bilinear_corners(4, 2, at(wi, hi)).is_empty(), "({wi}, {hi})");
        }
        // Just inside: w_im = −0.999 on row 1: column −1 reads 0, column 0 gets lw = 0.001.
        let v = s(at(-0.999, 1.0));
        assert!((v[0] - 0.001 * 40.0).abs() < 1e-12 && (v[1] + 0.001 * 4.0).abs() < 1e-12, "{v:?}");
        assert!((mass(at(-0.999, 1.0)) - 0.001).abs() < 1e-12);
        // Just inside on the far side: w_im = 3.999 on row 0 → 0.001 on column 3 (cell 3).
        let v = s(at(3.999, 0.0));
        assert!((v[0] - 0.001 * 30.0).abs() < 1e-12, "{v:?}");
        // On the border of the map (normalised 0 or 1): half weight on the edge cells.
        assert_eq!(s((0.0, (1.0 + 0.5) / 2.0)), vec![0.5 * 40.0, -0.5 * 4.0]);
        assert_eq!(s((1.0, (0.0 + 0.5) / 2.0)), vec![0.5 * 30.0, -0.5 * 3.0]);
        assert_eq!(mass((1.0, 0.25)), 0.5);
        // Corner of the map (1, 1): a quarter of cell 7, the other three corners off.
        assert_eq!(s((1.0, 1.0)), vec![0.25 * 70.0, -0.25 * 7.0]);
        assert_eq!(mass((1.0, 1.0)), 0.25);
        // The two bilinear forms agree everywhere on a grid of locations.
        for a in -6..=22 {
            for b in -4..=12 {
                let loc = (a as f64 * 0.0625 - 0.1, b as f64 * 0.125 - 0.3);
                let mut via_corners = [0.0; 2];
                for (cell, cw) in bilinear_corners(4, 2, loc) {
                    via_corners[0] += cw * map[2 * cell];
                    via_corners[1] += cw * map[2 * cell + 1];
                }
                assert!(max_abs_diff(&s(loc), &via_corners) < 1e-12, "{loc:?}");
            }
        }
    }

    #[test]
    fn attention_softmax_per_head_jointly_over_modalities() {
        let mut rng = Rng::new(5);
        let logits: Vec<f64> = (0..4 * 8).map(|_| rng.normal() * 3.0).collect();
        let w = attention_softmax(&logits, 8);
        for h in 0..4 {
            let s: f64 = w[h * 8..(h + 1) * 8].iter().sum();
            assert!((s - 1.0).abs() < 1e-15, "head {h}: {s}");
        }
        // Joint over both modalities (entries 0..4 image, 4..8 radar): a large image logit
        // starves the radar entries instead of each modality summing to 1 on its own.
        let mut l = vec![0.0; 8];
        l[0] = 10.0;
        let w = attention_softmax(&l, 8);
        assert!(w[4..8].iter().sum::<f64>() < 1e-3);
        assert!((w[0] - 1.0 / (1.0 + 7.0 * (-10.0f64).exp())).abs() < 1e-15);
        // Large logits stay finite (max-subtract).
        let w = attention_softmax(&[1000.0; 8], 8);
        assert_eq!(w, vec![0.125; 8]);
    }

    /// Offset bias of the §5 init: head direction (cos, sin of 2πh/heads, scaled to unit
    /// max-norm) × (k + 1), repeated for both modalities.
    fn init_offset_bias(d: &MfaDims) -> Vec<f32> {
        let mut b = Vec::new();
        for h in 0..d.heads {
            let t = std::f64::consts::TAU * h as f64 / d.heads as f64;
            let (x, y) = (t.cos(), t.sin());
            let n = x.abs().max(y.abs());
            for _m in 0..MODALITIES {
                for k in 0..d.points {
                    b.push((x / n * (k + 1) as f64) as f32);
                    b.push((y / n * (k + 1) as f64) as f32);
                }
            }
        }
        b
    }

    #[test]
    fn init_pattern_by_hand() {
        // 8 × 4 grid (powers of two: reference points and offsets/8, /4 exact), 4 heads,
        // E = 8 (2 ch/head), K = 4 (M·K = 8 as in CRN). Zero attention-weight layer → w = 1/8
        // each; zero offset weight and init offset bias → point k of head 0 samples
        // (i, j + k + 1), head 1 (i + k + 1, j), head 2 (i, j − k − 1), head 3 (i − k − 1, j),
        // for both modalities.
        let d = MfaDims { channels: 2, embed: 8, heads: 4, points: 4, layers: 1, ffn: 4, bev_x: 8, bev_y: 4 };
        let mut w = random_weights(&d, 9, 0.0, 0.0);
        let a = "model.fuser.attn_layers.0";
        // heads·M·K = 32 logits, 64 offsets.
        set(&mut w, &format!("{a}.attention_weights.weight"), &[32, 8], vec![0.0; 256]);
        set(&mut w, &format!("{a}.attention_weights.bias"), &[32], vec![0.0; 32]);
        set(&mut w, &format!("{a}.sampling_offsets.weight"), &[64, 8], vec![0.0; 512]);
        set(&mut w, &format!("{a}.sampling_offsets.bias"), &[64], init_offset_bias(&d));
        let p = load(&d, &w).unwrap();
        let layer = &p.layers[0];
        // Value maps: V_m[cell][ch] = 1000·m + 10·cell + ch.
        let v: Vec<Vec<f64>> = (0..2)
            .map(|m| {
                (0..32).flat_map(|cell| (0..8).map(move |ch| (1000 * m + 10 * cell + ch) as f64)).collect()
            })
            .collect();
        let qp = vec![0.3; 8]; // irrelevant: both layers have zero weights
        let (off, wts) = offsets_and_weights(&d, layer, &qp);
        assert!(wts.iter().all(|&x| x == 0.125));
        // Query (i 2, j 6): head 0's second point lands exactly on w_im = 8 = W (off, strict),
        // head 1's second on h_im = 4 = H (off), head 3's third on h_im = −1 (off).
        let cell = 2 * 8 + 6;
        let mut stats = SampleStats::default();
        let out = attend_direct(&d, &off, &wts, reference_point(&d, cell), [&v[0], &v[1]], &mut stats);
        let dirs: [(isize, isize); 4] = [(0, 1), (1, 0), (0, -1), (-1, 0)];
        for (h, &(di, dj)) in dirs.iter().enumerate() {
            for c in 0..2 {
                let ch = 2 * h + c;
                let mut e = 0.0;
                for vm in &v {
                    for k in 1..=4 {
                        let (i, j) = (2 + k * di, 6 + k * dj);
                        if (0..4).contains(&i) && (0..8).contains(&j) {
                            e += 0.125 * vm[(i as usize * 8 + j as usize) * 8 + ch];
                        }
                    }
                }
                assert!((out[ch] - e).abs() < 1e-9, "head {h} ch {c}: {} vs {e}", out[ch]);
            }
        }
        // Head 1, channel 2: 1/8 · (cell 30 of both maps) = (300 + 2 + 1300 + 2)/8.
        assert!((out[2] - 1604.0 / 8.0).abs() < 1e-9);
        // 4 heads × 2 modalities × 4 points; off per modality: 3 (head 0) + 3 (head 1) + 2
        // (head 3). Partial (a corner off the map, here with weight 0): head 0's first point
        // (column 7, corner column 8) and head 1's first (row 3, corner row 4), per modality.
        assert_eq!(stats, SampleStats { samples: 32, off_map: 16, partial: 4 });
        // The same layer through the rewrite and the direct path of the whole MFA.
        let bev = random_bev(&d, 3);
        let cells: Vec<usize> = (0..32).collect();
        let a = mfa_queries(&d, &w, &bev, &cells).unwrap();
        let b = mfa_queries_rewrite(&d, &w, &bev, &cells).unwrap();
        assert!(max_abs_diff(&a, &b) < 1e-12);
    }

    /// One layer with zero offset and attention-weight layers: every sample sits on the query's
    /// own cell centre with weight 1/(M·K), so out = (V_img[q] + V_rad[q])/2 and the layer is
    /// `LN2(x1 + W2·ReLU(W1·x1 + b1) + b2)`, `x1 = LN1(q0 + out)`: composed here by hand from
    /// the tensors (checks the post-norm order, that the residual uses x and not x + pos, and
    /// the reference point / positional-table orientation via a second, shifted check).
    #[test]
    fn one_layer_composed_by_hand() {
        // 8 × 4: the f32 reference points are then exact cell centres (on 6 × 5 the f32
        // rounding of (j + 0.5)/6 leaks ~1e-8 of a neighbour into the sample).
        let d = MfaDims { layers: 1, bev_x: 8, bev_y: 4, ..TINY_DIMS };
        let (c, e, hmk) = (d.channels, d.embed, d.heads * d.entries_per_head());
        let mut w = random_weights(&d, 41, 0.0, 0.0);
        let a = "model.fuser.attn_layers.0";
        set(&mut w, &format!("{a}.attention_weights.weight"), &[hmk, e], vec![0.0; hmk * e]);
        set(&mut w, &format!("{a}.attention_weights.bias"), &[hmk], vec![0.0; hmk]);
        let bev = random_bev(&d, 42);
        let z = normalized_maps(&d, &w, &bev).unwrap();
        let t = |name: &str| w[&format!("model.fuser.{name}")].to_f64();
        let all: Vec<usize> = (0..d.cells()).collect();
        let got = mfa_queries(&d, &w, &bev, &all).unwrap();
        for cell in all {
            let zi = &z[0][cell * c..(cell + 1) * c];
            let zr = &z[1][cell * c..(cell + 1) * c];
            let q0 = linear(&[zi, zr].concat(), &t("input_proj.weight"), Some(&t("input_proj.bias")), e);
            let vi = linear(
                zi,
                &t("attn_layers.0.value_proj_img.weight"),
                Some(&t("attn_layers.0.value_proj_img.bias")),
                e,
            );
            let vr = linear(
                zr,
                &t("attn_layers.0.value_proj_pts.weight"),
                Some(&t("attn_layers.0.value_proj_pts.bias")),
                e,
            );
            let r1: Vec<f64> = (0..e).map(|o| q0[o] + 0.5 * (vi[o] + vr[o])).collect();
            let x1 = layer_norm(&r1, &t("norm_layers1.0.weight"), &t("norm_layers1.0.bias"), LN_EPS);
            let mut hid = linear(
                &x1,
                &t("ffn_layers.0.layers.0.0.weight"),
                Some(&t("ffn_layers.0.layers.0.0.bias")),
                d.ffn,
            );
            relu(&mut hid);
            let f =
                linear(&hid, &t("ffn_layers.0.layers.1.weight"), Some(&t("ffn_layers.0.layers.1.bias")), e);
            let r2: Vec<f64> = (0..e).map(|o| x1[o] + f[o]).collect();
            let x2 = layer_norm(&r2, &t("norm_layers2.0.weight"), &t("norm_layers2.0.bias"), LN_EPS);
            assert!(max_abs_diff(&got[cell * e..(cell + 1) * e], &x2) < 1e-12, "cell {cell}");
        }

        // Reference points and positional encoding of cell 13 (row i 2, column j 1) on 6 × 5.
        let d = MfaDims { layers: 1, ..TINY_DIMS };
        let w = random_weights(&d, 43, 0.0, 0.0);
        let t = |name: &str| w[&format!("model.fuser.{name}")].to_f64();
        assert_eq!(reference_point(&d, 13), (1.5f32 as f64 / 6.0, 0.5));
        assert_eq!(reference_point(&d, 13).0, (1.5f32 / 6.0) as f64);
        let p = load(&d, &w).unwrap();
        let pos = positional(&d, &p, 13);
        let (row, col) =
            (t("positional_encoding.row_embed.weight"), t("positional_encoding.col_embed.weight"));
        assert_eq!(&pos[..4], &col[4..8], "first half = col_embed[j = 1]");
        assert_eq!(&pos[4..], &row[8..12], "second half = row_embed[i = 2]");
        // An offset of exactly one cell (+x) with zero attention logits samples the right-hand
        // neighbour: location of cell 13 + (1, 0) is the centre of cell 14.
        let loc = sampling_location(&d, reference_point(&d, 13), 1.0, 0.0);
        let corners = bilinear_corners(d.bev_x, d.bev_y, loc);
        assert_eq!(corners.len(), 4);
        assert!(corners.iter().all(|&(cell, cw)| if cell == 14 {
            (cw - 1.0).abs() < 1e-6
        } else {
            cw < 1e-6
        }));
        let loc = sampling_location(&d, reference_point(&d, 13), 0.0, -1.0);
        let corners = bilinear_corners(d.bev_x, d.bev_y, loc);
        assert!(corners.iter().any(|&(cell, cw)| cell == 7 && (cw - 1.0).abs() < 1e-6));
    }

    #[test]
    fn tiny_mfa_dense_rewrite_sparse() {
        let d = TINY_DIMS;
        let w = random_weights(&d, 11, 0.7, 1.5);
        let bev = random_bev(&d, 12);
        let dense = mfa_dense(&d, &w, &bev).unwrap();
        assert_eq!(dense.len(), d.embed * d.cells());
        assert!(dense.iter().all(|v| v.is_finite()));
        assert!(dense.iter().any(|&v| v != 0.0));
        assert_eq!(dense, mfa_dense(&d, &w, &bev).unwrap(), "deterministic");
        // Post-norm output: each cell's E channels are LN2 outputs (mean of (y−β)/γ ≈ 0).
        let all: Vec<usize> = (0..d.cells()).collect();
        let q = mfa_queries(&d, &w, &bev, &all).unwrap();
        for cell in 0..d.cells() {
            for ch in 0..d.embed {
                assert_eq!(q[cell * d.embed + ch], dense[ch * d.cells() + cell]);
            }
        }
        // Rewrite == direct.
        let r = mfa_queries_rewrite(&d, &w, &bev, &all).unwrap();
        let diff = max_abs_diff(&q, &r);
        assert!(diff < 1e-12, "rewrite differs by {diff}");
        // A changed weight changes the output (the comparison can fail).
        let mut w2 = w.clone();
        let name = "model.fuser.attn_layers.1.value_proj_pts.bias";
        let mut t = w2[name].clone();
        t.data[0] += 0.5;
        w2.insert(name.to_string(), t);
        assert!(max_abs_diff(&q, &mfa_queries(&d, &w2, &bev, &all).unwrap()) > 1e-6);

        // Sparse: selected cells equal dense, zero elsewhere; any order, subsets.
        let sel = [29, 0, 7, 13, 5];
        let sparse = mfa_sparse(&d, &w, &bev, &sel).unwrap();
        for cell in 0..d.cells() {
            for ch in 0..d.embed {
                let s = sparse[ch * d.cells() + cell];
                if sel.contains(&cell) {
                    assert_eq!(s, dense[ch * d.cells() + cell]);
                } else {
                    assert_eq!(s, 0.0);
                }
            }
        }
        let sub = mfa_queries_rewrite(&d, &w, &bev, &sel).unwrap();
        for (r, &cell) in sel.iter().enumerate() {
            assert!(max_abs_diff(&sub[r * 8..(r + 1) * 8], &q[cell * 8..(cell + 1) * 8]) < 1e-12);
        }
        // Errors name the problem.
        assert!(mfa_sparse(&d, &w, &bev, &[30]).unwrap_err().contains("cell 30"));
        assert!(mfa_dense(&d, &w, &bev[1..]).unwrap_err().contains("pool.bev"));
        let mut w3 = w.clone();
        w3.remove("model.fuser.norm_layers2.1.bias");
        assert!(mfa_dense(&d, &w3, &bev).unwrap_err().contains("model.fuser.norm_layers2.1.bias"));
        // Row/column tables are not interchangeable on a non-square grid (5 rows, 6 columns).
        let mut w4 = w.clone();
        let row = w4["model.fuser.positional_encoding.row_embed.weight"].clone();
        let col = w4["model.fuser.positional_encoding.col_embed.weight"].clone();
        w4.insert("model.fuser.positional_encoding.row_embed.weight".into(), col);
        w4.insert("model.fuser.positional_encoding.col_embed.weight".into(), row);
        assert!(mfa_dense(&d, &w4, &bev).unwrap_err().contains("row_embed"));
    }

    #[test]
    fn offsets_push_samples_off_the_map() {
        let d = TINY_DIMS;
        let w = random_weights(&d, 21, 0.3, 0.8);
        let bev = random_bev(&d, 22);
        let all: Vec<usize> = (0..d.cells()).collect();
        let (q, stats) = mfa_queries_with_stats(&d, &w, &bev, &all).unwrap();
        let n = (d.cells() * d.layers * d.heads * MODALITIES * d.points) as u64;
        assert_eq!(stats.samples, n);
        let off = stats.off_map as f64 / n as f64;
        let partial = stats.partial as f64 / n as f64;
        eprintln!("off map {off:.3}, partial {partial:.3} of {n} samples");
        assert!(off >= 0.05, "only {off} of the samples off the map");
        assert!(off < 0.5, "{off} of the samples off the map: degenerate");
        assert!(stats.partial > 0 && stats.off_map + stats.partial < n);
        let r = mfa_queries_rewrite(&d, &w, &bev, &all).unwrap();
        assert!(max_abs_diff(&q, &r) < 1e-12);
        assert!(q.iter().all(|v| v.is_finite()));
    }

    /// The released dimensions (E 128, 4 heads, K 4, 6 layers, FFN 256, C 80) on a 12 × 10
    /// grid: rewrite == direct, sparse == dense at the top-k cells of a random confidence.
    #[test]
    fn crn_dims_small_grid() {
        let d = MfaDims::crn(12, 10);
        let w = random_weights(&d, 31, 0.2, 1.0);
        let bev = random_bev(&d, 32);
        let dense = mfa_dense(&d, &w, &bev).unwrap();
        let mut rng = Rng::new(33);
        let conf: Vec<f64> = (0..d.cells()).map(|c| if c % 4 == 0 { 0.0 } else { rng.unit() }).collect();
        let sel = top_k(&conf, 40);
        let r = mfa_queries_rewrite(&d, &w, &bev, &sel).unwrap();
        let sparse = mfa_sparse(&d, &w, &bev, &sel).unwrap();
        let n = d.cells();
        for (q, &cell) in sel.iter().enumerate() {
            for ch in 0..d.embed {
                let v = dense[ch * n + cell];
                assert_eq!(sparse[ch * n + cell], v);
                assert!((r[q * d.embed + ch] - v).abs() < 1e-12, "cell {cell} ch {ch}");
            }
        }
        let zeros =
            (0..n).filter(|c| !sel.contains(c)).all(|c| (0..d.embed).all(|ch| sparse[ch * n + c] == 0.0));
        assert!(zeros);
    }

    #[test]
    fn top_k_ties_and_sizes() {
        let conf = [0.5, 0.7, 0.5, 0.7, 0.0, 0.5];
        assert_eq!(top_k(&conf, 4), vec![1, 3, 0, 2]);
        assert_eq!(top_k(&conf, 0), Vec::<usize>::new());
        // k ≥ cells: all cells in order.
        assert_eq!(top_k(&conf, 6), vec![1, 3, 0, 2, 5, 4]);
        assert_eq!(top_k(&conf, 100), vec![1, 3, 0, 2, 5, 4]);
        // −0.0 ties with +0.0 (lower index first).
        assert_eq!(top_k(&[-0.0, 0.0, 0.25], 3), vec![2, 0, 1]);
    }

    #[test]
    fn confidence_by_hand_and_selection() {
        // Two cameras, D = 2, H = 2 (image_h 32), W = 1 (image_w 16), 2×2 BEV.
        let c = ModelConfig {
            cameras: 2,
            context_channels: 1,
            depth_bins: 2,
            image_w: 16,
            image_h: 32,
            bev_x: 2,
            bev_y: 2,
            ..TINY
        };
        // Columns (n, d): (0,0) → cell 3, (0,1) → cell 3, (1,0) → dropped, (1,1) → cell 1.
        let geom = Geometry {
            cell: vec![3, 3, -1, 1],
            // (n, d, h): (0,0,·) = [T, F], (0,1,·) = [T, T], (1,0,·) = [T, T], (1,1,·) = [F, F].
            v_mask: vec![true, false, true, true, true, true, false, false],
            a_mask: vec![],
            count: vec![0, 1, 0, 2],
            points: vec![],
        };
        let depth = [0.2, 0.7, 0.1, 0.3, 0.9, 0.9, 0.4, 0.6];
        let occ = [0.5, 0.1, 0.99, 0.05];
        let conf = confidence_map(&c, &geom, &depth, &occ).unwrap();
        // Cell 3: P̄ = (0.2 + 0.3)/2 = 0.25 (0.7 masked), Ō = (0.5 + 0.1)/2 = 0.3 → 0.3.
        // Cell 1: P̄ = 0 (all masked), Ō = 0.05. Cells 0, 2 empty → 0 (dropped column ignored).
        let expect = [0.0, 0.05, 0.0, 0.3];
        assert!(max_abs_diff(&conf, &expect) < 1e-15, "{conf:?}");
        // Two non-empty cells; k = 3 selects an empty cell (lowest index first).
        assert_eq!(top_k(&conf, 3), vec![3, 1, 0]);
        assert_eq!(top_k(&conf, 4), vec![3, 1, 0, 2]);
        assert!(confidence_map(&c, &geom, &depth[1..], &occ).unwrap_err().contains("camera depth"));

        // A real geometry (one TINY camera): c ∈ [0, 1], 0 on empty cells, positive elsewhere.
        let c = ModelConfig { cameras: 1, ..TINY };
        let geom = crate::reference::geometry(&c, &[crate::reference::geometry::tests::rig([0.0, 0.0, 1.6])])
            .unwrap();
        let (d_n, hw) = (c.depth_bins, c.feat_h() * c.feat_w());
        let mut rng = Rng::new(3);
        let mut depth: Vec<f64> = (0..d_n * hw).map(|_| rng.normal()).collect();
        crate::reference::softmax_channels(&mut depth, d_n, hw);
        let occ: Vec<f64> = (0..d_n * c.feat_w()).map(|_| rng.unit() * 0.2).collect();
        let conf = confidence_map(&c, &geom, &depth, &occ).unwrap();
        for (cell, &v) in conf.iter().enumerate() {
            assert!((0.0..=1.0).contains(&v));
            if geom.count[cell] == 0 {
                assert_eq!(v, 0.0);
            } else {
                assert!(v > 0.0, "cell {cell}");
            }
        }
        let nonempty = geom.count.iter().filter(|&&k| k > 0).count();
        let sel = top_k(&conf, nonempty + 5);
        assert!(sel[..nonempty].iter().all(|&s| geom.count[s] > 0));
        let first_empty: Vec<usize> = (0..conf.len()).filter(|&s| geom.count[s] == 0).take(5).collect();
        assert_eq!(&sel[nonempty..], &first_empty[..]);
        assert!(sel[..nonempty].windows(2).all(|p| conf[p[0]] >= conf[p[1]]));
    }
}
