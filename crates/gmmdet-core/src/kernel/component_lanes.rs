//! The component-lane product: a chunk's partial tile scored with components as the lanes.
//!
//! With detections as lanes a frame costs whole tiles: 1 detection pays for `L` lanes. Here each
//! detection instead streams every component once, from a second packing of the model
//! ([`Packing`]): components in component groups of `G = L / 4`, a group's factors interleaved
//! so that one lane vector holds columns `4b..4b + 4` of one row for all `G` (lane `c G + q`:
//! column `4b + c` of component `q`). One FMA then advances four columns of `G` components. The
//! work depends on the number of detections and the model only; the stored zeros below each
//! diagonal block are multiplied here (they share vectors with real values). The detection-lane
//! product keeps its own per-component packing: interleaved, its broadcasts would touch four
//! times the cache lines (measured slower, docs/performance.md).
//!
//! Two loop orders (`plan::held` decides): up to `plan::HELD_BLOCKS` column blocks every
//! block's accumulators of a pass's detections fit the registers, so rows are centred in
//! registers and each feeds all its blocks (`held`); past that, block by block from centred rows
//! kept in scratch (`streamed`: with more blocks held the accumulators spill).

use super::pack::{packed_len, ClassParams, Lines};
use super::plan::{self, tuning};
use super::simd::{groups, Simd, NEG_HALF_LOG2_E};

/// The model's components interleaved for this path, numbered class by class (slots).
#[derive(Debug, Clone)]
pub(crate) struct Packing {
    /// Components per group, `L / 4`.
    g: usize,
    groups: usize,
    /// `[group][dp][G]`, zero past the last slot.
    means: Vec<f32>,
    /// `[group][packed row][L]`: the detection-lane packing's rows, interleaved (zero past
    /// the last slot).
    chol: Lines,
    /// `[group][L]`, lane `c G + q`: the constant of the group's component `q` (as the
    /// detection-lane packing's), the same in all four columns; zero past the last slot.
    consts: Lines,
    /// Per slot: its home, the row `class slot * k_max + c` of the output.
    home: Vec<usize>,
}

impl Packing {
    /// The detection-lane packing's classes, interleaved for `l` lanes.
    pub(crate) fn new(classes: &[ClassParams], dp: usize, l: usize, k_max: usize) -> Self {
        let g = l / 4;
        let plen = packed_len(dp);
        let rows = plen / 4;
        let slots: Vec<(&ClassParams, usize, usize)> = classes
            .iter()
            .enumerate()
            .flat_map(|(slot, cls)| (0..cls.k).map(move |c| (cls, c, slot * k_max + c)))
            .collect();
        let groups = slots.len().div_ceil(g);
        let mut means = vec![0f32; groups * dp * g];
        let mut chol = Lines::zeroed(groups * rows * l);
        let mut consts = Lines::zeroed(groups * l);
        for (slot, &(cls, c, _)) in slots.iter().enumerate() {
            let (group, q) = (slot / g, slot % g);
            for col in 0..4 {
                consts[group * l + col * g + q] = cls.consts[c];
            }
            for (i, &v) in cls.means[c * dp..(c + 1) * dp].iter().enumerate() {
                means[(group * dp + i) * g + q] = v;
            }
            let packed = &cls.chol[c * plen..(c + 1) * plen];
            for (r, row) in packed.chunks_exact(4).enumerate() {
                for (cc, &v) in row.iter().enumerate() {
                    chol[(group * rows + r) * l + cc * g + q] = v;
                }
            }
        }
        Self {
            g,
            groups,
            means,
            chol,
            consts,
            home: slots.iter().map(|&(_, _, home)| home).collect(),
        }
    }
}

/// Component values of the first `r` lanes of `tile` (`[dp][L]`, transposed and masked) into
/// `out` (`[class slot][k_max][L]`, lane = detection), using `dbuf` (at least `8 dp L`) past 16
/// dimensions.
#[inline(always)]
pub(crate) fn score<S: Simd>(
    s: S,
    pm: &Packing,
    tile: &[f32],
    r: usize,
    dbuf: &mut [f32],
    out: &mut [f32],
) {
    let dp = tile.len() / S::L;
    if !plan::held(dp) {
        return streamed(s, pm, tile, r, dbuf, out);
    }
    // The one dispatch of the column-block count NB: a constant so that the accumulators are
    // an array the compiler keeps in registers (plan::HELD_BLOCKS arms).
    match dp / 4 {
        1 => held::<S, 1>(s, pm, tile, r, out),
        2 => held::<S, 2>(s, pm, tile, r, out),
        3 => held::<S, 3>(s, pm, tile, r, out),
        _ => held::<S, 4>(s, pm, tile, r, out),
    }
}

