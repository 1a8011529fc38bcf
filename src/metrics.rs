//! `serve --metrics ADDR:PORT`: the scorer's counters in the Prometheus text exposition format
//! (version 0.0.4) on `GET /metrics`.
//!
//! The server is a thread of its own that reads the hot loop's atomics ([`LiveStats`]) at each
//! scrape and encodes them with prometheus-client; the hot loop never waits for it, and nothing
//! listens unless `--metrics` is given. Its HTTP is the least a scraper needs, one request per
//! connection, written here rather than taken from an HTTP crate for one property: every client
//! socket has read and write timeouts ([`CLIENT_TIMEOUT`]), so a client that sends slowly or
//! never reads holds one of at most [`RESPONDERS`] answering threads for at most that long, never
//! the server or the scorer's exit. (tiny_http, tried first, writes without a timeout, and
//! answers a connection's pipelined requests in order: one client that never read stalled
//! every scrape and the exit.)

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;

use crate::ipc::control::model_id_hex;
use crate::ipc::live::{LiveStats, LATENCY_BOUNDS_NS};

#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("--metrics {addr}: {cause}")]
    Bind { addr: String, cause: String },
    #[error("starting the metrics thread: {0}")]
    Thread(String),
}

/// How often the server looks for a connection (and at its stop flag).
const ACCEPT_POLL: Duration = Duration::from_millis(20);
/// Connections answered at once; one beyond them is closed unanswered.
pub const RESPONDERS: usize = 4;
/// Longest a client may take to send its request or to take its answer.
const CLIENT_TIMEOUT: Duration = Duration::from_secs(2);
/// Most bytes of a request's head read.
const MAX_HEAD: usize = 8 << 10;
/// The Prometheus text format, version 0.0.4.
const CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;
/// Longest a stopping scorer waits for the server thread.
const EXIT_WAIT: Duration = Duration::from_secs(1);

/// Help text of each counter, by its name in `ServeTotals::FIELD_NAMES` (and `reloads_refused`).
fn help(name: &str) -> &'static str {
    match name {
        "batches" => "Logit batches answered with a verdict batch.",
        "detections" => "Detections in the answered batches.",
        "rejected" => "Detections rejected as open-set errors.",
        "invalid" => "Detections with non-finite logits (flagged, not scored).",
        "mismatched_batches" => "Batches whose logit dimension or head did not match the model.",
        "malformed_batches" => "Batches with an impossible header or another schema version.",
        "input_gaps" => {
            "Logit batches dropped before the scorer saw them (gaps in detectors' frame ids)."
        }
        "detector_restarts" => "Times a detector's frame ids went backwards or repeated.",
        "detectors_evicted" => "Detectors forgotten to make room in the detector table.",
        "warnings_suppressed" => "Bad-batch warnings not logged (over the per-period budget).",
        "unheard" => "Verdict batches dropped because no subscriber was connected.",
        "transport_errors" => "Batches the transport failed to receive, loan or send.",
        "reloads" => "Models switched to since start.",
        "reloads_refused" => "Reloads refused (unloadable file, other D or head).",
        "recorded" => "Detections handed to the harvest writer (--record).",
        "records_dropped" => "Detections not recorded because the harvest queue was full.",
        "records_written" => "Harvested detections written to segment files.",
        "records_lost_writing" => {
            "Harvested detections lost because a segment could not be written."
        }
        "segments_written" => "Harvest segment files written.",
        "segments_rotated_out" => "Harvest segments deleted to stay under --record-max-mb.",
        _ => "",
    }
}

/// What a scrape encodes: a fresh reading of the scorer's atomics.
#[derive(Debug)]
struct Scrape {
    live: Arc<LiveStats>,
    service: String,
}

impl Collector for Scrape {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let s = self.live.snapshot();
        for (name, value) in &s.totals {
            let c = ConstCounter::new(*value);
            let full = format!("gmmdet_{name}");
            let m = encoder.encode_descriptor(&full, help(name), None, c.metric_type())?;
            c.encode(m)?;
        }
        // prometheus-client takes each bucket's own count and accumulates them itself.
        let bounds = LATENCY_BOUNDS_NS
            .iter()
            .map(|&ns| ns as f64 * 1e-9)
            .chain([f64::INFINITY]);
        let buckets: Vec<(f64, u64)> = bounds.zip(s.bucket_counts.iter().copied()).collect();
        let mut m = encoder.encode_descriptor(
            "gmmdet_scoring_latency_seconds",
            "Receive-to-publish time of each logit batch in the scorer.",
            None,
            MetricType::Histogram,
        )?;
        m.encode_histogram::<NoLabelSet>(
            s.latency_sum_ns as f64 * 1e-9,
            s.latency_count,
            &buckets,
            None,
        )?;
        let up = ConstGauge::new(s.uptime_s);
        let m = encoder.encode_descriptor(
            "gmmdet_uptime_seconds",
            "Seconds since the scorer started.",
            None,
            up.metric_type(),
        )?;
        up.encode(m)?;
        let mut m = encoder.encode_descriptor(
            "gmmdet_model",
            "The model being served (model_id: FNV-1a of its file, as in SCHEMA.md).",
            None,
            MetricType::Info,
        )?;
        m.encode_info(&[
            ("service", self.service.clone()),
            ("model_id", model_id_hex(s.model_id)),
        ])
    }
}

