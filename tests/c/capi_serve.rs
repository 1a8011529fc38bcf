//! The C ABI against a real `gmmdet serve`, called as C would call it: publisher loans written
//! in place and sent, verdict views waited for and released. Every verdict equals the Rust
//! scorer's, `gmmdet_scorer_score`'s and `gmmdet score`'s on the same frame, bit for bit.
//! Here rather than in bindings/c/ because the tests need the `gmmdet` binary (CARGO_BIN_EXE_gmmdet)
//! and the fixtures and serve helpers of tests/common.

use crate::capi;
use crate::common;

use std::ffi::CString;
use std::ptr::null_mut;

use capi::*;
use common::{unique_service, wait_until, ServeProcess};
use gmmdet_c::*;
use gmmdet_core::{Scorer, Verdict};
use gmmdet_ipc::schema::*;

const D: usize = 7;
const CLASSES: usize = 6;
const SECOND: u64 = 1_000_000_000;

struct Clients {
    publisher: *mut gmmdet_publisher,
    subscriber: *mut gmmdet_subscriber,
}

impl Clients {
    fn open(service: &str, detector_id: u64, logit_dim: u32) -> Self {
        let name = CString::new(service).unwrap();
        let mut c = Clients {
            publisher: null_mut(),
            subscriber: null_mut(),
        };
        // SAFETY: valid C string, NULL QoS (defaults), writable out pointers.
        unsafe {
            ok(gmmdet_subscriber_open(
                name.as_ptr(),
                std::ptr::null(),
                &mut c.subscriber,
            ));
            ok(gmmdet_publisher_open(
                name.as_ptr(),
                detector_id,
                logit_dim,
                GMMDET_HEAD_SOFTMAX_C,
                std::ptr::null(),
                &mut c.publisher,
            ));
            ok(gmmdet_publisher_wait_for_scorer(c.publisher, 10 * SECOND));
        }
        let mut scorers = 0;
        assert!(wait_until(10.0, || {
            // SAFETY: a live subscriber, a writable count.
            ok(unsafe { gmmdet_subscriber_scorers(c.subscriber, &mut scorers) });
            scorers >= 1
        }));
        c
    }

    /// Loans a frame, writes metas and logits in place, sends it.
    fn send(&self, frame_id: u64, x: &[f32], labels: &[u32], d: usize) {
        let n = labels.len();
        let mut loan = empty_loan();
        // SAFETY: a live publisher on this thread; `loan` is writable.
        ok(unsafe { gmmdet_publisher_loan(self.publisher, n as u32, &mut loan) });
        assert_eq!(
            (loan.num_detections as usize, loan.logit_dim as usize),
            (n, d)
        );
        assert_eq!(loan.metas.is_null(), n == 0);
        for (i, &label) in labels.iter().enumerate() {
            let meta = DetectionMeta {
                x1: i as f32,
                y1: 1.0,
                x2: i as f32 + 5.0,
                y2: 9.0,
                score: 0.5,
                label,
            };
            // SAFETY: the loan holds n metas and n x d logits in shared memory, ours to write.
            unsafe {
                loan.metas.add(i).write(meta);
                std::ptr::copy_nonoverlapping(x[i * d..].as_ptr(), loan.logits.add(i * d), d);
            }
        }
        let mut heard = u32::MAX;
        let capture = gmmdet_ipc::monotonic_ns();
        // SAFETY: the loan came from this publisher and is unsent.
        ok(unsafe {
            gmmdet_publisher_send(self.publisher, &mut loan, frame_id, capture, &mut heard)
        });
        assert_eq!(heard, 1, "the scorer got it");
        assert_eq!(loan.token, 0, "the loan is zeroed");
    }

    /// The next verdict batch's header, records and per-class values (copied), released.
    fn next(&self) -> (VerdictBatchHeader, Vec<Verdict>, Vec<f32>) {
        let mut view = empty_view();
        // SAFETY: a live subscriber on this thread; `view` is writable.
        let s = unsafe { gmmdet_subscriber_wait(self.subscriber, 10 * SECOND, &mut view) };
        assert_eq!(s, GMMDET_OK, "no verdict in 10 s: {}", last_error());
        // SAFETY: the view points into the held sample: a header, n records and n x c values.
        let got = unsafe {
            let h = *view.header;
            let (n, c) = (view.num_detections as usize, view.num_classes as usize);
            assert_eq!(
                (h.num_detections, h.num_classes),
                (view.num_detections, view.num_classes)
            );
            assert_eq!(view.records.is_null(), n == 0);
            let records = match n {
                0 => vec![],
                _ => std::slice::from_raw_parts(view.records, n).to_vec(),
            };
            let pc = match n * c {
                0 => vec![],
                _ => std::slice::from_raw_parts(view.per_class, n * c).to_vec(),
            };
            (h, records, pc)
        };
        // SAFETY: the view is this subscriber's and unreleased.
        ok(unsafe { gmmdet_subscriber_release(self.subscriber, &mut view) });
        assert_eq!(view.token, 0);
        got
    }
}

