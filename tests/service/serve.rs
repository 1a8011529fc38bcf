//! `gmmdet serve` as a real process: every verdict checked against the library and `gmmdet score`.

use crate::common;

use std::path::Path;
use std::time::Duration;

use common::{sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::{Model, Scorer};
use gmmdet_ipc::schema::*;
use gmmdet_ipc::{DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_toolkit::data::Detections;
use gmmdet_toolkit::synthetic::FrameArrays;

/// The scikit-learn k=5 model with a threshold, so accept/reject is exercised.
fn model_with_threshold(dir: &Path) -> (std::path::PathBuf, Model) {
    let mut m = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    m.set_threshold(Some(-14.0)).unwrap();
    let p = dir.join("m.safetensors");
    m.save(&p).unwrap();
    (p, m)
}

/// Test-set logits as f32 frames of `per` detections.
fn frames(per: usize) -> (Vec<f32>, usize) {
    let t = Detections::load(&sklearn_fixtures().join("test.json")).unwrap();
    let x: Vec<f32> = t.logits.iter().map(|&v| v as f32).collect();
    let n = t.len() / per;
    (x[..n * per * t.dim].to_vec(), n)
}

/// A frame of `logits` (rows of `d`), with the detector's predictions: the argmax over the known
/// classes, except every seventh (shifted by `seed`) that disagrees.
fn frame_data(logits: &[f32], d: usize, seed: u32) -> FrameArrays {
    let n = logits.len() / d;
    let labels = (0..n)
        .map(|i| {
            let row = &logits[i * d..(i + 1) * d - 1];
            let am = row
                .iter()
                .enumerate()
                .fold(0, |b, (j, v)| if *v > row[b] { j } else { b }) as u32;
            if (i as u32 + seed).is_multiple_of(7) {
                (am + 1) % 6
            } else {
                am
            }
        })
        .collect();
    FrameArrays {
        boxes: (0..n)
            .map(|i| [i as f32, 1.0, i as f32 + 10.0, 20.0])
            .collect(),
        scores: (0..n).map(|i| 0.5 + (i % 5) as f32 / 10.0).collect(),
        labels,
        logits: logits.to_vec(),
    }
}

fn publish(p: &DetectorPublisher, frame_id: u64, o: &FrameArrays) -> usize {
    p.publish(&o.frame(frame_id, gmmdet_ipc::monotonic_ns()))
        .unwrap()
}

fn next(sub: &mut VerdictSubscriber) -> gmmdet_ipc::VerdictBatch {
    for _ in 0..500 {
        if let Some(b) = sub.wait(Duration::from_millis(20)).unwrap() {
            return b;
        }
    }
    panic!("no verdict within 10 s");
}

#[test]
fn every_batch_gets_its_verdicts_in_order_equal_to_gmmdet_score() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, model) = model_with_threshold(dir.path());
    let service = unique_service("basic");
    let serve = ServeProcess::start(&model_path, &service, &["--per-class"]);
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let det = DetectorPublisher::new(&service, 42, Head::Softmax, 7, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() >= 1 && sub.scorers() >= 1));

    let (x, nframes) = frames(20);
    let d = 7;
    let mut scorer = Scorer::new(&model).unwrap();
    let mut all_ll = Vec::new();
    let mut seq0 = None;
    for f in 0..nframes {
        let o = frame_data(&x[f * 20 * d..(f + 1) * 20 * d], d, f as u32);
        assert_eq!(publish(&det, 1000 + f as u64, &o), 1);
        let b = next(&mut sub);
        let h = *b.header();
        assert_eq!(
            (h.detector_id, h.frame_id, h.num_detections),
            (42, 1000 + f as u64, 20)
        );
        assert_eq!(h.schema_version, SCHEMA_VERSION);
        assert_eq!(h.batch_flags, 0);
        let s0 = *seq0.get_or_insert(h.sequence);
        assert_eq!(h.sequence, s0 + f as u64, "consecutive sequence numbers");
        assert!(
            h.capture_ns <= h.detector_publish_ns
                && h.detector_publish_ns <= h.receive_ns
                && h.receive_ns <= h.publish_ns
        );
        assert_eq!(h.num_classes, 6);
        // The same scorer code on the same f32 logits: bit-identical verdicts.
        let mut want = vec![Verdict::default(); 20];
        let mut want_pc = vec![0f32; 20 * 6];
        scorer
            .score(&o.logits, &mut want, Some(&mut want_pc))
            .unwrap();
        for (i, (got, w)) in b.verdicts().iter().zip(&mut want).enumerate() {
            w.set_predicted(o.labels[i]);
            assert_eq!(got, w, "frame {f} detection {i}");
        }
        assert_eq!(b.per_class().unwrap(), &want_pc[..]);
        assert_eq!(
            h.num_rejected as usize,
            want.iter().filter(|v| !v.accept()).count()
        );
        all_ll.extend(b.verdicts().iter().map(|v| v.max_log_likelihood));
    }
    assert_eq!(sub.lost(), 0);
    assert!(
        all_ll.iter().any(|&v| v < -14.0) && all_ll.iter().any(|&v| v >= -14.0),
        "both verdicts occur"
    );

    // `gmmdet score` on the same logits gives the same numbers, up to f32 rounding: its one
    // batch puts in whole tiles rows that the 20-row frames leave in a partial tile, which the
    // kernel scores with components as lanes (another summation order).
    let rows: Vec<Vec<f64>> = x
        .chunks(d)
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    let input = dir.path().join("in.json");
    std::fs::write(&input, serde_json::json!({ "logits": rows }).to_string()).unwrap();
    let out = dir.path().join("out.json");
    common::gmmdet_ok(&[
        "score",
        "--model",
        model_path.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let cli: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for (i, &ll) in all_ll.iter().enumerate() {
        let batch = cli["max_log_likelihood"][i].as_f64().unwrap() as f32;
        assert!(
            (batch - ll).abs() <= 1e-6 * ll.abs().max(1.0),
            "row {i}: {batch} vs {ll}"
        );
    }
    let totals = serve.stop();
    assert!(totals.contains(&format!("batches {nframes} ")), "{totals}");
}

#[test]
fn two_detectors_three_subscribers_each_verdict_names_its_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, _) = model_with_threshold(dir.path());
    let service = unique_service("multi");
    let serve = ServeProcess::start(&model_path, &service, &["--wait", "spin"]);
    let mut subs: Vec<VerdictSubscriber> = (0..3)
        .map(|_| VerdictSubscriber::new(&service, Qos::default()).unwrap())
        .collect();
    let dets = [1u64, 2]
        .map(|id| DetectorPublisher::new(&service, id, Head::Softmax, 7, Qos::default()).unwrap());
    assert!(wait_until(10.0, || dets.iter().all(|d| d.scorers() >= 1)
        && subs.iter().all(|s| s.scorers() >= 1)));
    let (x, _) = frames(5);
    let d = 7;
    let per_round = 2;
    for round in 0..30u64 {
        for (k, det) in dets.iter().enumerate() {
            let o = frame_data(&x[(round as usize * 2 + k) * 5 * d..][..5 * d], d, 0);
            publish(det, round, &o);
        }
        // Read each round so no queue overflows: this test is about matching, not loss.
        for s in subs.iter_mut() {
            let mut seen = Vec::new();
            while seen.len() < per_round {
                let b = next(s);
                seen.push((
                    b.header().detector_id,
                    b.header().frame_id,
                    b.verdicts().len(),
                ));
            }
            seen.sort();
            assert_eq!(seen, vec![(1, round, 5), (2, round, 5)]);
        }
    }
    for s in &subs {
        assert_eq!(s.lost(), 0);
    }
    assert!(serve.stop().contains("batches 60 "));
}

