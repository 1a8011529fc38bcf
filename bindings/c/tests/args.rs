//! Every bad argument gmmdet.h names returns its code and a last error that names the
//! problem: NULL pointers, closed and foreign handles, stale, copied and foreign tokens, the
//! two-loan limit, wrong sizes and dimensions, bad heads, service names, QoS values and model
//! files, and handles used from the wrong thread. No scorer process is needed for these.

use std::ffi::{c_char, CStr, CString};
use std::path::PathBuf;
use std::ptr::{null, null_mut};
use std::sync::atomic::{AtomicU32, Ordering};

use gmmdet_c::*;
use gmmdet_ipc::schema::{DetectionMeta, Verdict, HEAD_SIGMOID, HEAD_SOFTMAX, MAX_DETECTIONS};

fn last_error() -> String {
    // SAFETY: never NULL, NUL-terminated.
    unsafe { CStr::from_ptr(gmmdet_last_error()) }
        .to_string_lossy()
        .into_owned()
}

/// Asserts the status and that the last error mentions each of `needles`.
#[track_caller]
fn expect(status: gmmdet_status, code: gmmdet_status, needles: &[&str]) {
    let m = last_error();
    assert_eq!(
        status,
        code,
        "expected {:?}, got {:?}: {m}",
        // SAFETY: static strings.
        unsafe { CStr::from_ptr(gmmdet_status_name(code)) },
        unsafe { CStr::from_ptr(gmmdet_status_name(status)) }
    );
    if code < 0 {
        assert!(!m.is_empty(), "an error leaves a message");
        for n in needles {
            assert!(m.contains(n), "{m:?} should mention {n:?}");
        }
    } else {
        assert_eq!(m, "", "a success clears the message");
    }
}

#[track_caller]
fn ok(status: gmmdet_status) {
    expect(status, GMMDET_OK, &[]);
}