impl Drop for Clients {
    fn drop(&mut self) {
        // SAFETY: handles from the opens above, closed once (close sets them to NULL).
        unsafe {
            ok(gmmdet_publisher_close(&mut self.publisher));
            ok(gmmdet_subscriber_close(&mut self.subscriber));
        }
        assert!(self.publisher.is_null() && self.subscriber.is_null());
    }
}

const GMMDET_HEAD_SOFTMAX_C: u32 = HEAD_SOFTMAX;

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
        header: std::ptr::null(),
        records: std::ptr::null(),
        per_class: std::ptr::null(),
        num_detections: 0,
        num_classes: 0,
        token: 0,
    }
}

fn open_scorer(path: &std::path::Path) -> *mut gmmdet_scorer {
    let p = CString::new(path.to_str().unwrap()).unwrap();
    let mut s = null_mut();
    // SAFETY: a valid path string, a writable out pointer.
    ok(unsafe { gmmdet_scorer_open(p.as_ptr(), &mut s) });
    s
}

/// `gmmdet_scorer_score` with labels and per-class values.
fn c_score(s: *mut gmmdet_scorer, x: &[f32], labels: &[u32]) -> (Vec<Verdict>, Vec<f32>) {
    let n = labels.len();
    let mut out = vec![Verdict::default(); n];
    let mut pc = vec![0f32; n * CLASSES];
    // SAFETY: buffers of the lengths passed, disjoint.
    ok(unsafe {
        gmmdet_scorer_score(
            s,
            x.as_ptr(),
            n as u32,
            D as u32,
            labels.as_ptr(),
            out.as_mut_ptr(),
            n,
            pc.as_mut_ptr(),
            pc.len(),
        )
    });
    (out, pc)
}

#[test]
fn frames_through_serve_equal_the_scorer_and_gmmdet_score() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, model) = model_with_threshold(dir.path());
    let model_id = fnv1a(&std::fs::read(&model_path).unwrap());
    let service = unique_service("capi");
    let serve = ServeProcess::start(&model_path, &service, &["--per-class"]);
    let c = Clients::open(&service, 42, D as u32);
    let in_process = open_scorer(&model_path);
    let mut rust = Scorer::new(&model).unwrap();
    let frames: [(usize, &[usize]); 5] = [
        (0, &[]),
        (1, &[]),
        (100, &[3, 50, 99]),
        (1000, &[0, 999]),
        (1, &[0]),
    ];
    let mut start = 0;
    for (f, (n, bad)) in frames.into_iter().enumerate() {
        let what = format!("frame {f} ({n} detections)");
        let x = rows(n, start, bad);
        start += n;
        let labels = labels(&x, D);
        c.send(f as u64, &x, &labels, D);
        let (h, got, got_pc) = c.next();
        assert_eq!(
            (h.schema_version, h.detector_id, h.frame_id, h.model_id),
            (SCHEMA_VERSION, 42, f as u64, model_id),
            "{what}"
        );
        assert_eq!((h.num_detections as usize, h.batch_flags), (n, 0), "{what}");
        assert_eq!(h.num_invalid as usize, bad.len(), "{what}");
        assert_eq!(h.num_classes as usize, CLASSES, "{what}");
        // The Rust scorer with serve's label step.
        let mut want = vec![Verdict::default(); n];
        let mut want_pc = vec![0f32; n * CLASSES];
        rust.score(&x, &mut want, Some(&mut want_pc)).unwrap();
        want.iter_mut()
            .zip(&labels)
            .for_each(|(v, &l)| v.set_predicted(l));
        assert_eq!(bits(&got), bits(&want), "{what}: serve vs Scorer");
        assert_eq!(f32_bits(&got_pc), f32_bits(&want_pc), "{what}");
        // The in-process C scorer with labels: what serve sent.
        let (c_got, c_pc) = c_score(in_process, &x, &labels);
        assert_eq!(
            bits(&c_got),
            bits(&got),
            "{what}: gmmdet_scorer_score vs serve"
        );
        assert_eq!(f32_bits(&c_pc), f32_bits(&got_pc), "{what}");
        if n > 0 {
            let cli = gmmdet_score(dir.path(), &model_path, &x, D);
            assert_equals_cli(&cli, &got, &got_pc, CLASSES, &what);
        }
        assert!(got.iter().all(|v| v.valid() || v.flags == INVALID_INPUT));
    }
    // SAFETY: a live scorer, closed once.
    ok(unsafe { gmmdet_scorer_close(&mut { in_process }) });
    let mut counters = gmmdet_loss_counters::default();
    // SAFETY: a live subscriber, a writable struct.
    ok(unsafe { gmmdet_subscriber_counters(c.subscriber, &mut counters) });
    assert_eq!(counters, gmmdet_loss_counters::default(), "nothing lost");
    drop(c);
    let totals = serve.stop();
    assert!(totals.contains("batches 5 "), "{totals}");
}

