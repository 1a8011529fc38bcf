//! The scoring kernel: every class GMM evaluated for a batch of detections, in f32, from
//! parameters packed once per model.
//!
//! Detections are the SIMD lanes. A batch is cut into chunks of up to [`CHUNK`] detections,
//! transposed once into tiles of `L` lanes (dimension-major), and every component streams all
//! tiles of the chunk while its parameters stay in L1. Per class and group of tiles: centre once
//! on the mixture mean m (`d = x - m`); per component the upper-triangular product
//! `y = d P - (mu - m) P` in column blocks of 4 (P stored block-packed, zero-padded to a multiple
//! of 4, so the work depends only on D, k and the batch size; the shift precomputed in f64),
//! `maha = |y|^2`; then a branch-free log-sum-exp over components and an argmax over
//! classes by compare-and-blend. Non-finite logits are replaced by 0 in the transpose and their
//! lanes marked invalid, so NaN never reaches the arithmetic and nothing branches on values.
//!
//! Error bound against the f64 reference (`Gmm::log_likelihood`): at most
//! 1e-3 + 1e-5 |log-likelihood| (tested on every path).
//!
//! One generic body (`body.rs`) is compiled per instruction set (`avx512.rs`, `avx2.rs`,
//! `portable.rs`); the best the CPU has is chosen once, in [`Kernel::new`].

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod body;
mod portable;

use crate::model::Model;

/// Largest component count per class the kernel takes (the authors use at most 15).
pub const MAX_COMPONENTS: usize = 64;
/// Largest logit dimension (LVIS has 1204 with background).
pub const MAX_DIM: usize = 4096;
/// Largest coordinate of `(mu_c - m) P_c` (component c's mean seen from the mixture mean m, in
/// c's own whitened units) for which c is centred on m. The product then cancels `shift_c` of
/// that size in f32, which adds about `sqrt(D) 2^-24 x` this limit to each coordinate of y: at 8,
/// under 1e-5 for D = 51, far inside the kernel's bound. Typical logit classes are well inside
/// it; components farther out get their own centre and the cancellation never arises.
pub const SHARED_CENTRE_LIMIT: f64 = 8.0;
/// Detections per chunk: the transposed chunk and its partial results live in scratch memory
/// owned by the kernel.
pub const CHUNK: usize = 128;

/// The instruction set a kernel runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Portable,
}

