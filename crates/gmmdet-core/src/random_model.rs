//! A model of random but valid parameters, for the tests and benchmarks that need a model's
//! shape rather than a fit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::gmm::Gmm;
use crate::model::{ClassInfo, Head, Model, ModelMeta, FORMAT_VERSION};

/// Where class `c`'s logit sits (`+ANCHOR` on its own column, `-ANCHOR` elsewhere), here and in
/// the synthetic detector of the toolkit.
pub const ANCHOR: f64 = 5.0;

/// A model with random but valid parameters: `classes` known classes, softmax head
/// (D = classes + 1), `k` components each, means near the class anchors. For benchmarks and
/// tests that need a model's shape, not a fit.
pub fn random_model(classes: usize, k: usize, seed: u64) -> Model {
    let d = classes + 1;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let gmms: Vec<Option<Gmm>> = (0..classes)
        .map(|c| {
            let raw: Vec<f64> = (0..k).map(|_| rng.random_range(0.2..1.0)).collect();
            let sum: f64 = raw.iter().sum();
            let means = (0..k * d)
                .map(|i| if i % d == c { ANCHOR } else { -ANCHOR } + rng.random_range(-1.0..1.0))
                .collect();
            let mut prec = vec![0.0; k * d * d];
            for comp in 0..k {
                for i in 0..d {
                    for j in i..d {
                        prec[comp * d * d + i * d + j] = if i == j {
                            rng.random_range(0.5..3.0)
                        } else {
                            rng.random_range(-0.3..0.3)
                        };
                    }
                }
            }
            Some(
                Gmm::new(d, raw.iter().map(|w| w / sum).collect(), means, prec)
                    .expect("valid by construction"),
            )
        })
        .collect();
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        head: Head::Softmax,
        dim: d,
        num_classes: classes,
        classes: vec![
            ClassInfo {
                name: None,
                has_gmm: true,
                n_correct: None,
                n_fit: None,
                fit_set: None
            };
            classes
        ],
        components: Some(k),
        fit: None,
        selection: vec![],
        threshold: None,
        producer: "gmmdet synthetic::random_model".into(),
    };
    Model::new(meta, gmms).expect("consistent by construction")
}
