//! The scoring kernel: every class GMM evaluated for a batch of detections, in f32, from
//! parameters packed once per model.
//!
//! Detections are the SIMD lanes. A batch is cut into chunks of up to [`CHUNK`] detections,
//! transposed once into tiles of `L` lanes (dimension-major, one gather per dimension), and every
//! component streams all tiles of the chunk while its parameters stay in L1. Per component and
//! group of up to six tiles: centre (`d_i = x_i - mu_i`, row by row inside the column block
//! that first needs it, so the centring overlaps the FMAs), the upper-triangular product
//! `y = d P` in column blocks of 4 (P stored
//! block-packed and zero-padded, the FMAs only where P can be non-zero: none on the diagonal
//! blocks' lower halves or past D, so the work depends only on D, k and the batch size),
//! `maha = |y|^2`; then a branch-free log-sum-exp over components (in base 2) and an argmax over
//! classes by compare-and-blend. Non-finite logits are replaced by 0 in the transpose and their
//! lanes marked invalid, so NaN never reaches the arithmetic and nothing branches on values.
//!
//! A chunk's last, partial tile (a whole 1-detection frame, or the 4 left over from 100) would
//! pay for `L` lanes; when it is cheaper (a choice that depends on the frame size and the model
//! only) its detections are scored with components as the lanes instead (`leftover.rs`), else,
//! up to `L / 4` of them after whole tiles, as a quad riding with the first tile group: one
//! vector of four columns per detection (see `Partial`). These sum in different orders, so a
//! row's result can differ in its last bits between a frame where it falls in a partial tile
//! and one where it does not (well inside the bound below); the same frame always scores
//! bit-identically.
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
pub(crate) mod cache;
mod leftover;
mod portable;

use crate::model::Model;

/// Largest component count per class the kernel takes (the authors use at most 15).
pub const MAX_COMPONENTS: usize = 64;
/// Largest logit dimension (LVIS has 1204 with background).
pub const MAX_DIM: usize = 4096;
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
    #[error("logit dimension {0} is larger than the scorer's limit of {MAX_DIM}")]
    TooLarge(usize),
    #[error("this CPU does not support the {0} kernel")]
    Unsupported(&'static str),
}

/// Refuses a logit dimension the kernel cannot take (`fit` checks its training set with it, so
/// that nothing is fitted that could not be scored).
pub fn check_dim(d: usize) -> Result<(), KernelError> {
    match d > MAX_DIM {
        true => Err(KernelError::TooLarge(d)),
        false => Ok(()),
    }
}

/// One class's components.
#[derive(Debug, Clone)]
pub(crate) struct ClassParams {
    pub class: u32,
    pub k: usize,
    /// `[k, dp]`, zero-padded.
    pub means: Vec<f32>,
    /// Per component, [`packed_len`] floats: for column block b (columns 4b..4b+4), rows
    /// 0..4b+4, four values `P[i][4b..4b+4]` each (zero below the diagonal and past D).
    pub chol: Vec<f32>,
    /// `(ln pi_c + sum ln diag P_c - D/2 ln 2pi) log2 e`, rounded to f32 once from f64: the
    /// component values are kept in base 2 (`log2 N`), so the log-sum-exp's range reduction is
    /// exact.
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
/// they did, and the triangular product's loop ran about 15% slower (the kernel bench's
/// `loop_shape` rows).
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

/// How a chunk's partial tile (its last `m % L` detections) is scored: a choice that depends
/// on the frame size and the model only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Partial {
    /// The chunk is whole tiles.
    None,
    /// With components as the lanes (`leftover.rs`), where that is cheaper.
    ComponentLanes,
    /// Else, of at most `L / 4` detections after whole tiles, with the first group of them as
    /// a quad (a lane vector of four columns for each detection): one FMA per packed row
    /// while the component's factor is in L1 for the whole tiles anyway, a quarter of a
    /// tile's. (Against the component-lane path with its packing in L2, as for the VOC-sized
    /// models at 97-104 detections, 2-6% slower: their short column blocks weigh the quad's
    /// centring and per-component sum more; so that path keeps those frames.)
    Quad,
    /// As a tile of its own.
    Tile,
}

