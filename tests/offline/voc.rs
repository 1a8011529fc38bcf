//! Pascal VOC inputs: the split over two roots, and association of the authors' raw form, on a
//! generated VOC layout with known answers.

use crate::common;

use std::path::Path;

use common::gmmdet_ok;
use gmmdet_toolkit::data::{DetectionType, Detections};
use serde_json::json;

/// An object: class name, difficult, box.
type Obj<'a> = (&'a str, bool, [i32; 4]);

fn voc_root(root: &Path, images: &[(&str, &[Obj])]) {
    std::fs::create_dir_all(root.join("Annotations")).unwrap();
    std::fs::create_dir_all(root.join("ImageSets/Main")).unwrap();
    let mut ids = String::new();
    for (id, objects) in images {
        let objs: String = objects
            .iter()
            .map(|(name, difficult, b)| format!("<object><name>{name}</name><difficult>{}</difficult><bndbox><xmin>{}</xmin><ymin>{}</ymin><xmax>{}</xmax><ymax>{}</ymax></bndbox></object>", *difficult as u8, b[0], b[1], b[2], b[3]))
            .collect();
        std::fs::write(
            root.join("Annotations").join(format!("{id}.xml")),
            format!("<annotation><filename>{id}.jpg</filename>{objs}</annotation>"),
        )
        .unwrap();
        ids += &format!("{id}\n");
    }
    std::fs::write(root.join("ImageSets/Main/trainval.txt"), &ids).unwrap();
    std::fs::write(root.join("ImageSets/Main/test.txt"), &ids).unwrap();
}

#[test]
fn voc_split_and_raw_form_association() {
    let dir = tempfile::tempdir().unwrap();
    let (v07, v12) = (dir.path().join("VOC2007"), dir.path().join("VOC2012"));
    voc_root(
        &v07,
        &[
            ("000001", &[("dog", false, [0, 0, 50, 50])]),
            (
                "000002",
                &[
                    ("cat", false, [0, 0, 50, 50]),
                    ("pottedplant", true, [60, 60, 90, 90]),
                ],
            ),
        ],
    );
    voc_root(
        &v12,
        &[
            ("2008_000001", &[("person", false, [10, 10, 40, 80])]),
            ("2008_000002", &[("sofa", false, [0, 0, 30, 30])]),
        ],
    );
    let out = dir.path().join("split");
    let stdout = gmmdet_ok(&[
        "dataset",
        "split",
        "--voc-root",
        v07.to_str().unwrap(),
        v12.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    // 15 known by default: pottedplant (15) and sofa (17) are unknown, difficult or not.
    assert_eq!(
        std::fs::read_to_string(out.join("VOC2007/trainval.txt")).unwrap(),
        "000001\n"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("VOC2012/trainval.txt")).unwrap(),
        "2008_000001\n"
    );
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(
        (report["images"].as_u64(), report["kept_images"].as_u64()),
        (Some(4), Some(2))
    );
    assert_eq!(report["classes"][7]["class"], "cat");
    assert_eq!(
        report["classes"][7]["ratio"], 0.0,
        "cat's only image holds a pottedplant"
    );
    assert_eq!(report["classes"][7]["below_recommended"], true);

    // The raw form on VOC2007's test set: 15 known classes, softmax head (16 logits).
    let logits = |c: usize| {
        let mut l = vec![-5.0; 16];
        l[c] = 5.0;
        l
    };
    let row = |c: usize, b: [f64; 4], s: f64| {
        let mut r = logits(c);
        r.extend(b);
        r.push(s);
        r
    };
    let raw = json!({
        "000001": [row(11, [0.0, 0.0, 50.0, 50.0], 0.9)],           // dog on the dog: correct
        "000002": [row(7, [61.0, 60.0, 90.0, 90.0], 0.8),             // cat on the pottedplant: open-set
                   row(7, [1.0, 0.0, 50.0, 50.0], 0.7)],              // cat on the cat: correct
        "not-an-image": [row(0, [0.0, 0.0, 1.0, 1.0], 0.9)]            // skipped, counted
    });
    let dets = dir.path().join("raw.json");
    std::fs::write(&dets, raw.to_string()).unwrap();
    let eval = dir.path().join("eval.json");
    let associate = |extra: &[&str]| {
        let base = [
            "associate",
            "--voc-root",
            v07.to_str().unwrap(),
            "--image-set",
            "test",
            "--detections",
            dets.to_str().unwrap(),
            "--known",
            "15",
            "--out",
            eval.to_str().unwrap(),
        ];
        gmmdet_ok(&[&base[..], extra].concat())
    };
    let stdout = associate(&["--mode", "eval"]);
    assert!(stdout.contains("1 detections on images not in"));
    let e = Detections::load(&eval).unwrap();
    use DetectionType::*;
    assert_eq!(
        e.types.as_deref().unwrap(),
        &[Correct, OpenSet, Correct],
        "the first unknown class is unknown, not background"
    );
    assert_eq!(e.dim, 16);
    // With the +1 convention the IoUs change (integer pixel boxes).
    associate(&["--mode", "train", "--iou-plus-one"]);
    let t = Detections::load(&eval).unwrap();
    let ious = t.ious.as_deref().unwrap();
    assert!(
        (ious[0] - 1.0).abs() < 1e-12 && (ious[1] - (50.0 * 51.0) / (51.0 * 51.0)).abs() < 1e-12,
        "{ious:?}"
    );
}