/// A service name no other test or run uses.
fn service(tag: &str) -> CString {
    static N: AtomicU32 = AtomicU32::new(0);
    CString::new(format!(
        "gmmdet-capi-{}-{}-{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ))
    .unwrap()
}

fn publisher(name: &CStr, d: u32) -> *mut gmmdet_publisher {
    let mut p = null_mut();
    // SAFETY: a valid name, defaults, a writable out pointer.
    ok(unsafe { gmmdet_publisher_open(name.as_ptr(), 1, d, HEAD_SOFTMAX, null(), &mut p) });
    p
}

fn subscriber(name: &CStr) -> *mut gmmdet_subscriber {
    let mut s = null_mut();
    // SAFETY: as above.
    ok(unsafe { gmmdet_subscriber_open(name.as_ptr(), null(), &mut s) });
    s
}

fn empty_loan() -> gmmdet_loan {
    gmmdet_loan {
        metas: null_mut(),
        logits: null_mut(),
        num_detections: 0,
        logit_dim: 0,
        token: 0,
    }
}

fn empty_view() -> gmmdet_verdict_view {
    gmmdet_verdict_view {
        header: null(),
        records: null(),
        per_class: null(),
        num_detections: 0,
        num_classes: 0,
        token: 0,
    }
}

/// A 3-class softmax model (D = 4) saved in `dir`.
fn model_file(dir: &std::path::Path) -> (PathBuf, CString) {
    let p = dir.join("m.safetensors");
    gmmdet_core::random_model(3, 2, 1).save(&p).unwrap();
    let c = CString::new(p.to_str().unwrap()).unwrap();
    (p, c)
}

fn scorer(path: &CStr) -> *mut gmmdet_scorer {
    let mut s = null_mut();
    // SAFETY: a valid path, a writable out pointer.
    ok(unsafe { gmmdet_scorer_open(path.as_ptr(), &mut s) });
    s
}

#[test]
fn versions_names_and_defaults() {
    assert_eq!(gmmdet_abi_version(), (1 << 16) | 1);
    assert_eq!(gmmdet_schema_version(), gmmdet_ipc::schema::SCHEMA_VERSION);
    // SAFETY: static strings.
    unsafe {
        assert_eq!(
            CStr::from_ptr(gmmdet_version_string()).to_str().unwrap(),
            "0.1.0"
        );
        assert_eq!(
            CStr::from_ptr(gmmdet_status_name(GMMDET_ERR_LIMIT)),
            c"GMMDET_ERR_LIMIT"
        );
        assert_eq!(CStr::from_ptr(gmmdet_status_name(42)), c"unknown status");
    }
    let mut q = gmmdet_qos {
        max_detectors: 0,
        max_verdict_subscribers: 0,
        buffer: 0,
        max_nodes: 0,
    };
    // SAFETY: a writable struct, then NULL.
    unsafe {
        ok(gmmdet_qos_default(&mut q));
        expect(
            gmmdet_qos_default(null_mut()),
            GMMDET_ERR_NULL,
            &["gmmdet_qos_default", "out is NULL"],
        );
    }
    assert_eq!(q, gmmdet_ipc::Qos::default().into());
}

#[test]
fn publisher_open_refuses_each_bad_argument() {
    let name = service("open");
    let mut p = null_mut();
    let bad_qos = |f: fn(&mut gmmdet_qos)| {
        let mut q = gmmdet_ipc::Qos::default().into();
        f(&mut q);
        q
    };
    let long = CString::new("x".repeat(300)).unwrap();
    let not_utf8 = [0xffu8 as c_char, 0];
    // SAFETY: every pointer is NULL, a valid C string or a writable out pointer.
    unsafe {
        let open = |s: *const c_char, d: u32, head: u32, q: *const gmmdet_qos, out| {
            gmmdet_publisher_open(s, 1, d, head, q, out)
        };
        expect(
            open(null(), 7, 0, null(), &mut p),
            GMMDET_ERR_NULL,
            &["gmmdet_publisher_open", "service is NULL"],
        );
        expect(
            open(name.as_ptr(), 7, 0, null(), null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(
            open(c"".as_ptr(), 7, 0, null(), &mut p),
            GMMDET_ERR_ARGUMENT,
            &["service", "empty"],
        );
        expect(
            open(not_utf8.as_ptr(), 7, 0, null(), &mut p),
            GMMDET_ERR_ARGUMENT,
            &["service is not UTF-8"],
        );
        expect(
            open(long.as_ptr(), 7, 0, null(), &mut p),
            GMMDET_ERR_ARGUMENT,
            &["invalid service name"],
        );
        expect(
            open(name.as_ptr(), 0, 0, null(), &mut p),
            GMMDET_ERR_ARGUMENT,
            &["logit_dim 0"],
        );
        expect(
            open(name.as_ptr(), 4097, 0, null(), &mut p),
            GMMDET_ERR_ARGUMENT,
            &["logit_dim 4097", "1..=4096"],
        );
        expect(
            open(name.as_ptr(), 7, 2, null(), &mut p),
            GMMDET_ERR_ARGUMENT,
            &["head 2"],
        );
        for (q, what) in [
            (
                bad_qos(|q| q.buffer = 0),
                "buffer must be in 1..=256, got 0",
            ),
            (bad_qos(|q| q.buffer = 257), "buffer"),
            (bad_qos(|q| q.max_detectors = 49), "max detectors"),
            (
                bad_qos(|q| q.max_verdict_subscribers = 0),
                "max verdict subscribers",
            ),
            (bad_qos(|q| q.max_nodes = 0), "max nodes"),
        ] {
            expect(
                open(name.as_ptr(), 7, 0, &q, &mut p),
                GMMDET_ERR_ARGUMENT,
                &["qos", what],
            );
        }
        assert!(p.is_null(), "a failed open leaves *out NULL");
        // A QoS that asks for more than the service's creator set: iceoryx2 refuses.
        let first = publisher(&name, 7);
        let more = bad_qos(|q| q.buffer = 64);
        expect(
            open(name.as_ptr(), 7, 0, &more, &mut p),
            GMMDET_ERR_TRANSPORT,
            &["iceoryx2", "logits"],
        );
        let mut first = first;
        ok(gmmdet_publisher_close(&mut first));
        // The largest dimension is fine, and so are its frames.
        let widest = service("widest");
        ok(open(widest.as_ptr(), MAX_LOGIT_DIM, 0, null(), &mut p));
        let mut l = empty_loan();
        ok(gmmdet_publisher_loan(p, 1000, &mut l));
        assert_eq!(l.logit_dim, MAX_LOGIT_DIM);
        ok(gmmdet_publisher_discard(p, &mut l));
        ok(gmmdet_publisher_close(&mut p));
        // Sigmoid heads are fine.
        ok(open(name.as_ptr(), 5, HEAD_SIGMOID, null(), &mut p));
        ok(gmmdet_publisher_close(&mut p));
    }
}

#[test]
fn loans_tokens_and_the_two_loan_limit() {
    let name = service("loans");
    let mut a = publisher(&name, 4);
    let mut b = publisher(&name, 4);
    let (mut l1, mut l2, mut l3) = (empty_loan(), empty_loan(), empty_loan());
    // SAFETY: live publishers on this thread; loans are writable structs.
    unsafe {
        expect(
            gmmdet_publisher_loan(null_mut(), 1, &mut l1),
            GMMDET_ERR_NULL,
            &["publisher is NULL"],
        );
        expect(
            gmmdet_publisher_loan(a, 1, null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(
            gmmdet_publisher_loan(a, MAX_DETECTIONS + 1, &mut l1),
            GMMDET_ERR_ARGUMENT,
            &["num_detections 65537", "GMMDET_MAX_DETECTIONS"],
        );
        ok(gmmdet_publisher_loan(a, 2, &mut l1));
        assert!(!l1.metas.is_null() && !l1.logits.is_null() && l1.token != 0);
        assert_eq!((l1.num_detections, l1.logit_dim), (2, 4));
        ok(gmmdet_publisher_loan(a, 0, &mut l2));
        assert!(
            l2.metas.is_null() && l2.logits.is_null(),
            "an empty loan has NULL views"
        );
        expect(
            gmmdet_publisher_loan(a, 1, &mut l3),
            GMMDET_ERR_LIMIT,
            &["2 loans are outstanding"],
        );
        let metas = [DetectionMeta::default()];
        let x = [0f32; 4];
        expect(
            gmmdet_publisher_publish(a, 0, 0, 1, metas.as_ptr(), x.as_ptr(), 4, null_mut()),
            GMMDET_ERR_LIMIT,
            &["loans are outstanding"],
        );
        // The loan is ours to write: every meta and every logit.
        for i in 0..2 {
            l1.metas.add(i).write(DetectionMeta {
                label: i as u32,
                ..Default::default()
            });
            for j in 0..4 {
                l1.logits.add(i * 4 + j).write(j as f32);
            }
        }
        // A copy of a loan is sent once; the copy's token is stale afterwards.
        let copy = gmmdet_loan { ..l1 };
        let mut copy = copy;
        let mut heard = 7;
        ok(gmmdet_publisher_send(a, &mut l1, 1, 2, &mut heard));
        assert_eq!(
            (heard, l1.token),
            (0, 0),
            "nobody subscribed; the loan is zeroed"
        );
        expect(
            gmmdet_publisher_send(a, &mut copy, 1, 2, null_mut()),
            GMMDET_ERR_HANDLE,
            &["not an outstanding loan"],
        );
        expect(
            gmmdet_publisher_send(a, &mut l1, 1, 2, null_mut()),
            GMMDET_ERR_HANDLE,
            &["token 0x0"],
        );
        expect(
            gmmdet_publisher_send(a, null_mut(), 1, 2, null_mut()),
            GMMDET_ERR_NULL,
            &["loan is NULL"],
        );
        expect(
            gmmdet_publisher_send(null_mut(), &mut l2, 1, 2, null_mut()),
            GMMDET_ERR_NULL,
            &["publisher is NULL"],
        );
        // Another publisher's loan is refused and left intact for its owner.
        let mut lb = empty_loan();
        ok(gmmdet_publisher_loan(b, 1, &mut lb));
        let token = lb.token;
        expect(
            gmmdet_publisher_send(a, &mut lb, 1, 2, null_mut()),
            GMMDET_ERR_HANDLE,
            &["another publisher's"],
        );
        expect(
            gmmdet_publisher_discard(a, &mut lb),
            GMMDET_ERR_HANDLE,
            &["not an outstanding loan"],
        );
        assert_eq!(lb.token, token);
        ok(gmmdet_publisher_discard(b, &mut lb));
        assert_eq!(lb.token, 0);
        expect(
            gmmdet_publisher_discard(b, &mut lb),
            GMMDET_ERR_HANDLE,
            &["discarded"],
        );
        expect(
            gmmdet_publisher_discard(b, null_mut()),
            GMMDET_ERR_NULL,
            &["loan is NULL"],
        );
        // A forged token: right tag, wrong slot or generation.
        let mut forged = gmmdet_loan {
            token: l2.token ^ 0x10,
            ..empty_loan()
        };
        expect(
            gmmdet_publisher_send(a, &mut forged, 1, 2, null_mut()),
            GMMDET_ERR_HANDLE,
            &["not an outstanding loan"],
        );
        forged.token = l2.token | 0xf;
        expect(
            gmmdet_publisher_discard(a, &mut forged),
            GMMDET_ERR_HANDLE,
            &["not an outstanding loan"],
        );
        // One slot is free again: a loan and the copying publish both work.
        ok(gmmdet_publisher_loan(a, 3, &mut l3));
        ok(gmmdet_publisher_discard(a, &mut l3));
        // A send that fails after naming one of the publisher's loans still consumes it.
        ok(gmmdet_publisher_loan(a, 3, &mut l3));
        let mut word = [0u32; 2];
        let misaligned = (word.as_mut_ptr() as *mut u8).add(1) as *mut u32;
        expect(
            gmmdet_publisher_send(a, &mut l3, 4, 0, misaligned),
            GMMDET_ERR_ARGUMENT,
            &["subscribers", "misaligned"],
        );
        assert_eq!(l3.token, 0, "the loan was consumed and zeroed");
        ok(gmmdet_publisher_send(a, &mut l2, 3, 0, null_mut()));
        // Closing with a loan outstanding gives it back.
        ok(gmmdet_publisher_loan(a, 1, &mut l3));
        ok(gmmdet_publisher_close(&mut a));
        ok(gmmdet_publisher_close(&mut b));
        assert!(a.is_null() && b.is_null());
    }
}

#[test]
fn publish_sizes_and_null_buffers() {
    let name = service("publish");
    let mut p = publisher(&name, 4);
    let metas = [DetectionMeta::default(); 2];
    let x = [0.5f32; 8];
    let mut heard = 9;
    // SAFETY: buffers hold what their lengths say, or are NULL.
    unsafe {
        let publish = |n: u32, m: *const DetectionMeta, l: *const f32, len: usize| {
            gmmdet_publisher_publish(p, 1, 0, n, m, l, len, null_mut())
        };
        expect(
            publish(2, metas.as_ptr(), x.as_ptr(), 7),
            GMMDET_ERR_SIZE,
            &["logits_len 7", "2 detections x logit_dim 4 need 8"],
        );
        expect(
            publish(0, null(), null(), 1),
            GMMDET_ERR_SIZE,
            &["logits_len 1"],
        );
        expect(
            publish(2, null(), x.as_ptr(), 8),
            GMMDET_ERR_NULL,
            &["metas is NULL"],
        );
        expect(
            publish(2, metas.as_ptr(), null(), 8),
            GMMDET_ERR_NULL,
            &["logits is NULL"],
        );
        expect(
            publish(MAX_DETECTIONS + 1, null(), null(), 0),
            GMMDET_ERR_ARGUMENT,
            &["num_detections"],
        );
        let misaligned = (x.as_ptr() as *const u8).add(1) as *const f32;
        expect(
            publish(1, metas.as_ptr(), misaligned, 4),
            GMMDET_ERR_ARGUMENT,
            &["logits", "aligned"],
        );
        ok(gmmdet_publisher_publish(
            p,
            1,
            0,
            2,
            metas.as_ptr(),
            x.as_ptr(),
            8,
            &mut heard,
        ));
        assert_eq!(heard, 0);
        ok(publish(0, null(), null(), 0));
        let mut n = 5;
        ok(gmmdet_publisher_scorers(p, &mut n));
        assert_eq!(n, 0);
        expect(
            gmmdet_publisher_scorers(p, null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(
            gmmdet_publisher_scorers(null(), &mut n),
            GMMDET_ERR_NULL,
            &["publisher is NULL"],
        );
        expect(
            gmmdet_publisher_wait_for_scorer(p, 20_000_000),
            GMMDET_TIMEOUT,
            &[],
        );
        expect(
            gmmdet_publisher_wait_for_scorer(null(), 0),
            GMMDET_ERR_NULL,
            &["publisher"],
        );
        ok(gmmdet_publisher_close(&mut p));
    }
}

#[test]
fn closed_null_and_foreign_handles() {
    let name = service("handles");
    let mut p = publisher(&name, 4);
    let mut s = subscriber(&name);
    let mut loan = empty_loan();
    let mut view = empty_view();
    // SAFETY: the pointers are live handles, NULL, or the wrong kind of live memory (which the
    // magic check refuses before anything else is read).
    unsafe {
        // A handle of another kind, and memory that is no handle at all.
        let wrong = s.cast::<gmmdet_publisher>();
        expect(
            gmmdet_publisher_loan(wrong, 1, &mut loan),
            GMMDET_ERR_HANDLE,
            &["not a live publisher handle"],
        );
        let junk = [0u64; 8];
        let junk_sub = junk.as_ptr().cast::<gmmdet_subscriber>().cast_mut();
        expect(
            gmmdet_subscriber_wait(junk_sub, 0, &mut view),
            GMMDET_ERR_HANDLE,
            &["not a live subscriber handle"],
        );
        let misaligned = (junk.as_ptr() as *const u8).add(1) as *mut gmmdet_scorer;
        expect(
            gmmdet_scorer_close(&mut { misaligned }),
            GMMDET_ERR_HANDLE,
            &["misaligned"],
        );
        // Close sets the handle to NULL: using it again is ERR_NULL, closing again is OK.
        ok(gmmdet_publisher_close(&mut p));
        ok(gmmdet_subscriber_close(&mut s));
        assert!(p.is_null() && s.is_null());
        ok(gmmdet_publisher_close(&mut p));
        ok(gmmdet_subscriber_close(&mut s));
        expect(
            gmmdet_publisher_close(null_mut()),
            GMMDET_ERR_NULL,
            &["publisher is NULL"],
        );
        expect(
            gmmdet_subscriber_close(null_mut()),
            GMMDET_ERR_NULL,
            &["subscriber is NULL"],
        );
        expect(
            gmmdet_scorer_close(null_mut()),
            GMMDET_ERR_NULL,
            &["scorer is NULL"],
        );
        expect(
            gmmdet_publisher_loan(p, 1, &mut loan),
            GMMDET_ERR_NULL,
            &["publisher is NULL"],
        );
        expect(
            gmmdet_subscriber_wait(s, 0, &mut view),
            GMMDET_ERR_NULL,
            &["subscriber is NULL"],
        );
    }
}

#[test]
fn subscriber_arguments_and_timeouts() {
    let name = service("sub");
    let mut s = null_mut();
    let mut view = empty_view();
    let mut counters = gmmdet_loss_counters::default();
    let mut n = 9;
    // SAFETY: live handles on this thread, NULL, or writable structs.
    unsafe {
        expect(
            gmmdet_subscriber_open(null(), null(), &mut s),
            GMMDET_ERR_NULL,
            &["service is NULL"],
        );
        expect(
            gmmdet_subscriber_open(name.as_ptr(), null(), null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        let q = gmmdet_qos {
            buffer: 0,
            ..gmmdet_ipc::Qos::default().into()
        };
        expect(
            gmmdet_subscriber_open(name.as_ptr(), &q, &mut s),
            GMMDET_ERR_ARGUMENT,
            &["qos", "buffer"],
        );
        let long = CString::new("y".repeat(300)).unwrap();
        expect(
            gmmdet_subscriber_open(long.as_ptr(), null(), &mut s),
            GMMDET_ERR_ARGUMENT,
            &["invalid service name"],
        );
        assert!(s.is_null());
        let mut s = subscriber(&name);
        expect(
            gmmdet_subscriber_wait(s, 0, null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(gmmdet_subscriber_wait(s, 0, &mut view), GMMDET_TIMEOUT, &[]);
        let t = std::time::Instant::now();
        expect(
            gmmdet_subscriber_wait(s, 30_000_000, &mut view),
            GMMDET_TIMEOUT,
            &[],
        );
        assert!(t.elapsed() >= std::time::Duration::from_millis(30));
        assert!(view.header.is_null() && view.token == 0);
        // Timeouts of a microsecond or less: iceoryx2 would take what truncates to 0 us as
        // "block forever"; a watchdog fails the run instead of letting it hang.
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let watchdog = {
            let done = std::sync::Arc::clone(&done);
            std::thread::spawn(move || {
                let t = std::time::Instant::now();
                while !done.load(Ordering::SeqCst) {
                    if t.elapsed() > std::time::Duration::from_secs(30) {
                        eprintln!("gmmdet_subscriber_wait with a sub-microsecond timeout hung");
                        std::process::abort();
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
            })
        };
        for _ in 0..20 {
            for timeout_ns in [1, 300, 700, 999, 1000, 1200, 1999] {
                expect(
                    gmmdet_subscriber_wait(s, timeout_ns, &mut view),
                    GMMDET_TIMEOUT,
                    &[],
                );
            }
        }
        done.store(true, Ordering::SeqCst);
        watchdog.join().unwrap();
        expect(
            gmmdet_subscriber_release(s, &mut view),
            GMMDET_ERR_HANDLE,
            &["view token 0x0"],
        );
        expect(
            gmmdet_subscriber_release(s, null_mut()),
            GMMDET_ERR_NULL,
            &["view is NULL"],
        );
        expect(
            gmmdet_subscriber_release(null_mut(), &mut view),
            GMMDET_ERR_NULL,
            &["subscriber is NULL"],
        );
        ok(gmmdet_subscriber_counters(s, &mut counters));
        assert_eq!(counters, gmmdet_loss_counters::default());
        expect(
            gmmdet_subscriber_counters(s, null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(
            gmmdet_subscriber_counters(null(), &mut counters),
            GMMDET_ERR_NULL,
            &["subscriber is NULL"],
        );
        ok(gmmdet_subscriber_scorers(s, &mut n));
        assert_eq!(n, 0);
        expect(
            gmmdet_subscriber_scorers(s, null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        ok(gmmdet_subscriber_close(&mut s));
    }
}

#[test]
fn handles_refuse_other_threads() {
    struct Handles(*mut gmmdet_publisher, *mut gmmdet_subscriber);
    struct Loan(gmmdet_loan);
    // SAFETY: only sent to a thread that must be refused; nothing there touches the ports or
    // the loan's memory.
    unsafe impl Send for Handles {}
    // SAFETY: as above.
    unsafe impl Send for Loan {}
    let name = service("threads");
    let h = Handles(publisher(&name, 4), subscriber(&name));
    let mut loan = empty_loan();
    // SAFETY: a live publisher on this thread.
    ok(unsafe { gmmdet_publisher_loan(h.0, 1, &mut loan) });
    let token = loan.token;
    let loan = Loan(loan);
    let (h, loan) = std::thread::spawn(move || {
        let mut h = h;
        // Moves the whole wrapper in (a closure would capture only the field).
        let loan = loan;
        let mut loan = loan.0;
        let mut l2 = empty_loan();
        let mut view = empty_view();
        let mut n = 0;
        let mut counters = gmmdet_loss_counters::default();
        let thread = &["belongs to the thread that opened it"];
        // SAFETY: live handles, refused by their thread check before anything else.
        unsafe {
            expect(
                gmmdet_publisher_loan(h.0, 1, &mut l2),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_publisher_send(h.0, &mut loan, 0, 0, null_mut()),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_publisher_discard(h.0, &mut loan),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_publisher_publish(h.0, 0, 0, 0, null(), null(), 0, null_mut()),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_publisher_scorers(h.0, &mut n),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_publisher_wait_for_scorer(h.0, 0),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_publisher_close(&mut h.0),
                GMMDET_ERR_THREAD,
                &["publisher belongs"],
            );
            expect(
                gmmdet_subscriber_wait(h.1, 0, &mut view),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_subscriber_release(h.1, &mut view),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_subscriber_counters(h.1, &mut counters),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_subscriber_scorers(h.1, &mut n),
                GMMDET_ERR_THREAD,
                thread,
            );
            expect(
                gmmdet_subscriber_close(&mut h.1),
                GMMDET_ERR_THREAD,
                &["subscriber belongs"],
            );
        }
        assert!(
            !h.0.is_null() && !h.1.is_null(),
            "a refused close keeps the handle"
        );
        (h, Loan(loan))
    })
    .join()
    .unwrap();
    assert_eq!(loan.0.token, token, "a refused send leaves the loan alone");
    let (mut p, mut s, mut loan) = (h.0, h.1, loan.0);
    // SAFETY: back on the owning thread.
    unsafe {
        ok(gmmdet_publisher_send(p, &mut loan, 0, 0, null_mut()));
        ok(gmmdet_publisher_close(&mut p));
        ok(gmmdet_subscriber_close(&mut s));
    }
}

#[test]
fn scorer_open_refuses_missing_and_corrupt_models() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = model_file(dir.path());
    let mut s = null_mut();
    let missing = CString::new(dir.path().join("none.safetensors").to_str().unwrap()).unwrap();
    let corrupt = dir.path().join("corrupt.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff; // a tensor byte: the content hash no longer matches
    std::fs::write(&corrupt, &bytes).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let c = |p: &std::path::Path| CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: valid C strings or NULL; writable out pointers or NULL.
    unsafe {
        expect(
            gmmdet_scorer_open(null(), &mut s),
            GMMDET_ERR_NULL,
            &["model_path is NULL"],
        );
        expect(
            gmmdet_scorer_open(c"".as_ptr(), &mut s),
            GMMDET_ERR_ARGUMENT,
            &["model_path is an empty path"],
        );
        expect(
            gmmdet_scorer_open(missing.as_ptr(), null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(
            gmmdet_scorer_open(missing.as_ptr(), &mut s),
            GMMDET_ERR_MODEL,
            &["none.safetensors"],
        );
        expect(
            gmmdet_scorer_open(c(&corrupt).as_ptr(), &mut s),
            GMMDET_ERR_MODEL,
            &["corrupt.safetensors"],
        );
        expect(
            gmmdet_scorer_open(c(&truncated).as_ptr(), &mut s),
            GMMDET_ERR_MODEL,
            &["truncated.safetensors"],
        );
        expect(
            gmmdet_scorer_open(c(dir.path()).as_ptr(), &mut s),
            GMMDET_ERR_MODEL,
            &[],
        );
        assert!(s.is_null());
    }
}

#[test]
fn score_checks_sizes_dimensions_and_overlaps() {
    let dir = tempfile::tempdir().unwrap();
    let (_, path) = model_file(dir.path());
    let mut s = scorer(&path);
    let mut info = gmmdet_model_info {
        logit_dim: 0,
        head: 9,
        num_classes: 0,
        has_threshold: 9,
        threshold: 0.0,
        reserved: 9,
        model_id: 0,
    };
    // SAFETY: a live scorer, a writable struct.
    unsafe {
        ok(gmmdet_scorer_info(s, &mut info));
        expect(
            gmmdet_scorer_info(s, null_mut()),
            GMMDET_ERR_NULL,
            &["out is NULL"],
        );
        expect(
            gmmdet_scorer_info(null(), &mut info),
            GMMDET_ERR_NULL,
            &["scorer is NULL"],
        );
    }
    assert_eq!(
        (info.logit_dim, info.head, info.num_classes),
        (4, HEAD_SOFTMAX, 3)
    );
    assert_eq!(
        (info.has_threshold, info.threshold, info.reserved),
        (0, f32::NEG_INFINITY, 0)
    );
    let bytes = std::fs::read(path.to_str().unwrap()).unwrap();
    assert_eq!(info.model_id, gmmdet_ipc::schema::fnv1a(&bytes));
    let x = [0.25f32; 8];
    let labels = [0u32, 1];
    let mut out = [Verdict::default(); 2];
    let mut pc = [0f32; 6];
    // SAFETY: each buffer holds at least what its length says, or is NULL.
    unsafe {
        let score =
            |s, x: *const f32, n, d, l: *const u32, o: *mut Verdict, olen, p: *mut f32, plen| {
                gmmdet_scorer_score(s, x, n, d, l, o, olen, p, plen)
            };
        let (xp, lp, op, pp) = (
            x.as_ptr(),
            labels.as_ptr(),
            out.as_mut_ptr(),
            pc.as_mut_ptr(),
        );
        expect(
            score(null_mut(), xp, 2, 4, lp, op, 2, pp, 6),
            GMMDET_ERR_NULL,
            &["scorer is NULL"],
        );
        expect(
            score(s, xp, 2, 5, lp, op, 2, pp, 6),
            GMMDET_ERR_ARGUMENT,
            &["logit_dim 5 is not the model's (4)"],
        );
        expect(
            score(s, xp, MAX_DETECTIONS + 1, 4, lp, op, 2, pp, 6),
            GMMDET_ERR_ARGUMENT,
            &["num_detections"],
        );
        expect(
            score(s, null(), 2, 4, lp, op, 2, pp, 6),
            GMMDET_ERR_NULL,
            &["logits is NULL"],
        );
        expect(
            score(s, xp, 2, 4, lp, null_mut(), 2, pp, 6),
            GMMDET_ERR_NULL,
            &["records is NULL"],
        );
        expect(
            score(s, xp, 2, 4, lp, op, 1, pp, 6),
            GMMDET_ERR_SIZE,
            &["records_len 1"],
        );
        expect(
            score(s, xp, 2, 4, lp, op, 2, pp, 5),
            GMMDET_ERR_SIZE,
            &["per_class_len 5", "need 6"],
        );
        expect(
            score(s, xp, 2, 4, lp, op, 2, null_mut(), 6),
            GMMDET_ERR_SIZE,
            &["per_class is NULL but per_class_len is 6"],
        );
        let odd = (xp as *const u8).add(2) as *const f32;
        expect(
            score(s, odd, 1, 4, lp, op, 1, null_mut(), 0),
            GMMDET_ERR_ARGUMENT,
            &["logits", "aligned"],
        );
        // Outputs over inputs or each other.
        let over = pp.cast::<Verdict>();
        expect(
            score(s, xp, 1, 4, lp, over, 1, pp.add(2), 3),
            GMMDET_ERR_ARGUMENT,
            &["records and per_class overlap"],
        );
        let mut inplace = [0f32; 8];
        let ip = inplace.as_mut_ptr();
        expect(
            score(s, ip, 1, 4, null(), ip.cast(), 1, null_mut(), 0),
            GMMDET_ERR_ARGUMENT,
            &["records and logits overlap"],
        );
        // Nothing to score: every buffer may be NULL.
        ok(score(s, null(), 0, 4, null(), null_mut(), 0, null_mut(), 0));
        ok(score(s, xp, 2, 4, lp, op, 2, pp, 6));
        ok(score(s, xp, 2, 4, null(), op, 2, null_mut(), 0));
        assert!(out.iter().all(|v| v.predicted_class == u32::MAX));
        ok(gmmdet_scorer_close(&mut s));
        assert!(s.is_null());
        ok(gmmdet_scorer_close(&mut s));
        expect(
            score(s, xp, 2, 4, lp, op, 2, pp, 6),
            GMMDET_ERR_NULL,
            &["scorer is NULL"],
        );
    }
}

#[test]
fn a_scorer_in_use_refuses_a_second_thread() {
    struct Shared(*mut gmmdet_scorer);
    // SAFETY: a scorer may move between threads; its in-use flag refuses concurrent use.
    unsafe impl Send for Shared {}
    unsafe impl Sync for Shared {}
    let dir = tempfile::tempdir().unwrap();
    let (_, path) = model_file(dir.path());
    let shared = Shared(scorer(&path));
    let n = MAX_DETECTIONS as usize;
    let stop = std::sync::atomic::AtomicBool::new(false);
    let refused = std::thread::scope(|sc| {
        let sh = &shared;
        let stop = &stop;
        let busy = sc.spawn(move || {
            let x = vec![0.5f32; n * 4];
            let mut out = vec![Verdict::default(); n];
            while !stop.load(Ordering::Relaxed) {
                // SAFETY: buffers of the lengths passed; the handle is shared on purpose.
                let st = unsafe {
                    gmmdet_scorer_score(
                        sh.0,
                        x.as_ptr(),
                        n as u32,
                        4,
                        null(),
                        out.as_mut_ptr(),
                        n,
                        null_mut(),
                        0,
                    )
                };
                assert!(
                    st == GMMDET_OK || st == GMMDET_ERR_THREAD,
                    "{}",
                    last_error()
                );
            }
        });
        let x = [0.5f32; 4];
        let mut out = [Verdict::default()];
        let end = std::time::Instant::now() + std::time::Duration::from_secs(20);
        let mut refused = false;
        // The busy thread holds the flag nearly all the time; a try that falls between two of
        // its calls scores, and the next one tries again.
        while std::time::Instant::now() < end && !refused {
            // SAFETY: as above.
            let st = unsafe {
                gmmdet_scorer_score(
                    shared.0,
                    x.as_ptr(),
                    1,
                    4,
                    null(),
                    out.as_mut_ptr(),
                    1,
                    null_mut(),
                    0,
                )
            };
            if st == GMMDET_ERR_THREAD {
                assert!(
                    last_error().contains("in use by another thread"),
                    "{}",
                    last_error()
                );
                refused = true;
            } else {
                ok(st);
            }
        }
        stop.store(true, Ordering::Relaxed);
        busy.join().unwrap();
        refused
    });
    assert!(refused, "a second thread is refused while one scores");
    let mut s = shared.0;
    // SAFETY: no other thread uses it now.
    ok(unsafe { gmmdet_scorer_close(&mut s) });
}
