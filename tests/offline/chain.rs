//! The whole offline chain on generated data: dataset split -> (synthetic detections with
//! logits) -> associate -> fit -> calibrate -> eval, every file and figure written.

use crate::common;

use std::path::Path;

use common::gmmdet_ok;
use gmmdet_toolkit::data::DetectionType;
use gmmdet_toolkit::synthetic::World;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

const KNOWN: usize = 8; // classes 1..=8 known, class 9 unknown; softmax head: D = 9

/// COCO ground truth for images `ids` and the detector's results with logits on them.
fn dataset(
    world: &mut World,
    ids: std::ops::Range<u64>,
    unknown_rate: f64,
    seed: u64,
) -> (Value, Value) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut images, mut anns, mut dets) = (Vec::new(), Vec::new(), Vec::new());
    for id in ids {
        images.push(json!({"id": id, "file_name": format!("{id}.jpg")}));
        for slot in 0..rng.random_range(1..4) {
            let (x, y) = (
                slot as f64 * 150.0 + rng.random_range(0.0..20.0),
                rng.random_range(0.0..200.0),
            );
            let unknown = rng.random::<f64>() < unknown_rate;
            let class = if unknown {
                KNOWN
            } else {
                rng.random_range(0..KNOWN)
            };
            anns.push(json!({"id": anns.len() + 1, "image_id": id, "category_id": class + 1, "bbox": [x, y, 100.0, 80.0], "area": 8000.0, "iscrowd": 0}));
            let kind = if unknown {
                DetectionType::OpenSet
            } else if rng.random::<f64>() < 0.15 {
                DetectionType::Misclassified
            } else {
                DetectionType::Correct
            };
            let c = if unknown {
                rng.random_range(0..KNOWN)
            } else {
                class
            };
            let d = world.detection(c, kind);
            let j = rng.random_range(-4.0..4.0);
            dets.push(json!({"image_id": id, "category_id": d.label + 1, "bbox": [x + j, y - j, 100.0, 80.0], "score": d.score.max(0.3), "logits": d.logits}));
        }
        if rng.random::<f64>() < 0.3 {
            let d = world.detection(0, DetectionType::Background);
            dets.push(json!({"image_id": id, "category_id": d.label + 1, "bbox": [500.0, 400.0, 50.0, 50.0], "score": 0.5, "logits": d.logits}));
        }
    }
    let cats: Vec<Value> = (1..=KNOWN + 1)
        .map(|c| json!({"id": c, "name": format!("class{c}")}))
        .collect();
    (
        json!({"images": images, "annotations": anns, "categories": cats}),
        json!(dets),
    )
}

fn write(dir: &Path, name: &str, v: &Value) -> String {
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn generated_dataset_to_evaluation() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = |n: &str| d.join(n).to_str().unwrap().to_string();
    // The training pool (some images hold the unknown class) and a whole test set.
    // One detector (one logit space) for both.
    let mut world = World::new(KNOWN, 7);
    let (pool_gt, pool_dets) = dataset(&mut world, 1..401, 0.08, 1);
    let (test_gt, test_dets) = dataset(&mut world, 1000..1200, 0.3, 2);
    let pool = write(d, "instances_train.json", &pool_gt);
    let pool_dets = write(d, "dets_train.json", &pool_dets);
    let test_gt = write(d, "instances_test.json", &test_gt);
    let test_dets = write(d, "dets_test.json", &test_dets);

    let report = gmmdet_ok(&[
        "dataset",
        "split",
        "--annotations",
        &pool,
        "--known",
        "8",
        "--val-fraction",
        "0.2",
        "--seed",
        "0",
        "--out",
        &p("split"),
        "--json",
    ]);
    let report: Value = serde_json::from_str(&report).unwrap();
    assert!(report["kept_images"].as_u64().unwrap() < 400);
    let split = |f: &str| d.join("split").join(f).to_str().unwrap().to_string();

    gmmdet_ok(&[
        "associate",
        "--gt",
        &split("train.json"),
        "--detections",
        &pool_dets,
        "--known",
        "8",
        "--mode",
        "train",
        "--out",
        &p("train.json"),
    ]);
    gmmdet_ok(&[
        "associate",
        "--gt",
        &split("val.json"),
        "--detections",
        &pool_dets,
        "--known",
        "8",
        "--mode",
        "eval",
        "--out",
        &p("val.json"),
    ]);
    let types = gmmdet_ok(&[
        "associate",
        "--gt",
        &test_gt,
        "--detections",
        &test_dets,
        "--known",
        "8",
        "--mode",
        "eval",
        "--out",
        &p("test.json"),
    ]);
    assert!(!types.contains(" 0 open-set"), "{types}");

    let fit = gmmdet_ok(&[
        "fit",
        "--train",
        &p("train.json"),
        "--val",
        &p("val.json"),
        "--components",
        "2..4",
        "--out",
        &p("model.safetensors"),
    ]);
    assert!(fit.contains("<- chosen"), "{fit}");
    let cal = gmmdet_ok(&[
        "calibrate",
        "--model",
        &p("model.safetensors"),
        "--val",
        &p("val.json"),
        "--target-osr",
        "0.1",
    ]);
    assert!(
        cal.contains("proxy"),
        "the split's validation set has no open-set errors: {cal}"
    );

    let out = gmmdet_ok(&[
        "eval",
        "--model",
        &p("model.safetensors"),
        "--test",
        &p("test.json"),
        "--train",
        &p("train.json"),
        "--json",
        &p("eval.json"),
        "--plots",
        &p("figs"),
        "--gt",
        &test_gt,
        "--detections",
        &test_dets,
    ]);
    assert!(out.contains("mAP@0.5"), "{out}");
    let e: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("eval.json")).unwrap()).unwrap();
    let auroc = e["gmm"]["auroc"].as_f64().unwrap();
    assert!(
        auroc > 0.7,
        "GMM-Det separates correct from open-set detections: {auroc}"
    );
    for key in ["gmm", "score", "entropy", "simple", "energy", "max-logit"] {
        assert!(e[key]["tpr_at_osr"]["0.05"].is_number(), "{key}");
    }
    let m = &e["map50"];
    assert_eq!(m["metric"], "coco");
    assert!(
        m["closed_set"].as_f64().unwrap() > 0.5 && m["open_set"].as_f64().unwrap() > 0.3,
        "{m}"
    );
    assert!(m["open_set_after_rejection"].as_f64().unwrap() > 0.0, "{m}");
    for f in ["roc.png", "accepted.png"] {
        assert!(std::fs::metadata(d.join("figs").join(f)).unwrap().len() > 10_000);
    }
}
