//! Service names no other test, bench or run of either uses (the process id and a counter).

use std::sync::atomic::{AtomicU32, Ordering};

/// `gmmdet-test-<pid>-<n>-<tag>`.
pub fn unique_service(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "gmmdet-test-{}-{}-{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    )
}