impl Isa {
    /// The best this CPU supports.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    pub fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Lanes per SIMD vector.
    pub fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 | Isa::Portable => 8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .find(|i| i.name() == s)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KernelError {
    #[error("class {class} has {k} components; the kernel takes at most {MAX_COMPONENTS}")]
    TooManyComponents { class: usize, k: usize },
    #[error("logit dimension {0} is larger than the kernel's {MAX_DIM}")]
    TooLarge(usize),
    #[error("this CPU does not support the {0} kernel")]
    Unsupported(&'static str),
}

/// One class's components.
#[derive(Debug, Clone)]
pub(crate) struct ClassParams {
    pub class: u32,
    pub k: usize,
    /// Centres, `[n, dp]` zero-padded, each shared by a run of components: tiles are centred
    /// once per centre instead of once per component. The first is the mixture mean
    /// `m = sum_c pi_c mu_c`; a component whose mean is far from it (see [`SHARED_CENTRE_LIMIT`])
    /// is centred on its own mean.
    pub centres: Vec<f32>,
    /// End (exclusive) of each centre's run of components; components are stored in this order.
    pub centre_ends: Vec<usize>,
    /// Per component `(mu_c - centre) P_c`, computed in f64 and rounded once, `[k, dp]`: the
    /// component's product is `(x - centre) P_c - shift_c`.
    pub shifts: Vec<f32>,
    /// Per component, [`packed_len`] floats: for column block b (columns 4b..4b+4), rows
    /// 0..4b+4, four values `P[i][4b..4b+4]` each (zero below the diagonal and past D).
    pub chol: Vec<f32>,
    /// `ln pi_c + sum ln diag P_c - D/2 ln 2pi`, rounded to f32 once from f64.
    pub consts: Vec<f32>,
}

/// Dimension padded to whole column blocks.
pub(crate) fn padded(d: usize) -> usize {
    d.div_ceil(4) * 4
}

/// Floats of one component's block-packed factor.
pub(crate) fn packed_len(dp: usize) -> usize {
    let nb = dp / 4;
    16 * nb * (nb + 1) / 2
}

/// One cache line of floats.
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// Zeroed f32 memory starting on a cache line. Every lane vector of the scratch starts at a
/// multiple of its width, so no vector load splits a line: with `Vec<f32>`'s 16-byte alignment
/// they did, and the triangular product ran at 60% of its aligned speed.
#[derive(Debug, Clone)]
pub(crate) struct Lines(Vec<Line>);

impl Lines {
    fn zeroed(len: usize) -> Self {
        Self(vec![Line([0.0; 16]); len.div_ceil(16)])
    }
}

impl std::ops::Deref for Lines {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        bytemuck::cast_slice(&self.0)
    }
}

impl std::ops::DerefMut for Lines {
    fn deref_mut(&mut self) -> &mut [f32] {
        bytemuck::cast_slice_mut(&mut self.0)
    }
}

/// Scratch memory for one chunk, allocated once with the kernel.
#[derive(Debug, Clone)]
pub(crate) struct Scratch {
    /// Transposed chunk: `[tile][dp][L]`.
    pub xt: Lines,
    /// The chunk centred on one centre, by tile group: `[group][dp][tile in group][L]`.
    pub d: Lines,
    /// Component values: `[tile][k_max][L]`.
    pub comp: Lines,
    /// Best log-likelihood and class (as f32) per lane: `[tile][L]`.
    pub best: Lines,
    pub best_class: Lines,
    /// 1.0 where every logit of the lane is finite.
    pub valid: Lines,
    /// Per-class log-likelihoods of the chunk, `[tile][class slot][L]`, when asked for.
    pub class_ll: Lines,
}

/// Precomputed f32 parameters of a whole model and the scratch to score with them.
#[derive(Debug, Clone)]
pub struct Kernel {
    pub(crate) dim: usize,
    pub(crate) dp: usize,
    pub(crate) num_classes: usize,
    pub(crate) k_max: usize,
    pub(crate) classes: Vec<ClassParams>,
    pub(crate) isa: Isa,
    /// AVX2 for frames of at most 8 detections on an AVX-512 kernel: one 8-lane tile instead of a
    /// 16-lane one, half the work (the choice depends on the frame size only). Set only where
    /// `Isa::Avx2.supported()`.
    pub(crate) narrow: Option<Isa>,
    pub(crate) scratch: Scratch,
}

impl Kernel {
    /// The best kernel for this CPU.
    pub fn new(model: &Model) -> Result<Self, KernelError> {
        Self::with_isa(model, Isa::detect())
    }

