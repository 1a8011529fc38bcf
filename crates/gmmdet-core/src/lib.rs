//! gmmdet's core: the GMM-Det method as arithmetic, with no transport and no I/O besides the
//! model file.
//!
//! One Gaussian mixture per known class ([`gmm`]: EM, k-means, Cholesky) is fitted to a
//! detector's logit vectors; a detection is accepted when its best class log-likelihood reaches
//! the threshold. [`kernel`] scores every class GMM with one SIMD code path per ISA, [`Scorer`]
//! turns scores into [`Verdict`]s, [`model`] is the safetensors model file, [`output`] writes
//! every file atomically. The method as implemented is `docs/method.md`.

pub mod frame;
pub mod gmm;
pub mod kernel;
pub mod model;
pub mod output;
pub mod random_model;
pub mod scorer;
pub mod verdict;

pub use frame::Frame;
pub use model::Model;
pub use random_model::random_model;
pub use scorer::Scorer;
pub use verdict::Verdict;