#[test]
fn a_subscriber_that_stops_reading_loses_counted_batches_and_blocks_nobody() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, _) = model_with_threshold(dir.path());
    let service = unique_service("slow");
    let serve = ServeProcess::start(&model_path, &service, &[]);
    let mut fast = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let mut slow = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let det = DetectorPublisher::new(&service, 9, Head::Softmax, 7, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() >= 1 && fast.scorers() >= 1));
    let (x, _) = frames(4);
    let o = frame_data(&x[..4 * 7], 7, 0);
    publish(&det, 0, &o);
    next(&mut fast);
    let first = next(&mut slow).header().sequence; // baseline for the slow one
    let total = 100u64;
    for f in 1..=total {
        publish(&det, f, &o);
        assert_eq!(
            next(&mut fast).header().frame_id,
            f,
            "the fast subscriber gets every batch"
        );
    }
    let mut got = Vec::new();
    while let Some(b) = slow.receive().unwrap() {
        got.push(b.header().sequence);
    }
    let buffer = Qos::default().buffer as u64;
    assert_eq!(got.len() as u64, buffer, "the newest batches are kept");
    assert_eq!(*got.last().unwrap(), first + total);
    assert_eq!(
        slow.lost(),
        total - buffer,
        "and the rest are counted as lost"
    );
    assert_eq!(fast.lost(), 0);
    serve.stop();
}

