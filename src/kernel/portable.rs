//! Portable scalar kernel: the same arithmetic on every CPU.

use super::{packed_len, Kernel, MAX_COMPONENTS, MAX_DIM};

pub(super) fn score_row(
    kernel: &Kernel,
    x: &[f32],
    mut per_class: Option<&mut [f32]>,
) -> (f32, u32) {
    let d = kernel.dim;
    let plen = packed_len(d);
    if let Some(pc) = per_class.as_deref_mut() {
        pc.fill(f32::NEG_INFINITY);
    }
    let mut best = (
        f32::NEG_INFINITY,
        kernel.classes.first().map_or(0, |c| c.class),
    );
    let mut comp = [0f32; MAX_COMPONENTS];
    let mut diff = [0f32; MAX_DIM];
    for cls in &kernel.classes {
        for (c, slot) in comp[..cls.k].iter_mut().enumerate() {
            let mu = &cls.means[c * d..(c + 1) * d];
            let chol = &cls.chol[c * plen..(c + 1) * plen];
            let mut maha = 0f32;
            let mut off = 0;
            for j in 0..d {
                diff[j] = x[j] - mu[j];
                let col = &chol[off..off + j + 1];
                let y: f32 = col.iter().zip(&diff[..=j]).map(|(p, v)| p * v).sum();
                maha += y * y;
                off += j + 1;
            }
            *slot = cls.consts[c] - 0.5 * maha;
        }
        let v = &comp[..cls.k];
        let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let ll = m + v.iter().map(|&a| (a - m).exp()).sum::<f32>().ln();
        if let Some(pc) = per_class.as_deref_mut() {
            pc[cls.class as usize] = ll;
        }
        // Strictly greater: the first class wins ties, as the reference does.
        if ll > best.0 {
            best = (ll, cls.class);
        }
    }
    best
}
