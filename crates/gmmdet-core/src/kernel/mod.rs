//! The scoring kernel: every class GMM evaluated for a batch of detections, in f32, from
//! parameters packed once per model. [`Kernel::score`] writes verdicts; the scorer adds only
//! the shape checks and the second core.
//!
//! # Glossary
//!
//! Every term the kernel's code and comments use, defined once:
//!
//! - **lane**: one f32 of a SIMD vector; `L` lanes per vector (16 on AVX-512, 8 on AVX2 and
//!   portable).
//! - **chunk**: up to [`CHUNK`] consecutive detections of a frame, scored together out of the
//!   kernel's scratch; a frame is cut into chunks.
//! - **tile**: `L` detections of a chunk transposed dimension-major (`[dp][L]`): one lane per
//!   detection. A chunk is `m / L` **whole tiles** and, when `m % L > 0`, one **partial tile**.
//! - **dp**: the dimension D padded to whole column blocks (a multiple of 4; zero past D).
//! - **column block**: four consecutive columns `4b..4b + 4` of the precision factor `P`; `P`
//!   is stored block-packed (per block, rows `0..4b + 4`, four floats each) so the triangular
//!   product never multiplies below the diagonal block.
//! - **tile group** (group): up to `Tuning::tiles_per_group` tiles that share one pass over a
//!   component's factor (their accumulators together fill the register file).
//! - **component value**: `log2` of a component's weighted density at a detection,
//!   `const - |(x - mu) P|^2 log2(e) / 2`; a class's log-likelihood is their log-sum-exp.
//! - **detection lanes**: detections as the lanes (`detection_lanes.rs`), the path for whole
//!   tiles.
//! - **component lanes** (**across**): components as the lanes (`component_lanes.rs`), for a
//!   partial tile: each detection streams the model once.
//! - **component group**: `G = L / 4` components interleaved in one lane vector on the
//!   component-lane path (lane `c G + q`: column `c` of the block, component `q`).
//! - **slot**: a component's index in the model numbered class by class, or (**class slot**) a
//!   class's index among the classes that have a GMM.
//! - **home**: a slot's row `class slot * k_max + c` in the partial tile's component values.
//! - **quad**: a partial tile of at most `L / 4` detections spread four lanes each (lane
//!   `4a + c`: detection `a`, column `c`), riding with the first tile group of whole tiles.
//! - **held** / **streamed**: the component-lane product's two loop orders: all column blocks'
//!   accumulators held in registers (small D), or block by block from centred rows in scratch.
//! - **pass**: the detections of a partial tile that share one stream of the model on the
//!   component-lane path (`Tuning::held_pass`, `Tuning::streamed_pass`).
//! - **SPLIT**: on the streamed order, the number of packed rows of a step that accumulate in
//!   separate chains, so a short pass is not bound by FMA latency.
//! - **path**: how a chunk's partial tile is scored ([`plan`]'s table): whole tiles only,
//!   component lanes, quad, or a tile of its own.
//! - **plan**: the one place that chooses the path and the loop widths.
//!
//! # Layout
//!
//! Imports point one way, top to bottom:
//!
//! - `mod.rs` (this file): the public [`Kernel`], [`Isa`], limits; the chunk loop and the
//!   dispatch to one ISA;
//! - `avx512.rs`, `avx2.rs`, `portable.rs`: one [`simd::Simd`] implementation each and its
//!   `#[target_feature]` entry point into the driver;
//! - `driver.rs`: one chunk: transpose, partial tile, classes, log-sum-exp and argmax, verdicts;
//! - `detection_lanes.rs`, `component_lanes.rs`: the two products;
//! - `plan.rs`: the path and the tuning table (with `cache.rs`, the core's L2);
//! - `pack.rs`, `simd.rs`: leaves (the f32 packing and aligned memory; the SIMD vocabulary).
//!
//! Non-finite logits are replaced by 0 in the transpose and their lanes marked invalid, so NaN
//! never reaches the arithmetic and nothing branches on values: the work depends only on D, k
//! and the batch size, and the same frame always scores bit-identically.
//!
//! Error bound against the f64 reference (`Gmm::log_likelihood`): at most
//! 1e-3 + 1e-5 |log-likelihood|, on every path (`tests.rs`).
//!
//! The environment variable `GMMDET_ISA` (`avx512`, `avx2` or `portable`) makes [`Kernel::new`]
//! use that instruction set instead of the best the CPU has (comparisons, docs/performance.md).

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod cache;
mod component_lanes;
mod detection_lanes;
mod driver;
mod pack;
mod plan;
mod portable;
mod simd;
#[cfg(test)]
mod tests;

use crate::model::Model;
use crate::verdict::Verdict;
use driver::{Params, Scratch};

