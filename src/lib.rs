pub mod data;
pub mod dataset;
pub mod eval;
pub mod fit;
pub mod gmm;
pub mod ipc;
pub mod kernel;
pub mod model;
pub mod monitor;
pub mod output;
pub mod scorer;
pub mod signals;
pub mod synthetic;
pub mod verdict;

pub use model::Model;
pub use scorer::Scorer;
pub use verdict::Verdict;
