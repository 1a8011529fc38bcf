//! The Rust loan API of `DetectorPublisher`: a frame written in place in shared memory
//! (`loan`, `parts_mut`/`metas_mut`/`logits_mut`, `send`) reaches a real `gmmdet serve` and gets
//! the Rust scorer's verdicts; a loan sent through another publisher is refused.

use crate::common;

use std::time::Duration;

use common::{sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_ipc::schema::{DetectionMeta, MAX_DETECTIONS};
use gmmdet_ipc::{DetectorPublisher, IpcError, Qos, Received, SignalPolicy, VerdictSubscriber};

#[test]
fn a_loaned_frame_written_in_place_is_scored() {
    let model_path = sklearn_fixtures().join("sk_k5.safetensors");
    let model = Model::load(&model_path).unwrap();
    let service = unique_service("loan");
    let serve = ServeProcess::start(&model_path, &service, &[]);
    let policy = SignalPolicy::LeaveToHost;
    let mut sub = VerdictSubscriber::open(&service, Qos::default(), policy).unwrap();
    let det =
        DetectorPublisher::open(&service, 3, Head::Softmax, 7, Qos::default(), policy).unwrap();
    let other =
        DetectorPublisher::open(&service, 4, Head::Softmax, 7, Qos::default(), policy).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    assert!(wait_until(10.0, || sub.scorers() >= 1));
    let e = det.loan(MAX_DETECTIONS as usize + 1).err().unwrap();
    assert!(matches!(e, IpcError::Frame(_)), "{e}");

    let n = 40;
    let x: Vec<f32> = (0..n * 7).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
    let mut frame = det.loan(n).unwrap();
    assert_eq!((frame.num_detections(), frame.logit_dim()), (n, 7));
    frame.logits_mut().copy_from_slice(&x);
    for (i, m) in frame.metas_mut().iter_mut().enumerate() {
        *m = DetectionMeta {
            label: (i % 6) as u32,
            ..Default::default()
        };
    }
    assert_eq!(det.send(frame, 11, 5).unwrap(), 1);
    let b = match sub.wait_for(Duration::from_secs(10)).unwrap() {
        Received::Batch(b) => b,
        _ => panic!("no verdict"),
    };
    assert_eq!((b.header().frame_id, b.header().capture_ns), (11, 5));
    let mut want = vec![Verdict::default(); n];
    Scorer::new(&model)
        .unwrap()
        .score(&x, &mut want, None)
        .unwrap();
    for (i, w) in want.iter_mut().enumerate() {
        w.set_predicted((i % 6) as u32);
    }
    assert_eq!(b.verdicts(), &want[..]);
    drop(b);

    // Another publisher's loan: refused, and dropping it gives the sample back.
    let foreign = other.loan(1).unwrap();
    let e = det.send(foreign, 12, 0).unwrap_err().to_string();
    assert!(e.contains("another publisher"), "{e}");
    assert!(matches!(
        sub.wait_for(Duration::from_millis(50)).unwrap(),
        Received::Timeout
    ));
    drop((det, other, sub));
    serve.stop();
}
