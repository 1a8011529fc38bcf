//! `gmmdet serve` as a real process: every verdict checked against the library and `gmmdet score`.

mod common;

use std::path::Path;
use std::time::Duration;

use common::{sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet::data::Detections;
use gmmdet::ipc::schema::*;
use gmmdet::ipc::{DetectorPublisher, Frame, Qos, VerdictSubscriber};
use gmmdet::{Model, Scorer};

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

struct Owned {
    boxes: Vec<[f32; 4]>,
    scores: Vec<f32>,
    labels: Vec<u32>,
    logits: Vec<f32>,
}

fn frame_data(logits: &[f32], d: usize, seed: u32) -> Owned {
    let n = logits.len() / d;
    let labels = (0..n)
        .map(|i| {
            let row = &logits[i * d..(i + 1) * d - 1];
            // The detector's prediction: argmax over known classes, except some that disagree.
            let am = row
                .iter()
                .enumerate()
                .fold(0, |b, (j, v)| if *v > row[b] { j } else { b }) as u32;
            if (i as u32 + seed) % 7 == 0 {
                (am + 1) % 6
            } else {
                am
            }
        })
        .collect();
    Owned {
        boxes: (0..n)
            .map(|i| [i as f32, 1.0, i as f32 + 10.0, 20.0])
            .collect(),
        scores: (0..n).map(|i| 0.5 + (i % 5) as f32 / 10.0).collect(),
        labels,
        logits: logits.to_vec(),
    }
}

fn publish(p: &DetectorPublisher, frame_id: u64, o: &Owned) -> usize {
    p.publish(&Frame {
        frame_id,
        capture_ns: gmmdet::ipc::monotonic_ns(),
        boxes: &o.boxes,
        scores: &o.scores,
        labels: &o.labels,
        logits: &o.logits,
    })
    .unwrap()
}

fn next(sub: &mut VerdictSubscriber) -> gmmdet::ipc::VerdictBatch {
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
    let det = DetectorPublisher::new(&service, 42, HEAD_SOFTMAX, 7, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() >= 1 && sub.scorers() >= 1));

    let (x, nframes) = frames(20);
    let d = 7;
    let scorer = Scorer::new(&model).unwrap();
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

    // `gmmdet score` on the same logits gives the same numbers.
    let rows: Vec<Vec<f64>> = x
        .chunks(d)
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    let input = dir.path().join("in.json");
    std::fs::write(&input, serde_json::json!({ "logits": rows }).to_string()).unwrap();
    let out = dir.path().join("out.json");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args([
            "score",
            "--model",
            model_path.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .status()
        .unwrap();
    assert!(st.success());
    let cli: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for (i, ll) in all_ll.iter().enumerate() {
        assert_eq!(
            cli["max_log_likelihood"][i].as_f64().unwrap(),
            *ll as f64,
            "row {i}"
        );
    }
    let totals = serve.stop();
    assert!(totals.contains(&format!("batches {nframes} ")), "{totals}");
}
