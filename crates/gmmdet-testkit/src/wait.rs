//! Polling with a deadline: what a test waits on when nothing wakes it.

use std::time::{Duration, Instant};

/// Polls `f` every 2 ms until it is true or `secs` pass; its last answer.
pub fn wait_until(secs: f64, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + Duration::from_secs_f64(secs);
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    f()
}