/// The text a scrape returns.
pub fn exposition(live: &Arc<LiveStats>, service: &str) -> String {
    let mut registry = Registry::default();
    registry.register_collector(Box::new(Scrape {
        live: Arc::clone(live),
        service: service.to_string(),
    }));
    let mut text = String::new();
    // Writing into a String cannot fail.
    let _ = prometheus_client::encoding::prometheus_text::encode(&mut text, &registry);
    text
}

/// The running metrics server; dropping it stops it (waiting at most [`EXIT_WAIT`]).
pub struct MetricsServer {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    done: std::sync::mpsc::Receiver<()>,
    handle: Option<JoinHandle<()>>,
}

impl MetricsServer {
    /// Listens on `addr` (for example `127.0.0.1:9464`; port 0 picks a free one) and serves
    /// `/metrics` from `live`.
    pub fn start(addr: &str, live: Arc<LiveStats>, service: &str) -> Result<Self, MetricsError> {
        let bind = |cause: String| MetricsError::Bind {
            addr: addr.to_string(),
            cause,
        };
        let listener = TcpListener::bind(addr).map_err(|e| bind(e.to_string()))?;
        let bound = listener.local_addr().map_err(|e| bind(e.to_string()))?;
        // Accepting without blocking lets the thread see its stop flag.
        listener
            .set_nonblocking(true)
            .map_err(|e| bind(e.to_string()))?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let (done_tx, done) = std::sync::mpsc::sync_channel(1);
        let service: Arc<str> = service.into();
        let handle = std::thread::Builder::new()
            .name("gmmdet-metrics".into())
            .spawn(move || {
                accept_loop(&listener, &live, &service, &flag);
                let _ = done_tx.send(());
            })
            .map_err(|e| MetricsError::Thread(e.to_string()))?;
        Ok(Self {
            addr: bound,
            stop,
            done,
            handle: Some(handle),
        })
    }

    /// The address it listens on (the port chosen when 0 was asked for).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if self.done.recv_timeout(EXIT_WAIT).is_ok() {
            if let Some(h) = self.handle.take() {
                let _ = h.join();
            }
        }
    }
}

fn accept_loop(
    listener: &TcpListener,
    live: &Arc<LiveStats>,
    service: &Arc<str>,
    stop: &AtomicBool,
) {
    let busy = Arc::new(AtomicUsize::new(0));
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => answer_in_thread(stream, live, service, &busy),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(ACCEPT_POLL),
            Err(e) => {
                tracing::warn!("metrics server: accepting: {e}");
                std::thread::sleep(ACCEPT_POLL);
            }
        }
    }
}

/// Answers one connection on a thread of its own, unless [`RESPONDERS`] are busy (then the
/// connection is closed at once).
fn answer_in_thread(
    stream: TcpStream,
    live: &Arc<LiveStats>,
    service: &Arc<str>,
    busy: &Arc<AtomicUsize>,
) {
    if busy.fetch_add(1, Ordering::AcqRel) >= RESPONDERS {
        busy.fetch_sub(1, Ordering::AcqRel);
        return;
    }
    let (live, service, done) = (Arc::clone(live), Arc::clone(service), Arc::clone(busy));
    let spawned = std::thread::Builder::new()
        .name("gmmdet-metrics-answer".into())
        .spawn(move || {
            if let Err(e) = answer(stream, &live, &service) {
                tracing::debug!("metrics server: a client: {e}");
            }
            done.fetch_sub(1, Ordering::AcqRel);
        });
    if spawned.is_err() {
        busy.fetch_sub(1, Ordering::AcqRel);
    }
}

/// One request per connection (`Connection: close`): `GET /metrics` (or `HEAD`) gets the
/// exposition, another path 404, another method 405, anything unreadable 400.
fn answer(mut stream: TcpStream, live: &Arc<LiveStats>, service: &str) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(CLIENT_TIMEOUT))?;
    stream.set_write_timeout(Some(CLIENT_TIMEOUT))?;
    let head = read_head(&mut stream)?;
    let line = head.lines().next().unwrap_or("");
    let mut parts = line.split(' ');
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let path = target.split('?').next().unwrap_or("");
    let (status, ctype, body) = match (method, path) {
        ("GET" | "HEAD", "/metrics") => ("200 OK", CONTENT_TYPE, exposition(live, service)),
        ("GET" | "HEAD", _) => (
            "404 Not Found",
            "text/plain",
            "not found: gmmdet serves /metrics\n".into(),
        ),
        ("", _) => ("400 Bad Request", "text/plain", "bad request\n".into()),
        _ => (
            "405 Method Not Allowed",
            "text/plain",
            "method not allowed: GET /metrics\n".into(),
        ),
    };
    let mut out = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )
    .into_bytes();
    if method != "HEAD" {
        out.extend_from_slice(body.as_bytes());
    }
    stream.write_all(&out)?;
    stream.flush()
}

/// The request's head, up to the blank line (at most [`MAX_HEAD`] bytes; what follows is
/// ignored).
fn read_head(stream: &mut TcpStream) -> std::io::Result<String> {
    let mut head = Vec::with_capacity(512);
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < MAX_HEAD {
        let n = stream.read(&mut buf)?;
        if n == 0 {
            break;
        }
        head.extend_from_slice(&buf[..n]);
    }
    Ok(String::from_utf8_lossy(&head).into_owned())
}
