pub mod data;
pub mod gmm;
