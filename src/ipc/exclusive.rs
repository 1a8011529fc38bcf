//! One scorer per service. iceoryx2's publisher limit is a count, not an exclusion: a second
//! scorer on a live service would answer every frame a second time, possibly with another
//! model. So a scorer holds an exclusive `flock` on a file named after the service, beside
//! iceoryx2's own files, for its whole life. The kernel drops the lock when the process dies,
//! however it dies, so the successor of a crashed scorer starts cleanly, and a standby scorer
//! can wait on the lock to take over.

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use rustix::fs::{flock, FlockOperation, Mode, OFlags};

use super::schema::fnv1a;
use super::{Domain, IpcError};
use crate::signals::Signals;

/// The held lock; dropping it (or dying) releases the service.
#[derive(Debug)]
pub struct ScorerLock {
    _file: File,
    path: PathBuf,
}

impl ScorerLock {
    /// Takes the service, or fails with [`IpcError::ScorerLive`] naming the live scorer's pid.
    pub fn acquire(service: &str) -> Result<Self, IpcError> {
        let path = lock_path(service)?;
        let mut file = open(&path)?;
        match flock(&file, FlockOperation::NonBlockingLockExclusive) {
            Ok(()) => Self::hold(file, path),
            Err(rustix::io::Errno::WOULDBLOCK) => Err(IpcError::ScorerLive {
                service: service.to_string(),
                pid: holder_pid(&mut file),
                lock: path,
            }),
            Err(e) => Err(lock_error(&path, e.into())),
        }
    }

    /// Waits until the service is free and takes it; `None` when SIGINT or SIGTERM came first.
    pub fn wait(service: &str, signals: &Signals) -> Result<Option<Self>, IpcError> {
        loop {
            match Self::acquire(service) {
                Err(IpcError::ScorerLive { .. }) if !signals.stop_requested() => {
                    std::thread::sleep(Duration::from_millis(50))
                }
                Err(IpcError::ScorerLive { .. }) => return Ok(None),
                other => return other.map(Some),
            }
        }
    }

    /// The lock file (tests and error messages name it).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes our pid into the file, for the error a second scorer reports.
    fn hold(mut file: File, path: PathBuf) -> Result<Self, IpcError> {
        let pid = std::process::id().to_string();
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| file.write_all(pid.as_bytes()))
            .map_err(|e| lock_error(&path, e))?;
        Ok(Self { _file: file, path })
    }
}

/// The pid the lock holder wrote, if it is there yet.
fn holder_pid(file: &mut File) -> Option<u32> {
    let mut s = String::new();
    file.read_to_string(&mut s).ok()?;
    s.trim().parse().ok()
}

/// `<iceoryx2 root>/<prefix>gmmdet_<readable part>_<hash>.scorer.lock`: the same iceoryx2
/// domain (root path and prefix) and service name give the same file, and nothing else does.
fn lock_path(service: &str) -> Result<PathBuf, IpcError> {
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
fn open(path: &Path) -> Result<File, IpcError> {
    let fd = rustix::fs::open(
        path,
        OFlags::RDWR | OFlags::CREATE | OFlags::NOFOLLOW | OFlags::CLOEXEC,
        Mode::RUSR | Mode::WUSR,
    )
    .map_err(|e| lock_error(path, e.into()))?;
    Ok(File::from(fd))
}

fn lock_error(path: &Path, e: std::io::Error) -> IpcError {
    IpcError::Lock {
        path: path.to_owned(),
        cause: e.to_string(),
    }
}
