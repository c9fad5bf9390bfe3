//! MFA — multi-modal feature aggregation (CRN-SPEC §5; sparse top-k §12.1), f32.
//!
//! Input `pool.bev` (2C × Y × X), output `mfa.out` (E × Y × X). Per frame:
//! 1. Per cell `Z_img = LN_img(bev[0..C])`, `Z_rad = LN_rad(bev[C..2C])` (kernels::layernorm:
//!    two-pass mean and variance in f32, an all-zero cell gives β), stored cell-major in
//!    `mfa.z` (`[Z_img | Z_rad]` per cell) so a sample reads contiguous channels.
//!    - Dense, [`normalize`] ([`Step::MfaNorm`](crate::plan::Step::MfaNorm)): once for every
//!      cell (O(X·Y)), and the query of every cell `q0 = input_proj(Z_img ‖ Z_rad)` into
//!      `mfa.out`.
//!    - Sparse: lazily, as CRN-SPEC §12.1 allows — a cell's Z is evaluated the first time a
//!      selected query or one of its sampling corners needs it, for its whole block of
//!      [`MFA_Z_BLOCK`] cells (one cache line of each `pool.bev` plane), memoised for the
//!      frame in a cache of [`mfa_z_slots`] blocks (`mfa.z_slot` maps a block to its slot;
//!      [`normalize`] only marks every block not yet evaluated). Same
//!      kernel, same operation order per cell, so the bits equal the eager evaluation (tested);
//!      untouched cells (most of a long-range map) cost nothing. A full cache is emptied and
//!      refilled (a re-evaluated block has the same bits). `q0` only at the selected cells.
//! 2. Sparse only, first of all: [`select`] ([`Step::MfaSelect`](crate::plan::Step::MfaSelect)),
//!    the N_k cells of highest `pool.confidence`.
//! 3. Post-norm layers l = 0..L on the queries (the kernels below, in tiles of [`MFA_TILE`]
//!    queries stored feature-major so every linear layer is `kernels::linear::linear_cols`):
//!    - `qp = x + pos`, `pos = col_embed[j] ‖ row_embed[i]` (E/2 each) for query cell (i, j);
//!    - `offsets = Linear(qp)` (order (head, modality, point, xy)), `logits = Linear(qp)`
//!      (order (head, modality, point)); per head, softmax over its M·K logits (max-subtract,
//!      libm `expf`, sum in increasing index, one division each);
//!    - reference point `ref = (f32(j + 0.5) / X, f32(i + 0.5) / Y)` (one f32 division each,
//!      the correctly rounded `(j + 0.5)/X` of CRN-SPEC §13); location
//!      `loc_x = ref_x + off_x / X`, `loc_y = ref_y + off_y / Y` (divide, then add);
//!      `kernels::bilinear` turns it into in-range corners with the strict rule of §5;
//!    - aggregation per head h, accumulator from +0.0, terms in the order modality (img, rad),
//!      then point k:
//!      - dense (the reference): `out[h][c] += a·(Σ_corners w·V_m[cell][h·hd + c])` with the
//!        value maps `V_m = value_proj_m(Z_m)` of this layer, cell-major (`mfa.value_img`,
//!        `mfa.value_rad`, built by [`values`] at [`Step::MfaValue`](crate::plan::Step::MfaValue));
//!      - sparse, the exact sample-then-project rewrite: per (h, m)
//!        `S[c] += a·(Σ_corners w·Z_m[cell][c])` (C channels), `β += a·mass`
//!        (mass = Σ in-range corner weights, kernels::bilinear), then
//!        `out[h][o] = Σ_m (b_m[h·hd + o]·β_m + Σ_c W_m[h·hd + o][c]·S_m[c])`
//!        (per m: the bias term first, then increasing c; m in order img, rad), so the cost
//!        depends on N_k only, not on X·Y;
//!    - no output projection; `x = LN1(x + out)`; `x = LN2(x + W2·ReLU(W1·x + b1) + b2)`.
//!
//! Dense runs layer-major (values of layer l for every cell, then layer l for every query);
//! sparse runs query-major (each tile of selected queries through every layer; no value maps).
//! Sparse output: zero everywhere except the selected cells, which match dense to f32
//! rounding (tested).
//!
//! In an int8 blob the stage runs integer-only: dense in [`crate::stages::mfa_i8`]
//! (`docs/int8-contract.md` §18), sparse in [`crate::stages::mfa_sparse_i8`] (§18.1). For
//! int8 calibration the f32 path hands its inner tensors to [`Observer::layer_output`] (keys:
//! the producing layer's name, [`input_name`] for a LayerNorm input).

use crate::arena::{cast_mut, Arena};
use crate::config::{ModelConfig, MFA_MODALITIES};
use crate::error::{Error, Result};
use crate::kernels::activation::softmax_inplace;
use crate::kernels::bilinear::{accumulate, corners, Corners};
use crate::kernels::{check_len, Activation};
use crate::pipeline::{NoObserver, Observer};
use crate::plan::{mfa_z_blocks, mfa_z_slots, BufferId, MFA_TILE, MFA_Z_BLOCK};
use crate::weights::manifest::{layer_spec, LayerId, Name, MFA_LN_EPS};
use crate::weights::model::{LayerW, Wt};
use crate::weights::ModelWeights;

/// Largest M·K (logits per head) the stage handles (K ≤ 16).
pub const MAX_HEAD_LOGITS: usize = 32;

/// The calibration key of a LayerNorm's input, `<layer name>.in`: the two halves of `pool.bev`
/// (`norm_img`, `norm_pts`) and the residual sums before `norm_layers1` / `norm_layers2`.
/// Every other inner MFA tensor is keyed by the name of the layer that produces it.
pub fn input_name(cfg: &ModelConfig, id: LayerId) -> Name {
    let mut n = layer_spec(cfg, id).name;
    // A manifest name is far shorter than the name buffer; a failed push only shortens the key.
    let _ = n.push_str(".in");
    n
}

/// Hands an f32 layer output to the observer when it asks for layer outputs.
fn observe(cfg: &ModelConfig, obs: &mut dyn Observer, id: LayerId, data: &[f32]) {
    if obs.wants_layers() {
        obs.layer_output(&layer_spec(cfg, id).name, data);
    }
}

/// Hands the input of LayerNorm `id` to the observer ([`input_name`]).
fn observe_input(cfg: &ModelConfig, obs: &mut dyn Observer, id: LayerId, data: &[f32]) {
    if obs.wants_layers() {
        obs.layer_output(&input_name(cfg, id), data);
    }
}

/// What MFA did in one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MfaDiag {
    /// Queries run (cells for dense, min(N_k, cells) for sparse).
    pub queries: u32,
    /// Sampling points evaluated (queries · layers · heads · M · K).
    pub samples: u64,
    /// Samples that failed the in-bounds rule and contributed nothing.
    pub off_map: u64,
    /// Cells whose input LayerNorm was evaluated (dense: every cell; sparse: the cells of the
    /// blocks touched, counted again when a block is re-evaluated after a cache flush).
    pub ln_cells: u64,
    /// Sparse: times the `mfa.z` block cache was full and was emptied.
    pub z_flushes: u32,
}

/// Runs MFA for the frame: [`select`] (sparse), [`normalize`], then the layers. Reads `Bev`
/// (and `PoolConfidence` when sparse); writes `MfaOut`.
pub fn run(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena, diag: &mut MfaDiag) -> Result<()> {
    run_with_bev(cfg, w, arena, None, diag, &mut NoObserver)
}