/// Scratch memory for one chunk, allocated once with the kernel.
#[derive(Debug, Clone)]
pub(crate) struct Scratch {
    /// Transposed chunk: `[tile][dp][L]`.
    pub xt: Lines,
    /// One tile group (and its quad) centred on a component's mean: `[dp][tile in group][L]`;
    /// on the component-lane path up to eight detections centred on a group's means,
    /// `[dp][det][L]`.
    pub d: Lines,
    /// The partial tile as a quad: `[dp][L]`.
    pub quad: Lines,
    /// Component values: `[tile][k_max][L]`.
    pub comp: Lines,
    /// Component values of a partial tile scored apart from the whole tiles (with components
    /// as lanes, or as a quad): `[class slot][k_max][L]`, lane = detection.
    pub leftover: Lines,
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
    /// The same components packed for the component-lane path.
    pub(crate) leftover: leftover::Params,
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
        check_dim(d)?;
        let dp = padded(d);
        let half_log_2pi = 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        let mut classes = Vec::new();
        for (class, g) in model.gmms().iter().enumerate() {
            let Some(g) = g else { continue };
            let k = g.n_components();
            if k > MAX_COMPONENTS {
                return Err(KernelError::TooManyComponents { class, k });
            }
            let mut means = vec![0f32; k * dp];
            let mut chol = Vec::with_capacity(k * packed_len(dp));
            let mut consts = Vec::with_capacity(k);
            for c in 0..k {
                for (m, &v) in means[c * dp..c * dp + d].iter_mut().zip(g.mean(c)) {
                    *m = v as f32;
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
                consts.push(
                    ((g.weights()[c].ln() + log_det - half_log_2pi) * std::f64::consts::LOG2_E)
                        as f32,
                );
            }
            classes.push(ClassParams {
                class: class as u32,
                k,
                means,
                chol,
                consts,
            });
        }
        let k_max = classes.iter().map(|c| c.k).max().unwrap_or(1);
        let l = isa.lanes();
        let leftover = leftover::Params::new(&classes, d, dp, l, k_max, cache::core_l2());
        let tiles = CHUNK / l;
        let scratch = Scratch {
            xt: Lines::zeroed(tiles * dp * l),
            d: Lines::zeroed(8 * dp * l),
            quad: Lines::zeroed(dp * l),
            comp: Lines::zeroed(tiles * k_max * l),
            leftover: Lines::zeroed(classes.len() * k_max * l),
            best: Lines::zeroed(tiles * l),
            best_class: Lines::zeroed(tiles * l),
            valid: Lines::zeroed(tiles * l),
            class_ll: Lines::zeroed(tiles * classes.len() * l),
        };
        Ok(Self {
            dim: d,
            dp,
            num_classes: model.num_classes(),
            k_max,
            classes,
            isa,
            leftover,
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

    /// How a chunk of `m` detections scores its partial tile.
    pub(crate) fn partial(&self, m: usize) -> Partial {
        let l = self.isa.lanes();
        let rest = m % l;
        if rest == 0 {
            Partial::None
        } else if self.leftover.takes(m) {
            Partial::ComponentLanes
        } else if m > l && rest <= l / 4 {
            Partial::Quad
        } else {
            Partial::Tile
        }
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
            self.score_chunk(rows, m, want_pc);
            self.emit(
                start,
                m,
                &mut out[start..start + m],
                per_class.as_deref_mut(),
            );
            start += m;
        }
    }

    /// One FMA at the kernel's vector width (none on the portable path). A busy-polling caller
    /// runs it while idle: a core that has not run wide vector instructions for a while powers
    /// their upper lanes down and runs the next frame's first microseconds slowly.
    pub fn keep_warm(&self) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512::keep_warm(),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2::keep_warm(),
            _ => {}
        }
    }

    fn score_chunk(&mut self, rows: &[f32], m: usize, want_pc: bool) {
        match self.isa {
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
        start: usize,
        m: usize,
        out: &mut [(f32, u32, bool)],
        per_class: Option<&mut [f32]>,
    ) {
        let s = &self.scratch;
        let l = self.isa.lanes();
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
