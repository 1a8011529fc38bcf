//! One service's legs bridged over Zenoh: the link, the legs held open, and the loop that
//! moves batches when one is sent.

use std::time::{Duration, Instant};

use gmmdet_ipc::relay::{relay_node, HeldLeg, Leg};
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{Domain, Qos};
use gmmdet_serve::{ScorerLock, ServeError};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::service_name::ServiceName;
use iceoryx2::waitset::WaitSetRunResult;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_backend::WakeService;
use iceoryx2_link_tunnel::Tunnel;
use zenoh::Wait;

use crate::{Network, TunnelError};

type ZenohLink = Link<ipc::Service, Tunnel<ZenohCarrier>>;

/// What to carry and how to reach the other hosts.
#[derive(Debug, Clone)]
pub struct TunnelOptions {
    /// The gmmdet service (NAME of `NAME/verdicts`).
    pub service: String,
    /// The legs carried: `Verdicts`, and `Logits` for a scorer on another host than its detector.
    pub legs: Vec<Leg>,
    pub network: Network,
    /// The settings the legs are held open with: those of the service's other processes.
    pub qos: Qos,
    /// How often the link looks for new local ports and remote offers.
    pub discovery: Duration,
}

/// What a run did, for its last log line.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct TunnelTotals {
    /// Rounds of propagation: one per wake-up.
    pub propagations: u64,
    pub discovery_failures: u64,
    pub propagation_failures: u64,
}

/// A leg this tunnel carries.
struct Carried {
    // Declared before `held`: a port is dropped before its service.
    listener: Listener<ipc::Service>,
    _held: HeldLeg,
}

/// The tunnel of one service.
pub struct GmmdetTunnel {
    // Dropped in this order: ports and held legs, then the node holding them, then the link.
    legs: Vec<Carried>,
    /// A node of its own, not the link's: the link exports a local service while a node other
    /// than its own has it open, so the carried legs stay exported from the tunnel's start to
    /// its end. On the link's node they would be exported only while a detector or scorer has
    /// them open, and a detector that restarts would lose its first frames to the bridge being
    /// rebuilt.
    _legs_node: Node<ipc::Service>,
    wake: Listener<WakeService>,
    link: ZenohLink,
    /// The carrier's session, asked which peers are connected.
    session: zenoh::Session,
    discovery: Duration,
    totals: TunnelTotals,
    /// One tunnel per host and service; released last, after every port is gone.
    _lock: ScorerLock,
}

/// A failure of one kind is logged when first seen and then once a minute with its count, so a
/// lasting fault neither floods the log nor goes unseen.
const REPEAT_LOG: Duration = Duration::from_secs(60);