/// [`score`] for models of `NB <= plan::HELD_BLOCKS` column blocks: every block's accumulators
/// of a pass's detections fit the registers (`Tuning::held_pass`), so each centred row is
/// computed once, in registers, and feeds every block it meets: one factor load per row and
/// block for all the pass's detections (the streamed order loads a centred row per FMA
/// besides), no centred copy in memory.
#[inline(always)]
fn held<S: Simd, const NB: usize>(s: S, pm: &Packing, tile: &[f32], r: usize, out: &mut [f32]) {
    let widest = tuning(S::L).held_pass[NB - 1];
    for (first, n) in groups(r, widest) {
        // The one dispatch of the pass width R (at most four, `Tuning::held_pass`): a constant
        // so that the `R NB` accumulators stay in registers.
        match n {
            4 => held_rows::<S, 4, NB>(s, pm, tile, first, out),
            3 => held_rows::<S, 3, NB>(s, pm, tile, first, out),
            2 => held_rows::<S, 2, NB>(s, pm, tile, first, out),
            _ => held_rows::<S, 1, NB>(s, pm, tile, first, out),
        }
    }
}

/// Lanes `first..first + R` of the tile against every component group, row by row, with the
/// `R NB` accumulators of every column block in registers. Row `i` meets blocks `i / 4..NB`
/// (block `b` holds packed rows `0..4b + 4`, from row `2b(b + 1)` of the group's).
#[inline(always)]
fn held_rows<S: Simd, const R: usize, const NB: usize>(
    s: S,
    pm: &Packing,
    tile: &[f32],
    first: usize,
    out: &mut [f32],
) {
    let l = S::L;
    let dp = 4 * NB;
    let g = pm.g;
    let rows = packed_len(dp) / 4;
    let zero = s.splat(0.0);
    for group in 0..pm.groups {
        let mu = &pm.means[group * dp * g..][..dp * g];
        let p = &pm.chol[group * rows * l..][..rows * l];
        let mut acc = [[zero; NB]; R];
        for (i, u) in mu.chunks_exact(g).enumerate() {
            let u = s.splat_group(u);
            let d: [S::V; R] = std::array::from_fn(|j| s.sub(s.splat(tile[i * l + first + j]), u));
            for b in 0..NB {
                // A loop-index test, the same for every frame: row i is above block b's end.
                if 4 * b + 4 > i {
                    let pv = s.load(&p[(2 * b * (b + 1) + i) * l..]);
                    for (a, &dj) in acc.iter_mut().zip(&d) {
                        a[b] = s.fma(dj, pv, a[b]);
                    }
                }
            }
        }
        let norm: [S::V; R] =
            std::array::from_fn(|j| acc[j].iter().fold(zero, |n, &y| s.fma(y, y, n)));
        write_values(s, pm, group, first, &norm, out);
    }
}

/// Lane `c G + q` of `norm[j]` holds column c's share of component q's squared norm for
/// detection `first + j`: summed over the four columns in registers, then one value per
/// component written out.
#[inline(always)]
fn write_values<S: Simd>(
    s: S,
    pm: &Packing,
    group: usize,
    first: usize,
    norm: &[S::V],
    out: &mut [f32],
) {
    let (l, g) = (S::L, pm.g);
    let cst = s.load(&pm.consts[group * l..]);
    let homes = &pm.home[group * g..pm.home.len().min((group + 1) * g)];
    for (j, nm) in norm.iter().enumerate() {
        let mut lanes = [0f32; 16];
        s.store(
            s.fma(s.sum_quarters(*nm), s.splat(NEG_HALF_LOG2_E), cst),
            &mut lanes,
        );
        for (&home, &v) in homes.iter().zip(&lanes) {
            out[home * l + first + j] = v;
        }
    }
}

/// [`score`] for larger models, block by block from centred rows kept in `dbuf`.
#[inline(always)]
fn streamed<S: Simd>(
    s: S,
    pm: &Packing,
    tile: &[f32],
    r: usize,
    dbuf: &mut [f32],
    out: &mut [f32],
) {
    let t = tuning(S::L);
    for (first, n) in groups(r, t.streamed_pass) {
        streamed_pass(s, (n, t.streamed_split[n]), pm, tile, first, dbuf, out);
    }
}

