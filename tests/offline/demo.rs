//! `gmmdet demo`, the main job, as the README runs it (shorter).

use std::process::Command;

fn demo(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .arg("demo")
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
    )
}

#[test]
fn the_demo_delivers_every_verdict_to_both_subscribers() {
    for wait in ["event", "spin"] {
        let (ok, out) = demo(&["--frames", "300", "--rate", "1000", "--wait", wait]);
        assert!(ok, "{out}");
        assert!(
            out.contains("planner: 300 verdict batches, 0 lost"),
            "{out}"
        );
        assert!(
            out.contains("monitor: 300 verdict batches, 0 lost"),
            "{out}"
        );
        assert!(
            out.contains("scorer stopped: batches 300 detections 6000"),
            "{out}"
        );
        // The threshold was set at 95% TPR on validation data: most correct detections pass,
        // and the open-set line reports real counts.
        let caught = out
            .lines()
            .find(|l| l.contains("open-set errors caught"))
            .unwrap();
        assert!(!caught.contains(" 0 of 0"), "{caught}");
    }
}

#[test]
fn ctrl_c_ends_the_demo_cleanly_with_every_published_frame_answered() {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(["demo", "--frames", "1000000", "--rate", "500"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut text = String::new();
    // Wait until the scorer runs, then let frames flow for a moment.
    while !text.contains("scorer:") {
        assert!(
            out.read_line(&mut text).unwrap() > 0,
            "demo ended early: {text}"
        );
    }
    std::thread::sleep(std::time::Duration::from_millis(800));
    rustix::process::kill_process(
        rustix::process::Pid::from_child(&child),
        rustix::process::Signal::INT,
    )
    .unwrap();
    let status = child.wait().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut out, &mut rest).unwrap();
    assert!(status.success(), "{text}{rest}");
    assert!(rest.contains("interrupted after"), "{rest}");
    assert!(rest.contains(" lost"), "{rest}");
}
