//! Quality of service of the two legs. Every gmmdet process opens the services with these same
//! values (iceoryx2 refuses an opener that asks for more than the creator set), so whoever starts
//! first, detector or scorer, creates them alike.
//!
//! Defaults never block the scorer: overflow drops the oldest sample of a full subscriber queue,
//! and every verdict carries a sequence number so the subscriber counts what it lost.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::schema::{LogitBatchHeader, VerdictBatchHeader, Word};
use super::{iox_with, service_name, IpcError};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Detectors that may publish logits at once.
    pub max_detectors: usize,
    /// Verdict subscribers at once (planners, loggers, monitors).
    pub max_verdict_subscribers: usize,
    /// Samples a subscriber queue holds before the oldest is dropped.
    pub buffer: usize,
    /// Nodes that may share a service.
    pub max_nodes: usize,
}

impl Default for Qos {
    fn default() -> Self {
        Self {
            max_detectors: 8,
            max_verdict_subscribers: 16,
            buffer: 16,
            max_nodes: 64,
        }
    }
}

/// Scorers per service: a restarted scorer may overlap the one it replaces, and a monitor may
/// listen to the logits.
const LOGIT_SUBSCRIBERS: usize = 4;
const VERDICT_PUBLISHERS: usize = 2;

pub(crate) type LogitService =
    publish_subscribe::PortFactory<ipc::Service, [Word], LogitBatchHeader>;
pub(crate) type VerdictService =
    publish_subscribe::PortFactory<ipc::Service, [Word], VerdictBatchHeader>;
pub(crate) type EventService = event::PortFactory<ipc::Service>;

impl Qos {
    pub(crate) fn logits(
        &self,
        node: &Node<ipc::Service>,
        base: &str,
    ) -> Result<(LogitService, EventService), IpcError> {
        open(
            node,
            &service_name(base, "logits")?,
            self.max_detectors,
            LOGIT_SUBSCRIBERS,
            self,
        )
    }

    pub(crate) fn verdicts(
        &self,
        node: &Node<ipc::Service>,
        base: &str,
    ) -> Result<(VerdictService, EventService), IpcError> {
        open(
            node,
            &service_name(base, "verdicts")?,
            VERDICT_PUBLISHERS,
            self.max_verdict_subscribers,
            self,
        )
    }
}

/// One leg: the publish-subscribe service with user header `H`, and its event service.
type Leg<H> = (
    publish_subscribe::PortFactory<ipc::Service, [Word], H>,
    EventService,
);

fn open<H: std::fmt::Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    publishers: usize,
    subscribers: usize,
    qos: &Qos,
) -> Result<Leg<H>, IpcError> {
    let ps = node
        .service_builder(name)
        .publish_subscribe::<[Word]>()
        .user_header::<H>()
        .max_publishers(publishers)
        .max_subscribers(subscribers)
        .subscriber_max_buffer_size(qos.buffer)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(qos.max_nodes)
        .open_or_create()
        .map_err(iox_with(|| format!("opening {name}")))?;
    let ev = node
        .service_builder(name)
        .event()
        .max_notifiers(publishers)
        .max_listeners(subscribers)
        .max_nodes(qos.max_nodes)
        .open_or_create()
        .map_err(iox_with(|| format!("opening event {name}")))?;
    Ok((ps, ev))
}
