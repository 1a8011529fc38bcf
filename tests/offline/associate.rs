//! `gmmdet associate` on a small hand-built COCO dataset, then the output read back as the
//! authors' files.

use crate::common;

use common::{gmmdet, gmmdet_ok};
use gmmdet_toolkit::data::{DetectionType, Detections};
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
    let associate = |mode: &str, out: &std::path::Path| {
        gmmdet(&[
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
    };
    let run = |mode: &str, out: &std::path::Path| {
        let o = associate(mode, out);
        assert!(o.ok(), "{}", o.stderr);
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
    let bad = dir.path().join("bad.json");
    let o = associate("eval", &bad);
    let err = &o.stderr;
    assert!(
        !o.ok() && err.contains("detection 0: unknown category_id 99"),
        "{err}"
    );
    assert!(!bad.exists(), "a failed run writes no output");
}

#[test]
fn dataset_split_keeps_known_only_images_and_reports_ratios() {
    let dir = tempfile::tempdir().unwrap();
    let coco = json!({
        "info": {"description": "kept as it is"},
        "images": (1..=10).map(|i| json!({"id": i, "file_name": format!("{i}.jpg")})).collect::<Vec<_>>(),
        "categories": [{"id": 1, "name": "a"}, {"id": 2, "name": "b"}, {"id": 3, "name": "c"}],
        "annotations": [
            // images 1-6: only a/b; image 7: a with a crowd of c; image 8: c; 9, 10: empty
            {"image_id": 1, "category_id": 1, "bbox": [0, 0, 1, 1]}, {"image_id": 2, "category_id": 1, "bbox": [0, 0, 1, 1]},
            {"image_id": 3, "category_id": 2, "bbox": [0, 0, 1, 1]}, {"image_id": 4, "category_id": 2, "bbox": [0, 0, 1, 1]},
            {"image_id": 5, "category_id": 1, "bbox": [0, 0, 1, 1]}, {"image_id": 6, "category_id": 2, "bbox": [0, 0, 1, 1]},
            {"image_id": 7, "category_id": 1, "bbox": [0, 0, 1, 1]}, {"image_id": 7, "category_id": 3, "bbox": [0, 0, 1, 1], "iscrowd": 1},
            {"image_id": 8, "category_id": 3, "bbox": [0, 0, 1, 1]}
        ]
    });
    let ann = dir.path().join("instances.json");
    std::fs::write(&ann, coco.to_string()).unwrap();
    let out = dir.path().join("split");
    let stdout = gmmdet_ok(&[
        "dataset",
        "split",
        "--annotations",
        ann.to_str().unwrap(),
        "--known",
        "2",
        "--val-fraction",
        "0.25",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["kept_images"], 8);
    assert_eq!(report["classes"][0]["instances"], 4);
    assert_eq!(report["classes"][0]["kept"], 3);
    assert_eq!(report["classes"][1]["ratio"], 1.0);
    let read = |f: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join(f)).unwrap()).unwrap()
    };
    let (train, val) = (read("train.json"), read("val.json"));
    let ids = |v: &serde_json::Value| {
        v["images"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["id"].as_u64().unwrap())
            .collect::<Vec<_>>()
    };
    let (t, v) = (ids(&train), ids(&val));
    assert_eq!((t.len(), v.len()), (6, 2));
    let mut all: Vec<u64> = t.iter().chain(&v).copied().collect();
    all.sort_unstable();
    assert_eq!(
        all,
        vec![1, 2, 3, 4, 5, 6, 9, 10],
        "images 7 and 8 hold class c"
    );
    assert!(train["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .all(|a| t.contains(&a["image_id"].as_u64().unwrap())));
    assert_eq!(train["info"]["description"], "kept as it is");
    // The same by name, with c known and a not: the remap puts c first.
    let stdout = gmmdet_ok(&[
        "dataset",
        "split",
        "--annotations",
        ann.to_str().unwrap(),
        "--known-classes",
        "c,b",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["classes"][0]["class"], "c");
    assert_eq!(
        report["kept_images"], 6,
        "images 3, 4, 6 (b only), 8 (c only), 9, 10"
    );
    // c keeps 1 of its 2 instances (image 7 goes: a is unknown now): 0.5 < 2/3, flagged.
    assert_eq!(report["classes"][0]["ratio"], 0.5);
    assert_eq!(report["classes"][0]["below_recommended"], true);
}
