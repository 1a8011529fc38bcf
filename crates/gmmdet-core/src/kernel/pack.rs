//! The model's parameters in f32, packed once per model for the detection-lane product, and the
//! cache-line-aligned memory every packing and scratch buffer lives in (a leaf: it imports
//! nothing from the kernel).

use crate::gmm::Gmm;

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

impl ClassParams {
    /// Class `class`'s GMM `g` (dimension `d`) packed for a padded dimension `dp`.
    pub(crate) fn new(class: usize, g: &Gmm, d: usize, dp: usize) -> Self {
        let k = g.n_components();
        let half_log_2pi = 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        let mut means = vec![0f32; k * dp];
        let mut chol = Vec::with_capacity(k * packed_len(dp));
        let mut consts = Vec::with_capacity(k);
        for c in 0..k {
            for (m, &v) in means[c * dp..c * dp + d].iter_mut().zip(g.mean(c)) {
                *m = v as f32;
            }
            let p = g.precision_cholesky(c);
            pack_factor(p, d, dp, &mut chol);
            let log_det: f64 = (0..d).map(|j| p[j * d + j].ln()).sum();
            consts.push(
                ((g.weights()[c].ln() + log_det - half_log_2pi) * std::f64::consts::LOG2_E) as f32,
            );
        }
        Self {
            class: class as u32,
            k,
            means,
            chol,
            consts,
        }
    }
}

/// Appends the upper-triangular `d x d` factor `p` (row-major) block-packed: column block by
/// column block, rows `0..4b + 4`, four columns each, zero below the diagonal and past `d`.
fn pack_factor(p: &[f64], d: usize, dp: usize, chol: &mut Vec<f32>) {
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
/// multiple of its width, so no vector load splits a line (with `Vec<f32>`'s 16-byte alignment
/// they did, and the triangular product slowed: docs/performance.md, `loop_shape`).
#[derive(Debug, Clone)]
pub(crate) struct Lines(Vec<Line>);

impl Lines {
    pub(crate) fn zeroed(len: usize) -> Self {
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
