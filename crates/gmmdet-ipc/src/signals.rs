//! Which signals end a gmmdet process: SIGINT and SIGTERM, nothing else.
//!
//! iceoryx2 installs its own handler for SIGINT, SIGTERM and the job-control and user signals
//! (SIGCONT, SIGTSTP, SIGQUIT, SIGUSR1/2, SIGPROF, ...). It remembers only the *last* signal, and
//! reading it clears it, so a SIGCONT right after a SIGTERM hides the SIGTERM; its WaitSet and
//! `Node::wait` report any of those signals as an interruption. gmmdet therefore keeps its own
//! sticky flags, chained in front of iceoryx2's handler, and a loop that wakes up asks
//! [`Signals::stop_requested`] instead of treating every wake-up as a stop.
//!
//! SIGHUP reloads the model: `gmmdet serve` calls [`Signals::catch_hangup`], and its control
//! thread takes the flag and re-reads the model file, so a closed terminal or a supervisor's
//! reload never ends it. Library clients leave SIGHUP to the application.
//!
//! A service must not die of a stray signal either, so `gmmdet serve` (and the tunnel) also
//! ignore every other signal whose default action would end them ([`Signals::ignore_the_rest`]):
//! timers (SIGALRM, SIGVTALRM, SIGPROF), SIGPWR, SIGQUIT, SIGUSR1/2, SIGIO, SIGSTKFLT, the
//! real-time signals, and SIGPIPE; SIGXFSZ, so a write over the file-size limit fails with EFBIG
//! and is counted like any failed write; SIGXCPU, so a soft CPU limit only warns (the hard limit
//! kills with SIGKILL, which a supervisor sees); SIGSYS and SIGTRAP as sent by `kill` (the kernel
//! still delivers a real trap or a seccomp violation with the default action). Faults are left
//! as they are: a real SIGSEGV, SIGBUS, SIGFPE or SIGILL ends the process (going on would be
//! wrong), and so does `kill -ILL` or `kill -FPE`; `kill -SEGV` and `kill -BUS` are taken once
//! by Rust's stack-overflow handler (which then restores the default), and `kill -ABRT` by
//! iceoryx2's handler, which ignores it; `abort()` itself still ends the process.

use std::os::raw::c_int;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};

/// The process's signal flags, installed once ([`Signals::install`]).
#[derive(Debug)]
pub struct Signals {
    stop: Arc<AtomicBool>,
    hangup: Arc<AtomicBool>,
    hangup_caught: OnceLock<Result<(), SignalError>>,
}

#[derive(Debug, Clone, thiserror::Error)]
#[error("installing the signal handlers: {0}")]
pub struct SignalError(String);

static SIGNALS: OnceLock<Result<Signals, SignalError>> = OnceLock::new();

fn io(e: std::io::Error) -> SignalError {
    SignalError(e.to_string())
}

impl Signals {
    /// Installs the flags on first use and returns them. iceoryx2's handler is installed first,
    /// so that ours chains in front of it instead of being replaced by it later.
    pub fn install() -> Result<&'static Signals, SignalError> {
        SIGNALS
            .get_or_init(Self::register)
            .as_ref()
            .map_err(Clone::clone)
    }

    fn register() -> Result<Signals, SignalError> {
        // Creates iceoryx2's handler singleton (it registers its handlers on creation).
        let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
        let signals = Signals {
            stop: Arc::new(AtomicBool::new(false)),
            hangup: Arc::new(AtomicBool::new(false)),
            hangup_caught: OnceLock::new(),
        };
        for sig in [SIGINT, SIGTERM] {
            signal_hook::flag::register(sig, Arc::clone(&signals.stop)).map_err(io)?;
        }
        Ok(signals)
    }

    /// SIGHUP no longer ends the process; [`Signals::take_hangup`] reports it.
    pub fn catch_hangup(&self) -> Result<(), SignalError> {
        self.hangup_caught
            .get_or_init(|| {
                signal_hook::flag::register(SIGHUP, Arc::clone(&self.hangup))
                    .map(drop)
                    .map_err(io)
            })
            .clone()
    }

    /// Ignores every signal of [`IGNORED`] and the real-time ones that still have their
    /// default action (a handler installed by iceoryx2 or the application is left alone).
    pub fn ignore_the_rest(&self) -> Result<(), SignalError> {
        IGNORED
            .iter()
            .copied()
            .chain(libc::SIGRTMIN()..=libc::SIGRTMAX())
            .try_for_each(ignore_if_default)
    }

    /// True once SIGINT or SIGTERM arrived; stays true.
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// True once per SIGHUP (or burst of them) since the last call.
    pub fn take_hangup(&self) -> bool {
        self.hangup.swap(false, Ordering::Relaxed)
    }
}

/// The signals that would end a service by default and mean nothing to it (the module doc says
/// why each).
pub const IGNORED: &[c_int] = &[
    libc::SIGALRM,
    libc::SIGVTALRM,
    libc::SIGPROF,
    libc::SIGPWR,
    libc::SIGQUIT,
    libc::SIGUSR1,
    libc::SIGUSR2,
    libc::SIGIO,
    libc::SIGSTKFLT,
    libc::SIGPIPE,
    libc::SIGXFSZ,
    libc::SIGXCPU,
    libc::SIGSYS,
    libc::SIGTRAP,
];

/// Sets `sig` to SIG_IGN if it has its default action.
fn ignore_if_default(sig: c_int) -> Result<(), SignalError> {
    let failed = || SignalError(format!("signal {sig}: {}", std::io::Error::last_os_error()));
    // SAFETY: an all-zero sigaction is a valid value (no handler, empty mask, no flags).
    let mut old: libc::sigaction = unsafe { std::mem::zeroed() };
    // SAFETY: a null new action only reads the current one into `old`, which is valid.
    if unsafe { libc::sigaction(sig, std::ptr::null(), &mut old) } != 0 {
        return Err(failed());
    }
    if old.sa_sigaction != libc::SIG_DFL {
        return Ok(());
    }
    // SAFETY: as above, a valid all-zero sigaction.
    let mut ignore: libc::sigaction = unsafe { std::mem::zeroed() };
    ignore.sa_sigaction = libc::SIG_IGN;
    // SAFETY: installs SIG_IGN, so no handler code ever runs for it; `ignore` is valid.
    if unsafe { libc::sigaction(sig, &ignore, std::ptr::null_mut()) } != 0 {
        return Err(failed());
    }
    Ok(())
}
