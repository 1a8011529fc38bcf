//! One scorer per service. iceoryx2's publisher limit is a count, not an exclusion: a second
//! scorer on a live service would answer every frame a second time, possibly with another
//! model. Two things keep a scorer alone, so that neither depends on a path someone can delete:
//!
//! - an exclusive `flock` on a file named after the service, beside iceoryx2's own files, held
//!   for the scorer's whole life. The kernel drops it when the process dies, however it dies, so
//!   the successor of a crashed scorer starts cleanly, and a standby can wait on it;
//! - then, before going live, no live scorer publishing on `NAME/verdicts` ([`ScorerLock::take`],
//!   told by its node's name from a relay that carries verdicts from another host): a lock
//!   file removed under a live scorer (a tmp cleaner, a logout) gives its lock to the next comer,
//!   but not the service. The live scorer notices the removal and makes its file again
//!   ([`ScorerLock::keep`]).
//!
//! The file holds the holder's pid (first line, for the error a second scorer reports) and the
//! model it serves (second line, JSON), kept current across reloads, so a standby that takes
//! over serves what its predecessor served, not what it was started with.

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;
use rustix::fs::{flock, FlockOperation, Mode, OFlags};
use serde::{Deserialize, Serialize};

use gmmdet_ipc::qos::VerdictService;
use gmmdet_ipc::schema::fnv1a;
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{Domain, Qos};

use crate::ServeError;

/// The held lock; dropping it (or dying) releases the service.
#[derive(Debug)]
pub struct ScorerLock {
    path: PathBuf,
    held: Mutex<Held>,
    /// What the previous holder recorded, read before this one wrote over it.
    previous: Option<Served>,
}

#[derive(Debug)]
struct Held {
    file: File,
    /// The last record written, written again into a file made anew.
    served: Option<Served>,
    /// The removal was reported (it is logged once, not at every look).
    reported: bool,
}

/// The model a scorer serves, as its lock file records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Served {
    pub model_path: PathBuf,
    /// 16 lowercase hex digits (docs/schema.md's model id).
    pub model_id: String,
}

/// What [`ScorerLock::keep`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kept {
    /// The path still names the held file.
    Held,
    /// The file had been removed or replaced; it is made and locked again.
    Remade,
    /// Removed, and another process holds the new file at the path (it will not go live while
    /// this scorer publishes).
    Taken,
}

/// The node name of every scorer ([`crate::Server::new`]): what tells a scorer's verdict
/// publisher from a relay's (`gmmdet-tunnel` publishes the verdicts it carries from another
/// host's scorer).
pub const SCORER_NODE: &str = "gmmdet-serve";

/// How often a waiting standby looks at the lock and the verdict publishers.
const WAIT_POLL: Duration = Duration::from_millis(50);

impl ScorerLock {
    /// Takes the service's lock, or fails with [`ServeError::ScorerLive`] naming the live
    /// scorer's pid. (The lock alone: [`ScorerLock::take`] also checks the service.)
    pub fn acquire(service: &str) -> Result<Self, ServeError> {
        let path = lock_path(service)?;
        let mut file = open(&path, OFlags::empty())?;
        match flock(&file, FlockOperation::NonBlockingLockExclusive) {
            Ok(()) => Self::hold(file, path),
            Err(rustix::io::Errno::WOULDBLOCK) => Err(ServeError::ScorerLive {
                service: service.to_string(),
                pid: read_record(&mut file).0,
                lock: path,
            }),
            Err(e) => Err(lock_error(&path, e.into())),
        }
    }

    /// Waits until the lock is free and takes it; `None` when SIGINT or SIGTERM came first.
    pub fn wait(service: &str, signals: &Signals) -> Result<Option<Self>, ServeError> {
        loop {
            match Self::acquire(service) {
                Err(ServeError::ScorerLive { .. }) if !signals.stop_requested() => {
                    std::thread::sleep(WAIT_POLL)
                }
                Err(ServeError::ScorerLive { .. }) => return Ok(None),
                other => return other.map(Some),
            }
        }
    }

    /// Takes the service for a scorer: the lock, then no live verdict publisher. With
    /// `standby`, waits for both (and says so through `on_wait`, once); without, a live
    /// scorer is an error. `None`: SIGINT or SIGTERM came first. The flag says whether it
    /// waited.
    pub fn take(
        service: &str,
        qos: &Qos,
        standby: bool,
        signals: &Signals,
        mut on_wait: impl FnMut(Option<u32>),
    ) -> Result<Option<(Self, bool)>, ServeError> {
        let mut waited = false;
        let lock = match Self::acquire(service) {
            Ok(lock) => lock,
            Err(ServeError::ScorerLive { pid, .. }) if standby => {
                on_wait(pid);
                waited = true;
                match Self::wait(service, signals)? {
                    Some(lock) => lock,
                    None => return Ok(None),
                }
            }
            Err(e) => return Err(e),
        };
        let node = gmmdet_ipc::node("gmmdet-serve-check")?;
        let (verdicts, _) = qos.verdicts(&node, service)?;
        loop {
            let _ = node.try_cleanup_dead_nodes();
            let Some(pid) = live_scorer(&verdicts) else {
                return Ok(Some((lock, waited)));
            };
            if !standby {
                tracing::warn!(
                    "{}: held by no one, but {service}/verdicts has a live publisher: the live \
                     scorer's lock file was removed",
                    lock.path.display()
                );
                return Err(ServeError::ScorerLive {
                    service: service.to_string(),
                    pid: Some(pid),
                    lock: lock.path.clone(),
                });
            }
            if !waited {
                on_wait(Some(pid));
                waited = true;
            }
            if signals.stop_requested() {
                return Ok(None);
            }
            std::thread::sleep(WAIT_POLL);
        }
    }

