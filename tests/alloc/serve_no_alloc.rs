//! The scorer service's per-batch path (receive, score into the loaned sample, send, notify)
//! allocates nothing of its own: counted on the calling thread by a wrapping global allocator
//! around `Server::process_pending` (which does all that work on that thread).
//!
//! iceoryx2 0.10.0 itself allocates once per loan: `Publisher::loan_slice_uninit` boxes a 48-byte
//! shared chunk state (`sample_mut_uninit.rs:327`, seen in a backtrace from this allocator). No
//! 0.10 API avoids it, so the count below is exactly that one; any allocation of ours on top, or a
//! change in iceoryx2's behaviour, fails the test.

use crate::common;

use std::time::Duration;

use common::{sklearn_fixtures, unique_service};
use gmmdet_core::model::Head;
use gmmdet_core::Model;
use gmmdet_ipc::control;
use gmmdet_ipc::schema::HEAD_SOFTMAX;
use gmmdet_ipc::schema::{logit_batch_words, LogitBatchHeader, Word, META_WORDS, SCHEMA_VERSION};
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_serve::harvest::HarvestOptions;
use gmmdet_serve::{BatchScorer, ScorerLock, ServeOptions, Server, WaitMode};
use gmmdet_toolkit::synthetic::FrameArrays;

/// One test at a time: the counts are per thread, but two scorers at once only slow each other.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The one allocation iceoryx2 0.10.0 makes in `loan_slice_uninit`.
const TRANSPORT_ALLOCATIONS_PER_BATCH: usize = 1;

/// A spinning scorer in this process (driven by `process_pending`), a verdict subscriber and a
/// softmax detector (id 5, D = 7) on `service`.
fn in_process(
    model: &Model,
    service: &str,
    per_class: bool,
) -> (Server, VerdictSubscriber, DetectorPublisher) {
    in_process_recording(model, service, per_class, None)
}

/// [`in_process`], recording as `record` says.
fn in_process_recording(
    model: &Model,
    service: &str,
    per_class: bool,
    record: Option<HarvestOptions>,
) -> (Server, VerdictSubscriber, DetectorPublisher) {
    let opts = ServeOptions {
        service: service.to_string(),
        model_path: sklearn_fixtures().join("sk_k5.safetensors"),
        wait: WaitMode::Spin,
        per_class,
        qos: Qos::default(),
        report_every: Duration::from_secs(3600),
        second_core_from: None,
        record,
    };
    let lock = ScorerLock::acquire(service).unwrap();
    let server = Server::new(model, 1, opts, lock).unwrap();
    let sub = VerdictSubscriber::new(service, Qos::default()).unwrap();
    let det = DetectorPublisher::new(service, 5, Head::Softmax, 7, Qos::default()).unwrap();
    (server, sub, det)
}

#[test]
fn processing_a_batch_allocates_nothing() {
    let _peak_watch = common::alloc::sharing();
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let model = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    let service = unique_service("noalloc");
    for per_class in [false, true] {
        let (mut server, mut sub, det) =
            in_process(&model, &format!("{service}-{per_class}"), per_class);
        let n = 100;
        let frame = FrameArrays {
            boxes: vec![[0.0, 0.0, 1.0, 1.0]; n],
            scores: vec![0.9; n],
            labels: vec![1; n],
            logits: (0..n * 7)
                .map(|i| if i % 7 == (i / 7) % 6 { 5.0 } else { -5.0 } + (i % 3) as f32 * 0.1)
                .collect(),
        };
        let mut counted = 0;
        for frame_id in 0..40u64 {
            det.publish(&frame.frame(frame_id, monotonic_ns())).unwrap();
            // Warm up on the first frames (first loans size the publisher's pool).
            let measure = frame_id >= 4;
            let before = common::alloc::allocations_here();
            let done = server.process_pending();
            let allocated = common::alloc::allocations_here() - before;
            assert_eq!(done, 1);
            if measure {
                assert_eq!(
                    allocated, TRANSPORT_ALLOCATIONS_PER_BATCH,
                    "frame {frame_id} (per_class {per_class}) allocated {allocated} times"
                );
            }
            counted += measure as usize;
            let b = sub.receive().unwrap().expect("verdict published");
            assert_eq!(b.verdicts().len(), n);
            assert_eq!(b.per_class().is_some(), per_class);
        }
        assert_eq!(counted, 36);
        assert_eq!(server.totals().batches, 40);
    }
}