/// The one dispatch of the streamed order's pass width and split (`Tuning::streamed_split`):
/// constants so that the `R SPLIT` accumulators stay in registers. Its arms are the pairs
/// [`TUNING`](plan::TUNING) names ([`dispatched`] lists them; a test checks the table against it).
#[inline(always)]
fn streamed_pass<S: Simd>(
    s: S,
    (r, split): (usize, usize),
    pm: &Packing,
    tile: &[f32],
    first: usize,
    dbuf: &mut [f32],
    out: &mut [f32],
) {
    match (r, split) {
        (8, 2) => streamed_rows::<S, 8, 2>(s, pm, tile, first, dbuf, out),
        (7, 2) => streamed_rows::<S, 7, 2>(s, pm, tile, first, dbuf, out),
        (6, 2) => streamed_rows::<S, 6, 2>(s, pm, tile, first, dbuf, out),
        (5, 2) => streamed_rows::<S, 5, 2>(s, pm, tile, first, dbuf, out),
        (4, 4) => streamed_rows::<S, 4, 4>(s, pm, tile, first, dbuf, out),
        (4, 2) => streamed_rows::<S, 4, 2>(s, pm, tile, first, dbuf, out),
        (3, 4) => streamed_rows::<S, 3, 4>(s, pm, tile, first, dbuf, out),
        (3, 2) => streamed_rows::<S, 3, 2>(s, pm, tile, first, dbuf, out),
        (2, 4) => streamed_rows::<S, 2, 4>(s, pm, tile, first, dbuf, out),
        (1, 4) => streamed_rows::<S, 1, 4>(s, pm, tile, first, dbuf, out),
        _ => unreachable!("no streamed pass of {r} detections split {split}"),
    }
}

/// The `(R, SPLIT)` pairs [`streamed_pass`] has an instance for.
#[cfg(test)]
const DISPATCHED: [(usize, usize); 10] = [
    (8, 2),
    (7, 2),
    (6, 2),
    (5, 2),
    (4, 4),
    (4, 2),
    (3, 4),
    (3, 2),
    (2, 4),
    (1, 4),
];

/// Lanes `first..first + R` of the tile against every component group. Per packed row one
/// factor load feeds R FMAs; the `SPLIT` rows of a step accumulate apart (`R SPLIT` chains),
/// so a single detection is not bound by FMA latency alone. (Several column blocks per pass,
/// so one loaded row of `d` feeds several FMAs, measured slower: docs/performance.md; `held_rows`
/// holds them all where they fit the registers.)
#[inline(always)]
fn streamed_rows<S: Simd, const R: usize, const SPLIT: usize>(
    s: S,
    pm: &Packing,
    tile: &[f32],
    first: usize,
    dbuf: &mut [f32],
    out: &mut [f32],
) {
    let l = S::L;
    let dp = tile.len() / l;
    let g = pm.g;
    let rows = packed_len(dp) / 4;
    let dbuf = &mut dbuf[..dp * R * l];
    let zero = s.splat(0.0);
    for group in 0..pm.groups {
        // Each detection centred on the group's means: `[dp][R][L]`, lane c G + q = x_i - mu_qi.
        let mu = &pm.means[group * dp * g..(group + 1) * dp * g];
        for (i, (drow, u)) in dbuf
            .chunks_exact_mut(R * l)
            .zip(mu.chunks_exact(g))
            .enumerate()
        {
            let u = s.splat_group(u);
            for (j, d) in drow.chunks_exact_mut(l).enumerate() {
                s.store(s.sub(s.splat(tile[i * l + first + j]), u), d);
            }
        }
        let dbuf = &*dbuf;
        let p = &pm.chol[group * rows * l..(group + 1) * rows * l];
        let mut norm = [s.splat(0.0); R];
        let mut off = 0;
        for b in 0..dp / 4 {
            // Rows 0..4b + 4, SPLIT at a time, each into its own accumulator.
            let n = 4 * (b + 1);
            let mut acc = [[zero; SPLIT]; R];
            for (ps, ds) in p[off * l..(off + n) * l]
                .chunks_exact(SPLIT * l)
                .zip(dbuf.chunks_exact(SPLIT * R * l))
            {
                for a in 0..SPLIT {
                    let pv = s.load(&ps[a * l..]);
                    for (j, acc) in acc.iter_mut().enumerate() {
                        acc[a] = s.fma(s.load(&ds[(a * R + j) * l..]), pv, acc[a]);
                    }
                }
            }
            for (nm, a) in norm.iter_mut().zip(&acc) {
                let y = a.iter().fold(zero, |y, &v| s.add(y, v));
                *nm = s.fma(y, y, *nm);
            }
            off += n;
        }
        write_values(s, pm, group, first, &norm, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_streamed_pass_the_tuning_table_names_has_an_instance() {
        for t in &plan::TUNING {
            for r in 1..=t.streamed_pass {
                let pair = (r, t.streamed_split[r]);
                assert!(DISPATCHED.contains(&pair), "{} lanes: {pair:?}", t.lanes);
            }
        }
    }
}