impl GmmdetTunnel {
    /// Opens the Zenoh session, the link on a node of gmmdet's domain, and the legs.
    pub fn open(o: &TunnelOptions) -> Result<Self, TunnelError> {
        // First, so that a second instance neither listens nor joins the link.
        let lock = lock(&o.service)?;
        let session = zenoh::open(o.network.zenoh_config()?)
            .wait()
            .map_err(|e| TunnelError::Session(e.to_string()))?;
        let carrier = ZenohCarrier::open(session.clone()).map_err(|e| TunnelError::Link {
            what: "creating the Zenoh carrier",
            cause: e.to_string(),
        })?;
        let domain = Domain::get()?;
        let node = relay_node("gmmdet-tunnel")?;
        let names = leg_names(&o.service, &o.legs)?;
        let mut link = Link::new(node, Tunnel::new(carrier, domain.config()))
            .with_filter(move |name: &ServiceName| names.contains(name));
        let wake = link.listener().map_err(|e| TunnelError::Link {
            what: "creating the tunnel's wake-up listener",
            cause: e.to_string(),
        })?;
        let legs_node = relay_node("gmmdet-tunnel-legs")?;
        let legs = o
            .legs
            .iter()
            .map(|&leg| carry(&legs_node, &o.qos, &o.service, leg))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            legs,
            _legs_node: legs_node,
            wake,
            link,
            session,
            discovery: o.discovery,
            totals: TunnelTotals::default(),
            _lock: lock,
        })
    }

    /// Moves batches until SIGINT or SIGTERM: woken by every batch sent on a carried leg here
    /// and by every frame the carrier receives, and at least every discovery period.
    pub fn run(&mut self, signals: &Signals) -> Result<TunnelTotals, TunnelError> {
        let Self {
            legs,
            wake,
            link,
            _legs_node: _,
            session,
            discovery,
            totals,
            _lock: _,
        } = self;
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(link_err("creating the WaitSet"))?;
        let _wake = waitset
            .attach_notification(wake)
            .map_err(link_err("attaching the tunnel's listener"))?;
        let _legs = legs
            .iter()
            .map(|c| waitset.attach_notification(&c.listener))
            .collect::<Result<Vec<_>, _>>()
            .map_err(link_err("attaching a leg's listener"))?;
        let mut peers = Vec::new();
        let mut faults = Faults::default();
        let mut next_discovery = Instant::now();
        loop {
            let now = Instant::now();
            if now >= next_discovery {
                if let Err(e) = link.discover() {
                    totals.discovery_failures += 1;
                    faults.discovery.seen(now, &e.to_string());
                }
                report_peers(session, &mut peers);
                next_discovery = now + *discovery;
            }
            if let Err(e) = link.propagate() {
                totals.propagation_failures += 1;
                faults.propagation.seen(now, &e.to_string());
            }
            totals.propagations += 1;
            let timeout = next_discovery.saturating_duration_since(Instant::now());
            let r = waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
                .map_err(link_err("waiting in the WaitSet"))?;
            drain(wake);
            legs.iter().for_each(|c| drain(&c.listener));
            // The Zenoh runtime's threads may take a signal, so a stop may be seen only at the
            // next wake-up: within one discovery period.
            if signals.stop_requested() || matches!(r, WaitSetRunResult::TerminationRequest) {
                return Ok(*totals);
            }
        }
    }
}

/// Logs each peer as it connects and disconnects (its Zenoh id): what an operator looks for
/// first when verdicts do not arrive.
fn report_peers(session: &zenoh::Session, known: &mut Vec<zenoh::session::ZenohId>) {
    let mut now: Vec<_> = session.info().peers_zid().wait().collect();
    now.sort_unstable();
    for p in now.iter().filter(|p| !known.contains(p)) {
        tracing::info!("peer connected: {p}");
    }
    for p in known.iter().filter(|p| !now.contains(p)) {
        tracing::info!("peer disconnected: {p}");
    }
    *known = now;
}

/// Consumes a listener's pending notifications, so the next wait sleeps until a new one.
fn drain<S: iceoryx2::service::Service>(listener: &Listener<S>) {
    let _ = listener.try_wait(|_| {});
}

/// The host's tunnel lock of `service`: the scorer's lock mechanism (`ScorerLock`, an flock
/// in the domain's root) under a name of its own, `NAME/tunnel`, so it never meets the scorer's.
fn lock(service: &str) -> Result<ScorerLock, TunnelError> {
    ScorerLock::acquire(&format!("{service}/tunnel")).map_err(|e| match e {
        ServeError::ScorerLive { pid, lock, .. } => TunnelError::TunnelLive {
            service: service.to_string(),
            pid,
            lock,
        },
        other => other.into(),
    })
}

fn leg_names(service: &str, legs: &[Leg]) -> Result<Vec<ServiceName>, TunnelError> {
    Ok(legs
        .iter()
        .map(|l| l.service_name(service))
        .collect::<Result<_, _>>()?)
}

fn carry(
    node: &Node<ipc::Service>,
    qos: &Qos,
    service: &str,
    leg: Leg,
) -> Result<Carried, TunnelError> {
    let held = qos.hold(node, service, leg)?;
    Ok(Carried {
        listener: held.listener()?,
        _held: held,
    })
}

fn link_err<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> TunnelError {
    move |e| TunnelError::Link {
        what,
        cause: format!("{e:?}"),
    }
}

#[derive(Default)]
struct Faults {
    discovery: Fault,
    propagation: Fault,
}

/// One kind of recurring failure.
#[derive(Default)]
struct Fault {
    count: u64,
    last_log: Option<Instant>,
}

impl Fault {
    fn seen(&mut self, now: Instant, what: &str) {
        self.count += 1;
        if self
            .last_log
            .is_none_or(|t| now.duration_since(t) >= REPEAT_LOG)
        {
            tracing::warn!("{what} ({} so far)", self.count);
            self.last_log = Some(now);
        }
    }
}