/// The same with every detection recorded (`--record-all`) and, halfway, a reload: neither the
/// recording nor the switch to the new model allocates on the hot thread.
#[test]
fn recording_and_a_model_switch_allocate_nothing() {
    let _peak_watch = common::alloc::sharing();
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let path = sklearn_fixtures().join("sk_k5.safetensors");
    let model = Model::load(&path).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let service = unique_service("noalloc-rec");
    let record = HarvestOptions {
        dir: dir.path().to_owned(),
        all: true,
        max_bytes: 1 << 30,
    };
    let (mut server, mut sub, det) = in_process_recording(&model, &service, false, Some(record));
    let n = 50;
    let frame = FrameArrays {
        boxes: vec![[0.0, 0.0, 1.0, 1.0]; n],
        scores: vec![0.9; n],
        labels: vec![1; n],
        logits: (0..n * 7).map(|i| (i % 11) as f32 - 5.0).collect(),
    };
    let mut reload = None;
    let mut switched_at = None;
    for frame_id in 0..60u64 {
        if frame_id == 20 {
            let (service, path) = (service.clone(), path.clone());
            reload = Some(std::thread::spawn(move || {
                control::reload(
                    &service,
                    &Qos::default(),
                    Some(&path),
                    Duration::from_secs(30),
                )
            }));
        }
        det.publish(&frame.frame(frame_id, monotonic_ns())).unwrap();
        // After the reload was asked, wait until the control thread has offered the model.
        if frame_id == 30 {
            std::thread::sleep(Duration::from_millis(300));
        }
        let before = common::alloc::allocations_here();
        assert_eq!(server.process_pending(), 1);
        let allocated = common::alloc::allocations_here() - before;
        if frame_id >= 4 {
            assert_eq!(
                allocated, TRANSPORT_ALLOCATIONS_PER_BATCH,
                "frame {frame_id}"
            );
        }
        if switched_at.is_none() && server.totals().reloads == 1 {
            switched_at = Some(frame_id);
        }
        assert_eq!(sub.receive().unwrap().expect("verdict").verdicts().len(), n);
    }
    let reply = reload.unwrap().join().unwrap().unwrap().expect("an answer");
    assert!(reply.ok, "{reply:?}");
    assert!(switched_at.is_some_and(|f| f >= 20), "{switched_at:?}");
    assert_eq!(server.totals().recorded, 60 * n as u64);
    assert_eq!(server.totals().records_dropped, 0);
}

/// What `serve --wait adaptive` runs just before a batch is due, the kernel's rehearsal on a
/// zero frame of the last batch's size, allocates nothing either (the per-batch path above also
/// covers its period predictor, which every batch feeds).
#[test]
fn rehearsing_the_kernel_allocates_nothing() {
    let _peak_watch = common::alloc::sharing();
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let model = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    let mut scorer = BatchScorer::new(&model, false).unwrap();
    for n in [1u32, 20, 100, 300] {
        let header = LogitBatchHeader {
            schema_version: SCHEMA_VERSION,
            head: HEAD_SOFTMAX,
            detector_id: 1,
            frame_id: n as u64,
            capture_ns: 0,
            publish_ns: 0,
            num_detections: n,
            logit_dim: 7,
        };
        let payload = vec![Word::default(); logit_batch_words(n, 7).unwrap()];
        let plan = scorer.plan(&header, payload.len());
        let mut out = vec![Word::default(); plan.words()];
        scorer.fill(&plan, &payload, &mut out);
        scorer.rehearse(); // warm-up
        let before = common::alloc::allocations_here();
        for _ in 0..10 {
            scorer.rehearse();
        }
        assert_eq!(
            common::alloc::allocations_here() - before,
            0,
            "{n} detections"
        );
    }
}

/// Detector ids are the detectors' word: 100k distinct ones (good batches and bad, frame ids
/// jumping and going backwards) cost no allocation, and the fixed table counts who it forgot.
#[test]
fn any_pattern_of_detector_ids_allocates_nothing() {
    let _peak_watch = common::alloc::sharing();
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let model = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    let (mut server, mut sub, det) = in_process(&model, &unique_service("noalloc-ids"), false);
    let mut payload = vec![Word::default(); META_WORDS + 9]; // room for either dimension
    payload[META_WORDS].bits = 5.0f32.to_bits();
    let ids = 100_000u64;
    let mut measured = 0;
    for i in 0..ids {
        let header = LogitBatchHeader {
            schema_version: SCHEMA_VERSION,
            head: HEAD_SOFTMAX,
            detector_id: i.wrapping_mul(0x2545_F491_4F6C_DD1D), // scattered ids
            frame_id: if i % 3 == 0 { u64::MAX - i } else { i },
            capture_ns: 0,
            publish_ns: 0,
            num_detections: 1,
            logit_dim: if i % 2 == 0 { 7 } else { 9 }, // every other one a mismatch
        };
        det.publish_raw(header, &payload).unwrap();
        let measure = i >= 8;
        let before = common::alloc::allocations_here();
        assert_eq!(server.process_pending(), 1);
        let allocated = common::alloc::allocations_here() - before;
        if measure {
            assert_eq!(
                allocated, TRANSPORT_ALLOCATIONS_PER_BATCH,
                "batch {i} allocated {allocated} times"
            );
            measured += 1;
        }
        assert!(sub.receive().unwrap().is_some());
    }
    assert_eq!(measured, ids - 8);
    let t = server.totals();
    assert_eq!(t.batches, ids);
    assert_eq!(t.mismatched_batches, ids / 2);
    assert!(
        t.detectors_evicted >= ids - gmmdet_ipc::detectors::DETECTOR_SLOTS as u64,
        "{}",
        t.detectors_evicted
    );
    assert!(t.warnings_suppressed > 0);
}
