//! Carries a gmmdet service between hosts over iceoryx2's own Zenoh tunnel.
//!
//! iceoryx2 is host-local: its shared memory reaches the processes of one machine. Across
//! hosts its maintainers' engine is the link tunnel (`iceoryx2-link-tunnel`) over a Zenoh
//! carrier, which iceoryx2's CLI `iox2-link-tunnel-zenoh` also runs. `gmmdet-tunnel` runs that
//! same engine for one gmmdet service, with what a robot needs on top:
//!
//! - the service's own iceoryx2 domain (gmmdet's private per-user root and prefix), found as
//!   every gmmdet process finds it ([`gmmdet_ipc::Domain`]);
//! - only `NAME/verdicts` (and `NAME/logits` when asked) cross the network, each with its event
//!   service, so a remote subscriber sleeps in a WaitSet as a local one does;
//! - the legs held open with gmmdet's settings ([`gmmdet_ipc::relay`]), so a subscriber on a
//!   remote host opens the mirror the tunnel made;
//! - nothing listens on the network and no multicast scouting runs unless asked ([`network`]);
//! - woken by every batch on a carried leg and by the carrier, not by a poll period.
//!
//! Loss stays visible where a client looks for it: a verdict batch the network loses is a gap
//! in the scorer's sequence numbers, which the remote subscriber counts, and a logit batch is a
//! gap in its detector's frame ids, which the scorer counts.

pub mod network;
mod tunnel;

pub use network::Network;
pub use tunnel::{GmmdetTunnel, TunnelOptions, TunnelTotals};

/// Why the tunnel could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum TunnelError {
    #[error("--zenoh-config {path}: {cause}")]
    ZenohConfigFile { path: String, cause: String },
    #[error("--zenoh-config {path}: {what} are set with --listen and --connect, not in the file")]
    EndpointsInFile { path: String, what: &'static str },
    #[error("--{flag} {value:?}: {cause}")]
    Endpoint {
        flag: &'static str,
        value: String,
        cause: String,
    },
    #[error("zenoh configuration {key}: {cause}")]
    ZenohSetting { key: &'static str, cause: String },
    #[error("opening the zenoh session: {0}")]
    Session(String),
    #[error("tunnel: {what}: {cause}")]
    Link { what: &'static str, cause: String },
    #[error("service {service:?} already has a tunnel on this host ({}); one per host and service, or every batch would cross twice (lock {})",
        pid.map_or("pid unknown".to_string(), |p| format!("pid {p}")), lock.display())]
    TunnelLive {
        service: String,
        pid: Option<u32>,
        lock: std::path::PathBuf,
    },
    #[error(transparent)]
    Ipc(#[from] gmmdet_ipc::IpcError),
    #[error(transparent)]
    Lock(#[from] gmmdet_serve::ServeError),
}
