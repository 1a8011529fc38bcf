//! Status codes, this thread's last error, and the guard every entry point runs its body in:
//! it catches panics (none may cross the C boundary), records the message of an error and
//! clears it after a success.

use std::cell::RefCell;
use std::ffi::{c_char, CStr};
use std::io::Write;
use std::panic::{catch_unwind, AssertUnwindSafe};

use gmmdet_core::model::ModelError;
use gmmdet_ipc::IpcError;

/// `gmmdet_status`: 0, a positive outcome, or a negative error code.
#[allow(non_camel_case_types)]
pub type gmmdet_status = i32;

pub const GMMDET_OK: gmmdet_status = 0;
pub const GMMDET_TIMEOUT: gmmdet_status = 1;
pub const GMMDET_INTERRUPTED: gmmdet_status = 2;
pub const GMMDET_ERR_NULL: gmmdet_status = -1;
pub const GMMDET_ERR_ARGUMENT: gmmdet_status = -2;
pub const GMMDET_ERR_SIZE: gmmdet_status = -3;
pub const GMMDET_ERR_HANDLE: gmmdet_status = -4;
pub const GMMDET_ERR_THREAD: gmmdet_status = -5;
pub const GMMDET_ERR_LIMIT: gmmdet_status = -6;
pub const GMMDET_ERR_TRANSPORT: gmmdet_status = -7;
pub const GMMDET_ERR_MODEL: gmmdet_status = -8;
pub const GMMDET_ERR_PANIC: gmmdet_status = -9;
/// Raised by the C++ wrapper for a library whose ABI does not serve its header; the library
/// itself never returns it (it cannot know the caller's header).
pub const GMMDET_ERR_VERSION: gmmdet_status = -10;

/// Every status and its name, as gmmdet.h defines them.
pub const STATUSES: [(gmmdet_status, &CStr); 13] = [
    (GMMDET_OK, c"GMMDET_OK"),
    (GMMDET_TIMEOUT, c"GMMDET_TIMEOUT"),
    (GMMDET_INTERRUPTED, c"GMMDET_INTERRUPTED"),
    (GMMDET_ERR_NULL, c"GMMDET_ERR_NULL"),
    (GMMDET_ERR_ARGUMENT, c"GMMDET_ERR_ARGUMENT"),
    (GMMDET_ERR_SIZE, c"GMMDET_ERR_SIZE"),
    (GMMDET_ERR_HANDLE, c"GMMDET_ERR_HANDLE"),
    (GMMDET_ERR_THREAD, c"GMMDET_ERR_THREAD"),
    (GMMDET_ERR_LIMIT, c"GMMDET_ERR_LIMIT"),
    (GMMDET_ERR_TRANSPORT, c"GMMDET_ERR_TRANSPORT"),
    (GMMDET_ERR_MODEL, c"GMMDET_ERR_MODEL"),
    (GMMDET_ERR_PANIC, c"GMMDET_ERR_PANIC"),
    (GMMDET_ERR_VERSION, c"GMMDET_ERR_VERSION"),
];

/// Why a call failed; each kind is one status code. The message names the argument or the
/// step that was wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{0} is NULL")]
    Null(&'static str),
    #[error("{0}")]
    Argument(String),
    #[error("{0}")]
    Size(String),
    #[error("{0}")]
    Handle(String),
    #[error("{0}")]
    Thread(String),
    #[error("{0}")]
    Limit(String),
    #[error("{0}")]
    Transport(String),
    #[error("{0}")]
    Model(String),
    #[error("panic (a bug in gmmdet; close the handle): {0}")]
    Panic(String),
}

impl Error {
    pub fn code(&self) -> gmmdet_status {
        match self {
            Error::Null(_) => GMMDET_ERR_NULL,
            Error::Argument(_) => GMMDET_ERR_ARGUMENT,
            Error::Size(_) => GMMDET_ERR_SIZE,
            Error::Handle(_) => GMMDET_ERR_HANDLE,
            Error::Thread(_) => GMMDET_ERR_THREAD,
            Error::Limit(_) => GMMDET_ERR_LIMIT,
            Error::Transport(_) => GMMDET_ERR_TRANSPORT,
            Error::Model(_) => GMMDET_ERR_MODEL,
            Error::Panic(_) => GMMDET_ERR_PANIC,
        }
    }
}

/// Names, QoS values and frame shapes are the caller's arguments; the rest is the transport.
impl From<IpcError> for Error {
    fn from(e: IpcError) -> Self {
        match e {
            IpcError::ServiceName(_) | IpcError::Qos(_) | IpcError::Frame(_) => {
                Error::Argument(e.to_string())
            }
            _ => Error::Transport(e.to_string()),
        }
    }
}