#[test]
fn the_copying_publish_and_a_wrong_dimension() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, model) = model_with_threshold(dir.path());
    let service = unique_service("capi-copy");
    let serve = ServeProcess::start(&model_path, &service, &[]);
    let c = Clients::open(&service, 7, D as u32);
    let x = rows(100, 200, &[10]);
    let labels = labels(&x, D);
    let metas: Vec<DetectionMeta> = labels
        .iter()
        .map(|&label| DetectionMeta {
            label,
            ..Default::default()
        })
        .collect();
    let mut heard = 0;
    // SAFETY: 100 metas and 700 logits, as passed.
    ok(unsafe {
        gmmdet_publisher_publish(
            c.publisher,
            5,
            0,
            100,
            metas.as_ptr(),
            x.as_ptr(),
            x.len(),
            &mut heard,
        )
    });
    assert_eq!(heard, 1);
    let (h, got, pc) = c.next();
    assert_eq!((h.frame_id, h.num_detections, h.num_classes), (5, 100, 0));
    assert!(pc.is_empty(), "serve runs without --per-class");
    let mut want = vec![Verdict::default(); 100];
    Scorer::new(&model)
        .unwrap()
        .score(&x, &mut want, None)
        .unwrap();
    want.iter_mut()
        .zip(&labels)
        .for_each(|(v, &l)| v.set_predicted(l));
    assert_eq!(bits(&got), bits(&want));
    // An empty frame through the copy path: NULL buffers.
    // SAFETY: no detections, so no buffers.
    ok(unsafe {
        gmmdet_publisher_publish(
            c.publisher,
            6,
            0,
            0,
            std::ptr::null(),
            std::ptr::null(),
            0,
            &mut heard,
        )
    });
    let (h, got, _) = c.next();
    assert_eq!((h.frame_id, h.num_detections, got.len()), (6, 0, 0));

    // A detector of another dimension on the same service: flagged, not scored.
    let wrong = Clients::open(&service, 8, 5);
    let x5 = vec![0.5f32; 3 * 5];
    wrong.send(0, &x5, &[1, 2, 3], 5);
    let (h, got, _) = c.next();
    assert_eq!(
        (h.detector_id, h.batch_flags & BATCH_DIM_MISMATCH),
        (8, BATCH_DIM_MISMATCH)
    );
    for (v, label) in got.iter().zip([1, 2, 3]) {
        assert_eq!(
            (v.flags, v.predicted_class, v.best_class),
            (DIM_MISMATCH, label, u32::MAX)
        );
        assert!(v.max_log_likelihood.is_nan());
    }
    // The other subscriber saw it too; drain it.
    let _ = wrong.next();
    drop(wrong);
    drop(c);
    serve.stop();
}