    pub fn with_isa(model: &Model, isa: Isa) -> Result<Self, KernelError> {
        if !isa.supported() {
            return Err(KernelError::Unsupported(isa.name()));
        }
        let d = model.dim();
        if d > MAX_DIM {
            return Err(KernelError::TooLarge(d));
        }
        let dp = padded(d);
        let half_log_2pi = 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        let mut classes = Vec::new();
        for (class, g) in model.gmms().iter().enumerate() {
            let Some(g) = g else { continue };
            let k = g.n_components();
            if k > MAX_COMPONENTS {
                return Err(KernelError::TooManyComponents { class, k });
            }
            let shift = |c: usize, centre: &[f32]| -> Vec<f64> {
                let p = g.precision_cholesky(c);
                let offset: Vec<f64> = (0..d).map(|i| g.mean(c)[i] - centre[i] as f64).collect();
                (0..d)
                    .map(|j| (0..=j).map(|i| offset[i] * p[i * d + j]).sum())
                    .collect()
            };
            let mean: Vec<f32> = (0..d)
                .map(|j| (0..k).map(|c| g.weights()[c] * g.mean(c)[j]).sum::<f64>() as f32)
                .collect();
            let near = |c: &usize| {
                let far = shift(*c, &mean).iter().fold(0f64, |a, v| a.max(v.abs()));
                far <= SHARED_CENTRE_LIMIT
            };
            let (shared, own): (Vec<usize>, Vec<usize>) = (0..k).partition(near);
            let mut centres = Vec::new();
            let mut centre_ends = Vec::new();
            let mut centre_of = Vec::new();
            let padded_f32 = |v: Vec<f32>| v.into_iter().chain(std::iter::repeat(0.0)).take(dp);
            if !shared.is_empty() {
                centres.extend(padded_f32(mean.clone()));
                centre_ends.push(shared.len());
                centre_of.extend(shared.iter().map(|&c| (c, mean.clone())));
            }
            for &c in &own {
                let mu: Vec<f32> = g.mean(c).iter().map(|&v| v as f32).collect();
                centres.extend(padded_f32(mu.clone()));
                centre_ends.push(centre_of.len() + 1);
                centre_of.push((c, mu));
            }
            let mut shifts = vec![0f32; k * dp];
            let mut chol = Vec::with_capacity(k * packed_len(dp));
            let mut consts = Vec::with_capacity(k);
            for (slot, (c, centre)) in centre_of.into_iter().enumerate() {
                for (sh, v) in shifts[slot * dp..].iter_mut().zip(shift(c, &centre)) {
                    *sh = v as f32;
                }
                let p = g.precision_cholesky(c);
                let at = |i: usize, j: usize| {
                    if i < d && j < d && i <= j {
                        p[i * d + j] as f32
                    } else {
                        0.0
                    }
                };
                for b in 0..dp / 4 {
                    for i in 0..4 * b + 4 {
                        chol.extend((0..4).map(|jj| at(i, 4 * b + jj)));
                    }
                }
                let log_det: f64 = (0..d).map(|j| p[j * d + j].ln()).sum();
                consts.push((g.weights()[c].ln() + log_det - half_log_2pi) as f32);
            }
            classes.push(ClassParams {
                class: class as u32,
                k,
                centres,
                centre_ends,
                shifts,
                chol,
                consts,
            });
        }
        let k_max = classes.iter().map(|c| c.k).max().unwrap_or(1);
        let l = isa.lanes();
        let tiles = CHUNK / l;
        let scratch = Scratch {
            xt: Lines::zeroed(tiles * dp * l),
            d: Lines::zeroed(tiles * dp * l),
            comp: Lines::zeroed(tiles * k_max * l),
            best: Lines::zeroed(tiles * l),
            best_class: Lines::zeroed(tiles * l),
            valid: Lines::zeroed(tiles * l),
            class_ll: Lines::zeroed(tiles * classes.len() * l),
        };
        let narrow = (isa == Isa::Avx512 && Isa::Avx2.supported()).then_some(Isa::Avx2);
        Ok(Self {
            dim: d,
            dp,
            num_classes: model.num_classes(),
            k_max,
            classes,
            isa,
            narrow,
            scratch,
        })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Floating-point operations per detection, as the FMA limit counts them:
    /// `D^2 + 4D + 2` per component (triangular product, squared norm, centring, constants).
    pub fn flops_per_detection(&self) -> f64 {
        let d = self.dim as f64;
        self.classes.iter().map(|c| c.k as f64).sum::<f64>() * (d * d + 4.0 * d + 2.0)
    }

    /// Scores `n = logits.len() / dim` detections: for each, `(max_i log p(x; G_i), argmax,
    /// all finite)` into `out`, and when asked every class's log-likelihood into `per_class`
    /// (`[n, num_classes]`, `-inf` where a class has no GMM). Allocates nothing.
    pub fn score(
        &mut self,
        logits: &[f32],
        out: &mut [(f32, u32, bool)],
        mut per_class: Option<&mut [f32]>,
    ) {
        let n = out.len();
        debug_assert_eq!(logits.len(), n * self.dim);
        if let Some(pc) = per_class.as_deref_mut() {
            pc.fill(f32::NEG_INFINITY);
        }
        let mut start = 0;
        while start < n {
            let m = CHUNK.min(n - start);
            let rows = &logits[start * self.dim..(start + m) * self.dim];
            let want_pc = per_class.is_some();
            let isa = match self.narrow {
                Some(narrow) if m <= narrow.lanes() => narrow,
                _ => self.isa,
            };
            self.score_chunk(isa, rows, m, want_pc);
            self.emit(
                isa.lanes(),
                start,
                m,
                &mut out[start..start + m],
                per_class.as_deref_mut(),
            );
            start += m;
        }
    }

    /// One 512-bit FMA on an AVX-512 kernel, nothing otherwise. A busy-polling caller runs it
    /// while idle: a core that has not run 512-bit instructions for a while powers their upper
    /// lanes down and runs the next frame's first microseconds at reduced width.
    pub fn keep_warm(&self) {
        #[cfg(target_arch = "x86_64")]
        if self.isa == Isa::Avx512 {
            avx512::keep_warm();
        }
    }

    fn score_chunk(&mut self, isa: Isa, rows: &[f32], m: usize, want_pc: bool) {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512::score_chunk(self, rows, m, want_pc),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2::score_chunk(self, rows, m, want_pc),
            _ => portable::score_chunk(self, rows, m, want_pc),
        }
    }

