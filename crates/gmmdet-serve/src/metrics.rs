//! `serve --metrics ADDR:PORT`: the scorer's counters in the Prometheus text exposition format
//! (version 0.0.4) on `GET /metrics`.
//!
//! The server is a thread of its own that reads the hot loop's atomics ([`LiveStats`]) at each
//! scrape and encodes them with prometheus-client; the hot loop never waits for it, and nothing
//! listens unless `--metrics` is given. Its HTTP is the least a scraper needs, one request per
//! connection, written here rather than taken from an HTTP crate for one property: no client
//! can hold the server. It is one thread that polls every connection without blocking on any,
//! and each connection has one deadline for its whole request and answer ([`CLIENT_DEADLINE`]),
//! however slowly its bytes come; at most [`MAX_CONNECTIONS`] are open, and a new one closes the
//! oldest one still waiting for its request (a connection's first bytes are read as it is
//! accepted, so a scraper's complete request is answered then). So a scrape is answered as soon
//! as its request has arrived, whoever else is connected or connecting. (tiny_http, tried first, writes without a timeout, and answers a connection's
//! pipelined requests in order: one client that never read stalled every scrape and the exit.
//! Threads with per-read timeouts, tried next, let a client that sends a byte a second hold
//! one for ever.)

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rustix::event::{PollFd, PollFlags};

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;

use crate::live::{LiveStats, LATENCY_BOUNDS_NS};
use gmmdet_ipc::control::model_id_hex;

#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("--metrics {addr}: {cause}")]
    Bind { addr: String, cause: String },
    #[error("starting the metrics thread: {0}")]
    Thread(String),
}

/// Longest the server sleeps between looks at its stop flag.
const STOP_POLL: Duration = Duration::from_millis(20);
/// Connections open at once; a new one beyond them closes the oldest whose request is not in
/// yet (never one being answered).
pub const MAX_CONNECTIONS: usize = 256;
/// Longest a client may take from connecting to having taken its whole answer.
pub const CLIENT_DEADLINE: Duration = Duration::from_secs(2);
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
        "segments_rotated_out" => {
            "Harvest segments deleted to stay under --record-max-mb or to make room on a full disk."
        }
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
            "The model being served (model_id: FNV-1a of its file, as in docs/schema.md).",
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
                serve_loop(&listener, &live, &service, &flag);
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

/// One connection: its request as it arrives, then its answer as it leaves.
struct Conn {
    stream: TcpStream,
    deadline: Instant,
    head: Vec<u8>,
    /// The answer and how much of it is sent, once the request is in.
    answer: Option<(Vec<u8>, usize)>,
}

/// What a connection needs next.
enum Step {
    Wait,
    Close,
}

/// Polls the listener and every connection, accepting, reading, answering and closing, until
/// stopped.
fn serve_loop(listener: &TcpListener, live: &Arc<LiveStats>, service: &str, stop: &AtomicBool) {
    let mut conns: Vec<Conn> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let ready = wait_for_events(listener, &conns);
        let now = Instant::now();
        let mut i = 0;
        while i < conns.len() {
            let step = if now >= conns[i].deadline {
                Step::Close
            } else if ready.get(i + 1).copied().unwrap_or(false) {
                advance(&mut conns[i], live, service)
            } else {
                Step::Wait
            };
            match step {
                Step::Close => drop(conns.swap_remove(i)),
                Step::Wait => i += 1,
            }
        }
        if ready.first().copied().unwrap_or(false) {
            accept_all(listener, &mut conns, live, service);
        }
    }
}

/// Sleeps in poll(2) until the listener or a connection is ready, the nearest deadline passes
/// or [`STOP_POLL`] is up; returns which are ready (the listener first).
fn wait_for_events(listener: &TcpListener, conns: &[Conn]) -> Vec<bool> {
    let mut fds = Vec::with_capacity(conns.len() + 1);
    fds.push(PollFd::new(listener, PollFlags::IN));
    for c in conns {
        let want = if c.answer.is_some() {
            PollFlags::OUT
        } else {
            PollFlags::IN
        };
        fds.push(PollFd::new(&c.stream, want));
    }
    let now = Instant::now();
    let wait = conns
        .iter()
        .map(|c| c.deadline.saturating_duration_since(now))
        .fold(STOP_POLL, Duration::min);
    let timeout = rustix::time::Timespec {
        tv_sec: wait.as_secs() as _,
        tv_nsec: wait.subsec_nanos() as _,
    };
    match rustix::event::poll(&mut fds, Some(&timeout)) {
        Ok(_) => fds.iter().map(|f| !f.revents().is_empty()).collect(),
        Err(rustix::io::Errno::INTR) => vec![false; fds.len()],
        Err(e) => {
            tracing::warn!("metrics server: poll: {e}");
            std::thread::sleep(STOP_POLL);
            vec![false; fds.len()]
        }
    }
}

/// Takes every waiting connection and reads what it sent already (a scraper's whole request,
/// usually, which is then answered at once); beyond [`MAX_CONNECTIONS`] the oldest connection
/// whose request is not complete is closed.
fn accept_all(listener: &TcpListener, conns: &mut Vec<Conn>, live: &Arc<LiveStats>, service: &str) {
    loop {
        match listener.accept() {
            Ok((stream, _)) => {
                if stream.set_nonblocking(true).is_err() {
                    continue;
                }
                let mut c = Conn {
                    stream,
                    deadline: Instant::now() + CLIENT_DEADLINE,
                    head: Vec::with_capacity(512),
                    answer: None,
                };
                if let Step::Close = advance(&mut c, live, service) {
                    continue;
                }
                if conns.len() >= MAX_CONNECTIONS {
                    let waiting = (0..conns.len()).filter(|&i| conns[i].answer.is_none());
                    match waiting.min_by_key(|&i| conns[i].deadline) {
                        Some(i) => drop(conns.swap_remove(i)),
                        None => continue, // every one is being answered: this one is closed
                    }
                }
                conns.push(c);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return,
            Err(e) => {
                tracing::debug!("metrics server: accepting: {e}");
                return;
            }
        }
    }
}

/// Reads what has arrived or sends what the client takes, without blocking.
fn advance(c: &mut Conn, live: &Arc<LiveStats>, service: &str) -> Step {
    if let Some((out, sent)) = &mut c.answer {
        return match c.stream.write(&out[*sent..]) {
            Ok(n) => {
                *sent += n;
                if *sent == out.len() {
                    Step::Close
                } else {
                    Step::Wait
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Step::Wait,
            Err(_) => Step::Close,
        };
    }
    let mut buf = [0u8; 1024];
    let ended = match c.stream.read(&mut buf) {
        Ok(0) if c.head.is_empty() => return Step::Close,
        Ok(0) => true,
        Ok(n) => {
            c.head.extend_from_slice(&buf[..n]);
            false
        }
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Step::Wait,
        Err(_) => return Step::Close,
    };
    let complete = c.head.windows(4).any(|w| w == b"\r\n\r\n");
    if complete || ended || c.head.len() >= MAX_HEAD {
        c.answer = Some((answer(&c.head, live, service), 0));
        return advance(c, live, service);
    }
    Step::Wait
}

/// The answer to one request (`Connection: close`): `GET /metrics` (or `HEAD`) gets the
/// exposition, another path 404, another method 405, anything unreadable 400.
fn answer(head: &[u8], live: &Arc<LiveStats>, service: &str) -> Vec<u8> {
    let head = String::from_utf8_lossy(head);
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
    out
}
