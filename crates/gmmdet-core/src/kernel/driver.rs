//! The chunk driver, generic over the instruction set: transpose a chunk into tiles, score its
//! partial tile on the path the plan chose, run the detection-lane product class by class,
//! reduce each class's component values by a log-sum-exp and keep the running argmax; then
//! write verdicts. Each ISA module's `#[target_feature]` entry point inlines [`score_chunk`].
//! Nothing here branches on logit values.

use super::component_lanes::{self, Packing};
use super::detection_lanes::{self, Tiles, Values};
use super::pack::{ClassParams, Lines};
use super::plan::{Path, Plan};
use super::simd::{exp2_neg, ln, Simd};
use crate::verdict::{Verdict, ACCEPT, INVALID_INPUT};

/// A model's packed parameters and its plan, for one instruction set.
#[derive(Debug, Clone)]
pub(crate) struct Params {
    pub dim: usize,
    /// `dim` padded to whole column blocks.
    pub dp: usize,
    /// Classes of the model, with or without a GMM (the per-class rows' width).
    pub num_classes: usize,
    /// Most components of any class: the stride of the component-value buffers.
    pub k_max: usize,
    /// Lanes per vector of the instruction set.
    pub lanes: usize,
    /// The classes that have a GMM, in class order (their index is the class slot).
    pub classes: Vec<ClassParams>,
    /// The same components interleaved for the component-lane product.
    pub across: Packing,
    pub plan: Plan,
}

/// Scratch memory for one chunk, allocated once with the kernel.
#[derive(Debug, Clone)]
pub(crate) struct Scratch {
    /// Transposed chunk: `[tile][dp][L]`.
    pub xt: Lines,
    /// One tile group (and its quad) centred on a component's mean: `[dp][tile in group][L]`;
    /// on the component-lane path up to eight detections centred on a group's means,
    /// `[dp][det][L]`.
    pub centred: Lines,
    /// The partial tile as a quad: `[dp][L]`.
    pub quad: Lines,
    /// Component values of the detection-lane tiles: `[tile][k_max][L]`.
    pub comp: Lines,
    /// Component values of the partial tile when it is not a tile (component lanes, or quad):
    /// `[class slot][k_max][L]`, lane = detection in the partial tile.
    pub partial: Lines,
    /// Best log-likelihood and class (as f32) per lane: `[tile][L]`.
    pub best: Lines,
    pub best_class: Lines,
    /// 1.0 where every logit of the lane is finite.
    pub valid: Lines,
    /// Per-class log-likelihoods of the chunk, `[tile][class slot][L]`, when asked for.
    pub class_ll: Lines,
}

impl Scratch {
    /// Room for `tiles` tiles of `p`'s shape.
    pub(crate) fn new(p: &Params, tiles: usize) -> Self {
        let (dp, l, k_max, nc) = (p.dp, p.lanes, p.k_max, p.classes.len());
        Self {
            xt: Lines::zeroed(tiles * dp * l),
            centred: Lines::zeroed(8 * dp * l),
            quad: Lines::zeroed(dp * l),
            comp: Lines::zeroed(tiles * k_max * l),
            partial: Lines::zeroed(nc * k_max * l),
            best: Lines::zeroed(tiles * l),
            best_class: Lines::zeroed(tiles * l),
            valid: Lines::zeroed(tiles * l),
            class_ll: Lines::zeroed(tiles * nc * l),
        }
    }
}

/// Scores `m` rows (row-major, `dim` each) into `sc`'s best, best_class, valid (and class_ll
/// when `want_pc`).
#[inline(always)]
pub(crate) fn score_chunk<S: Simd>(
    s: S,
    p: &Params,
    sc: &mut Scratch,
    rows: &[f32],
    m: usize,
    want_pc: bool,
) {
    let l = S::L;
    let tiles = m.div_ceil(l);
    let path = p.plan.path(m);
    let lane_tiles = path.lane_tiles(m, l);
    transpose(s, p, sc, rows, m);
    let span = p.dp * l;
    let tile = &sc.xt[lane_tiles * span..tiles * span];
    match path {
        Path::ComponentLanes => {
            component_lanes::score(s, &p.across, tile, m % l, &mut sc.centred, &mut sc.partial)
        }
        Path::Quad => detection_lanes::spread_quad(tile, l, &mut sc.quad),
        Path::WholeTiles | Path::OwnTile => {}
    }
    let kl = p.k_max * l;
    for (slot, cls) in p.classes.iter().enumerate() {
        let on_tiles = Tiles {
            xt: &sc.xt,
            count: lane_tiles,
            quad: &sc.quad,
            with_quad: path == Path::Quad,
        };
        let values = &mut Values {
            centred: &mut sc.centred,
            comp: &mut sc.comp,
            quad: &mut sc.partial[slot * kl..(slot + 1) * kl],
        };
        detection_lanes::class_values(s, cls, (p.dim, p.dp, p.k_max), &on_tiles, values);
        for t in 0..tiles {
            let comp = if t < lane_tiles {
                &sc.comp[t * kl..]
            } else {
                &sc.partial[slot * kl..]
            };
            let ll = log_sum_exp(s, &comp[..cls.k * l]);
            if want_pc {
                s.store(ll, &mut sc.class_ll[(t * p.classes.len() + slot) * l..]);
            }
            keep_best(
                s,
                ll,
                cls.class,
                &mut sc.best[t * l..],
                &mut sc.best_class[t * l..],
            );
        }
    }
}

