//! The control service `NAME/control`: `gmmdet status` and `gmmdet reload` ask the scorer, the
//! scorer answers from a thread of its own, off the hot loop.
//!
//! It is an iceoryx2 request-response service whose requests and responses are UTF-8 JSON in
//! `[u8]` slices (docs/schema.md, "The control service"): `{"op":"status"}` is answered by a
//! [`Status`], `{"op":"reload","model":PATH|null}` by a [`ReloadReply`]. The scorer creates it;
//! clients only open it, so a client never leaves a service behind.
//!
//! A reload is loaded, verified and packed on this thread ([`ModelRecipe::load`]) and handed to
//! the hot loop, which switches between two batches (`live::SwapSender`); the retired model is
//! freed here. SIGHUP reloads the model from the path being served.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use gmmdet_ipc::control::{
    model_id_hex, ReloadReply, Request, ServedModel, Status, INITIAL_SLICE, MAX_REPLY, MAX_REQUEST,
};
use gmmdet_ipc::qos::{ControlService, LogitService, VerdictService};
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{iox, Qos};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::server::Server as RrServer;
use iceoryx2::prelude::*;

use crate::exclusive::{ScorerLock, Served};
use crate::live::{LiveStats, LoadedModel, ModelRecipe, ReloadError, SwapError, SwapSender};
use crate::ServeError;

/// The scorer's end of `NAME/control`: JSON bytes each way, no user headers.
type ControlServer = RrServer<ipc::Service, [u8], (), [u8], ()>;

/// How often the control thread looks for requests and SIGHUP.
const CONTROL_POLL: Duration = Duration::from_millis(5);
/// Longest wait for the hot loop to take a new model. It looks before every batch and at least
/// every 100 ms when idle, so only a stuck scorer takes this long.
const SWITCH_TIMEOUT: Duration = Duration::from_secs(5);
/// How often the control thread checks that the scorer's lock file is still there.
const KEEP_LOCK_EVERY: Duration = Duration::from_secs(1);

/// What the control thread needs from the scorer that starts it.
pub(crate) struct ControlContext {
    pub service: String,
    pub qos: Qos,
    pub recipe: ModelRecipe,
    pub model_path: PathBuf,
    pub model_id: u64,
    pub served: ServedModel,
    /// `event` or `spin`.
    pub wait: &'static str,
    pub per_class: bool,
    pub live: Arc<LiveStats>,
    pub swap: SwapSender,
    pub signals: &'static Signals,
    /// The scorer's lock: kept while serving, and told of every reload.
    pub lock: Arc<ScorerLock>,
}

/// The running control thread; dropping it stops it, waiting at most [`EXIT_WAIT`] (a reload
/// of a large file in progress must not hold up the scorer's exit).
pub(crate) struct ControlThread {
    stop: Arc<AtomicBool>,
    done: std::sync::mpsc::Receiver<()>,
    handle: Option<JoinHandle<()>>,
}

/// Longest a stopping scorer waits for its control thread.
const EXIT_WAIT: Duration = Duration::from_secs(1);

impl Drop for ControlThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        match self.done.recv_timeout(EXIT_WAIT) {
            Ok(()) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                if let Some(h) = self.handle.take() {
                    let _ = h.join();
                }
            }
            // Busy (reading a model): left to end with the process.
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                tracing::warn!("control thread busy at exit; not waiting for it")
            }
        }
    }
}

