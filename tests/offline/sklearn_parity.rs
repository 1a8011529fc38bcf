//! gmmdet against scikit-learn on the same data: scoring, fit sets, fit quality, selection, ROC.

use crate::common;

use common::{expected, f64s, sklearn_fixtures};
use gmmdet_core::model::FitSetRule;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::{DetectionType, Detections};
use gmmdet_toolkit::eval::{auroc, roc_curve};
use gmmdet_toolkit::fit::{self, fit_sets, FitSettings, Training};

fn load(name: &str) -> Detections {
    Detections::load(&sklearn_fixtures().join(name)).unwrap()
}

fn test_auroc(model: &Model, test: &Detections) -> f64 {
    let types = test.require_types().unwrap();
    let s: Vec<f64> = (0..test.len())
        .map(|i| model.max_log_likelihood(test.row(i)).0)
        .collect();
    let pick = |t| {
        s.iter()
            .zip(types)
            .filter(|(_, &ty)| ty == t)
            .map(|(v, _)| *v)
            .collect::<Vec<_>>()
    };
    auroc(&pick(DetectionType::Correct), &pick(DetectionType::OpenSet)).unwrap()
}

#[test]
fn sklearn_models_score_the_same_near_and_far() {
    let e = expected();
    let points: Vec<Vec<f64>> = e["points"].as_array().unwrap().iter().map(f64s).collect();
    for (k, s) in e["scores"].as_object().unwrap() {
        let model = Model::load(&sklearn_fixtures().join(format!("sk_k{k}.safetensors"))).unwrap();
        let want_max = f64s(&s["max"]);
        let mut scorer = Scorer::new(&model).unwrap();
        let x32: Vec<f32> = points.iter().flatten().map(|&v| v as f32).collect();
        let mut out = vec![Verdict::default(); points.len()];
        let mut pc = vec![0f32; points.len() * model.num_classes()];
        scorer.score(&x32, &mut out, Some(&mut pc)).unwrap();
        let mut worst = 0f64;
        for (i, p) in points.iter().enumerate() {
            let want = want_max[i];
            // f64 reference: the same formula as scikit-learn, so equal to rounding.
            let (ll, _) = model.max_log_likelihood(p);
            assert!(
                (ll - want).abs() <= 1e-9 * want.abs().max(1.0),
                "k={k} row {i}: {ll} vs {want}"
            );
            // f32 kernel: within the documented bound.
            let got = out[i].max_log_likelihood as f64;
            let tol = 1e-3 + 1e-5 * want.abs();
            assert!(
                (got - want).abs() <= tol,
                "k={k} row {i}: kernel {got} vs sklearn {want}"
            );
            worst = worst.max((got - want).abs() / tol);
            let want_pc = f64s(&s["per_class"][i]);
            for (c, w) in want_pc.iter().enumerate() {
                let g = pc[i * model.num_classes() + c] as f64;
                assert!(
                    g == *w || (g - w).abs() <= 1e-3 + 1e-5 * w.abs(),
                    "k={k} row {i} class {c}: {g} vs {w}"
                );
            }
        }
        println!(
            "k = {k}: {} points, worst kernel error {:.3} of the bound",
            points.len(),
            worst
        );
        assert!(
            want_max.iter().any(|v| *v < -1e4),
            "the far points really are far"
        );
    }
}