    /// The lock file (tests and error messages name it).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The model the previous holder last recorded serving, if it recorded one.
    pub fn previous(&self) -> Option<&Served> {
        self.previous.as_ref()
    }

    /// Records the model now served (at start and after every reload).
    pub fn record(&self, served: Served) {
        let mut held = self.held.lock().unwrap_or_else(|p| p.into_inner());
        let Held {
            file, served: kept, ..
        } = &mut *held;
        *kept = Some(served);
        if let Err(e) = write_record(file, kept.as_ref()) {
            tracing::warn!("{}: recording the served model: {e}", self.path.display());
        }
    }

    /// Checks that the path still names the held file; one removed or replaced is made and
    /// locked again (logged once). Cheap: two stats.
    pub fn keep(&self) -> Kept {
        let mut held = self.held.lock().unwrap_or_else(|p| p.into_inner());
        let same = match (held.file.metadata(), std::fs::symlink_metadata(&self.path)) {
            (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
            _ => false,
        };
        if same {
            return Kept::Held;
        }
        let remade = open(&self.path, OFlags::EXCL).and_then(|file| {
            flock(&file, FlockOperation::NonBlockingLockExclusive)
                .map_err(|e| lock_error(&self.path, e.into()))?;
            Ok(file)
        });
        match remade {
            Ok(mut file) => {
                let _ = write_record(&mut file, held.served.as_ref());
                held.file = file;
                held.reported = false;
                tracing::warn!(
                    "{}: this scorer's lock file was removed; made it again",
                    self.path.display()
                );
                Kept::Remade
            }
            Err(e) => {
                if !held.reported {
                    held.reported = true;
                    tracing::warn!(
                        "{}: this scorer's lock file was removed and cannot be made again \
                         ({e}); no other scorer goes live while this one publishes",
                        self.path.display()
                    );
                }
                Kept::Taken
            }
        }
    }

    /// Reads what the previous holder left, then writes our pid over it.
    fn hold(mut file: File, path: PathBuf) -> Result<Self, ServeError> {
        let (_, previous) = read_record(&mut file);
        write_record(&mut file, None).map_err(|e| lock_error(&path, e))?;
        Ok(Self {
            path,
            held: Mutex::new(Held {
                file,
                served: None,
                reported: false,
            }),
            previous,
        })
    }
}

/// The pid of a live scorer publishing on the service's verdicts, if there is one (a relay's
/// publisher is not one).
fn live_scorer(verdicts: &VerdictService) -> Option<u32> {
    let mut nodes = vec![];
    verdicts.dynamic_config().list_publishers(|p| {
        nodes.push(p.node_id);
        CallbackProgression::Continue
    });
    if nodes.is_empty() {
        return None;
    }
    let config = Domain::get().ok()?.config();
    let mut found = None;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(v) = &state {
            let scorer = v
                .details()
                .as_ref()
                .filter(|d| nodes.contains(v.id()) && d.name().as_str() == SCORER_NODE);
            if let Some(d) = scorer {
                found = Some(d.process_id().value() as u32);
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    found
}

/// Our pid, then the served model as JSON, each on a line; replaces the file's content.
fn write_record(file: &mut File, served: Option<&Served>) -> std::io::Result<()> {
    let mut text = format!("{}\n", std::process::id());
    if let Some(s) = served {
        text.push_str(&serde_json::to_string(s).unwrap_or_default());
        text.push('\n');
    }
    file.set_len(0)?;
    file.rewind()?;
    file.write_all(text.as_bytes())
}

/// The holder's pid and served model, as far as they are there (the file is the user's own;
/// anything unreadable is simply absent).
fn read_record(file: &mut File) -> (Option<u32>, Option<Served>) {
    let mut s = String::new();
    if file.rewind().is_err() || file.take(64 << 10).read_to_string(&mut s).is_err() {
        return (None, None);
    }
    let mut lines = s.lines();
    let pid = lines.next().and_then(|l| l.trim().parse().ok());
    let served = lines.next().and_then(|l| serde_json::from_str(l).ok());
    (pid, served)
}

/// `<iceoryx2 root>/<prefix>gmmdet_<readable part>_<hash>.scorer.lock`: the same iceoryx2
/// domain (root path and prefix) and service name give the same file, and nothing else does.
fn lock_path(service: &str) -> Result<PathBuf, ServeError> {
    let domain = Domain::get()?;
    let root = domain.root();
    std::fs::create_dir_all(&root).map_err(|e| lock_error(&root, e))?;
    let readable: String = service
        .chars()
        .take(64)
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    Ok(root.join(format!(
        "{}gmmdet_{readable}_{:016x}.scorer.lock",
        domain.prefix(),
        fnv1a(service.as_bytes())
    )))
}

/// Opens (creating, 0600) without following a symlink planted in a shared directory.
fn open(path: &Path, extra: OFlags) -> Result<File, ServeError> {
    let fd = rustix::fs::open(
        path,
        OFlags::RDWR | OFlags::CREATE | OFlags::NOFOLLOW | OFlags::CLOEXEC | extra,
        Mode::RUSR | Mode::WUSR,
    )
    .map_err(|e| lock_error(path, e.into()))?;
    Ok(File::from(fd))
}

fn lock_error(path: &Path, e: std::io::Error) -> ServeError {
    ServeError::Lock {
        path: path.to_owned(),
        cause: e.to_string(),
    }
}
