//! AP at IoU 0.5 against pycocotools' COCOeval on a generated dataset with crowds and ties.

use crate::common;

use gmmdet_toolkit::dataset::coco;
use gmmdet_toolkit::eval::ap::{ap50, ApDetection};
use serde_json::Value;

#[test]
fn ap50_equals_cocoeval() {
    let dir = common::coco_ap_fixtures();
    let gt = coco::load(&dir.join("gt.json")).unwrap();
    let read = |f: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap()
    };
    let dets: Vec<ApDetection> = read("dets.json")
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            let b: Vec<f64> = d["bbox"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let class = gt
                .class_ids
                .iter()
                .position(|&id| id == d["category_id"].as_u64().unwrap())
                .unwrap();
            ApDetection {
                image_id: d["image_id"].as_u64().unwrap(),
                class,
                bbox: [b[0], b[1], b[0] + b[2], b[1] + b[3]],
                score: d["score"].as_f64().unwrap(),
            }
        })
        .collect();
    let (mean, per_class) = ap50(&gt, &dets, 100);
    let want = read("expected_ap.json");
    assert!(
        (mean - want["ap50"].as_f64().unwrap()).abs() <= 1e-4,
        "AP50 {mean} vs COCOeval {}",
        want["ap50"]
    );
    for (k, (got, w)) in per_class
        .iter()
        .zip(want["per_class"].as_array().unwrap())
        .enumerate()
    {
        match (got, w.as_f64()) {
            (None, None) => {}
            (Some(g), Some(w)) => assert!((g - w).abs() <= 1e-4, "class {k}: {g} vs {w}"),
            other => panic!("class {k}: {other:?}"),
        }
    }
    assert!(
        per_class.last().unwrap().is_none(),
        "the class without objects is excluded"
    );
}