/// [`run`], with sparse MFA reading `pool.bev` from `bev` (2C × Y × X, the caller's tensor) in
/// place instead of from the arena's `Bev` buffer, so a frame started from a supplied `pool.bev`
/// needs no copy of the map. Dense MFA (and `bev = None`) reads the arena buffer. An int8 MFA
/// runs [`crate::stages::mfa_i8::run`] (dense) or [`crate::stages::mfa_sparse_i8::run`]. The f32 path
/// hands its inner tensors to [`Observer::layer_output`] when the observer asks
/// (named by the producing layer, or [`input_name`] for a LayerNorm input).
pub fn run_with_bev(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    bev: Option<&[f32]>,
    diag: &mut MfaDiag,
    obs: &mut dyn Observer,
) -> Result<()> {
    check_config(cfg)?;
    *diag = MfaDiag::default();
    if crate::stages::mfa_i8::is_int8(w) {
        if let Some(b) = bev {
            check_len(cfg.bev_channels() * cfg.bev_cells(), b.len())?;
        }
        // Dense §18 or, for a sparse configuration, §18.1 (`stages::mfa_sparse_i8`).
        return crate::stages::mfa_i8::run(cfg, w, arena, bev, diag);
    }
    if cfg.mfa_sparse() {
        if let Some(b) = bev {
            check_len(cfg.bev_channels() * cfg.bev_cells(), b.len())?;
        }
        return run_sparse(cfg, w, arena, diag, mfa_z_slots(cfg), false, bev, obs);
    }
    normalize_observed(cfg, w, arena, obs)?;
    diag.queries = cfg.bev_cells() as u32;
    diag.ln_cells = cfg.bev_cells() as u64;
    for l in 0..cfg.mfa_layers {
        values_observed(cfg, w, l, arena, obs)?;
        let cells = cfg.bev_cells();
        let mut start = 0;
        while start < cells {
            let len = (cells - start).min(MFA_TILE);
            dense_tile(cfg, w, l, arena, start, len, diag, obs)?;
            start += len;
        }
    }
    Ok(())
}

/// Sparse MFA with a `mfa.z` cache of `cap` blocks (≤ the plan's); `eager` normalises every
/// block up front in index order (the eager evaluation, for tests) instead of on first touch.
#[allow(clippy::too_many_arguments)] // cache size and mode for tests, the optional map, the observer
fn run_sparse(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    diag: &mut MfaDiag,
    cap: usize,
    eager: bool,
    ext: Option<&[f32]>,
    obs: &mut dyn Observer,
) -> Result<()> {
    select(cfg, arena)?;
    normalize(cfg, w, arena)?;
    if obs.wants_layers() {
        // The same calibration keys as dense: both halves of the whole `pool.bev`.
        let [bev_b] = arena.views([BufferId::Bev])?;
        let own: &[f32] = cast_mut(bev_b)?;
        let bev = ext.unwrap_or(own);
        let half = cfg.context_channels * cfg.bev_cells();
        check_len(2 * half, bev.len())?;
        let (img, rad) = bev.split_at(half);
        obs.layer_output(&input_name(cfg, LayerId::MfaNormImg), img);
        obs.layer_output(&input_name(cfg, LayerId::MfaNormPts), rad);
        observe_z(cfg, w, arena, ext, obs)?;
    }
    let mut zs = ZState { used: 0, cap: cap.min(mfa_z_slots(cfg)), flushes: 0, ln_cells: 0 };
    if eager {
        let mut lz = LazyZ::new(cfg, w, arena, &mut zs, ext)?;
        for cell in (0..cfg.bev_cells()).step_by(MFA_Z_BLOCK) {
            lz.row(cell)?;
        }
    }
    let n = cfg.mfa_queries();
    diag.queries = n as u32;
    arena.f32(BufferId::MfaOut)?.fill(0.0);
    let mut start = 0;
    while start < n {
        let len = (n - start).min(MFA_TILE);
        sparse_tile(cfg, w, arena, start, len, &mut zs, ext, diag, obs)?;
        start += len;
    }
    diag.ln_cells = zs.ln_cells;
    diag.z_flushes = zs.flushes;
    Ok(())
}

/// Sparse calibration: Z of every cell (any cell may be sampled), block by block in
/// `MfaZBlock`, handed to the observer under the dense keys (the input LayerNorms' names).
fn observe_z(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    ext: Option<&[f32]>,
    obs: &mut dyn Observer,
) -> Result<()> {
    let (c, cells) = (cfg.context_channels, cfg.bev_cells());
    let c2 = 2 * c;
    let ln_img = w.layer(LayerId::MfaNormImg)?;
    let ln_rad = w.layer(LayerId::MfaNormPts)?;
    let [bev_b, block_b] = arena.views([BufferId::Bev, BufferId::MfaZBlock])?;
    let own: &[f32] = cast_mut(bev_b)?;
    let bev = ext.unwrap_or(own);
    let block: &mut [f32] = cast_mut(block_b)?;
    check_len((c2 + 2) * MFA_Z_BLOCK, block.len())?;
    let (tin, stats) = block.split_at_mut(c2 * MFA_Z_BLOCK);
    let mut start = 0;
    while start < cells {
        let n = (cells - start).min(MFA_Z_BLOCK);
        let t = tin.get_mut(..c2 * n).ok_or(Error::ShapeMismatch { expected: c2 * n, got: 0 })?;
        gather_columns(bev, cells, c2, n, |k| start + k, t)?;
        let (img, rad) = t.split_at_mut(c * n);
        ln_img.layer_norm_cols(img, n, MFA_LN_EPS, stats)?;
        ln_rad.layer_norm_cols(rad, n, MFA_LN_EPS, stats)?;
        observe(cfg, obs, LayerId::MfaNormImg, img);
        observe(cfg, obs, LayerId::MfaNormPts, rad);
        start += n;
    }
    Ok(())
}

/// Marks a block of `MfaZSlot` as not normalised this frame.
const NO_SLOT: u32 = u32::MAX;

/// Sparse: the fill state of the `mfa.z` block cache during one frame.
struct ZState {
    /// Slots in use (slots `0..used` hold blocks).
    used: usize,
    /// Slots available.
    cap: usize,
    /// Times the cache was emptied.
    flushes: u32,
    /// Cells normalised.
    ln_cells: u64,
}

/// Sparse: the lazily normalised `MfaZ`, a cache of blocks of [`MFA_Z_BLOCK`] consecutive
/// cells. A block is normalised on its first touch in the frame (`MfaZSlot` maps it to its
/// slot): its 2C × n columns of `Bev` are gathered feature-major into `MfaZBlock`, the two
/// LayerNorms run with `layer_norm_cols` (each column on its own, so the bits are those of
/// the eager evaluation of [`normalize`]) and the block is stored cell-major in its slot.
/// When every slot is taken the cache is emptied and filling starts over: Z is a pure
/// function of the cell, so a re-evaluated block has the same bits.
struct LazyZ<'b> {
    bev: &'b [f32],
    z: &'b mut [f32],
    slot: &'b mut [u32],
    block: &'b mut [f32],
    ln: [LayerW<'b>; 2],
    cells: usize,
    c: usize,
    st: &'b mut ZState,
}

impl<'b> LazyZ<'b> {
    fn new(
        cfg: &ModelConfig,
        w: &ModelWeights<'b>,
        arena: &'b mut Arena,
        st: &'b mut ZState,
        ext: Option<&'b [f32]>,
    ) -> Result<Self> {
        let [bev, z, slot, block] =
            arena.views([BufferId::Bev, BufferId::MfaZ, BufferId::MfaZSlot, BufferId::MfaZBlock])?;
        Self::from_views(cfg, w, [bev, z, slot, block], st, ext)
    }

