//! A chunk's partial tile scored with components as the lanes.
//!
//! With detections as lanes a frame costs whole tiles: 1 detection pays for `L` lanes, 100 pay
//! for 112 at 16 per vector. Here each detection instead streams every component once, from a
//! second packing of the model: components in groups of `G = L / 4`, a group's factors
//! interleaved so that one lane vector holds columns `4b..4b + 4` of one row for all `G`
//! (lane `c G + q`: column `4b + c` of component `q`). One FMA then advances four columns of
//! `G` components. The work depends on the number of detections and the model only; the
//! stored zeros below each diagonal block are multiplied here (they share vectors with real
//! values). The detection-lane path keeps its own per-component packing: interleaved, its
//! broadcasts touch four times the cache lines, and it ran 12-19% slower on the COCO-sized
//! models.
//!
//! Two loop orders: up to 16 dimensions (four column blocks) every block's accumulators of a
//! pass's detections fit the registers, so rows are centred in registers and each feeds all
//! its blocks (`held`); past that, block by block from centred rows kept in scratch
//! (`streamed`: with five or six blocks held the accumulators spilled, 2.5x slower at D = 21).

use super::body::{groups, lane_fmas, Simd, NEG_HALF_LOG2_E};
use super::{packed_len, ClassParams, Lines};

/// The model's components for this path, numbered class by class (slots).
#[derive(Debug, Clone)]
pub(crate) struct Params {
    /// Components per group, `L / 4`.
    g: usize,
    groups: usize,
    /// `[group][dp][G]`, zero past the last slot.
    means: Vec<f32>,
    /// `[group][packed row][L]`: the detection-lane path's packed rows, interleaved (zero past
    /// the last slot).
    chol: Lines,
    /// `[group][L]`, lane `c G + q`: the constant of the group's component `q` (as the
    /// detection-lane path's), the same in all four columns; zero past the last slot.
    consts: Lines,
    /// Per slot: its row `class slot * k_max + c` of the output.
    home: Vec<usize>,
    /// Partial tiles of at most this many detections are cheaper here.
    max: usize,
    /// Both packings' bytes.
    footprint: usize,
    /// The L2 of the core this kernel runs on: a partial tile takes this path after a frame's
    /// whole tiles only if `footprint` fits it (else only in frames without one; see
    /// [`Params::new`]).
    l2: usize,
}

/// Models of at most this many column blocks take the held loop order (see the module doc).
const HELD_BLOCKS: usize = 4;

impl Params {
    /// The detection-lane path's packed classes, interleaved for `l` lanes, on a core with
    /// `l2` bytes of L2.
    ///
    /// Both packings of the factors together within that L2 let a frame's partial tile take
    /// this path after its whole tiles: their pass has just streamed the detection-lane packing
    /// through L2, and this path's must still be there, else it streams from L3 with each
    /// 64-byte line feeding only a few FMAs. Past it the partial tile rides as a quad (or is a
    /// tile of its own). Back to back, 100 detections: the COCO-sized k = 5 model (2.9 MB for
    /// both) 496-501 us here, 443-450 as a quad (2 MiB L2); a 40-class k = 5 model at D = 41
    /// (1.7 MB) 302 us here, 283 as a quad (1.25 MiB L2).
    pub(crate) fn new(
        classes: &[ClassParams],
        dim: usize,
        dp: usize,
        l: usize,
        k_max: usize,
        l2: usize,
    ) -> Self {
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
        // Vector FMAs of a partial tile either way: a whole tile of detection lanes, or per
        // detection every group's packed rows. The margin covers this path's centring and its
        // share of loads per FMA. Streamed (one store per row, group and detection; a centred
        // row loaded per FMA), 33/20 puts the limit where the two paths were measured to cost
        // about the same for the four benchmark models (8 detections of 16 on AVX-512, 4 of 8
        // on AVX2; for the COCO-sized k = 15 model, streamed from L3, that is also one pass).
        // Held, 6/5 puts it at or just below the measured break-even (VOC-sized k = 5 and 15,
        // D = 12: 11 of 16 and 5 of 8, measured 11-12 and 5; D = 7: 7 and 3, measured 10 and 5).
        let (num, den) = if dp <= 4 * HELD_BLOCKS {
            (6, 5)
        } else {
            (33, 20)
        };
        let per_detection = (groups * rows * num / den).max(1);
        let max = (slots.len() * lane_fmas(dim) / per_detection).min(l - 1);
        let footprint = 2 * slots.len() * plen * std::mem::size_of::<f32>();
        Self {
            g,
            groups,
            means,
            chol,
            consts,
            home: slots.iter().map(|&(_, _, home)| home).collect(),
            max,
            footprint,
            l2,
        }
    }