    /// Copies the chunk's lane results out, row order restored.
    fn emit(
        &self,
        l: usize,
        start: usize,
        m: usize,
        out: &mut [(f32, u32, bool)],
        per_class: Option<&mut [f32]>,
    ) {
        let s = &self.scratch;
        for (r, o) in out.iter_mut().enumerate() {
            let (t, lane) = (r / l, r % l);
            *o = (
                s.best[t * l + lane],
                s.best_class[t * l + lane] as u32,
                s.valid[t * l + lane] != 0.0,
            );
        }
        if let Some(pc) = per_class {
            let nc = self.classes.len();
            for r in 0..m {
                let (t, lane) = (r / l, r % l);
                let row =
                    &mut pc[(start + r) * self.num_classes..(start + r + 1) * self.num_classes];
                for (slot, cls) in self.classes.iter().enumerate() {
                    row[cls.class as usize] = s.class_ll[(t * nc + slot) * l + lane];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gmm::Gmm;
    use crate::model::Model;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// One class of dimension `d` with three components: two close to the mixture mean and one
    /// `far` whitened units away from it in every coordinate (a tight component: precision 4).
    fn three_components(d: usize, far: f64) -> Model {
        let mut means = vec![0.0; 3 * d];
        let mut prec = vec![0.0; 3 * d * d];
        for j in 0..d {
            means[j] = 0.5;
            means[d + j] = -0.5;
            means[2 * d + j] = far / 4.0;
            for c in 0..3 {
                prec[c * d * d + j * d + j] = if c == 2 { 4.0 } else { 1.0 };
            }
        }
        let gmm = Gmm::new(d, vec![0.4, 0.4, 0.2], means, prec).unwrap();
        let base = crate::synthetic::random_model(d - 1, 3, 0);
        let mut meta = base.meta().clone();
        let mut gmms = vec![None; d - 1];
        gmms[0] = Some(gmm);
        for (i, info) in meta.classes.iter_mut().enumerate() {
            info.has_gmm = i == 0;
        }
        Model::new(meta, gmms).unwrap()
    }

    /// Worst |kernel - f64 reference| / bound over points around every component.
    fn worst_error(model: &Model, isa: Isa) -> f64 {
        let d = model.dim();
        let gmm = model.gmms()[0].as_ref().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 96;
        let x: Vec<f32> = (0..n * d)
            .map(|i| (gmm.mean((i / d) % 3)[i % d] + rng.random_range(-1.0..1.0)) as f32)
            .collect();
        let mut kernel = Kernel::with_isa(model, isa).unwrap();
        let mut out = vec![(0.0, 0, false); n];
        kernel.score(&x, &mut out, None);
        out.iter()
            .enumerate()
            .map(|(r, o)| {
                let row: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                let want = gmm.log_likelihood(&row);
                (o.0 as f64 - want).abs() / (1e-3 + 1e-5 * want.abs())
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn far_components_get_their_own_centre() {
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
            if !isa.supported() {
                continue;
            }
            // Both kinds of centre, and a shared centre near the limit, stay well inside the
            // bound.
            for far in [4.0, 7.0, 60.0, 1000.0] {
                let worst = worst_error(&three_components(51, far), isa);
                assert!(worst < 0.2, "{isa:?} far {far}: {worst} of the bound");
            }
            let near = Kernel::with_isa(&three_components(51, 4.0), isa).unwrap();
            assert_eq!(near.classes[0].centre_ends, vec![3]);
            let far = Kernel::with_isa(&three_components(51, 60.0), isa).unwrap();
            assert_eq!(far.classes[0].centre_ends, vec![2, 3]);
        }
    }
}
