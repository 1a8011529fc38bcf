//! The C ABI's hot paths allocate nothing of their own, counted on the calling thread by
//! tests/common/alloc.rs's allocator: gmmdet_scorer_score, loan + write + send (against a real
//! `gmmdet serve`), and wait + release of its verdicts.
//!
//! iceoryx2 0.10.0 itself allocates once per loan (a boxed shared chunk state, see
//! tests/alloc/serve_no_alloc.rs), so a loan and send counts exactly that one.

use crate::capi;
use crate::common;

use std::ffi::CString;
use std::ptr::{null, null_mut};

use capi::*;
use common::alloc::allocations_here;
use common::{unique_service, ServeProcess};
use gmmdet_c::*;
use gmmdet_core::Verdict;
use gmmdet_ipc::schema::{DetectionMeta, HEAD_SOFTMAX};

/// The one allocation iceoryx2 0.10.0 makes in `loan_slice_uninit`.
const TRANSPORT_ALLOCATIONS_PER_LOAN: usize = 1;

const D: usize = 7;

#[test]
fn score_loan_send_wait_release_allocate_nothing_of_their_own() {
    let _peak_watch = common::alloc::sharing();
    let dir = tempfile::tempdir().unwrap();
    let (model_path, _) = model_with_threshold(dir.path());
    let service = unique_service("capi-noalloc");
    let serve = ServeProcess::start(&model_path, &service, &["--per-class"]);
    let name = CString::new(service.as_str()).unwrap();
    let path = CString::new(model_path.to_str().unwrap()).unwrap();
    let (mut p, mut s, mut sc) = (null_mut(), null_mut(), null_mut());
    // SAFETY: valid strings and writable out pointers.
    unsafe {
        ok(gmmdet_subscriber_open(name.as_ptr(), null(), &mut s));
        ok(gmmdet_publisher_open(
            name.as_ptr(),
            1,
            D as u32,
            HEAD_SOFTMAX,
            null(),
            &mut p,
        ));
        ok(gmmdet_publisher_wait_for_scorer(p, 10_000_000_000));
        ok(gmmdet_scorer_open(path.as_ptr(), &mut sc));
    }
    let n = 100;
    let x = rows(n, 0, &[7]);
    let labels = labels(&x, D);
    let mut records = vec![Verdict::default(); n];
    let mut per_class = vec![0f32; n * 6];
    let mut loan = gmmdet_loan {
        metas: null_mut(),
        logits: null_mut(),
        num_detections: 0,
        logit_dim: 0,
        token: 0,
    };
    let mut view = gmmdet_verdict_view {
        header: null(),
        records: null(),
        per_class: null(),
        num_detections: 0,
        num_classes: 0,
        token: 0,
    };
    let mut measured = 0;
    for frame in 0..40u64 {
        // Warm up on the first frames (the first loans size the publisher's pool, the first
        // error messages their buffer).
        let measure = frame >= 4;
        let a0 = allocations_here();
        // SAFETY: buffers of the lengths passed.
        let st = unsafe {
            gmmdet_scorer_score(
                sc,
                x.as_ptr(),
                n as u32,
                D as u32,
                labels.as_ptr(),
                records.as_mut_ptr(),
                n,
                per_class.as_mut_ptr(),
                per_class.len(),
            )
        };
        let a1 = allocations_here();
        // SAFETY: a live publisher on this thread; the loan's views hold n metas and n x D logits.
        let sent = unsafe {
            let loaned = gmmdet_publisher_loan(p, n as u32, &mut loan);
            for (i, &label) in labels.iter().enumerate() {
                loan.metas.add(i).write(DetectionMeta {
                    label,
                    ..Default::default()
                });
            }
            std::ptr::copy_nonoverlapping(x.as_ptr(), loan.logits, n * D);
            (
                loaned,
                gmmdet_publisher_send(p, &mut loan, frame, 0, null_mut()),
            )
        };
        let a2 = allocations_here();
        // SAFETY: a live subscriber on this thread; the view is released at once.
        let got = unsafe {
            (
                gmmdet_subscriber_wait(s, 10_000_000_000, &mut view),
                gmmdet_subscriber_release(s, &mut view),
            )
        };
        let a3 = allocations_here();
        // Checked after the counting: a failed assertion's message allocates.
        ok(st);
        ok(sent.0);
        ok(sent.1);
        ok(got.0);
        ok(got.1);
        if measure {
            assert_eq!(a1 - a0, 0, "frame {frame}: gmmdet_scorer_score allocated");
            assert_eq!(
                a2 - a1,
                TRANSPORT_ALLOCATIONS_PER_LOAN,
                "frame {frame}: loan + send allocated {} times",
                a2 - a1
            );
            assert_eq!(a3 - a2, 0, "frame {frame}: wait + release allocated");
            measured += 1;
        }
    }
    assert_eq!(measured, 36);
    // SAFETY: the handles opened above, closed once.
    unsafe {
        ok(gmmdet_scorer_close(&mut sc));
        ok(gmmdet_publisher_close(&mut p));
        ok(gmmdet_subscriber_close(&mut s));
    }
    serve.stop();
}