/// Largest component count per class the kernel takes: the model format's own limit.
pub use crate::model::MAX_COMPONENTS;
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
    /// The instruction set [`Kernel::new`] uses: `GMMDET_ISA` when set (refused when this CPU
    /// lacks it, naming the variable), else [`Isa::detect`].
    pub fn chosen() -> Result<Self, KernelError> {
        let Ok(name) = std::env::var("GMMDET_ISA") else {
            return Ok(Isa::detect());
        };
        match Isa::from_name(&name) {
            Some(isa) if isa.supported() => Ok(isa),
            Some(isa) => Err(KernelError::UnsupportedIsa(isa.name())),
            None => Err(KernelError::UnknownIsa(name)),
        }
    }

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
    #[error(
        "GMMDET_ISA={0} asks for a kernel this CPU does not support (unset it, or choose portable)"
    )]
    UnsupportedIsa(&'static str),
    #[error("GMMDET_ISA={0:?} names no kernel (avx512, avx2, portable)")]
    UnknownIsa(String),
}

/// Refuses a logit dimension the kernel cannot take (`fit` checks its training set with it, so
/// that nothing is fitted that could not be scored).
pub fn check_dim(d: usize) -> Result<(), KernelError> {
    match d > MAX_DIM {
        true => Err(KernelError::TooLarge(d)),
        false => Ok(()),
    }
}

/// Precomputed f32 parameters of a whole model and the scratch to score with them.
#[derive(Debug, Clone)]
pub struct Kernel {
    isa: Isa,
    params: Params,
    scratch: Scratch,
}

impl Kernel {
    /// The kernel on [`Isa::chosen`]: the best this CPU has, unless `GMMDET_ISA` says otherwise.
    pub fn new(model: &Model) -> Result<Self, KernelError> {
        Self::with_isa(model, Isa::chosen()?)
    }

    pub fn with_isa(model: &Model, isa: Isa) -> Result<Self, KernelError> {
        if !isa.supported() {
            return Err(KernelError::Unsupported(isa.name()));
        }
        let params = pack_model(model, isa.lanes())?;
        let scratch = Scratch::new(&params, CHUNK / isa.lanes());
        Ok(Self {
            isa,
            params,
            scratch,
        })
    }

    pub fn dim(&self) -> usize {
        self.params.dim
    }
    pub fn num_classes(&self) -> usize {
        self.params.num_classes
    }
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Floating-point operations per detection, as the FMA limit counts them:
    /// `D^2 + 4D + 2` per component (triangular product, squared norm, centring, constants).
    pub fn flops_per_detection(&self) -> f64 {
        let d = self.params.dim as f64;
        let k: f64 = self.params.classes.iter().map(|c| c.k as f64).sum();
        k * (d * d + 4.0 * d + 2.0)
    }

    /// Scores `n = out.len()` detections (`logits`: `[n, dim]`): each verdict's likelihood, best
    /// class and flags ([`Verdict`]; accepted when valid and not below `threshold`, the
    /// predicted class unknown), and when asked every class's log-likelihood into `per_class`
    /// (`[n, num_classes]`, `-inf` where a class has no GMM). Allocates nothing.
    pub fn score(
        &mut self,
        logits: &[f32],
        threshold: f32,
        out: &mut [Verdict],
        mut per_class: Option<&mut [f32]>,
    ) {
        let (n, dim) = (out.len(), self.params.dim);
        debug_assert_eq!(logits.len(), n * dim);
        if let Some(pc) = per_class.as_deref_mut() {
            pc.fill(f32::NEG_INFINITY);
        }
        let want_pc = per_class.is_some();
        for start in (0..n).step_by(CHUNK) {
            let m = CHUNK.min(n - start);
            self.score_chunk(&logits[start * dim..(start + m) * dim], m, want_pc);
            let chunk_out = &mut out[start..start + m];
            self.params.write_verdicts(
                &self.scratch,
                start,
                threshold,
                chunk_out,
                per_class.as_deref_mut(),
            );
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

    /// The one dispatch to an instruction set's entry point.
    fn score_chunk(&mut self, rows: &[f32], m: usize, want_pc: bool) {
        let (p, sc) = (&self.params, &mut self.scratch);
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => avx512::score_chunk(p, sc, rows, m, want_pc),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => avx2::score_chunk(p, sc, rows, m, want_pc),
            _ => portable::score_chunk(p, sc, rows, m, want_pc),
        }
    }
}

/// The model's classes packed for `lanes` lanes, and their plan on this core.
fn pack_model(model: &Model, lanes: usize) -> Result<Params, KernelError> {
    let d = model.dim();
    check_dim(d)?;
    let dp = pack::padded(d);
    let mut classes = Vec::new();
    for (class, g) in model.gmms().iter().enumerate() {
        let Some(g) = g else { continue };
        let k = g.n_components();
        if k > MAX_COMPONENTS {
            return Err(KernelError::TooManyComponents { class, k });
        }
        classes.push(pack::ClassParams::new(class, g, d, dp));
    }
    let k_max = classes.iter().map(|c| c.k).max().unwrap_or(1);
    Ok(Params {
        dim: d,
        dp,
        num_classes: model.num_classes(),
        k_max,
        lanes,
        across: component_lanes::Packing::new(&classes, dp, lanes, k_max),
        plan: plan::Plan::new(&classes, d, dp, lanes),
        classes,
    })
}
