//! numpy's legacy `RandomState` stream (MT19937 seeded by `init_genrand`), for the two draws
//! scikit-learn's k-means++ makes: `choice(n, p)` and `uniform()`. Same seed, same centres, so a
//! gmmdet fit starts where the authors' scikit-learn fit starts.

use rand_mt::Mt;

pub struct NumpyRandomState {
    mt: Mt,
}

impl NumpyRandomState {
    /// `np.random.RandomState(seed)`.
    pub fn new(seed: u32) -> Self {
        Self { mt: Mt::new(seed) }
    }

    /// `random_sample()`: 53 random bits from two 32-bit draws, in [0, 1).
    pub fn random_sample(&mut self) -> f64 {
        let a = (self.mt.next_u32() >> 5) as f64;
        let b = (self.mt.next_u32() >> 6) as f64;
        (a * 67108864.0 + b) / 9007199254740992.0
    }

    /// `choice(n, p=ones(n) / n)`: the cumulative distribution, normalised by its last entry,
    /// searched (side = right) for one uniform draw, with numpy's rounding.
    pub fn choice_uniform(&mut self, n: usize) -> usize {
        let p = 1.0 / n as f64;
        let mut total = 0.0;
        let cdf: Vec<f64> = (0..n)
            .map(|_| {
                total += p;
                total
            })
            .collect();
        let last = cdf[n - 1];
        let u = self.random_sample();
        cdf.partition_point(|&c| c / last <= u).min(n - 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_numpy_random_state() {
        // np.random.RandomState(0).random_sample(3)
        let mut r = NumpyRandomState::new(0);
        assert_eq!(r.random_sample(), 0.5488135039273248);
        assert_eq!(r.random_sample(), 0.7151893663724195);
        assert_eq!(r.random_sample(), 0.6027633760716439);
        // np.random.RandomState(0).choice(10, p=np.ones(10) / 10) == 5
        assert_eq!(NumpyRandomState::new(0).choice_uniform(10), 5);
        // np.random.RandomState(42).random_sample()
        assert_eq!(
            NumpyRandomState::new(42).random_sample(),
            0.3745401188473625
        );
    }
}
