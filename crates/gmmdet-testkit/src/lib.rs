//! The dev-only test kit of gmmdet's tests and benches: what drives real processes, in one place.
//!
//! - [`child`]: a child process whose stdout lines arrive on a channel and whose stderr can be
//!   kept, with [`ready`]'s one parser of the `ready:` line every gmmdet process prints when it
//!   can be used, and [`serve`]: a `gmmdet serve` child as the tests start it.
//! - [`names`] and [`wait`]: service names no other test uses, and polling with a deadline.
//! - [`traffic`]: one frame published, one round trip through a scorer.
//! - [`frames`]: the benches' pool of synthetic frames and their latency histograms.
//! - [`machine`], [`results`] and [`options`]: the machine a result was measured on, the dated
//!   run directory results are written to (atomically), and the benches' shared flags.
//!
//! Not published: nothing here is part of gmmdet's interface.

pub mod child;
pub mod frames;
pub mod machine;
pub mod names;
pub mod options;
pub mod ready;
pub mod results;
pub mod serve;
pub mod traffic;
pub mod wait;

pub use child::{gmmdet_bin, Child, ChildError, Stderr};
pub use names::unique_service;
pub use ready::Ready;
pub use serve::ServeProcess;
pub use traffic::{publish_one, round_trip};
pub use wait::wait_until;
