//! gmmdet's transport: logit batches in and verdict batches out over iceoryx2 shared memory, in
//! gmmdet's private domain.
//!
//! For a service NAME there are two publish-subscribe services, `NAME/logits` and
//! `NAME/verdicts`, each paired with an event service of the same name that publishers notify
//! after sending, so readers can sleep in a WaitSet instead of polling. A third,
//! request-response service `NAME/control` answers status and reload requests ([`control`]).
//!
//! Here: the wire contract ([`schema`]), the domain and its node ([`domain`], [`node`]), the
//! services' settings ([`qos`]), the detector's [`DetectorPublisher`], the consumer's
//! [`VerdictSubscriber`], the control client ([`control`]), the [`monitor`], and what a relay
//! across hosts needs ([`relay`]). The scorer that answers is the `gmmdet-serve` crate.

pub mod control;
pub mod detectors;
pub mod domain;
pub mod monitor;
mod publisher;
pub mod qos;
pub mod relay;
pub mod schema;
pub mod signals;
mod subscriber;
mod wait;

pub use control::{ReloadReply, Status};
pub use domain::Domain;
pub use publisher::{DetectorPublisher, Frame, LoanedFrame};
pub use qos::Qos;
pub use subscriber::{Received, VerdictBatch, VerdictSubscriber};
pub use wait::SignalPolicy;

use iceoryx2::prelude::*;

/// Transport failures, each with the iceoryx2 cause as text.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2: {what}: {cause}")]
    Iceoryx { what: String, cause: String },
    #[error("invalid service name {0:?}")]
    ServiceName(String),
    #[error("{0}")]
    Frame(String),
    #[error("iceoryx2 domain: {0}")]
    Domain(String),
    #[error("quality of service: {0}")]
    Qos(String),
    #[error("control service: {0}")]
    Control(String),
    #[error("no scorer has opened the control service")]
    ControlMissing,
    #[error(transparent)]
    Signals(#[from] signals::SignalError),
}

/// Maps an iceoryx2 error, building the message only on failure (this runs on the hot path).
pub fn iox<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> IpcError {
    move |e| IpcError::Iceoryx {
        what: what.to_string(),
        cause: format!("{e:?}"),
    }
}

/// [`iox`] with a message made on failure.
pub fn iox_with<E: std::fmt::Debug>(what: impl FnOnce() -> String) -> impl FnOnce(E) -> IpcError {
    move |e| IpcError::Iceoryx {
        what: what(),
        cause: format!("{e:?}"),
    }
}

/// `NAME/logits` or `NAME/verdicts`.
pub fn service_name(base: &str, leg: &str) -> Result<ServiceName, IpcError> {
    let s = format!("{base}/{leg}");
    ServiceName::new(&s).map_err(|_| IpcError::ServiceName(s))
}

/// A node in this process's [`Domain`].
pub fn node(name: &str) -> Result<Node<ipc::Service>, IpcError> {
    node_with(name, SignalHandlingMode::HandleTerminationRequests)
}

/// [`node`] with iceoryx2's signal handling chosen: `Disabled` keeps `Node::wait` from
/// installing iceoryx2's SIGINT/SIGTERM handler (for hosts that keep their own).
pub fn node_with(name: &str, signals: SignalHandlingMode) -> Result<Node<ipc::Service>, IpcError> {
    let domain = Domain::get()?;
    domain.prepare_node()?;
    let name = NodeName::new(name).map_err(|_| IpcError::ServiceName(name.into()))?;
    let node = NodeBuilder::new()
        .name(&name)
        .config(domain.config())
        .signal_handling_mode(signals)
        .create::<ipc::Service>()
        .map_err(iox("creating a node"))?;
    domain.close_node_counter();
    Ok(node)
}

/// CLOCK_MONOTONIC in nanoseconds: the clock every timestamp in the schema uses (Python's
/// `time.monotonic_ns()`, C's `clock_gettime(CLOCK_MONOTONIC)`); read through the C library,
/// which takes it from the vDSO without a syscall. (Not rustix's own vDSO reader: it parses the
/// vDSO's ELF image itself, which faults under valgrind, where a C host of the C ABI runs its
/// memory checks.)
pub fn monotonic_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid, writable timespec; CLOCK_MONOTONIC exists on every Linux, so the
    // call cannot fail (and on failure `t` stays 0, still a valid value).
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// Quiets iceoryx2's own logger unless IOX2_LOG_LEVEL says otherwise (it warns on every start
/// when no config file exists).
pub fn quiet_iceoryx_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}