/// Transposes `m` rows to `[tile][dp][lane]`, one gathered column per dimension; non-finite
/// values become 0 and clear the lane's valid flag (x - x is 0 exactly when x is finite). The
/// lanes past the frame (a count that depends on the frame size only) and the dimensions past
/// D are zero. Also resets each tile's running best.
#[inline(always)]
fn transpose<S: Simd>(s: S, p: &Params, sc: &mut Scratch, rows: &[f32], m: usize) {
    let (l, dim, dp) = (S::L, p.dim, p.dp);
    let (zero, one) = (s.splat(0.0), s.splat(1.0));
    for t in 0..m.div_ceil(l) {
        let xt = &mut sc.xt[t * dp * l..(t + 1) * dp * l];
        let lanes = l.min(m - t * l);
        let tile_rows = &rows[t * l * dim..(t * l + lanes) * dim];
        let mut ok = one;
        for (i, col) in xt.chunks_exact_mut(l).enumerate() {
            let x = if i < dim {
                let v = s.gather(&tile_rows[i..], dim, lanes);
                let finite = s.sub(v, v);
                ok = s.select_gt(one, finite, ok, zero);
                s.select_gt(one, finite, v, zero)
            } else {
                zero
            };
            s.store(x, col);
        }
        s.store(ok, &mut sc.valid[t * l..]);
        s.store(s.splat(f32::NEG_INFINITY), &mut sc.best[t * l..]);
        s.store(
            s.splat(p.classes.first().map_or(0, |c| c.class) as f32),
            &mut sc.best_class[t * l..],
        );
    }
}

/// A class's log-likelihood per lane from its component values (`[k][L]`, base 2): the
/// log-sum-exp in base 2, back to nats at the end.
#[inline(always)]
fn log_sum_exp<S: Simd>(s: S, comp: &[f32]) -> S::V {
    // Sliced into whole vectors once, so the loads need no bounds checks.
    let comp = comp.chunks_exact(S::L);
    let mx = comp
        .clone()
        .fold(s.splat(f32::NEG_INFINITY), |m, v| s.max(m, s.load(v)));
    let sum = comp.fold(s.splat(0.0), |a, v| {
        s.add(a, exp2_neg(s, s.sub(s.load(v), mx)))
    });
    s.fma(mx, s.splat(std::f32::consts::LN_2), ln(s, sum))
}

/// The running argmax over classes, by compare-and-blend (the first class wins ties).
#[inline(always)]
fn keep_best<S: Simd>(s: S, ll: S::V, class: u32, best: &mut [f32], best_class: &mut [f32]) {
    let class_id = s.splat(class as f32);
    let b = s.load(best);
    let bc = s.load(best_class);
    s.store(s.select_gt(ll, b, class_id, bc), best_class);
    s.store(s.select_gt(ll, b, ll, b), best);
}

impl Params {
    /// The chunk's lane results as verdicts (row order restored), rows `start..start + m` of the
    /// frame; a row is valid when its logits are finite and its likelihood too (finite logits
    /// can still overflow f32, |l| near 1e19), accepted when valid and not below `threshold`.
    /// An invalid row's likelihood is NaN and its best class `u32::MAX`.
    /// Per-class rows (`[frame row][num_classes]`) get the classes that have a GMM.
    pub(crate) fn write_verdicts(
        &self,
        sc: &Scratch,
        start: usize,
        threshold: f32,
        out: &mut [Verdict],
        per_class: Option<&mut [f32]>,
    ) {
        for (r, v) in out.iter_mut().enumerate() {
            let ll = sc.best[r];
            let valid = (sc.valid[r] != 0.0) & ll.is_finite();
            let accept = valid & (ll >= threshold);
            *v = Verdict {
                max_log_likelihood: if valid { ll } else { f32::NAN },
                // Defined on every record (docs/schema.md): no class on a row that was not scored.
                best_class: if valid {
                    sc.best_class[r] as u32
                } else {
                    u32::MAX
                },
                predicted_class: u32::MAX,
                flags: (ACCEPT * accept as u32) | (INVALID_INPUT * !valid as u32),
            };
        }
        let Some(pc) = per_class else { return };
        let (l, nc, width) = (self.lanes, self.classes.len(), self.num_classes);
        for r in 0..out.len() {
            let (t, lane) = (r / l, r % l);
            let row = &mut pc[(start + r) * width..(start + r + 1) * width];
            for (slot, cls) in self.classes.iter().enumerate() {
                row[cls.class as usize] = sc.class_ll[(t * nc + slot) * l + lane];
            }
        }
    }
}
