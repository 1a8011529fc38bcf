//! The library leaves signals to the host: opening and waiting install no handler, and a
//! signal the host handles cuts a wait short as GMMDET_INTERRUPTED. Its own test binary, so no
//! other test's Rust clients install gmmdet's handlers in this process.

use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use gmmdet_c::*;
use gmmdet_ipc::schema::HEAD_SOFTMAX;

fn ok(status: gmmdet_status) {
    // SAFETY: never NULL, NUL-terminated.
    let m = unsafe { CStr::from_ptr(gmmdet_last_error()) };
    assert_eq!(status, GMMDET_OK, "{m:?}");
}

fn service(tag: &str) -> CString {
    CString::new(format!("gmmdet-capi-sig-{}-{tag}", std::process::id())).unwrap()
}

fn view() -> gmmdet_verdict_view {
    gmmdet_verdict_view {
        header: null(),
        records: null(),
        per_class: null(),
        num_detections: 0,
        num_classes: 0,
        token: 0,
    }
}

/// The disposition of `sig` now: SIG_DFL or SIG_IGN unless someone installed a handler.
fn disposition(sig: i32) -> libc::sighandler_t {
    // SAFETY: a query only (NULL new action), into a zeroed struct.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        assert_eq!(libc::sigaction(sig, null(), &mut old), 0);
        old.sa_sigaction
    }
}

/// The signals iceoryx2's handler takes when it is installed (SIGUSR2 is left out: the other
/// test installs a handler for it).
const WATCHED: [i32; 7] = [
    libc::SIGINT,
    libc::SIGTERM,
    libc::SIGCONT,
    libc::SIGTSTP,
    libc::SIGQUIT,
    libc::SIGUSR1,
    libc::SIGHUP,
];

#[test]
fn opening_and_waiting_install_no_handler() {
    let before: Vec<_> = WATCHED.iter().map(|&s| disposition(s)).collect();
    // No handler yet: default or ignored (a parent such as nohup may leave SIGHUP ignored).
    assert!(
        before
            .iter()
            .all(|&d| d == libc::SIG_DFL || d == libc::SIG_IGN),
        "the test starts with no handler installed"
    );
    let name = service("quiet");
    let (mut p, mut s) = (null_mut(), null_mut());
    let mut v = view();
    // SAFETY: a valid name, writable out pointers, live handles on this thread.
    unsafe {
        ok(gmmdet_subscriber_open(name.as_ptr(), null(), &mut s));
        ok(gmmdet_publisher_open(
            name.as_ptr(),
            3,
            4,
            HEAD_SOFTMAX,
            null(),
            &mut p,
        ));
        assert_eq!(
            gmmdet_subscriber_wait(s, 20_000_000, &mut v),
            GMMDET_TIMEOUT
        );
        assert_eq!(gmmdet_subscriber_wait(s, 0, &mut v), GMMDET_TIMEOUT);
        assert_eq!(
            gmmdet_publisher_wait_for_scorer(p, 5_000_000),
            GMMDET_TIMEOUT
        );
        ok(gmmdet_publisher_publish(
            p,
            0,
            0,
            0,
            null(),
            null(),
            0,
            null_mut(),
        ));
        ok(gmmdet_publisher_close(&mut p));
        ok(gmmdet_subscriber_close(&mut s));
    }
    let after: Vec<_> = WATCHED.iter().map(|&s| disposition(s)).collect();
    assert_eq!(after, before, "no handler was installed");
}

#[test]
fn a_signal_interrupts_a_wait() {
    // The host's own handler (signal-hook sets SA_RESTART, which a timed wait ignores).
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(libc::SIGUSR2, Arc::clone(&flag)).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let waiter = std::thread::spawn(move || {
        let name = service("interrupt");
        let mut s = null_mut();
        let mut v = view();
        // SAFETY: a valid name and out pointers; the handle stays on this thread.
        unsafe {
            ok(gmmdet_subscriber_open(name.as_ptr(), null(), &mut s));
            // SAFETY: pthread_self has no preconditions.
            tx.send(libc::pthread_self() as u64).unwrap();
            let t = Instant::now();
            let status = gmmdet_subscriber_wait(s, 20_000_000_000, &mut v);
            let waited = t.elapsed();
            assert!(v.header.is_null());
            ok(gmmdet_subscriber_close(&mut s));
            (status, waited)
        }
    });
    let thread = rx.recv().unwrap() as libc::pthread_t;
    // Signal until the waiter returns: one sent before it sleeps interrupts nothing.
    let t = Instant::now();
    while !waiter.is_finished() && t.elapsed() < Duration::from_secs(15) {
        // SAFETY: the thread is not yet joined, so its id is still valid (ESRCH once it ended).
        let r = unsafe { libc::pthread_kill(thread, libc::SIGUSR2) };
        assert!(r == 0 || r == libc::ESRCH, "pthread_kill: {r}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let (status, waited) = waiter.join().unwrap();
    assert_eq!(status, GMMDET_INTERRUPTED, "after {waited:?}");
    assert!(waited < Duration::from_secs(15));
    assert!(
        flag.load(std::sync::atomic::Ordering::Relaxed),
        "the host's handler ran"
    );
}
