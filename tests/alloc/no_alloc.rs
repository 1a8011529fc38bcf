//! The per-frame scoring path allocates nothing: counted on the scoring thread by a wrapping
//! global allocator (one core: the scorer starts no thread).

use crate::common;

use gmmdet_core::random_model;
use gmmdet_core::{Model, Scorer, Verdict};

#[test]
fn scoring_a_frame_allocates_nothing() {
    let _peak_watch = common::alloc::sharing();
    // 3 classes, D = 4 (softmax head), k = 3, with a threshold.
    let base = random_model(3, 3, 0);
    let mut meta = base.meta().clone();
    meta.threshold = Some(-20.0);
    let mut scorer = Scorer::new(&Model::new(meta, base.gmms().to_vec()).unwrap()).unwrap();
    let d = 4;
    let logits: Vec<f32> = (0..100 * d).map(|i| (i % 11) as f32 - 5.0).collect();
    let mut out = vec![Verdict::default(); 100];
    let mut per_class = vec![0f32; 300];
    scorer
        .score(&logits, &mut out, Some(&mut per_class))
        .unwrap(); // warm-up
    let before = common::alloc::allocations_here();
    for _ in 0..100 {
        scorer
            .score(&logits, &mut out, Some(&mut per_class))
            .unwrap();
        scorer.score(&logits, &mut out, None).unwrap();
        // One detection: the whole frame scored with components as lanes (D <= 16: the
        // accumulators of every column block held in registers).
        scorer.score(&logits[..d], &mut out[..1], None).unwrap();
    }
    let after = common::alloc::allocations_here();
    assert_eq!(after - before, 0, "the scoring path allocated");
    assert!(out.iter().all(|v| v.valid()));

    // A model whose two packings exceed a core's L2 (400 components at D = 51): a frame
    // of whole tiles and one detection more scores that one as a quad with the whole tiles
    // (the path choice is asserted in the scorer's unit tests); one detection alone takes the
    // component-lane path for models past 16 dimensions (centred rows kept in scratch).
    let mut scorer = Scorer::new(&random_model(50, 8, 0)).unwrap();
    let (d, n) = (51, 6 * scorer.isa().lanes() + 1);
    let logits: Vec<f32> = (0..n * d).map(|i| (i % 13) as f32 - 6.0).collect();
    let mut out = vec![Verdict::default(); n];
    scorer.score(&logits, &mut out, None).unwrap(); // warm-up
    let before = common::alloc::allocations_here();
    for _ in 0..5 {
        scorer.score(&logits, &mut out, None).unwrap();
        scorer.score(&logits[..d], &mut out[..1], None).unwrap();
    }
    let after = common::alloc::allocations_here();
    assert_eq!(
        after - before,
        0,
        "the quad or wide component-lane path allocated"
    );
    assert!(out.iter().all(|v| v.valid()));
}