impl From<ModelError> for Error {
    fn from(e: ModelError) -> Self {
        Error::Model(e.to_string())
    }
}

thread_local! {
    /// This thread's last error message, NUL-terminated; empty after a success. Cleared
    /// without freeing, so a success never allocates.
    static LAST_ERROR: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

fn clear_last_error() {
    let _ = LAST_ERROR.try_with(|m| m.borrow_mut().clear());
}

fn set_last_error(func: &str, e: &Error) {
    let _ = LAST_ERROR.try_with(|m| {
        let mut m = m.borrow_mut();
        m.clear();
        let _ = write!(m, "{func}: {e}");
        // An interior NUL would cut the message short in C.
        m.iter_mut().filter(|b| **b == 0).for_each(|b| *b = b'?');
        m.push(0);
    });
}

/// This thread's last error ("" after a success); valid until the next call on this thread
/// that records or clears it.
pub(crate) fn last_error_ptr() -> *const c_char {
    LAST_ERROR
        .try_with(|m| {
            let m = m.borrow();
            if m.is_empty() {
                c"".as_ptr()
            } else {
                m.as_ptr().cast()
            }
        })
        .unwrap_or(c"".as_ptr())
}

/// Runs an entry point's body: its status on success (clearing the last error), its error's
/// code and message otherwise, and a caught panic as [`GMMDET_ERR_PANIC`].
pub(crate) fn guard(
    func: &'static str,
    body: impl FnOnce() -> Result<gmmdet_status, Error>,
) -> gmmdet_status {
    // AssertUnwindSafe: after a panic the handle may be inconsistent; the status tells the
    // caller to close it, which only frees.
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(status)) => {
            clear_last_error();
            status
        }
        Ok(Err(e)) => {
            set_last_error(func, &e);
            e.code()
        }
        Err(payload) => {
            let e = Error::Panic(panic_message(payload.as_ref()));
            // The payload's own drop could panic in turn; keep it from unwinding out.
            let _ = catch_unwind(AssertUnwindSafe(move || drop(payload)));
            set_last_error(func, &e);
            e.code()
        }
    }
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// `gmmdet_status_name`: the name of a status, "unknown status" for other values.
pub(crate) fn status_name(status: gmmdet_status) -> &'static CStr {
    STATUSES
        .iter()
        .find(|(s, _)| *s == status)
        .map_or(c"unknown status", |(_, name)| name)
}

/// An entry point that panics, for the test that no panic crosses the boundary.
#[cfg(test)]
#[no_mangle]
pub extern "C" fn gmmdet_test_panic(code: i32) -> gmmdet_status {
    guard("gmmdet_test_panic", || {
        if code != 0 {
            panic!("boom {code}");
        }
        Ok(GMMDET_OK)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last() -> String {
        // SAFETY: last_error_ptr is never NULL and points at a NUL-terminated string.
        unsafe { CStr::from_ptr(last_error_ptr()) }
            .to_str()
            .unwrap()
            .to_string()
    }

    #[test]
    fn a_panic_becomes_err_panic_with_its_message() {
        let s = gmmdet_test_panic(7);
        assert_eq!(s, GMMDET_ERR_PANIC);
        let m = last();
        assert!(
            m.starts_with("gmmdet_test_panic: panic") && m.ends_with("boom 7"),
            "{m}"
        );
        let s = guard("gmmdet_test_panic", || std::panic::panic_any(5u8));
        assert_eq!(s, GMMDET_ERR_PANIC);
        assert!(last().contains("without a message"));
        assert_eq!(gmmdet_test_panic(0), GMMDET_OK);
        assert_eq!(last(), "");
        assert_eq!(guard("ok", || Ok(GMMDET_TIMEOUT)), GMMDET_TIMEOUT);
        assert_eq!(last(), "", "a success clears the message");
    }

    #[test]
    fn messages_are_per_thread_and_nul_free() {
        let s = guard("f", || Err(Error::Argument("a\0b".into())));
        assert_eq!(s, GMMDET_ERR_ARGUMENT);
        assert_eq!(last(), "f: a?b");
        std::thread::spawn(|| assert_eq!(last(), ""))
            .join()
            .unwrap();
        assert_eq!(last(), "f: a?b");
    }

    #[test]
    fn every_status_has_its_name() {
        for (s, name) in STATUSES {
            assert_eq!(status_name(s), name);
        }
        assert_eq!(status_name(3), c"unknown status");
        assert_eq!(status_name(i32::MIN), c"unknown status");
    }
}