    /// Decides again as on a core with `l2` bytes of L2 (0: only frames without a whole tile
    /// take this path; for tests of the other paths).
    #[cfg(test)]
    pub(crate) fn assume_core_l2(&mut self, l2: usize) {
        self.l2 = l2;
    }

    /// Both packings' bytes.
    #[cfg(test)]
    pub(crate) fn footprint(&self) -> usize {
        self.footprint
    }

    /// Whether a chunk of `m` detections scores its partial tile here (frame size and model
    /// only).
    pub(crate) fn takes(&self, m: usize) -> bool {
        let l = 4 * self.g;
        let partial = m % l;
        partial > 0 && partial <= self.max && (m < l || self.footprint <= self.l2)
    }
}

/// Component values of the first `r` lanes of `tile` (`[dp][L]`, transposed and masked) into
/// `out` (`[class slot][k_max][L]`, lane = detection), using `dbuf` (at least `8 dp L`) past 16
/// dimensions.
#[inline(always)]
pub(crate) fn score<S: Simd>(
    s: S,
    pm: &Params,
    tile: &[f32],
    r: usize,
    dbuf: &mut [f32],
    out: &mut [f32],
) {
    // Up to HELD_BLOCKS column blocks.
    match tile.len() / S::L / 4 {
        1 => held::<S, 1>(s, pm, tile, r, out),
        2 => held::<S, 2>(s, pm, tile, r, out),
        3 => held::<S, 3>(s, pm, tile, r, out),
        4 => held::<S, 4>(s, pm, tile, r, out),
        _ => streamed(s, pm, tile, r, dbuf, out),
    }
}

/// [`score`] for models of `NB <= 4` column blocks: every block's accumulators of a pass's
/// detections fit the registers (at most 16 of them on AVX-512, 8 with 16 registers), so each
/// centred row is computed once, in registers, and feeds every block it meets: one factor
/// load per row and block for all the pass's detections (the streamed order loads a centred
/// row per FMA besides), no centred copy in memory. VOC-sized k = 5, back to back: 1, 4 and 8
/// detections 1.55 -> 1.30, 2.63 -> 2.11 and 4.0 -> 3.5 us; 100 (4 of them here) 22.3 -> 21.9.
#[inline(always)]
fn held<S: Simd, const NB: usize>(s: S, pm: &Params, tile: &[f32], r: usize, out: &mut [f32]) {
    let widest = if S::L == 16 { 16 / NB } else { 8 / NB }.min(4);
    for (first, n) in groups(r, widest) {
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
    pm: &Params,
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
    pm: &Params,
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
fn streamed<S: Simd>(s: S, pm: &Params, tile: &[f32], r: usize, dbuf: &mut [f32], out: &mut [f32]) {
    // Up to eight detections share each pass over the model where the registers allow (32 on
    // AVX-512: 8 x 2 accumulators), else four: a model larger than L2 is streamed once per
    // pass.
    let widest = if S::L == 16 { 8 } else { 4 };
    for (first, n) in groups(r, widest) {
        match n {
            8 => streamed_rows::<S, 8, 2>(s, pm, tile, first, dbuf, out),
            7 => streamed_rows::<S, 7, 2>(s, pm, tile, first, dbuf, out),
            6 => streamed_rows::<S, 6, 2>(s, pm, tile, first, dbuf, out),
            5 => streamed_rows::<S, 5, 2>(s, pm, tile, first, dbuf, out),
            4 if S::L == 16 => streamed_rows::<S, 4, 4>(s, pm, tile, first, dbuf, out),
            4 => streamed_rows::<S, 4, 2>(s, pm, tile, first, dbuf, out),
            3 if S::L == 16 => streamed_rows::<S, 3, 4>(s, pm, tile, first, dbuf, out),
            3 => streamed_rows::<S, 3, 2>(s, pm, tile, first, dbuf, out),
            2 => streamed_rows::<S, 2, 4>(s, pm, tile, first, dbuf, out),
            _ => streamed_rows::<S, 1, 4>(s, pm, tile, first, dbuf, out),
        }
    }
}

/// Lanes `first..first + R` of the tile against every component group. Per packed row one
/// factor load feeds R FMAs; the `SPLIT` rows of a step accumulate apart (`R SPLIT` chains),
/// so a single detection is not bound by FMA latency alone. (Several column blocks per pass,
/// so one loaded row of `d` feeds several FMAs, measured slower here; `held_rows` holds them
/// all where they fit the registers.)
#[inline(always)]
fn streamed_rows<S: Simd, const R: usize, const SPLIT: usize>(
    s: S,
    pm: &Params,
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