#[test]
fn two_views_at_most_and_tokens_name_one_view_once() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, _) = model_with_threshold(dir.path());
    let service = unique_service("capi-views");
    let serve = ServeProcess::start(&model_path, &service, &[]);
    let c = Clients::open(&service, 3, D as u32);
    let other = Clients::open(&service, 4, D as u32);
    let x = rows(2, 0, &[]);
    let labels = labels(&x, D);
    for f in 0..3 {
        c.send(f, &x, &labels, D);
    }
    let (mut v1, mut v2, mut v3, mut foreign) =
        (empty_view(), empty_view(), empty_view(), empty_view());
    // SAFETY: live subscribers on this thread; views are writable structs.
    unsafe {
        ok(gmmdet_subscriber_wait(c.subscriber, 10 * SECOND, &mut v1));
        ok(gmmdet_subscriber_wait(c.subscriber, 10 * SECOND, &mut v2));
        assert_eq!(((*v1.header).frame_id, (*v2.header).frame_id), (0, 1));
        let s = gmmdet_subscriber_wait(c.subscriber, 10 * SECOND, &mut v3);
        assert_eq!(s, GMMDET_ERR_LIMIT);
        assert!(
            last_error().contains("2 views are held"),
            "{}",
            last_error()
        );
        // A copy of a view is released once; the other subscriber's view is refused and kept.
        let mut copy = gmmdet_verdict_view { ..v1 };
        ok(gmmdet_subscriber_release(c.subscriber, &mut v1));
        assert!(v1.header.is_null() && v1.token == 0);
        assert_eq!(
            gmmdet_subscriber_release(c.subscriber, &mut copy),
            GMMDET_ERR_HANDLE
        );
        assert!(last_error().contains("not a view held by this subscriber"));
        ok(gmmdet_subscriber_wait(
            other.subscriber,
            10 * SECOND,
            &mut foreign,
        ));
        let token = foreign.token;
        assert_eq!(
            gmmdet_subscriber_release(c.subscriber, &mut foreign),
            GMMDET_ERR_HANDLE
        );
        assert_eq!(foreign.token, token, "left for its owner");
        ok(gmmdet_subscriber_release(other.subscriber, &mut foreign));
        // The frame that waited is still there once a view is free.
        ok(gmmdet_subscriber_wait(c.subscriber, 10 * SECOND, &mut v3));
        assert_eq!((*v3.header).frame_id, 2);
        ok(gmmdet_subscriber_release(c.subscriber, &mut v3));
        // Closing with a view held gives it back.
        assert!(!v2.header.is_null());
    }
    drop(other);
    drop(c);
    serve.stop();
}

/// gmmdet_publisher_scorers' promise: once a scorer is subscribed to the logits, its verdict
/// publisher is up, so the very next frame is answered. The clients open first; serve starts
/// while the publisher waits for it.
#[test]
fn a_scorer_seen_on_the_logits_answers_the_next_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, _) = model_with_threshold(dir.path());
    let service = unique_service("capi-ready");
    let name = CString::new(service.as_str()).unwrap();
    let (mut p, mut s) = (null_mut(), null_mut());
    // SAFETY: a valid name and writable out pointers.
    unsafe {
        ok(gmmdet_subscriber_open(
            name.as_ptr(),
            std::ptr::null(),
            &mut s,
        ));
        ok(gmmdet_publisher_open(
            name.as_ptr(),
            9,
            D as u32,
            HEAD_SOFTMAX,
            std::ptr::null(),
            &mut p,
        ));
        let mut n = 7;
        ok(gmmdet_publisher_scorers(p, &mut n));
        assert_eq!(n, 0, "no scorer yet");
    }
    let starter = {
        let (m, s) = (model_path.clone(), service.clone());
        std::thread::spawn(move || ServeProcess::start(&m, &s, &[]))
    };
    // SAFETY: live handles on this thread.
    unsafe { ok(gmmdet_publisher_wait_for_scorer(p, 30 * SECOND)) };
    // SAFETY: as above. The longest timeout a C caller can pass ends at once when met.
    unsafe { ok(gmmdet_publisher_wait_for_scorer(p, u64::MAX)) };
    let x = rows(3, 5, &[]);
    let metas = [DetectionMeta::default(); 3];
    let mut view = empty_view();
    // SAFETY: 3 metas and 3 x D logits; a writable view.
    unsafe {
        ok(gmmdet_publisher_publish(
            p,
            0,
            0,
            3,
            metas.as_ptr(),
            x.as_ptr(),
            x.len(),
            null_mut(),
        ));
        ok(gmmdet_subscriber_wait(s, 10 * SECOND, &mut view));
        assert_eq!(((*view.header).frame_id, view.num_detections), (0, 3));
        ok(gmmdet_subscriber_release(s, &mut view));
        // The longest timeout, bounded by a watchdog that fails the run instead of hanging it.
        ok(gmmdet_publisher_publish(
            p,
            1,
            0,
            3,
            metas.as_ptr(),
            x.as_ptr(),
            x.len(),
            null_mut(),
        ));
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let watchdog = {
            let done = std::sync::Arc::clone(&done);
            std::thread::spawn(move || {
                let t = std::time::Instant::now();
                while !done.load(std::sync::atomic::Ordering::SeqCst) {
                    if t.elapsed() > std::time::Duration::from_secs(60) {
                        eprintln!("gmmdet_subscriber_wait(UINT64_MAX) hung");
                        std::process::abort();
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
            })
        };
        ok(gmmdet_subscriber_wait(s, u64::MAX, &mut view));
        done.store(true, std::sync::atomic::Ordering::SeqCst);
        watchdog.join().unwrap();
        assert_eq!((*view.header).frame_id, 1);
        ok(gmmdet_subscriber_release(s, &mut view));
        ok(gmmdet_publisher_close(&mut p));
        ok(gmmdet_subscriber_close(&mut s));
    }
    starter.join().unwrap().stop();
}
