//! What the publisher's and subscriber's waits share: how long one sleep may be, when a wait
//! ends, and who handles SIGINT and SIGTERM.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use crate::signals::Signals;
use crate::IpcError;

/// The longest single sleep of a wait; a longer timeout sleeps again (iceoryx2 turns the
/// timeout into OS time structures, which must not overflow).
pub(crate) const LONGEST_SLEEP: Duration = Duration::from_secs(3600);

/// The sleep to ask of a listener for `left` (not zero): iceoryx2 0.10 passes it to the socket as
/// SO_RCVTIMEO in whole microseconds, and a timeout that truncates to 0 there means "block
/// forever", so less than a microsecond is rounded up to one.
pub(crate) fn listener_sleep(left: Duration) -> Duration {
    left.clamp(Duration::from_micros(1), LONGEST_SLEEP)
}

/// When a wait of `timeout` from now ends; a timeout past what `Instant` can hold (a C caller's
/// `UINT64_MAX` nanoseconds, say) is capped at a century.
pub(crate) fn deadline(timeout: Duration) -> Instant {
    const CENTURY: Duration = Duration::from_secs(100 * 365 * 24 * 3600);
    let now = Instant::now();
    now.checked_add(timeout.min(CENTURY)).unwrap_or(now)
}

/// Who handles SIGINT and SIGTERM in a process that uses the clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SignalPolicy {
    /// gmmdet installs its flags ([`Signals::install`], chained in front of iceoryx2's
    /// handler): waits end at once after SIGINT or SIGTERM. A Rust program's default.
    #[default]
    Handle,
    /// No handler is installed and iceoryx2's is disabled on the client's node: the host
    /// (a C++ program with its own SIGINT/SIGTERM handling) keeps every signal. A wait cut short
    /// by any signal returns [`Received::Interrupted`] so the host can look at its own flags.
    LeaveToHost,
}

impl SignalPolicy {
    /// The process's flags under [`SignalPolicy::Handle`]; none otherwise.
    pub(crate) fn install(self) -> Result<Option<&'static Signals>, IpcError> {
        match self {
            SignalPolicy::Handle => Ok(Some(Signals::install()?)),
            SignalPolicy::LeaveToHost => Ok(None),
        }
    }

    pub(crate) fn iceoryx_mode(self) -> SignalHandlingMode {
        match self {
            SignalPolicy::Handle => SignalHandlingMode::HandleTerminationRequests,
            SignalPolicy::LeaveToHost => SignalHandlingMode::Disabled,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{listener_sleep, LONGEST_SLEEP};
    use std::time::Duration;

    #[test]
    fn a_listener_sleep_never_truncates_to_forever() {
        assert_eq!(
            listener_sleep(Duration::from_nanos(1)),
            Duration::from_micros(1)
        );
        assert_eq!(
            listener_sleep(Duration::from_nanos(999)),
            Duration::from_micros(1)
        );
        assert_eq!(
            listener_sleep(Duration::from_millis(20)),
            Duration::from_millis(20)
        );
        assert_eq!(listener_sleep(Duration::MAX), LONGEST_SLEEP);
    }
}