#[test]
fn bad_input_is_flagged_and_the_stream_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, _) = model_with_threshold(dir.path());
    let service = unique_service("bad");
    let serve = ServeProcess::start(&model_path, &service, &[]);
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let good = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let wrong_dim = DetectorPublisher::new(&service, 2, Head::Softmax, 5, Qos::default()).unwrap();
    let wrong_head = DetectorPublisher::new(&service, 3, Head::Sigmoid, 7, Qos::default()).unwrap();
    assert!(wait_until(10.0, || good.scorers() >= 1 && sub.scorers() >= 1));
    let (x, _) = frames(3);
    let ok = frame_data(&x[..3 * 7], 7, 0);

    // Dimension mismatch, twice: every detection flagged, logged once for the detector.
    for f in 0..2 {
        let o = frame_data(&x[..3 * 5], 5, 0);
        publish(&wrong_dim, f, &o);
        let b = next(&mut sub);
        assert_eq!(
            b.header().batch_flags & BATCH_DIM_MISMATCH,
            BATCH_DIM_MISMATCH
        );
        assert_eq!(b.verdicts().len(), 3);
        for (v, l) in b.verdicts().iter().zip(&o.labels) {
            assert_eq!(v.flags, DIM_MISMATCH);
            assert!(v.max_log_likelihood.is_nan() && v.predicted_class == *l);
        }
        assert_eq!(b.header().num_rejected, 3);
    }
    publish(&wrong_head, 0, &ok);
    assert_eq!(
        next(&mut sub).header().batch_flags & BATCH_HEAD_MISMATCH,
        BATCH_HEAD_MISMATCH
    );

    // NaN and infinite logits reject that detection only.
    let mut nan = frame_data(&x[..3 * 7], 7, 0);
    nan.logits[7 + 2] = f32::NAN;
    nan.logits[14] = f32::INFINITY;
    publish(&good, 0, &nan);
    let b = next(&mut sub);
    let v = b.verdicts();
    assert_eq!(v[1].flags & INVALID_INPUT, INVALID_INPUT);
    assert_eq!(v[2].flags & INVALID_INPUT, INVALID_INPUT);
    assert!(v[0].valid() && v[0].max_log_likelihood.is_finite());
    assert_eq!(b.header().num_invalid, 2);
    drop(b);

    // A header that claims more than the payload holds: flagged, nothing read past the end.
    let lie = LogitBatchHeader {
        schema_version: SCHEMA_VERSION,
        head: HEAD_SOFTMAX,
        detector_id: 1,
        frame_id: 1,
        capture_ns: 0,
        publish_ns: 0,
        num_detections: 1000,
        logit_dim: 7,
    };
    good.publish_raw(lie, &[Word::default(); 13]).unwrap();
    let b = next(&mut sub);
    assert_eq!(
        (b.header().batch_flags & BATCH_MALFORMED, b.verdicts().len()),
        (BATCH_MALFORMED, 0)
    );
    drop(b);
    good.publish_raw(
        LogitBatchHeader {
            num_detections: u32::MAX,
            logit_dim: u32::MAX,
            ..lie
        },
        &[],
    )
    .unwrap();
    assert_eq!(
        next(&mut sub).header().batch_flags & BATCH_MALFORMED,
        BATCH_MALFORMED
    );
    good.publish_raw(
        LogitBatchHeader {
            schema_version: 99,
            ..lie
        },
        &[],
    )
    .unwrap();
    assert_eq!(
        next(&mut sub).header().batch_flags & BATCH_VERSION_MISMATCH,
        BATCH_VERSION_MISMATCH
    );

    // And a good batch is still scored normally.
    publish(&good, 2, &ok);
    let b = next(&mut sub);
    assert_eq!(b.header().batch_flags, 0);
    assert!(b.verdicts().iter().all(|v| v.valid()));
    drop(b);
    let stderr = serve.stderr();
    let totals = serve.stop();
    assert!(totals.contains("mismatched 3 malformed 3"), "{totals}");
    assert_eq!(
        stderr.matches("detector=2").count(),
        1,
        "logged once per detector: {stderr}"
    );
    assert_eq!(stderr.matches("detector=3").count(), 1);
}

#[test]
fn large_frames_on_two_cores_get_the_one_core_verdicts() {
    let dir = tempfile::tempdir().unwrap();
    let (model_path, model) = model_with_threshold(dir.path());
    let service = unique_service("two-cores");
    let serve = ServeProcess::start(&model_path, &service, &["--second-core-from", "256"]);
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let det = DetectorPublisher::new(&service, 5, Head::Softmax, 7, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() >= 1 && sub.scorers() >= 1));
    let (x, _) = frames(1);
    let d = 7;
    let mut scorer = Scorer::new(&model).unwrap();
    for (f, n) in [700usize, 1000, 100].into_iter().enumerate() {
        // n rows, cycling through the test set.
        let logits: Vec<f32> = (0..n * d).map(|i| x[i % x.len()]).collect();
        let o = frame_data(&logits, d, f as u32);
        assert_eq!(publish(&det, f as u64, &o), 1);
        let b = next(&mut sub);
        assert_eq!(
            (b.header().frame_id, b.header().num_detections),
            (f as u64, n as u32)
        );
        // One core's verdicts with the detector's labels, as `serve` sets them: equal to the bit.
        let mut want = vec![Verdict::default(); n];
        scorer.score(&logits, &mut want, None).unwrap();
        for (r, (got, w)) in b.verdicts().iter().zip(&mut want).enumerate() {
            w.set_predicted(o.labels[r]);
            let bits = |v: &Verdict| v.max_log_likelihood.to_bits();
            assert_eq!((got, bits(got)), (&*w, bits(w)), "frame {f} row {r}");
        }
    }
    let out = serve.stop();
    assert!(out.contains("batches 3 detections 1800 "), "{out}");
}