    fn from_views(
        cfg: &ModelConfig,
        w: &ModelWeights<'b>,
        [bev, z, slot, block]: [&'b mut [u8]; 4],
        st: &'b mut ZState,
        ext: Option<&'b [f32]>,
    ) -> Result<Self> {
        let (c, cells) = (cfg.context_channels, cfg.bev_cells());
        let own: &[f32] = cast_mut(bev)?;
        let bev = ext.unwrap_or(own);
        let z: &mut [f32] = cast_mut(z)?;
        let slot: &mut [u32] = cast_mut(slot)?;
        let block: &mut [f32] = cast_mut(block)?;
        check_len(2 * c * cells, bev.len())?;
        check_len(mfa_z_blocks(cfg), slot.len())?;
        check_len((2 * c + 2) * MFA_Z_BLOCK, block.len())?;
        if st.cap < 1 || st.cap * MFA_Z_BLOCK * 2 * c > z.len() {
            return Err(Error::ShapeMismatch { expected: st.cap * MFA_Z_BLOCK * 2 * c, got: z.len() });
        }
        let img = w.layer(LayerId::MfaNormImg)?;
        let rad = w.layer(LayerId::MfaNormPts)?;
        Ok(LazyZ { bev, z, slot, block, ln: [*img, *rad], cells, c, st })
    }

    /// The row of `cell` in `z`, normalising its block first if needed.
    fn row(&mut self, cell: usize) -> Result<usize> {
        let b = cell / MFA_Z_BLOCK;
        let s = *self.slot.get(b).ok_or(Error::ShapeMismatch { expected: self.cells, got: cell })?;
        let s = if s == NO_SLOT {
            if self.st.used >= self.st.cap {
                self.slot.fill(NO_SLOT);
                self.st.used = 0;
                self.st.flushes += 1;
            }
            let s = self.st.used;
            self.fill(b, s)?;
            self.st.used += 1;
            if let Some(m) = self.slot.get_mut(b) {
                *m = s as u32;
            }
            s
        } else {
            s as usize
        };
        Ok(s * MFA_Z_BLOCK + cell % MFA_Z_BLOCK)
    }

    /// Normalises block `b` into slot `s`.
    fn fill(&mut self, b: usize, s: usize) -> Result<()> {
        let (c, c2) = (self.c, 2 * self.c);
        let start = b * MFA_Z_BLOCK;
        let n = self.cells.saturating_sub(start).min(MFA_Z_BLOCK);
        let short = Error::ShapeMismatch { expected: self.cells, got: start };
        let (tin, stats) = self.block.split_at_mut(c2 * MFA_Z_BLOCK);
        let tin = tin.get_mut(..c2 * n).ok_or(short)?;
        gather_columns(self.bev, self.cells, c2, n, |t| start + t, tin)?;
        let (img, rad) = tin.split_at_mut(c * n);
        let [ln_img, ln_rad] = self.ln;
        ln_img.layer_norm_cols(img, n, MFA_LN_EPS, stats)?;
        ln_rad.layer_norm_cols(rad, n, MFA_LN_EPS, stats)?;
        let first = s * MFA_Z_BLOCK * c2;
        let dst = self.z.get_mut(first..first + n * c2).ok_or(short)?;
        for (t, row) in dst.chunks_exact_mut(c2).enumerate() {
            for (ch, v) in row.iter_mut().enumerate() {
                *v = tin[ch * n + t];
            }
        }
        self.st.ln_cells += n as u64;
        Ok(())
    }

    /// `k` with every corner's cell replaced by its row in `z` (all four resident at once).
    fn taps(&mut self, k: &Corners) -> Result<Corners> {
        // A flush while resolving may evict an earlier corner; the second pass starts from an
        // emptied cache with room for ≥ 4 blocks unless the cache holds fewer than 4.
        for _ in 0..2 {
            let flushes = self.st.flushes;
            let mut out = *k;
            for tap in out.taps.iter_mut().take(k.count) {
                tap.0 = self.row(tap.0)?;
            }
            if self.st.flushes == flushes {
                return Ok(out);
            }
        }
        Err(Error::ShapeMismatch { expected: 4, got: self.st.cap })
    }
}

fn check_config(cfg: &ModelConfig) -> Result<()> {
    cfg.check()?;
    if cfg.mfa_logits() / cfg.mfa_heads > MAX_HEAD_LOGITS {
        return Err(Error::ShapeMismatch {
            expected: MAX_HEAD_LOGITS,
            got: cfg.mfa_logits() / cfg.mfa_heads,
        });
    }
    Ok(())
}

/// `true` when cell `a` (confidence `ca`) ranks before cell `b` (`cb`): higher confidence
/// first, ties to the lower index. NaN ranks as −∞.
fn ranks_before(ca: f32, a: u32, cb: f32, b: u32) -> bool {
    let key = |c: f32| if c.is_nan() { f32::NEG_INFINITY } else { c };
    let (ka, kb) = (key(ca), key(cb));
    ka > kb || (ka == kb && a < b)
}

/// [`Step::MfaSelect`](crate::plan::Step::MfaSelect)(crate::plan::Step::MfaSelect): the min(N_k, cells) cells of highest
/// `PoolConfidence` into `MfaTopK`, in ascending cell index. Returns the count.
///
/// Algorithm (no sort of all cells): a binary heap of capacity N_k held in `MfaTopK`, whose
/// root is the worst selected cell (lowest confidence, highest index among equals). Cells are
/// visited in increasing index; a cell replaces the root only if it ranks strictly before it,
/// so among equal confidences the lower index stays (ties → lower index first). O(cells ·
/// log N_k); the N_k survivors are then sorted by index (O(N_k log N_k)). Empty cells have
/// c = 0, so when N_k exceeds the non-empty cells the remaining places go to empty cells in
/// index order; N_k ≥ cells selects every cell.
pub fn select(cfg: &ModelConfig, arena: &mut Arena) -> Result<usize> {
    let cells = cfg.bev_cells();
    let k = cfg.mfa_queries();
    let [conf_b, top_b] = arena.views([BufferId::PoolConfidence, BufferId::MfaTopK])?;
    let conf: &[f32] = cast_mut(conf_b)?;
    let top: &mut [u32] = cast_mut(top_b)?;
    check_len(cells, conf.len())?;
    check_len(k, top.len())?;
    select_top_k(conf, top)?;
    Ok(k)
}

/// The selection of [`select`] on plain slices: `top.len()` cells of `conf` (≤ `conf.len()`).
pub fn select_top_k(conf: &[f32], top: &mut [u32]) -> Result<()> {
    let k = top.len();
    if k > conf.len() || conf.len() > u32::MAX as usize {
        return Err(Error::ShapeMismatch { expected: conf.len(), got: k });
    }
    if k == conf.len() {
        for (i, t) in top.iter_mut().enumerate() {
            *t = i as u32;
        }
        return Ok(());
    }
    if k == 0 {
        return Ok(());
    }
    let c = |i: u32| conf.get(i as usize).copied().unwrap_or(f32::NEG_INFINITY);
    crate::kernels::topk::select_into(0..conf.len() as u32, top, |a, b| ranks_before(c(a), a, c(b), b));
    top.sort_unstable();
    Ok(())
}

/// Copies columns `cells(t)` (t < n) of the channel-major `src` (`ch` planes of `plane`
/// values) into the feature-major tile `dst` (`ch × n`).
fn gather_columns(
    src: &[f32],
    plane: usize,
    ch: usize,
    n: usize,
    cell: impl Fn(usize) -> usize,
    dst: &mut [f32],
) -> Result<()> {
    check_len(ch * n, dst.len())?;
    for (c, row) in dst.chunks_exact_mut(n).enumerate() {
        let p = src
            .get(c * plane..(c + 1) * plane)
            .ok_or(Error::ShapeMismatch { expected: ch * plane, got: src.len() })?;
        for (t, v) in row.iter_mut().enumerate() {
            *v = *p.get(cell(t)).ok_or(Error::ShapeMismatch { expected: plane, got: cell(t) })?;
        }
    }
    Ok(())
}

/// Copies `width` channels from `offset` of cell-major rows `cells(t)` of `src` (`stride`
/// values per cell) into the feature-major tile `dst` (`width × n`).
fn gather_rows(
    src: &[f32],
    stride: usize,
    offset: usize,
    width: usize,
    n: usize,
    cell: impl Fn(usize) -> usize,
    dst: &mut [f32],
) -> Result<()> {
    check_len(width * n, dst.len())?;
    for t in 0..n {
        let start = cell(t) * stride + offset;
        let row = src
            .get(start..start + width)
            .ok_or(Error::ShapeMismatch { expected: start + width, got: src.len() })?;
        for (c, &v) in row.iter().enumerate() {
            dst[c * n + t] = v;
        }
    }
    Ok(())
}

/// [`Step::MfaNorm`](crate::plan::Step::MfaNorm). Dense: `MfaZ` = per-cell LayerNorms of
/// `Bev` (cell-major) and `q0 = input_proj(Z)` of every cell into `MfaOut`. Sparse: marks
/// every block of `MfaZSlot` as not normalised (the LayerNorm runs lazily, module docs).
pub fn normalize(cfg: &ModelConfig, w: &ModelWeights, arena: &mut Arena) -> Result<()> {
    normalize_observed(cfg, w, arena, &mut NoObserver)
}

/// [`normalize`], handing the two halves of `pool.bev`, Z and q0 to the observer.
fn normalize_observed(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    if cfg.mfa_sparse() {
        let [slot] = arena.views([BufferId::MfaZSlot])?;
        let slot: &mut [u32] = cast_mut(slot)?;
        check_len(mfa_z_blocks(cfg), slot.len())?;
        slot.fill(NO_SLOT);
        return Ok(());
    }
    let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
    let c2 = 2 * c;
    let ln_img = w.layer(LayerId::MfaNormImg)?;
    let ln_rad = w.layer(LayerId::MfaNormPts)?;
    let proj = w.layer(LayerId::MfaInputProj)?;
    let [bev, z, out, tile_in, tile_x, stats] = arena.f32s([
        BufferId::Bev,
        BufferId::MfaZ,
        BufferId::MfaOut,
        BufferId::MfaTileIn,
        BufferId::MfaTileX,
        BufferId::MfaTileStats,
    ])?;
    check_len(c2 * cells, bev.len())?;
    check_len(c2 * cells, z.len())?;
    check_len(e * cells, out.len())?;
    if obs.wants_layers() {
        let (img, rad) = bev.split_at(c * cells);
        obs.layer_output(&input_name(cfg, LayerId::MfaNormImg), img);
        obs.layer_output(&input_name(cfg, LayerId::MfaNormPts), rad);
    }
    let mut start = 0;
    while start < cells {
        let n = (cells - start).min(MFA_TILE);
        let tin = tile_in.get_mut(..c2 * n).ok_or(Error::ShapeMismatch { expected: c2 * n, got: 0 })?;
        gather_columns(bev, cells, c2, n, |t| start + t, tin)?;
        let (img, rad) = tin.split_at_mut(c * n);
        ln_img.layer_norm_cols(img, n, MFA_LN_EPS, stats)?;
        ln_rad.layer_norm_cols(rad, n, MFA_LN_EPS, stats)?;
        observe(cfg, obs, LayerId::MfaNormImg, img);
        observe(cfg, obs, LayerId::MfaNormPts, rad);
        for t in 0..n {
            let row = &mut z[(start + t) * c2..(start + t + 1) * c2];
            for (ch, v) in row.iter_mut().enumerate() {
                *v = tin[ch * n + t];
            }
        }
        let tx = tile_x.get_mut(..e * n).ok_or(Error::ShapeMismatch { expected: e * n, got: 0 })?;
        proj.linear_cols(tin, n, Activation::None, tx)?;
        observe(cfg, obs, LayerId::MfaInputProj, tx);
        for (row, o) in tx.chunks_exact(n).zip(out.chunks_exact_mut(cells)) {
            o[start..start + n].copy_from_slice(row);
        }
        start += n;
    }
    Ok(())
}

/// [`Step::MfaValue`](crate::plan::Step::MfaValue)(crate::plan::Step::MfaValue), dense: `MfaValueImg`, `MfaValueRad` =
/// `value_proj_{img,pts}` of layer `l` applied to every cell's Z, stored cell-major (cells × E).
pub fn values(cfg: &ModelConfig, w: &ModelWeights, l: usize, arena: &mut Arena) -> Result<()> {
    values_observed(cfg, w, l, arena, &mut NoObserver)
}

/// [`values`], handing the value maps to the observer.
fn values_observed(
    cfg: &ModelConfig,
    w: &ModelWeights,
    l: usize,
    arena: &mut Arena,
    obs: &mut dyn Observer,
) -> Result<()> {
    let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
    let l8 = l as u8;
    let layers = [w.layer(LayerId::MfaValueImg { l: l8 })?, w.layer(LayerId::MfaValuePts { l: l8 })?];
    let [z, v_img, v_rad, tile_in, tile_attn] = arena.f32s([
        BufferId::MfaZ,
        BufferId::MfaValueImg,
        BufferId::MfaValueRad,
        BufferId::MfaTileIn,
        BufferId::MfaTileAttn,
    ])?;
    check_len(cells * e, v_img.len())?;
    check_len(cells * e, v_rad.len())?;
    for (m, (layer, v)) in layers.iter().zip([v_img, v_rad]).enumerate() {
        let mut start = 0;
        while start < cells {
            let n = (cells - start).min(MFA_TILE);
            let tin = tile_in.get_mut(..c * n).ok_or(Error::ShapeMismatch { expected: c * n, got: 0 })?;
            gather_rows(z, 2 * c, m * c, c, n, |t| start + t, tin)?;
            let ta = tile_attn.get_mut(..e * n).ok_or(Error::ShapeMismatch { expected: e * n, got: 0 })?;
            layer.linear_cols(tin, n, Activation::None, ta)?;
            observe(cfg, obs, layer.id, ta);
            for t in 0..n {
                let row = &mut v[(start + t) * e..(start + t + 1) * e];
                for (o, r) in row.iter_mut().enumerate() {
                    *r = ta[o * n + t];
                }
            }
            start += n;
        }
    }
    Ok(())
}

/// Dense layer `l` for the queries of cells `start..start + n`: loads their state from
/// `MfaOut`, runs [`layer_tile`], stores it back.
#[allow(clippy::too_many_arguments)] // one tile of one layer, its diagnostics and the observer
fn dense_tile(
    cfg: &ModelConfig,
    w: &ModelWeights,
    l: usize,
    arena: &mut Arena,
    start: usize,
    n: usize,
    diag: &mut MfaDiag,
    obs: &mut dyn Observer,
) -> Result<()> {
    let (cells, e) = (cfg.bev_cells(), cfg.mfa_embed);
    {
        let [out, tile_x] = arena.f32s([BufferId::MfaOut, BufferId::MfaTileX])?;
        let tx = tile_x.get_mut(..e * n).ok_or(Error::ShapeMismatch { expected: e * n, got: 0 })?;
        gather_columns(out, cells, e, n, |t| start + t, tx)?;
    }
    let cell_of = |t: usize| start + t;
    let mut cell_list = [0u32; MFA_TILE];
    for (t, c) in cell_list.iter_mut().enumerate().take(n) {
        *c = cell_of(t) as u32;
    }
    layer_tile(cfg, w, l, arena, &cell_list[..n], None, None, diag, obs)?;
    let [out, tile_x] = arena.f32s([BufferId::MfaOut, BufferId::MfaTileX])?;
    for (row, o) in tile_x.chunks_exact(n).take(e).zip(out.chunks_exact_mut(cells)) {
        o[start..start + n].copy_from_slice(row);
    }
    Ok(())
}

/// Sparse: the selected queries `MfaTopK[start..start + n]` through input projection and every
/// layer, then scattered into `MfaOut`.
#[allow(clippy::too_many_arguments)] // the tile, its cache state and the optional external map
fn sparse_tile(
    cfg: &ModelConfig,
    w: &ModelWeights,
    arena: &mut Arena,
    start: usize,
    n: usize,
    zs: &mut ZState,
    ext: Option<&[f32]>,
    diag: &mut MfaDiag,
    obs: &mut dyn Observer,
) -> Result<()> {
    let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
    let c2 = 2 * c;
    let mut cell_list = [0u32; MFA_TILE];
    {
        let [top_b] = arena.views([BufferId::MfaTopK])?;
        let top: &[u32] = cast_mut(top_b)?;
        let sel =
            top.get(start..start + n).ok_or(Error::ShapeMismatch { expected: start + n, got: top.len() })?;
        for (d, &s) in cell_list.iter_mut().zip(sel) {
            if s as usize >= cells {
                return Err(Error::ShapeMismatch { expected: cells, got: s as usize });
            }
            *d = s;
        }
    }
    let list = &cell_list[..n];
    {
        let proj = w.layer(LayerId::MfaInputProj)?;
        let [bev, z, slot, block, tile_in, tile_x] = arena.views([
            BufferId::Bev,
            BufferId::MfaZ,
            BufferId::MfaZSlot,
            BufferId::MfaZBlock,
            BufferId::MfaTileIn,
            BufferId::MfaTileX,
        ])?;
        let mut lz = LazyZ::from_views(cfg, w, [bev, z, slot, block], zs, ext)?;
        let short = Error::ShapeMismatch { expected: c2 * n, got: 0 };
        let tin = cast_mut::<f32>(tile_in)?.get_mut(..c2 * n).ok_or(short)?;
        for (t, &cell) in list.iter().enumerate() {
            let r = lz.row(cell as usize)?;
            let row = lz.z.get(r * c2..(r + 1) * c2).ok_or(short)?;
            for (ch, &v) in row.iter().enumerate() {
                tin[ch * n + t] = v;
            }
        }
        let tx = cast_mut::<f32>(tile_x)?.get_mut(..e * n).ok_or(short)?;
        proj.linear_cols(tin, n, Activation::None, tx)?;
        // q0 at the selected cells (dense: at every cell).
        observe(cfg, obs, LayerId::MfaInputProj, tx);
    }
    for l in 0..cfg.mfa_layers {
        layer_tile(cfg, w, l, arena, list, Some(&mut *zs), ext, diag, &mut *obs)?;
    }
    let [out, tile_x] = arena.f32s([BufferId::MfaOut, BufferId::MfaTileX])?;
    for (row, o) in tile_x.chunks_exact(n).take(e).zip(out.chunks_exact_mut(cells)) {
        for (&v, &cell) in row.iter().zip(list) {
            o[cell as usize] = v;
        }
    }
    Ok(())
}

/// One post-norm layer `l` on the tile state `MfaTileX` (E × n) of the queries at `cells`
/// (module docs give every step and its order). Dense (`zs` = `None`) reads the value maps,
/// sparse the lazily normalised `MfaZ`.
/// The sparse rewrite's projection of one head and modality:
/// `acc[o] += b[o]·β + Σ_c W[h·hd + o][c]·S[c]` for `o < hd`, from the transposed weights
/// `wt[c][o']` (`c < s.len()`, `o' < e`, head rows at `o' = h0 + o`). Each output's sum starts
/// from `b[o]·β` and adds the terms in increasing `c` — the order of a row-by-row dot product —
/// but reads each `c`'s `hd` weights contiguously, so the outputs are computed side by side.
/// `t` (≥ hd) holds the partial sums.
#[allow(clippy::too_many_arguments)]
fn project_head(
    wt: &[f32],
    e: usize,
    h0: usize,
    b: &Wt,
    s: &[f32],
    beta: f32,
    t: &mut [f32],
    acc: &mut [f32],
) {
    let hd = acc.len().min(b.len().saturating_sub(h0)).min(t.len());
    let t = &mut t[..hd];
    for (i, tv) in t.iter_mut().enumerate() {
        *tv = b.get(h0 + i).unwrap_or(0.0) * beta;
    }
    for (ci, &sv) in s.iter().enumerate() {
        let Some(row) = wt.get(ci * e + h0..ci * e + h0 + hd) else { return };
        for (tv, &wv) in t.iter_mut().zip(row) {
            *tv += wv * sv;
        }
    }
    for (a, &tv) in acc.iter_mut().zip(t.iter()) {
        *a += tv;
    }
}

/// `wt[m][c][o] = W_m[o][c]` for the value projections `W_m` (E × C each) of one layer.
fn transpose_values(vproj: &[Wt; MFA_MODALITIES], e: usize, c: usize, wt: &mut [f32]) -> Result<()> {
    for (m, w) in vproj.iter().enumerate() {
        check_len(e * c, w.len())?;
        for o in 0..e {
            for ci in 0..c {
                if let (Some(d), Some(v)) = (wt.get_mut((m * c + ci) * e + o), w.get(o * c + ci)) {
                    *d = v;
                }
            }
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)] // one layer over one tile: sparse state and external map are optional
fn layer_tile(
    cfg: &ModelConfig,
    w: &ModelWeights,
    l: usize,
    arena: &mut Arena,
    cells: &[u32],
    zs: Option<&mut ZState>,
    ext: Option<&[f32]>,
    diag: &mut MfaDiag,
    obs: &mut dyn Observer,
) -> Result<()> {
    let n = cells.len();
    let (c, e, heads) = (cfg.context_channels, cfg.mfa_embed, cfg.mfa_heads);
    let (bx, by) = (cfg.bev_x, cfg.bev_y);
    let (k_pts, hd, half) = (cfg.mfa_points, cfg.mfa_head_dim(), e / 2);
    let mk = MFA_MODALITIES * k_pts;
    let sparse = cfg.mfa_sparse();
    let l8 = l as u8;
    let row_embed = w.layer(LayerId::MfaRowEmbed)?.weight;
    let col_embed = w.layer(LayerId::MfaColEmbed)?.weight;
    let off_l = w.layer(LayerId::MfaOffsets { l: l8 })?;
    let att_l = w.layer(LayerId::MfaAttnWeights { l: l8 })?;
    let vproj = [w.layer(LayerId::MfaValueImg { l: l8 })?, w.layer(LayerId::MfaValuePts { l: l8 })?];
    let ffn1 = w.layer(LayerId::MfaFfn1 { l: l8 })?;
    let ffn2 = w.layer(LayerId::MfaFfn2 { l: l8 })?;
    let ln1 = w.layer(LayerId::MfaNorm1 { l: l8 })?;
    let ln2 = w.layer(LayerId::MfaNorm2 { l: l8 })?;
    check_len(bx * half, col_embed.len())?;
    check_len(by * half, row_embed.len())?;
    // Mode maps first (sparse: the lazy Z; dense: the value maps), then the tile buffers.
    // Only buffers of non-zero size in this mode are requested.
    let maps = if sparse {
        [BufferId::Bev, BufferId::MfaZ, BufferId::MfaZSlot, BufferId::MfaZBlock]
    } else {
        [BufferId::MfaValueImg, BufferId::MfaValueRad, BufferId::MfaZ, BufferId::MfaTileIn]
    };
    let [m0, m1, m2, m3, tx_b, qp_b, off_b, lg_b, at_b, hid_b, st_b, scratch, pt_b] = arena.views([
        maps[0],
        maps[1],
        maps[2],
        maps[3],
        BufferId::MfaTileX,
        BufferId::MfaTileQp,
        BufferId::MfaTileOffsets,
        BufferId::MfaTileLogits,
        BufferId::MfaTileAttn,
        BufferId::MfaTileHidden,
        BufferId::MfaTileStats,
        BufferId::MfaQueryScratch,
        BufferId::MfaProjT,
    ])?;
    let proj_t: &mut [f32] = cast_mut(pt_b)?;
    let [tx_b, qp_b, off_b, lg_b, at_b, hid_b, st_b, scratch] =
        [tx_b, qp_b, off_b, lg_b, at_b, hid_b, st_b, scratch].map(cast_mut::<f32>);
    let (tx_b, qp_b, off_b, lg_b, at_b, hid_b, st_b, scratch) =
        (tx_b?, qp_b?, off_b?, lg_b?, at_b?, hid_b?, st_b?, scratch?);
    let (mut lazy, v_img, v_rad): (Option<LazyZ>, &[f32], &[f32]) = match zs {
        Some(zs) if sparse => (Some(LazyZ::from_views(cfg, w, [m0, m1, m2, m3], zs, ext)?), &[], &[]),
        _ => (None, cast_mut::<f32>(m0)?, cast_mut::<f32>(m1)?),
    };
    let short = Error::ShapeMismatch { expected: n, got: 0 };
    let x = tx_b.get_mut(..e * n).ok_or(short)?;
    let qp = qp_b.get_mut(..e * n).ok_or(short)?;
    let offsets = off_b.get_mut(..cfg.mfa_offsets() * n).ok_or(short)?;
    let logits = lg_b.get_mut(..cfg.mfa_logits() * n).ok_or(short)?;
    let attn = at_b.get_mut(..e * n).ok_or(short)?;
    let hidden = hid_b.get_mut(..cfg.mfa_ffn * n).ok_or(short)?;
    let (q_acc, sums) = scratch.split_at_mut(e.min(scratch.len()));
    check_len(e, q_acc.len())?;
    let (wt, head_t) = proj_t.split_at_mut((MFA_MODALITIES * c * e).min(proj_t.len()));
    if sparse {
        check_len(MFA_MODALITIES * c * e + hd, wt.len() + head_t.len())?;
        transpose_values(&[vproj[0].weight, vproj[1].weight], e, c, wt)?;
    }

    // qp = x + pos.
    for (ch, (q_row, x_row)) in qp.chunks_exact_mut(n).zip(x.chunks_exact(n)).enumerate() {
        for ((q, &xv), &cell) in q_row.iter_mut().zip(x_row).zip(cells) {
            let (i, j) = (cell as usize / bx, cell as usize % bx);
            let p =
                if ch < half { col_embed.get(j * half + ch) } else { row_embed.get(i * half + ch - half) };
            *q = xv + p.ok_or(short)?;
        }
    }
    w.narrow(qp);
    // f16 model: sampling offsets (coordinates) and attention logits (softmax in registers)
    // stay f32.
    off_l.linear_cols_unrounded(qp, n, Activation::None, offsets)?;
    att_l.linear_cols_unrounded(qp, n, Activation::None, logits)?;
    observe(cfg, obs, att_l.id, logits);

    let (xf, yf) = (bx as f32, by as f32);
    for (t, &cell) in cells.iter().enumerate() {
        let (i, j) = (cell as usize / bx, cell as usize % bx);
        let ref_x = (j as f32 + 0.5) / xf;
        let ref_y = (i as f32 + 0.5) / yf;
        q_acc.fill(0.0);
        for h in 0..heads {
            let mut a = [0.0f32; MAX_HEAD_LOGITS];
            let a = a.get_mut(..mk).ok_or(short)?;
            for (s, v) in a.iter_mut().enumerate() {
                *v = logits[(h * mk + s) * n + t];
            }
            softmax_inplace(a);
            let head_acc = &mut q_acc[h * hd..(h + 1) * hd];
            for (m, wm) in vproj.iter().enumerate() {
                let mut beta = 0.0f32;
                if sparse {
                    sums.get_mut(..c).ok_or(short)?.fill(0.0);
                }
                for k in 0..k_pts {
                    let s = m * k_pts + k;
                    let o = (h * mk + s) * 2;
                    let off_x = offsets[o * n + t];
                    let off_y = offsets[(o + 1) * n + t];
                    let loc_x = ref_x + off_x / xf;
                    let loc_y = ref_y + off_y / yf;
                    let taps = corners(loc_x, loc_y, bx, by);
                    diag.samples += 1;
                    if taps.count == 0 {
                        diag.off_map += 1;
                        continue;
                    }
                    if let Some(lz) = lazy.as_mut() {
                        let rows = lz.taps(&taps)?;
                        let sm = sums.get_mut(..c).ok_or(short)?;
                        let mass = accumulate(&*lz.z, 2 * c, m * c, &rows, a[s], sm)?;
                        beta += a[s] * mass;
                    } else {
                        let v: &[f32] = if m == 0 { v_img } else { v_rad };
                        accumulate(v, e, h * hd, &taps, a[s], head_acc)?;
                    }
                }
                if sparse {
                    let sm = sums.get(..c).ok_or(short)?;
                    let wt_m = wt.get(m * c * e..(m + 1) * c * e).ok_or(short)?;
                    if wm.bias.len() < (h + 1) * hd {
                        return Err(short);
                    }
                    project_head(wt_m, e, h * hd, &wm.bias, sm, beta, head_t, head_acc);
                }
            }
        }
        for (ch, &v) in q_acc.iter().enumerate() {
            attn[ch * n + t] = v;
        }
    }
    w.narrow(attn);
    // x = LN1(x + out).
    for (xv, &av) in x.iter_mut().zip(attn.iter()) {
        *xv += av;
    }
    w.narrow(x);
    observe_input(cfg, obs, ln1.id, x);
    ln1.layer_norm_cols(x, n, MFA_LN_EPS, st_b)?;
    observe(cfg, obs, ln1.id, x);
    // x = LN2(x + W2·ReLU(W1·x + b1) + b2).
    ffn1.linear_cols(x, n, Activation::Relu, hidden)?;
    observe(cfg, obs, ffn1.id, hidden);
    ffn2.linear_cols(hidden, n, Activation::None, attn)?;
    observe(cfg, obs, ffn2.id, attn);
    for (xv, &fv) in x.iter_mut().zip(attn.iter()) {
        *xv += fv;
    }
    w.narrow(x);
    observe_input(cfg, obs, ln2.id, x);
    ln2.layer_norm_cols(x, n, MFA_LN_EPS, st_b)?;
    observe(cfg, obs, ln2.id, x);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{with_top_k, TINY};
    use crate::geometry::test_support::{weights, AlignedBytes, Lcg};
    use crate::kernels::layernorm::layer_norm;
    use crate::kernels::linear::linear;
    use crate::weights::manifest::{layer_ids, layer_spec, LayerKind};
    use std::vec::Vec;

    #[test]
    fn transposed_projection_equals_one_row_at_a_time_bitwise() {
        let mut rng = Lcg(77);
        for (e, hd, c) in [(128usize, 32usize, 80usize), (32, 8, 16), (12, 3, 5), (6, 6, 0)] {
            let w = rng.vec(e * c, 1.5);
            let mut wt = std::vec![0.0f32; 2 * c * e];
            transpose_values(&[Wt::F32(&w), Wt::F32(&w)], e, c, &mut wt).unwrap();
            let b = rng.vec(e, 0.5);
            let sv = rng.vec(c, 3.0);
            let beta = 0.37f32;
            for h0 in (0..e).step_by(hd) {
                let start = rng.vec(hd, 1.0);
                let mut got = start.clone();
                let mut t = std::vec![0.0f32; hd];
                project_head(&wt[c * e..], e, h0, &Wt::F32(&b), &sv, beta, &mut t, &mut got);
                for o in 0..hd {
                    let r = h0 + o;
                    let mut acc = b[r] * beta;
                    for ci in 0..c {
                        acc += w[r * c + ci] * sv[ci];
                    }
                    let want = start[o] + acc;
                    assert_eq!(got[o].to_bits(), want.to_bits(), "e {e} c {c} row {r}");
                }
            }
        }
    }

    /// A small grid with X ≠ Y and other head / point counts.
    const SMALL: ModelConfig = ModelConfig {
        name: "mfa-small",
        context_channels: 6,
        bev_x: 10,
        bev_y: 7,
        mfa_embed: 16,
        mfa_heads: 2,
        mfa_points: 3,
        mfa_layers: 2,
        mfa_ffn: 24,
        ..TINY
    };

    /// Weights in `weights()` order with MFA-like scales: LayerNorm γ ≈ 1, embeddings ±1,
    /// linear ±sqrt(3/fan_in), offsets with spread ≈ 3 cells so samples leave the map.
    fn storage(cfg: &ModelConfig, seed: u64) -> Vec<f32> {
        let mut rng = Lcg(seed);
        let mut out = Vec::new();
        for id in layer_ids(cfg) {
            let s = layer_spec(cfg, id);
            let n = s.weight_len();
            let fan_in = (n / s.out_ch).max(1);
            match (s.kind, id) {
                (LayerKind::LayerNorm, _) => out.extend(rng.vec(n, 0.3).iter().map(|v| 1.0 + v)),
                (LayerKind::Embedding, _) => out.extend(rng.vec(n, 1.0)),
                (_, LayerId::MfaOffsets { .. }) => out.extend(rng.vec(n, 3.0 * (3.0 / fan_in as f32).sqrt())),
                _ => out.extend(rng.vec(n, (3.0 / fan_in as f32).sqrt())),
            }
            let bias_scale = if matches!(id, LayerId::MfaOffsets { .. }) { 2.0 } else { 0.1 };
            out.extend(rng.vec(s.out_ch, bias_scale));
        }
        out
    }

    /// Random BEV with every fifth cell empty (all channels zero).
    fn bev(cfg: &ModelConfig, seed: u64) -> Vec<f32> {
        let cells = cfg.bev_cells();
        let mut v = Lcg(seed).vec(cfg.bev_channels() * cells, 2.0);
        for (i, x) in v.iter_mut().enumerate() {
            if (i % cells) % 5 == 3 {
                *x = 0.0;
            }
        }
        v
    }

    fn run_mfa(
        cfg: &ModelConfig,
        w: &ModelWeights,
        bev_in: &[f32],
        conf: Option<&[f32]>,
    ) -> (Vec<f32>, Vec<u32>, MfaDiag) {
        run_mfa_with(cfg, w, bev_in, conf, None)
    }

    /// `run`, or with `Some((cap, eager))` sparse MFA with a `mfa.z` cache of `cap` blocks,
    /// normalised on first touch or (`eager`) all up front.
    fn run_mfa_with(
        cfg: &ModelConfig,
        w: &ModelWeights,
        bev_in: &[f32],
        conf: Option<&[f32]>,
        lazy: Option<(usize, bool)>,
    ) -> (Vec<f32>, Vec<u32>, MfaDiag) {
        let mut mem = AlignedBytes::for_config(cfg);
        let mut arena = mem.arena(cfg);
        // Stale Z (from an earlier frame) must not leak into this one. (`MfaZ` may share
        // bytes with `PoolConfidence`, so first.)
        arena.f32(BufferId::MfaZ).unwrap().fill(f32::NAN);
        arena.f32(BufferId::Bev).unwrap().copy_from_slice(bev_in);
        if let Some(c) = conf {
            arena.f32(BufferId::PoolConfidence).unwrap().copy_from_slice(c);
        }
        let mut diag = MfaDiag::default();
        match lazy {
            None => run(cfg, w, &mut arena, &mut diag).unwrap(),
            Some((cap, eager)) => {
                run_sparse(cfg, w, &mut arena, &mut diag, cap, eager, None, &mut NoObserver).unwrap()
            }
        }
        let out = arena.f32(BufferId::MfaOut).unwrap().to_vec();
        let [t] = arena.views([BufferId::MfaTopK]).unwrap();
        let top: &[u32] = cast_mut(t).unwrap();
        (out, top.to_vec(), diag)
    }

    /// Dense MFA for one query written directly from CRN-SPEC §5 with the vector kernels
    /// (`linear`, `layer_norm`, `corners`): the scalar specification of the tile code.
    fn naive_dense(cfg: &ModelConfig, w: &ModelWeights, bev_in: &[f32]) -> Vec<f32> {
        let (c, cells, e) = (cfg.context_channels, cfg.bev_cells(), cfg.mfa_embed);
        let (bx, by, heads, kp, hd) =
            (cfg.bev_x, cfg.bev_y, cfg.mfa_heads, cfg.mfa_points, cfg.mfa_head_dim());
        let lay = |id| w.layer(id).unwrap();
        let lin = |id, x: &[f32], act| {
            let l = lay(id);
            let mut y = std::vec![0.0; l.out_ch];
            linear(x, l.weight.as_f32().unwrap(), l.bias.as_f32().unwrap(), act, &mut y).unwrap();
            y
        };
        let ln = |id, x: &[f32]| {
            let l = lay(id);
            let mut y = std::vec![0.0; x.len()];
            layer_norm(x, l.weight.as_f32().unwrap(), l.bias.as_f32().unwrap(), MFA_LN_EPS, &mut y).unwrap();
            y
        };
        // Z per cell and q0.
        let z: Vec<Vec<f32>> = (0..cells)
            .map(|q| {
                let col: Vec<f32> = (0..2 * c).map(|ch| bev_in[ch * cells + q]).collect();
                let mut zz = ln(LayerId::MfaNormImg, &col[..c]);
                zz.extend(ln(LayerId::MfaNormPts, &col[c..]));
                zz
            })
            .collect();
        let mut x: Vec<Vec<f32>> =
            z.iter().map(|zz| lin(LayerId::MfaInputProj, zz, Activation::None)).collect();
        for l in 0..cfg.mfa_layers as u8 {
            let v: [Vec<Vec<f32>>; 2] = [
                z.iter().map(|zz| lin(LayerId::MfaValueImg { l }, &zz[..c], Activation::None)).collect(),
                z.iter().map(|zz| lin(LayerId::MfaValuePts { l }, &zz[c..], Activation::None)).collect(),
            ];
            #[allow(clippy::needless_range_loop)]
            for q in 0..cells {
                let (i, j) = (q / bx, q % bx);
                let half = e / 2;
                let qp: Vec<f32> = (0..e)
                    .map(|ch| {
                        let p = if ch < half {
                            lay(LayerId::MfaColEmbed).weight.get(j * half + ch).unwrap()
                        } else {
                            lay(LayerId::MfaRowEmbed).weight.get(i * half + ch - half).unwrap()
                        };
                        x[q][ch] + p
                    })
                    .collect();
                let off = lin(LayerId::MfaOffsets { l }, &qp, Activation::None);
                let logit = lin(LayerId::MfaAttnWeights { l }, &qp, Activation::None);
                let mut out = std::vec![0.0f32; e];
                for h in 0..heads {
                    let mut a: Vec<f32> = logit[h * 2 * kp..(h + 1) * 2 * kp].to_vec();
                    softmax_inplace(&mut a);
                    for m in 0..2 {
                        for k in 0..kp {
                            let o = ((h * 2 + m) * kp + k) * 2;
                            let lx = (j as f32 + 0.5) / bx as f32 + off[o] / bx as f32;
                            let ly = (i as f32 + 0.5) / by as f32 + off[o + 1] / by as f32;
                            let t = corners(lx, ly, bx, by);
                            for ch in 0..hd {
                                let mut s = 0.0f32;
                                for &(cell, wt) in t.present() {
                                    s += wt * v[m][cell][h * hd + ch];
                                }
                                if t.count > 0 {
                                    out[h * hd + ch] += a[m * kp + k] * s;
                                }
                            }
                        }
                    }
                }
                let y: Vec<f32> = x[q].iter().zip(&out).map(|(a, b)| a + b).collect();
                let x1 = ln(LayerId::MfaNorm1 { l }, &y);
                let hid = lin(LayerId::MfaFfn1 { l }, &x1, Activation::Relu);
                let f = lin(LayerId::MfaFfn2 { l }, &hid, Activation::None);
                let y: Vec<f32> = x1.iter().zip(&f).map(|(a, b)| a + b).collect();
                x[q] = ln(LayerId::MfaNorm2 { l }, &y);
            }
        }
        let mut flat = std::vec![0.0f32; e * cells];
        for (q, xq) in x.iter().enumerate() {
            for (ch, &v) in xq.iter().enumerate() {
                flat[ch * cells + q] = v;
            }
        }
        flat
    }

    #[test]
    fn dense_equals_the_per_query_specification_bit_for_bit() {
        for cfg in [&SMALL, &TINY] {
            let store = storage(cfg, 5);
            let w = weights(cfg, &store);
            let b = bev(cfg, 6);
            let (out, _, diag) = run_mfa(cfg, &w, &b, None);
            let want = naive_dense(cfg, &w, &b);
            assert_eq!(out.len(), want.len());
            for (i, (g, r)) in out.iter().zip(&want).enumerate() {
                assert_eq!(g.to_bits(), r.to_bits(), "{} element {i}: {g} vs {r}", cfg.name);
            }
            let per_query = (cfg.mfa_layers * cfg.mfa_logits()) as u64;
            assert_eq!(diag.samples, cfg.bev_cells() as u64 * per_query);
            assert!(diag.off_map * 20 >= diag.samples, "{}: {diag:?}: fewer than 5 % off the map", cfg.name);
            assert!(diag.off_map * 2 < diag.samples, "{diag:?}");
            assert!(out.iter().all(|v| v.is_finite()));
        }
    }

    fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
        let num: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
        let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
        (num / den).sqrt()
    }

    #[test]
    fn sparse_equals_dense_at_every_selected_cell() {
        for (cfg, k) in [(&SMALL, 23), (&SMALL, 70), (&SMALL, 500), (&TINY, 256), (&TINY, 1000)] {
            let store = storage(cfg, 8);
            let w = weights(cfg, &store);
            let b = bev(cfg, 9);
            let (dense, _, _) = run_mfa(cfg, &w, &b, None);
            let sp = with_top_k(cfg, k);
            // Confidence with ties (quantised) and empty (zero) cells.
            let conf: Vec<f32> =
                Lcg(10).vec(cfg.bev_cells(), 1.0).iter().map(|v| (v.abs() * 8.0).floor() / 8.0).collect();
            let (sparse, top, diag) = run_mfa(&sp, &w, &b, Some(&conf));
            let n = sp.mfa_queries();
            assert_eq!((top.len(), diag.queries as usize), (n, n));
            let (cells, e) = (cfg.bev_cells(), cfg.mfa_embed);
            let mut selected = std::vec![false; cells];
            let mut worst = 0.0f64;
            for &q in &top {
                selected[q as usize] = true;
                let d: Vec<f32> = (0..e).map(|ch| dense[ch * cells + q as usize]).collect();
                let s: Vec<f32> = (0..e).map(|ch| sparse[ch * cells + q as usize]).collect();
                worst = worst.max(rel_l2(&s, &d));
            }
            assert!(worst <= 1e-5, "{} k {k}: worst relative L2 {worst:e}", cfg.name);
            for q in 0..cells {
                if !selected[q] {
                    assert!((0..e).all(|ch| sparse[ch * cells + q] == 0.0), "cell {q} not selected but set");
                }
            }
            std::println!("{} top-k {k}: worst per-cell relative L2 {worst:.2e}", cfg.name);
        }
    }

    #[test]
    fn lazy_layer_norm_equals_the_eager_one_bit_for_bit() {
        // Lazy (plan cache), lazy with a 4-block cache (flushes and re-evaluations), against
        // every block normalised up front in index order; plus N_k ≥ cells.
        for (cfg, k) in [(&SMALL, 23), (&SMALL, 70), (&TINY, 23), (&TINY, 256), (&TINY, 5000)] {
            let store = storage(cfg, 11);
            let w = weights(cfg, &store);
            let mut b = bev(cfg, 12);
            // Negative zeros in one cell: the LayerNorm of that cell, not an "empty" shortcut.
            for ch in 0..cfg.bev_channels() {
                b[ch * cfg.bev_cells() + 7] = -0.0;
            }
            let sp = with_top_k(cfg, k);
            let conf: Vec<f32> = Lcg(13).vec(cfg.bev_cells(), 1.0).iter().map(|v| v.abs()).collect();
            let blocks = mfa_z_blocks(&sp);
            let (eager, _, de) = run_mfa_with(&sp, &w, &b, Some(&conf), Some((blocks, true)));
            assert_eq!(de.ln_cells, sp.bev_cells() as u64);
            assert!(eager.iter().all(|v| v.is_finite()));
            for (name, lazy) in [("plan cache", None), ("4-block cache", Some((4, false)))] {
                let (out, _, d) = run_mfa_with(&sp, &w, &b, Some(&conf), lazy);
                for (i, (g, r)) in out.iter().zip(&eager).enumerate() {
                    assert_eq!(g.to_bits(), r.to_bits(), "{} k {k} {name}: element {i}", cfg.name);
                }
                assert_eq!((d.samples, d.off_map), (de.samples, de.off_map));
                if lazy.is_some() && blocks > 8 {
                    assert!(d.z_flushes > 0, "{} k {k}: {d:?}", cfg.name);
                }
                std::println!("{} k {k} {name}: {d:?}", cfg.name);
            }
        }
        // Few queries on a larger map touch only part of it.
        let store = storage(&TINY, 11);
        let w = weights(&TINY, &store);
        let b = bev(&TINY, 12);
        let mut conf = std::vec![0.0f32; TINY.bev_cells()];
        conf[5 * TINY.bev_x + 6] = 1.0;
        let (_, top, d) = run_mfa_with(&with_top_k(&TINY, 1), &w, &b, Some(&conf), None);
        assert_eq!(top, [5 * TINY.bev_x as u32 + 6]);
        assert!(d.ln_cells > 0 && d.ln_cells < TINY.bev_cells() as u64 / 2, "{d:?}");
    }

    #[test]
    fn rewrite_equals_project_then_sample() {
        // 3×2 map, C = 3, one head of 2 channels, three samples: inside, partial at the border,
        // off the map.
        let (bx, by, c) = (3usize, 2usize, 3usize);
        let z: Vec<f32> = (0..bx * by * c).map(|i| ((i * 7) % 11) as f32 * 0.25 - 1.0).collect();
        let wm = [0.5f32, -1.0, 2.0, 1.5, 0.25, -0.75];
        let bm = [0.125f32, -0.5];
        let samples = [((0.4f32, 0.3f32), 0.5f32), ((-0.1, 0.9), 0.3), ((1.3, 0.5), 0.2)];
        // Project then sample: V = W·Z + b per cell.
        let v: Vec<f32> = (0..bx * by)
            .flat_map(|cell| {
                let mut y = [0.0f32; 2];
                linear(&z[cell * c..(cell + 1) * c], &wm, &bm, Activation::None, &mut y).unwrap();
                y
            })
            .collect();
        let mut direct = [0.0f32; 2];
        let mut s = [0.0f32; 3];
        let mut beta = 0.0f32;
        for &((lx, ly), a) in &samples {
            let t = corners(lx, ly, bx, by);
            accumulate(&v, 2, 0, &t, a, &mut direct).unwrap();
            beta += a * accumulate(&z, c, 0, &t, a, &mut s).unwrap();
        }
        assert_eq!(corners(1.3, 0.5, bx, by).count, 0);
        // (−0.1, 0.9): w_im = −0.8, h_im = 1.3: only corner (row 1, col 0) is inside.
        assert!(corners(-0.1, 0.9, bx, by).count == 1 && beta > 0.5 && beta < 0.8, "{beta}");
        let mut rewrite = [0.0f32; 2];
        for (o, r) in rewrite.iter_mut().enumerate() {
            let mut term = bm[o] * beta;
            for i in 0..c {
                term += wm[o * c + i] * s[i];
            }
            *r = term;
        }
        for o in 0..2 {
            assert!(
                (rewrite[o] - direct[o]).abs() <= 1e-6 * direct[o].abs().max(1.0),
                "{rewrite:?} {direct:?}"
            );
        }
        assert!(direct.iter().all(|v| v.abs() > 0.05));
    }

    #[test]
    fn top_k_ties_go_to_the_lower_index() {
        let conf = [0.5f32, 0.9, 0.5, 0.5, 0.9, 0.1, 0.5, 0.0];
        let mut top = [0u32; 4];
        select_top_k(&conf, &mut top).unwrap();
        assert_eq!(top, [0, 1, 2, 4]);
        let mut top = [0u32; 3];
        select_top_k(&conf, &mut top).unwrap();
        assert_eq!(top, [0, 1, 4]);
        // NaN ranks last.
        let mut top = [0u32; 1];
        select_top_k(&[f32::NAN, 0.0, -1.0], &mut top).unwrap();
        assert_eq!(top, [1]);
    }

    #[test]
    fn top_k_beyond_the_non_empty_cells_and_beyond_all_cells() {
        // Three non-empty cells; N_k = 5 fills up with empty cells (c = 0) in index order.
        let conf = [0.0f32, 0.3, 0.0, 0.0, 0.7, 0.0, 0.1, 0.0];
        let mut top = [0u32; 5];
        select_top_k(&conf, &mut top).unwrap();
        assert_eq!(top, [0, 1, 2, 4, 6]);
        let mut top = [9u32; 8];
        select_top_k(&conf, &mut top).unwrap();
        assert_eq!(top, [0, 1, 2, 3, 4, 5, 6, 7]);
        assert!(select_top_k(&conf, &mut [0u32; 9]).is_err());
        assert_eq!(with_top_k(&TINY, 1 << 20).mfa_queries(), TINY.bev_cells());
    }

    proptest::proptest! {
        #[test]
        fn top_k_equals_a_full_sort(levels in 1u32..6, seed in 0u64..1000, n in 1usize..300, k_frac in 0.0f64..1.0) {
            let mut rng = Lcg(seed);
            let conf: Vec<f32> = (0..n).map(|_| (rng.next().abs() * levels as f32).floor()).collect();
            let k = ((n as f64 * k_frac) as usize).max(1);
            let mut top = std::vec![0u32; k];
            select_top_k(&conf, &mut top).unwrap();
            let mut order: Vec<u32> = (0..n as u32).collect();
            order.sort_by(|&a, &b| conf[b as usize].partial_cmp(&conf[a as usize]).unwrap().then(a.cmp(&b)));
            let mut want = order[..k].to_vec();
            want.sort_unstable();
            proptest::prop_assert_eq!(top, want);
        }
    }
}