/// Starts the control thread; returns once its service is open, or with why it could not be.
pub(crate) fn start(ctx: ControlContext) -> Result<ControlThread, ServeError> {
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
    let (done_tx, done) = std::sync::mpsc::sync_channel(1);
    let flag = Arc::clone(&stop);
    let handle = std::thread::Builder::new()
        .name("gmmdet-control".into())
        .spawn(move || {
            match Controller::open(ctx, flag) {
                Ok(c) => {
                    let _ = ready_tx.send(Ok(()));
                    c.run();
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
            let _ = done_tx.send(());
        })
        .map_err(|e| ServeError::Control(format!("starting the control thread: {e}")))?;
    let opened = ready_rx
        .recv()
        .map_err(|_| ServeError::Control("the control thread died while starting".into()))?;
    let thread = ControlThread {
        stop,
        done,
        handle: Some(handle),
    };
    opened.map(|()| thread)
}

/// A request being answered, held until its answer is sent.
type Pending = ActiveRequest<ipc::Service, [u8], (), [u8], ()>;

/// A reload whose file is being read and packed on a thread of its own, so that status keeps
/// being answered meanwhile (a health check must not call a reloading scorer down).
struct Loading {
    path: PathBuf,
    why: &'static str,
    started: Instant,
    result: Receiver<Result<LoadedModel, ReloadError>>,
    /// Who asked (none for SIGHUP).
    request: Option<Pending>,
}

/// The control thread's state: its own node and ports (iceoryx2 ports stay on their thread).
struct Controller {
    ctx: ControlContext,
    stop: Arc<AtomicBool>,
    /// A model offered whose switch timed out: it serves once the hot loop takes it.
    late: Option<(PathBuf, u64)>,
    loading: Option<Loading>,
    last_keep: Instant,
    server: ControlServer,
    logits: LogitService,
    verdicts: VerdictService,
    _control: ControlService,
    _node: Node<ipc::Service>,
}

impl Controller {
    fn open(ctx: ControlContext, stop: Arc<AtomicBool>) -> Result<Self, ServeError> {
        let node = gmmdet_ipc::node("gmmdet-control")?;
        let control = ctx.qos.control(&node, &ctx.service, true)?;
        let server = control
            .server_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox("creating the control server"))?;
        let (logits, _) = ctx.qos.logits(&node, &ctx.service)?;
        let (verdicts, _) = ctx.qos.verdicts(&node, &ctx.service)?;
        Ok(Self {
            ctx,
            stop,
            late: None,
            loading: None,
            last_keep: Instant::now(),
            server,
            logits,
            verdicts,
            _control: control,
            _node: node,
        })
    }

    fn run(mut self) {
        while !self.stop.load(Ordering::Relaxed) {
            self.note_late_switch();
            self.finish_reload();
            if self.ctx.signals.take_hangup() {
                self.start_reload(None, "SIGHUP", None);
            }
            self.answer_pending();
            self.keep_lock();
            std::thread::sleep(CONTROL_POLL);
        }
    }

    /// Answers every queued request; a failure is logged and never ends the thread. A reload
    /// is answered when its model is ready ([`Controller::finish_reload`]).
    fn answer_pending(&mut self) {
        loop {
            let request = match self.server.receive() {
                Ok(Some(r)) => r,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!("control service: receiving a request: {e:?}");
                    return;
                }
            };
            let bytes = request.payload();
            if bytes.len() > MAX_REQUEST {
                let e = format!(
                    "a control request of {} bytes is larger than the {MAX_REQUEST} allowed",
                    bytes.len()
                );
                send_reply(request, &refusal(&e));
                continue;
            }
            match serde_json::from_slice::<Request>(bytes) {
                Ok(Request::Status) => {
                    let reply = encode(serde_json::to_value(self.status()));
                    send_reply(request, &reply);
                }
                Ok(Request::Reload { model }) => self.start_reload(model, "request", Some(request)),
                Err(e) => send_reply(request, &refusal(&format!("not a control request: {e}"))),
            }
        }
    }

    fn status(&self) -> Status {
        let s = self.ctx.live.snapshot();
        Status {
            up: true,
            service: self.ctx.service.clone(),
            pid: std::process::id(),
            model_path: self.ctx.model_path.clone(),
            model_id: model_id_hex(s.model_id),
            uptime_s: s.uptime_s,
            wait: self.ctx.wait.into(),
            per_class: self.ctx.per_class,
            detectors: self.logits.dynamic_config().number_of_publishers(),
            subscribers: self.verdicts.dynamic_config().number_of_subscribers(),
            totals: s.totals.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            latency_us: s
                .latency_us
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect(),
            version: env!("CARGO_PKG_VERSION").into(),
            model: Some(self.ctx.served),
        }
    }

    /// A switch that timed out has happened since: what serves is the model offered then.
    fn note_late_switch(&mut self) {
        if let Some(done) = self.ctx.swap.late_switch() {
            if let Some((path, id)) = self.late.take() {
                tracing::info!(
                    "reloaded late: {} (model {}) from verdict batch {} on",
                    path.display(),
                    model_id_hex(id),
                    done.first_sequence
                );
                self.serving(path, id);
            }
        }
    }

    /// Starts reading a model on a loader thread; one at a time (a reload asked for while
    /// another loads is refused, a SIGHUP then is folded into it).
    fn start_reload(
        &mut self,
        model: Option<PathBuf>,
        why: &'static str,
        request: Option<Pending>,
    ) {
        self.note_late_switch();
        let path = model
            .map(|p| std::path::absolute(&p).unwrap_or(p))
            .unwrap_or_else(|| self.ctx.model_path.clone());
        if let Some(busy) = &self.loading {
            let e = format!("a reload of {} is in progress", busy.path.display());
            match request {
                Some(r) => {
                    let reply = self.refused(path, e, 0.0);
                    send_reply(r, &encode(serde_json::to_value(reply)));
                }
                None => tracing::info!("{why} while {e}: not reloading again"),
            }
            return;
        }
        let (tx, result) = std::sync::mpsc::sync_channel(1);
        let (recipe, file) = (self.ctx.recipe.clone(), path.clone());
        let spawned = std::thread::Builder::new()
            .name("gmmdet-reload".into())
            .spawn(move || {
                let _ = tx.send(recipe.load(&file));
            });
        if let Err(e) = spawned {
            let reply = self.refused(path, format!("starting the loader thread: {e}"), 0.0);
            if let Some(r) = request {
                send_reply(r, &encode(serde_json::to_value(reply)));
            }
            return;
        }
        self.loading = Some(Loading {
            path,
            why,
            started: Instant::now(),
            result,
            request,
        });
    }

    /// A reload whose model is read: hands it over and answers whoever asked.
    fn finish_reload(&mut self) {
        let Some(loading) = &self.loading else {
            return;
        };
        let loaded = match loading.result.try_recv() {
            Ok(r) => r.map_err(|e| e.to_string()),
            Err(TryRecvError::Empty) => return,
            Err(TryRecvError::Disconnected) => Err("the loader thread died".to_string()),
        };
        let Loading {
            path,
            why,
            started,
            request,
            ..
        } = self.loading.take().expect("checked above");
        let reply = self.switch(path, why, started, loaded);
        if let Some(r) = request {
            send_reply(r, &encode(serde_json::to_value(reply)));
        }
    }

    /// Hands a loaded model to the hot loop; on any failure the old one keeps serving.
    fn switch(
        &mut self,
        path: PathBuf,
        why: &str,
        started: Instant,
        loaded: Result<LoadedModel, String>,
    ) -> ReloadReply {
        let previous = self.ctx.model_id;
        let mut offered = previous;
        let mut served = self.ctx.served;
        let switched = match loaded {
            Ok(m) => {
                offered = m.model_id;
                served = m.served;
                self.ctx
                    .swap
                    .switch(Box::new(m), SWITCH_TIMEOUT)
                    .map(|s| (offered, s))
            }
            Err(e) => Err(SwapError::Refused(e)),
        };
        let took_ms = started.elapsed().as_secs_f64() * 1000.0;
        match switched {
            Ok((id, s)) => {
                drop(s.retired); // freed here, not on the hot loop
                self.serving(path.clone(), id);
                self.ctx.served = served;
                tracing::info!(
                    "reloaded ({why}): {} (model {}), from verdict batch {} on; was model {}",
                    path.display(),
                    model_id_hex(id),
                    s.first_sequence,
                    model_id_hex(previous)
                );
                ReloadReply {
                    ok: true,
                    model_path: path,
                    model_id: model_id_hex(id),
                    previous_model_id: model_id_hex(previous),
                    first_sequence: Some(s.first_sequence),
                    error: None,
                    took_ms,
                }
            }
            Err(e) => {
                if e == SwapError::Timeout {
                    self.late = Some((path.clone(), offered));
                }
                let e = swap_message(e);
                self.ctx.live.count_refused_reload();
                tracing::warn!(
                    "reload refused ({why}): {e}; still serving {} (model {})",
                    self.ctx.model_path.display(),
                    model_id_hex(previous)
                );
                self.refused(path, e, took_ms)
            }
        }
    }

    /// The reply to a reload that did not happen: the old model serves on.
    fn refused(&self, path: PathBuf, error: String, took_ms: f64) -> ReloadReply {
        ReloadReply {
            ok: false,
            model_path: path,
            model_id: model_id_hex(self.ctx.model_id),
            previous_model_id: model_id_hex(self.ctx.model_id),
            first_sequence: None,
            error: Some(error),
            took_ms,
        }
    }

    /// The model now serving: for status, and in the lock file for a standby taking over.
    fn serving(&mut self, path: PathBuf, id: u64) {
        self.ctx.lock.record(Served {
            model_path: path.clone(),
            model_id: model_id_hex(id),
        });
        self.ctx.model_path = path;
        self.ctx.model_id = id;
    }

    /// Makes the lock file again if someone removed it ([`ScorerLock::keep`]), once a second.
    fn keep_lock(&mut self) {
        if self.last_keep.elapsed() >= KEEP_LOCK_EVERY {
            self.last_keep = Instant::now();
            self.ctx.lock.keep();
        }
    }
}

