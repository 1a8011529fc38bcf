//! Quality of service of the two legs. Every gmmdet process opens the services with these same
//! values (iceoryx2 refuses an opener that asks for more than the creator set), so whoever starts
//! first, detector or scorer, creates them alike.
//!
//! Defaults never block the scorer: overflow drops the oldest sample of a full subscriber queue,
//! and every verdict carries a sequence number so the subscriber counts what it lost.

use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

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

impl Qos {
    /// Most detectors, and most verdict subscribers, a service may be set up for: each leg's
    /// nodes (`max_nodes`) must also hold the scorer, a standby scorer and monitors.
    pub const MAX_PORTS: usize = 48;
    /// Most batches a subscriber queue may hold: shared memory grows with queue x subscribers.
    pub const MAX_BUFFER: usize = 256;

    /// Refuses values iceoryx2 would fail on or that would reserve unbounded shared memory.
    pub fn check(&self) -> Result<(), IpcError> {
        let range = |what: &'static str, v: usize, max: usize| {
            if (1..=max).contains(&v) {
                Ok(())
            } else {
                Err(IpcError::Qos(format!(
                    "{what} must be in 1..={max}, got {v}"
                )))
            }
        };
        range("max detectors", self.max_detectors, Self::MAX_PORTS)?;
        range(
            "max verdict subscribers",
            self.max_verdict_subscribers,
            Self::MAX_PORTS,
        )?;
        range("buffer", self.buffer, Self::MAX_BUFFER)?;
        range(
            "max nodes",
            self.max_nodes,
            Self::MAX_PORTS + LOGIT_SUBSCRIBERS + VERDICT_PUBLISHERS + 10,
        )
    }
}

/// Ports the scorer's side holds on a leg: on `NAME/logits` the scorer, a standby or a
/// restarted scorer overlapping the one it replaces, a monitor, and a relay to other hosts
/// (`gmmdet-tunnel`: its bridge and its wake-up listener); on `NAME/verdicts` the scorer, its
/// successor, and a relay and its successor (a relay publishes what it receives).
const LOGIT_SUBSCRIBERS: usize = 6;
const VERDICT_PUBLISHERS: usize = 4;

pub type LogitService = publish_subscribe::PortFactory<ipc::Service, [Word], LogitBatchHeader>;
pub type VerdictService = publish_subscribe::PortFactory<ipc::Service, [Word], VerdictBatchHeader>;
pub type EventService = event::PortFactory<ipc::Service>;
pub type ControlService = request_response::PortFactory<ipc::Service, [u8], (), [u8], ()>;

/// Control clients (`gmmdet status`, `gmmdet reload`, monitors) at once, and servers: a scorer,
/// and one that replaces it before the old one's port is gone.
const CONTROL_CLIENTS: usize = 16;
const CONTROL_SERVERS: usize = 2;

impl Qos {
    pub fn logits(
        &self,
        node: &Node<ipc::Service>,
        base: &str,
    ) -> Result<(LogitService, EventService), IpcError> {
        self.check()?;
        open(
            node,
            &service_name(base, "logits")?,
            self.max_detectors,
            LOGIT_SUBSCRIBERS,
            self,
        )
    }

    pub fn verdicts(
        &self,
        node: &Node<ipc::Service>,
        base: &str,
    ) -> Result<(VerdictService, EventService), IpcError> {
        self.check()?;
        open(
            node,
            &service_name(base, "verdicts")?,
            VERDICT_PUBLISHERS,
            self.max_verdict_subscribers,
            self,
        )
    }
}

impl Qos {
    /// `NAME/control`: created only by the scorer (`create`), opened by its clients, which get
    /// [`IpcError::ControlMissing`] while no scorer has created it.
    pub fn control(
        &self,
        node: &Node<ipc::Service>,
        base: &str,
        create: bool,
    ) -> Result<ControlService, IpcError> {
        self.check()?;
        let name = service_name(base, "control")?;
        let builder = node
            .service_builder(&name)
            .request_response::<[u8], [u8]>()
            .max_clients(CONTROL_CLIENTS)
            .max_servers(CONTROL_SERVERS)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .max_nodes(self.max_nodes);
        if create {
            builder
                .open_or_create()
                .map_err(iox_with(|| format!("opening {name}")))
        } else {
            builder.open().map_err(|e| {
                if missing(&e) {
                    IpcError::ControlMissing
                } else {
                    IpcError::Iceoryx {
                        what: format!("opening {name}"),
                        cause: format!("{e:?}"),
                    }
                }
            })
        }
    }
}

/// Whether an open failed only because no scorer has created the service (yet).
fn missing(e: &RequestResponseOpenError) -> bool {
    matches!(
        e,
        RequestResponseOpenError::DoesNotExist | RequestResponseOpenError::Interrupt
    )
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
