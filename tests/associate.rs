//! `gmmdet associate` on a small hand-built COCO dataset, then the output read back as the
//! authors' files.

use std::process::Command;

use gmmdet::data::{DetectionType, Detections};
use serde_json::json;

#[test]
fn coco_results_with_logits_become_training_and_evaluation_files() {
    let dir = tempfile::tempdir().unwrap();
    let gt = json!({
        "images": [{"id": 1, "file_name": "a.jpg"}, {"id": 2, "file_name": "b.jpg"}, {"id": 3, "file_name": "empty.jpg"}],
        "categories": [{"id": 10, "name": "cat"}, {"id": 20, "name": "dog"}, {"id": 30, "name": "zebra"}],
        "annotations": [
            {"image_id": 1, "category_id": 10, "bbox": [0, 0, 10, 10], "iscrowd": 0},
            {"image_id": 1, "category_id": 20, "bbox": [100, 0, 10, 10], "iscrowd": 1},
            {"image_id": 2, "category_id": 30, "bbox": [0, 0, 10, 10], "iscrowd": 0},
            {"image_id": 2, "category_id": 20, "bbox": [50, 0, 10, 10], "iscrowd": 0}
        ]
    });
    let l = |c: usize| {
        let mut v = vec![-5.0; 3];
        v[c] = 5.0;
        v
    };
    let dets = json!([
        {"image_id": 1, "category_id": 10, "bbox": [0, 0, 10, 10], "score": 0.9, "logits": l(0)},    // correct
        {"image_id": 1, "category_id": 10, "bbox": [1, 0, 10, 10], "score": 0.8, "logits": l(0)},    // object taken: background
        {"image_id": 1, "category_id": 20, "bbox": [100, 0, 10, 10], "score": 0.8, "logits": l(1)},  // on a crowd: dropped
        {"image_id": 2, "category_id": 10, "bbox": [0, 0, 10, 10], "score": 0.7, "logits": l(0)},    // on the zebra: open-set
        {"image_id": 2, "category_id": 10, "bbox": [50, 0, 10, 10], "score": 0.6, "logits": l(0)},   // on the dog: misclassified
        {"image_id": 3, "category_id": 20, "bbox": [0, 0, 10, 10], "score": 0.1, "logits": l(1)}     // below 0.2: not valid
    ]);
    let (g, d) = (dir.path().join("gt.json"), dir.path().join("dets.json"));
    std::fs::write(&g, gt.to_string()).unwrap();
    std::fs::write(&d, dets.to_string()).unwrap();
    let run = |mode: &str, out: &std::path::Path| {
        let o = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .args([
                "associate",
                "--gt",
                g.to_str().unwrap(),
                "--detections",
                d.to_str().unwrap(),
                "--known",
                "2",
                "--mode",
                mode,
                "--out",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        Detections::load(out).unwrap()
    };
    let eval = run("eval", &dir.path().join("eval.json"));
    use DetectionType::*;
    assert_eq!(
        eval.types.as_deref().unwrap(),
        &[Correct, Background, OpenSet, Misclassified]
    );
    assert_eq!(eval.labels.as_deref().unwrap(), &[0, 0, 0, 0]);
    assert_eq!(eval.row(2), &[5.0, -5.0, -5.0][..]);
    let train = run("train", &dir.path().join("train.json"));
    assert_eq!(
        train.labels.as_deref().unwrap(),
        &[0, 0],
        "the two cat detections on the cat (IoU 1 and 0.82)"
    );
    let ious = train.ious.as_deref().unwrap();
    assert!(
        (ious[0] - 1.0).abs() < 1e-12 && (ious[1] - 90.0 / 110.0).abs() < 1e-12,
        "{ious:?}"
    );

    // A detection naming a category the dataset does not have: an error naming it.
    std::fs::write(&d, json!([{"image_id": 1, "category_id": 99, "bbox": [0, 0, 1, 1], "score": 0.9, "logits": [0.0]}]).to_string()).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args([
            "associate",
            "--gt",
            g.to_str().unwrap(),
            "--detections",
            d.to_str().unwrap(),
            "--known",
            "2",
            "--mode",
            "eval",
            "--out",
            "/dev/null",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("detection 0: unknown category_id 99"),
        "{err}"
    );
}
