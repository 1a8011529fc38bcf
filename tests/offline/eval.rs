//! `gmmdet eval` and `gmmdet calibrate` against sklearn.metrics on the same detections.

use crate::common;

use common::{expected, gmmdet, gmmdet_ok, sklearn_fixtures};
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::{DetectionType, Detections};
use serde_json::Value;

fn f(p: &str) -> String {
    sklearn_fixtures().join(p).to_str().unwrap().to_string()
}

#[test]
fn every_measure_equals_sklearn_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("e.json");
    let out = gmmdet_ok(&[
        "eval",
        "--model",
        &f("sk_k5.safetensors"),
        "--test",
        &f("test.json"),
        "--train",
        &f("train.json"),
        "--json",
        json.to_str().unwrap(),
    ]);
    for m in ["gmm", "score", "entropy", "simple", "energy", "max-logit"] {
        assert!(
            out.lines().any(|l| l.starts_with(m)),
            "table row {m}: {out}"
        );
    }
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let want = &expected()["eval"];
    for (m, w) in want.as_object().unwrap() {
        let g = &got[m];
        // The logit-only measures are the same numbers on both sides: equal to rounding.
        // The GMM's are the f32 kernel's against scikit-learn's f64 scores: ranks may swap
        // where two scores are within the kernel's error bound.
        let tol = if m == "gmm" { 2e-3 } else { 1e-9 };
        let close = |a: &Value, b: &Value, what: &str| {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            assert!(
                (a - b).abs() <= tol,
                "{m} {what}: gmmdet {a} vs sklearn {b}"
            );
        };
        close(&g["auroc"], &w["auroc"], "AUROC");
        close(
            &g["min_uncertainty_error"],
            &w["min_uncertainty_error"],
            "MUE",
        );
        for t in ["0.05", "0.1", "0.2"] {
            let tol_t = if m == "gmm" { 0.02 } else { 1e-9 };
            let (a, b) = (
                g["tpr_at_osr"][t].as_f64().unwrap(),
                w["tpr_at_osr"][t].as_f64().unwrap(),
            );
            assert!((a - b).abs() <= tol_t, "{m} TPR at {t}: {a} vs {b}");
        }
        // Counts follow from the rates and the set sizes.
        let c = &g["counts_at_osr"]["0.1"];
        let tpr = g["tpr_at_osr"]["0.1"].as_f64().unwrap();
        assert_eq!(
            c["correct"].as_u64().unwrap(),
            (tpr * g["positives"].as_f64().unwrap()).round() as u64
        );
    }
    let r = gmmdet(&[
        "eval",
        "--model",
        &f("sk_k5.safetensors"),
        "--test",
        &f("val.json"),
    ]);
    assert!(
        !r.ok() && r.stderr.contains("no open-set errors (type 2)"),
        "{}",
        r.stderr
    );
}

fn scores(model: &Model, set: &Detections, t: DetectionType) -> Vec<f64> {
    let x: Vec<f32> = set.logits.iter().map(|&v| v as f32).collect();
    let mut v = vec![Verdict::default(); set.len()];
    Scorer::new(model).unwrap().score(&x, &mut v, None).unwrap();
    v.iter()
        .zip(set.types.as_ref().unwrap())
        .filter(|(_, &ty)| ty == t)
        .map(|(v, _)| v.max_log_likelihood as f64)
        .collect()
}

#[test]
fn calibrate_hits_its_target_and_says_what_it_used() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    // Validation without open-set errors: misclassified ones are the proxy.
    let text = gmmdet_ok(&[
        "calibrate",
        "--model",
        &f("sk_k5.safetensors"),
        "--val",
        &f("val.json"),
        "--target-osr",
        "0.05",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        text.contains("misclassified detections (type 1) as the proxy"),
        "{text}"
    );
    let m = Model::load(&out).unwrap();
    let t = m.threshold().unwrap();
    let val = Detections::load(&sklearn_fixtures().join("val.json")).unwrap();
    let neg = scores(&m, &val, DetectionType::Misclassified);
    let rate = |s: &[f64], t: f64| s.iter().filter(|&&x| x >= t).count() as f64 / s.len() as f64;
    assert!(rate(&neg, t) <= 0.05, "OSR {}", rate(&neg, t));
    // And it is the most permissive such threshold: the next lower score breaks the target.
    let pos = scores(&m, &val, DetectionType::Correct);
    let next = pos
        .iter()
        .chain(&neg)
        .copied()
        .filter(|&x| x < t)
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(rate(&neg, next) > 0.05 || rate(&pos, next) == rate(&pos, t));
    // With open-set errors present they are used; a TPR target is met exactly or just above.
    let text = gmmdet_ok(&[
        "calibrate",
        "--model",
        out.to_str().unwrap(),
        "--val",
        &f("test.json"),
        "--target-tpr",
        "0.95",
    ]);
    assert!(text.contains("open-set errors (type 2)"), "{text}");
    let m = Model::load(&out).unwrap();
    let test = Detections::load(&sklearn_fixtures().join("test.json")).unwrap();
    let r = rate(
        &scores(&m, &test, DetectionType::Correct),
        m.threshold().unwrap(),
    );
    assert!((0.95..0.955).contains(&r), "TPR {r}");
    let r = gmmdet(&[
        "calibrate",
        "--model",
        out.to_str().unwrap(),
        "--val",
        &f("val.json"),
    ]);
    assert!(
        !r.ok() && r.stderr.contains("--target-osr"),
        "one target is required: {}",
        r.stderr
    );
}

#[test]
fn plots_are_written_as_png_figures() {
    let dir = tempfile::tempdir().unwrap();
    let plots = dir.path().join("figs");
    let out = gmmdet_ok(&[
        "eval",
        "--model",
        &f("sk_k5.safetensors"),
        "--test",
        &f("test.json"),
        "--plots",
        plots.to_str().unwrap(),
    ]);
    assert!(out.contains("roc.png"), "{out}");
    for name in ["roc.png", "accepted.png"] {
        let bytes = std::fs::read(plots.join(name)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{name} is a PNG");
        // 900 x 700, as drawn (IHDR width and height).
        assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 900);
        assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), 700);
        assert!(
            bytes.len() > 20_000,
            "{name} has content ({} bytes)",
            bytes.len()
        );
    }
}