#[test]
fn fit_sets_follow_the_authors_rules() {
    let e = expected();
    let train = load("train.json");
    let s = FitSettings::default();
    let t = Training::check(&train, s.head).unwrap();
    for k in e["ks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_u64().unwrap() as usize)
    {
        let sets = fit_sets(&t, k, &s);
        for (c, want) in e["per_k"][k.to_string()]["fit_sets"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            let rule = match want["rule"].as_str().unwrap() {
                "thresholds" => FitSetRule::Thresholds,
                "all_correct" => FitSetRule::AllCorrect,
                _ => FitSetRule::TooFew,
            };
            assert_eq!(sets[c].rule, rule, "k={k} class {c}");
            assert_eq!(
                sets[c].n_correct as u64,
                want["n_correct"].as_u64().unwrap()
            );
            assert_eq!(sets[c].rows.len() as u64, want["n_fit"].as_u64().unwrap());
        }
    }
}

#[test]
fn fit_quality_at_least_sklearns() {
    let e = expected();
    let (train, test) = (load("train.json"), load("test.json"));
    let s = FitSettings::default();
    let t = Training::check(&train, s.head).unwrap();
    let mut failures = Vec::new();
    for k in e["ks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_u64().unwrap() as usize)
    {
        let want = &e["per_k"][k.to_string()];
        let model = fit::fit_model(&train, k, &s, &|| {}).unwrap();
        let sets = fit_sets(&t, k, &s);
        for (c, sk) in want["train_mean_ll"].as_array().unwrap().iter().enumerate() {
            match (model.gmm(c), sk.as_f64()) {
                (None, None) => {}
                (Some(g), Some(sk)) => {
                    let pts: Vec<f64> = sets[c]
                        .rows
                        .iter()
                        .flat_map(|&r| train.row(r))
                        .copied()
                        .collect();
                    let ours = g.mean_log_likelihood(&pts);
                    println!(
                        "k={k} class {c}: gmmdet {ours:.4}, sklearn {sk:.4} nats/sample ({:+.4})",
                        ours - sk
                    );
                    if ours < sk - 0.01 {
                        failures.push(format!(
                            "k={k} class {c}: gmmdet {ours:.4} < sklearn {sk:.4} - 0.01"
                        ));
                    }
                }
                (g, sk) => panic!(
                    "k={k} class {c}: gmmdet has GMM {}, sklearn {}",
                    g.is_some(),
                    sk.is_some()
                ),
            }
        }
        let (ours, sk) = (
            test_auroc(&model, &test),
            want["test_auroc"].as_f64().unwrap(),
        );
        println!("k={k}: test AUROC (0 vs 2) gmmdet {ours:.4}, sklearn {sk:.4}");
        if (ours - sk).abs() > 0.005 {
            failures.push(format!("k={k}: test AUROC {ours:.4} vs sklearn {sk:.4}"));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn selection_finds_sklearns_best_validation_auroc() {
    let e = expected();
    let (train, val, test) = (load("train.json"), load("val.json"), load("test.json"));
    let ks: Vec<usize> = e["ks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_u64().unwrap() as usize)
        .collect();
    let sel = fit::select(&train, &val, &ks, &FitSettings::default(), &|| {}).unwrap();
    let best = sel
        .table
        .iter()
        .find(|r| r.k == sel.best_k)
        .unwrap()
        .val_auroc;
    let sk_best = e["best_val_auroc"].as_f64().unwrap();
    println!(
        "gmmdet chose k = {} (val AUROC {best:.4}); sklearn k = {} ({sk_best:.4})",
        sel.best_k, e["best_k"]
    );
    assert!(best >= sk_best - 0.005, "{best} < {sk_best} - 0.005");
    assert!(sel.table.iter().all(|r| r.val_auroc <= best));
    // The whole pipeline: test AUROC at each side's chosen k.
    let sk_test = e["per_k"][e["best_k"].to_string()]["test_auroc"]
        .as_f64()
        .unwrap();
    let ours = test_auroc(&sel.model, &test);
    println!("pipeline test AUROC: gmmdet {ours:.4}, sklearn {sk_test:.4}");
    assert!((ours - sk_test).abs() <= 0.005);
    assert_eq!(sel.model.meta().selection, sel.table);
}

#[test]
fn roc_curve_and_auc_equal_sklearns_with_ties() {
    let r = &expected()["roc"];
    let scores = f64s(&r["scores"]);
    let pos: Vec<bool> = r["positive"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_bool().unwrap())
        .collect();
    let p: Vec<f64> = scores
        .iter()
        .zip(&pos)
        .filter(|(_, &b)| b)
        .map(|(s, _)| *s)
        .collect();
    let n: Vec<f64> = scores
        .iter()
        .zip(&pos)
        .filter(|(_, &b)| !b)
        .map(|(s, _)| *s)
        .collect();
    let roc = roc_curve(&p, &n).unwrap();
    let close = |a: &[f64], b: &[f64]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| x == y || (x - y).abs() <= 1e-9)
    };
    assert!(close(&roc.fpr, &f64s(&r["fpr"])), "fpr {:?}", roc.fpr);
    assert!(close(&roc.tpr, &f64s(&r["tpr"])));
    let want_thr: Vec<f64> = r["thresholds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap_or(f64::INFINITY))
        .collect();
    assert!(close(&roc.thresholds, &want_thr));
    assert!((auroc(&p, &n).unwrap() - r["auc"].as_f64().unwrap()).abs() <= 1e-9);
}

#[test]
fn npz_files_read_as_their_json_twins() {
    let (j, z) = (load("train.json"), load("train.npz"));
    assert_eq!((j.dim, j.len()), (z.dim, z.len()));
    assert!(j.labels == z.labels, "labels differ");
    assert!(
        j.logits
            .iter()
            .zip(&z.logits)
            .all(|(a, b)| (*a as f32) as f64 == *b),
        "f32 logits"
    );
    assert!(j.scores == z.scores, "scores differ");
    let (j, z) = (load("test.json"), load("test_fortran.npz"));
    assert!(j.logits == z.logits, "Fortran order is transposed back");
    assert!(j.types == z.types, "types differ");
}
