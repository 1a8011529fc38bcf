//! The control service `NAME/control`, the client's side: `gmmdet status` and `gmmdet reload`
//! ask the scorer, which answers from a thread of its own (the `gmmdet-serve` crate).
//!
//! It is an iceoryx2 request-response service whose requests and responses are UTF-8 JSON in
//! `[u8]` slices (docs/service.md, "The control service"): `{"op":"status"}` is answered by a
//! [`Status`], `{"op":"reload","model":PATH|null}` by a [`ReloadReply`]. The scorer creates it;
//! clients only open it, so a client never leaves a service behind.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::client::ClientCreateError;
use serde::{Deserialize, Serialize};

use crate::{iox, IpcError, Qos};

/// A control request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    Status,
    /// `model`: the file to switch to; `None` re-reads the file being served.
    Reload {
        model: Option<PathBuf>,
    },
}

/// The scorer's answer to a status request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub up: bool,
    pub service: String,
    pub pid: u32,
    pub model_path: PathBuf,
    /// FNV-1a of the model file, 16 lowercase hex digits (docs/schema.md).
    pub model_id: String,
    pub uptime_s: f64,
    pub wait: String,
    pub per_class: bool,
    /// Detectors publishing on NAME/logits now.
    pub detectors: usize,
    /// Verdict subscribers on NAME/verdicts now.
    pub subscribers: usize,
    pub totals: BTreeMap<String, u64>,
    /// Receive-to-publish time: p50, p99, p999 and max, microseconds, over the whole run.
    pub latency_us: BTreeMap<String, f64>,
    pub version: String,
    /// What it serves; `None` from a scorer older than this field.
    #[serde(default)]
    pub model: Option<ServedModel>,
}

/// What a scorer serves: what a publisher's frames must match, without the model file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ServedModel {
    /// D, the logits per detection.
    pub logit_dim: u32,
    /// The head's wire code (docs/schema.md: 0 softmax, 1 sigmoid).
    pub head: u32,
    /// C, the length of the per-class vectors.
    pub num_classes: u32,
    /// theta_OSE, when the model carries one.
    pub threshold: Option<f64>,
}

impl ServedModel {
    pub fn of(model: &gmmdet_core::Model) -> ServedModel {
        ServedModel {
            logit_dim: model.dim() as u32,
            head: crate::schema::head_code(model.meta().head),
            num_classes: model.num_classes() as u32,
            threshold: model.threshold(),
        }
    }
}

/// The scorer's answer to a reload request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReloadReply {
    pub ok: bool,
    /// The file asked for.
    pub model_path: PathBuf,
    /// The model now serving: the new one, or on refusal the old one.
    pub model_id: String,
    pub previous_model_id: String,
    /// Sequence number of the first verdict batch scored by the new model.
    pub first_sequence: Option<u64>,
    /// Why the model was refused.
    pub error: Option<String>,
    /// Request received to switch done (or refusal), milliseconds.
    pub took_ms: f64,
}

/// A model id as docs/schema.md writes it.
pub fn model_id_hex(id: u64) -> String {
    format!("{id:016x}")
}

/// Largest request a client sends and first response size the server reserves (bytes; larger
/// responses grow the segment, up to [`MAX_REPLY`]).
pub const INITIAL_SLICE: usize = 4096;
/// Largest request answered (a reload's path is at most PATH_MAX, 4096 bytes); a larger one
/// gets an error reply, unread.
pub const MAX_REQUEST: usize = 64 << 10;
/// Largest reply sent: a reply that would be larger (none of gmmdet's is) is replaced by an
/// error, so a client cannot make the scorer's response segment grow.
pub const MAX_REPLY: usize = 256 << 10;

/// The client's end of `NAME/control`: JSON bytes each way, no user headers.
type ControlClient = Client<ipc::Service, [u8], (), [u8], ()>;

/// Sends `request` to the service's scorer and waits for its answer's bytes. `Ok(None)`: no
/// scorer answered within `timeout`.
pub fn ask(
    service: &str,
    qos: &Qos,
    request: &Request,
    timeout: Duration,
) -> Result<Option<Vec<u8>>, IpcError> {
    let bytes = serde_json::to_vec(request).map_err(|e| IpcError::Control(e.to_string()))?;
    if bytes.len() > MAX_REQUEST {
        return Err(IpcError::Control(format!(
            "a request of {} bytes is larger than the {MAX_REQUEST} a scorer answers",
            bytes.len()
        )));
    }
    ask_raw(service, qos, &bytes, timeout)
}

