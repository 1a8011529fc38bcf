//! `libgmmdet_c`: the C ABI of gmmdet, as `bindings/c/include/gmmdet.h` declares it (that header is
//! the contract; the message layouts are in `gmmdet_ipc.h` and `docs/schema.md`).
//!
//! Three kinds of opaque handle wrap the Rust clients of [`gmmdet_ipc`] and the scorer:
//! a publisher ([`gmmdet_ipc::DetectorPublisher`], zero-copy loans), a subscriber
//! ([`gmmdet_ipc::VerdictSubscriber`], views into shared memory) and an in-process scorer
//! ([`gmmdet_core::Scorer`] with `gmmdet serve`'s policy). Built as a cdylib (soname
//! `libgmmdet_c.so.<ABI major>`), a staticlib and an rlib (the Rust tests call the same
//! functions).
//!
//! Rules every entry point keeps:
//! - **Errors.** Each returns a `gmmdet_status`; a negative one leaves a message naming the
//!   argument or step in `gmmdet_last_error()`, per thread. NULL pointers, wrong sizes, values
//!   out of range, closed or foreign handles and stale tokens are error codes. Every body runs
//!   inside `catch_unwind`: a panic becomes `GMMDET_ERR_PANIC`, never an unwind into C.
//! - **Threads.** iceoryx2 ports may not move between threads, so a publisher or subscriber
//!   remembers the thread that opened it and refuses every other (`GMMDET_ERR_THREAD`). A scorer
//!   may move, but an atomic in-use flag (no lock) refuses a second thread while one scores.
//! - **Signals.** The library installs no signal handler: its clients are opened with
//!   [`gmmdet_ipc::SignalPolicy::LeaveToHost`] (iceoryx2's handling disabled on their nodes,
//!   no `Node::wait` or WaitSet). A wait cut short by a signal returns `GMMDET_INTERRUPTED`.
//! - **Hot paths.** Loans (at most two per publisher) and views (at most two per subscriber)
//!   live in fixed slots in the handle; a token names slot and generation, so a stale, copied
//!   or foreign token is `GMMDET_ERR_HANDLE`. Loan, send, wait, release and score allocate
//!   nothing of their own and take no lock.
//! - **Logging.** iceoryx2's logger is quieted on the first open unless `IOX2_LOG_LEVEL` says
//!   otherwise.
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(clippy::undocumented_unsafe_blocks)]

mod args;
pub mod control;
mod handle;
pub mod publisher;
pub mod qos;
pub mod scorer;
pub mod status;
pub mod subscriber;
pub mod version;

pub use args::MAX_LOGIT_DIM;
pub use publisher::*;
pub use qos::*;
pub use scorer::*;
pub use status::*;
pub use subscriber::*;
pub use version::*;

/// Quiets iceoryx2's logger once per process, on the first open.
fn quiet_iceoryx_once() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(gmmdet_ipc::quiet_iceoryx_logs);
}
