//! What a relay of a service to other hosts (`gmmdet-tunnel`, over iceoryx2's Zenoh tunnel)
//! needs from the transport: the names of the legs it carries, a node in gmmdet's domain, and
//! the legs held open with gmmdet's settings.
//!
//! iceoryx2's tunnel mirrors a service it learns of from a peer with the iceoryx2 defaults of
//! the local configuration (8 subscribers, a queue of 2, 20 nodes, ...), and a gmmdet process
//! that opens the mirror afterwards is refused for asking more than its creator set. A relay
//! that holds its legs from its start creates them as any gmmdet process would; the mirror then
//! opens what exists, asking for less.

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

use super::qos::{EventService, LogitService, VerdictService};
use super::{iox, service_name, IpcError, Qos};

/// One of a service's two publish-subscribe legs (each with its event service of the same name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Leg {
    /// `NAME/logits`: detectors to the scorer.
    Logits,
    /// `NAME/verdicts`: the scorer to its subscribers.
    Verdicts,
}

impl Leg {
    /// The leg's iceoryx2 service name for the service `base` (`base/logits`, `base/verdicts`).
    pub fn service_name(self, base: &str) -> Result<ServiceName, IpcError> {
        service_name(
            base,
            match self {
                Leg::Logits => "logits",
                Leg::Verdicts => "verdicts",
            },
        )
    }
}

/// A node in this process's [`Domain`](super::Domain), with iceoryx2's termination handling
/// (the relay's WaitSet wakes on SIGINT and SIGTERM).
pub fn relay_node(name: &str) -> Result<Node<ipc::Service>, IpcError> {
    super::node(name)
}

/// A leg held open: while it lives the leg exists with gmmdet's settings.
pub struct HeldLeg {
    _service: Held,
    event: EventService,
}

/// Held for its lifetime only: dropping it closes the service's last port factory here.
#[allow(dead_code)]
enum Held {
    Logits(LogitService),
    Verdicts(VerdictService),
}

impl Qos {
    /// Opens (or creates) `leg` of `base` on `node` with these settings, as every gmmdet process
    /// does, and keeps it open.
    pub fn hold(
        &self,
        node: &Node<ipc::Service>,
        base: &str,
        leg: Leg,
    ) -> Result<HeldLeg, IpcError> {
        let (service, event) = match leg {
            Leg::Logits => {
                let (ps, ev) = self.logits(node, base)?;
                (Held::Logits(ps), ev)
            }
            Leg::Verdicts => {
                let (ps, ev) = self.verdicts(node, base)?;
                (Held::Verdicts(ps), ev)
            }
        };
        Ok(HeldLeg {
            _service: service,
            event,
        })
    }
}

impl HeldLeg {
    /// A listener on the leg's event service, notified after every batch sent on it.
    pub fn listener(&self) -> Result<Listener<ipc::Service>, IpcError> {
        self.event
            .listener_builder()
            .create()
            .map_err(iox("creating a listener"))
    }
}
