//! A verdict subscriber in an event loop: its descriptor, polled with others, is readable
//! exactly when a batch waits, and stays quiet once the wake-ups are taken and the batches
//! received (so a level-triggered loop does not spin).

use crate::common;

use std::os::fd::AsFd;
use std::time::Duration;

use common::{publish_one, sklearn_fixtures, unique_service, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_ipc::{DetectorPublisher, Qos, VerdictSubscriber};
use rustix::event::{poll, PollFd, PollFlags, Timespec};

/// Which of `subs` are readable within `ms` milliseconds.
fn readable(subs: &[&VerdictSubscriber], ms: i64) -> Vec<bool> {
    let mut fds: Vec<PollFd> = subs
        .iter()
        .map(|s| PollFd::from_borrowed_fd(s.as_fd(), PollFlags::IN))
        .collect();
    let t = Timespec {
        tv_sec: ms / 1000,
        tv_nsec: (ms % 1000) * 1_000_000,
    };
    poll(&mut fds, Some(&t)).unwrap();
    fds.iter()
        .map(|f| f.revents().contains(PollFlags::IN))
        .collect()
}

#[test]
fn two_subscribers_polled_together_wake_for_their_own_batches_only() {
    let model = sklearn_fixtures().join("sk_k5.safetensors");
    let (a, b) = (unique_service("loop-a"), unique_service("loop-b"));
    let serve_a = ServeProcess::start(&model, &a, &[]);
    let serve_b = ServeProcess::start(&model, &b, &[]);
    let mut sub_a = VerdictSubscriber::new(&a, Qos::default()).unwrap();
    let mut sub_b = VerdictSubscriber::new(&b, Qos::default()).unwrap();
    let det_a = DetectorPublisher::new(&a, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let det_b = DetectorPublisher::new(&b, 1, Head::Softmax, 7, Qos::default()).unwrap();
    assert!(det_a.wait_for_scorer(Duration::from_secs(10)));
    assert!(det_b.wait_for_scorer(Duration::from_secs(10)));
    assert_eq!(
        readable(&[&sub_a, &sub_b], 100),
        [false, false],
        "nothing sent yet"
    );

    // Each detector numbers its own frames without gaps.
    for (det, which, frame) in [(&det_a, 0, 0u64), (&det_b, 1, 0), (&det_a, 0, 1)] {
        publish_one(det, frame);
        let ready = readable(&[&sub_a, &sub_b], 10_000);
        assert!(
            ready[which] && !ready[1 - which],
            "frame {frame}: {ready:?}"
        );
        let sub = if which == 0 { &mut sub_a } else { &mut sub_b };
        assert!(sub.clear_wakeups().unwrap() >= 1);
        let mut got = Vec::new();
        while let Some(batch) = sub.receive().unwrap() {
            got.push(batch.header().frame_id);
        }
        assert_eq!(got, [frame]);
        assert_eq!(
            readable(&[&sub_a, &sub_b], 50),
            [false, false],
            "quiet after draining"
        );
    }
    // Batches that arrive together: one wake-up or several, every batch received.
    for f in 2..6 {
        publish_one(&det_a, f);
    }
    let mut got = Vec::new();
    while got.len() < 4 {
        assert!(readable(&[&sub_a], 10_000)[0], "after {got:?}");
        sub_a.clear_wakeups().unwrap();
        while let Some(batch) = sub_a.receive().unwrap() {
            got.push(batch.header().frame_id);
        }
    }
    assert_eq!(got, [2, 3, 4, 5]);
    assert_eq!((sub_a.lost(), sub_b.lost()), (0, 0));
    serve_a.stop();
    serve_b.stop();
}