/// [`ask`] with the request's bytes as they are (any client's, or a hostile one's). A request
/// that reached no scorer is sent again until one does, so a client started just before its
/// scorer still gets an answer; one that reached a scorer is never repeated (a reload happens
/// once).
pub fn ask_raw(
    service: &str,
    qos: &Qos,
    bytes: &[u8],
    timeout: Duration,
) -> Result<Option<Vec<u8>>, IpcError> {
    let deadline = Instant::now() + timeout;
    let node = super::node("gmmdet-ctl")?;
    let Some(client) = open_client(&node, service, qos, deadline)? else {
        return Ok(None);
    };
    while Instant::now() < deadline {
        let pending = client
            .loan_slice_uninit(bytes.len())
            .map_err(iox("loaning a control request"))?
            .write_from_slice(bytes)
            .send()
            .map_err(iox("sending a control request"))?;
        let heard = pending.number_of_server_connections() > 0;
        while Instant::now() < deadline {
            if let Some(r) = pending
                .receive()
                .map_err(iox("receiving a control reply"))?
            {
                return Ok(Some(r.payload().to_vec()));
            }
            if !heard || !pending.is_connected() {
                break; // no scorer got it (or it went away): send again, to whichever comes
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(None)
}

/// The service's client, once the scorer has created the service and a client slot is free
/// (`None` if not in time: said once, when the slots are what is missing).
fn open_client(
    node: &Node<ipc::Service>,
    service: &str,
    qos: &Qos,
    deadline: Instant,
) -> Result<Option<ControlClient>, IpcError> {
    let mut said = false;
    loop {
        let client = match qos.control(node, service, false) {
            Ok(s) => s
                .client_builder()
                .initial_max_slice_len(INITIAL_SLICE)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create(),
            Err(IpcError::ControlMissing) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            Err(IpcError::ControlMissing) => return Ok(None),
            Err(e) => return Err(e),
        };
        match client {
            Ok(c) => return Ok(Some(c)),
            Err(ClientCreateError::ExceedsMaxSupportedClients) if Instant::now() < deadline => {
                if !said {
                    said = true;
                    tracing::info!(
                        "{service}/control: every client slot is taken; retrying until the timeout"
                    );
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(ClientCreateError::ExceedsMaxSupportedClients) => {
                tracing::warn!(
                    "{service}/control: every client slot stayed taken until the timeout"
                );
                return Ok(None);
            }
            Err(e) => return Err(iox("creating the control client")(e)),
        }
    }
}

/// Asks for the scorer's status; `None` when none answered within `timeout`.
pub fn status(service: &str, qos: &Qos, timeout: Duration) -> Result<Option<Status>, IpcError> {
    ask(service, qos, &Request::Status, timeout)?
        .map(|b| parse(&b))
        .transpose()
}

/// Asks what the scorer serves; `None` when none answered within `timeout` (or it is older
/// than [`Status::model`]).
pub fn served_model(
    service: &str,
    qos: &Qos,
    timeout: Duration,
) -> Result<Option<ServedModel>, IpcError> {
    Ok(status(service, qos, timeout)?.and_then(|s| s.model))
}

/// Asks the scorer to reload (`model`, or the file it serves); `None` when none answered.
pub fn reload(
    service: &str,
    qos: &Qos,
    model: Option<&Path>,
    timeout: Duration,
) -> Result<Option<ReloadReply>, IpcError> {
    let model = model.map(|p| std::path::absolute(p).unwrap_or_else(|_| p.to_owned()));
    ask(service, qos, &Request::Reload { model }, timeout)?
        .map(|b| parse(&b))
        .transpose()
}

fn parse<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, IpcError> {
    serde_json::from_slice(bytes).map_err(|e| {
        IpcError::Control(format!(
            "the scorer's reply is not what this version expects ({e}): {}",
            String::from_utf8_lossy(bytes)
        ))
    })
}