/// A reply's bytes; one that cannot be encoded or is over [`MAX_REPLY`] becomes an error.
fn encode(reply: Result<serde_json::Value, serde_json::Error>) -> Vec<u8> {
    match reply.map(|v| serde_json::to_vec(&v)) {
        Ok(Ok(bytes)) if bytes.len() <= MAX_REPLY => bytes,
        Ok(Ok(bytes)) => refusal(&format!(
            "the reply of {} bytes is larger than the {MAX_REPLY} allowed",
            bytes.len()
        )),
        Ok(Err(e)) | Err(e) => refusal(&e.to_string()),
    }
}

/// `{"ok": false, "error": ...}`, the error cut to fit [`MAX_REPLY`].
fn refusal(error: &str) -> Vec<u8> {
    let mut end = error.len().min(MAX_REPLY / 8);
    while !error.is_char_boundary(end) {
        end -= 1;
    }
    let reply = serde_json::json!({"ok": false, "error": &error[..end]});
    serde_json::to_vec(&reply).unwrap_or_default()
}

/// Sends a reply; a failure is logged.
fn send_reply(request: Pending, reply: &[u8]) {
    let sent = request
        .loan_slice_uninit(reply.len())
        .map_err(|e| format!("{e:?}"))
        .and_then(|r| {
            r.write_from_slice(reply)
                .send()
                .map_err(|e| format!("{e:?}"))
        });
    if let Err(e) = sent {
        tracing::warn!("control service: answering a request: {e}");
    }
}

fn swap_message(e: SwapError) -> String {
    match e {
        SwapError::Refused(why) => why,
        SwapError::Stopped => "the scorer is stopping".into(),
        SwapError::Busy => "an earlier reload has not been taken yet".into(),
        SwapError::Timeout => format!(
            "the scorer did not switch within {} s (it will, at its next batch)",
            SWITCH_TIMEOUT.as_secs()
        ),
    }
}
