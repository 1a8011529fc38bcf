//! gmmdet's scorer service, `gmmdet serve`: logit batches in over iceoryx2, every class GMM
//! scored, verdict batches out to any number of subscribers.
//!
//! The hot loop ([`Server`]) takes a batch, runs the one pure batch step ([`batch`]: verdicts,
//! header and counts from the payload), publishes, and counts ([`live`]). Beside it: reload and
//! status on the control thread ([`control`]), one scorer per service ([`ScorerLock`]), the
//! wake-up policy ([`pacing`]), the optional harvest of scored batches ([`harvest`]) and the
//! Prometheus endpoint ([`metrics`]).

pub mod batch;
mod control;
mod exclusive;
pub mod harvest;
pub mod live;
pub mod metrics;
mod pacing;
mod serve;

pub use batch::{BatchCounts, BatchPlan, BatchScorer};
pub use exclusive::ScorerLock;
pub use live::{LiveStats, ModelRecipe, ReloadError, ServeTotals};
pub use serve::{ServeOptions, Server, WaitMode};

/// What can stop the scorer service from starting or running.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Ipc(#[from] gmmdet_ipc::IpcError),
    #[error("service {service:?} already has a live scorer ({}); stop it first, or start this one with --standby to take over when it exits (lock {})",
        pid.map_or("pid unknown".to_string(), |p| format!("pid {p}")), lock.display())]
    ScorerLive {
        service: String,
        pid: Option<u32>,
        lock: std::path::PathBuf,
    },
    #[error("scorer lock {}: {cause}", path.display())]
    Lock {
        path: std::path::PathBuf,
        cause: String,
    },
    /// The model could not be packed for the kernel.
    #[error(transparent)]
    Model(#[from] ReloadError),
    #[error("harvest: {0}")]
    Harvest(#[from] harvest::HarvestError),
    #[error("control service: {0}")]
    Control(String),
    #[error(
        "{0} is a bench hook: it needs a build with the `hooks` feature (`cargo bench` builds one)"
    )]
    NoHooks(&'static str),
}
