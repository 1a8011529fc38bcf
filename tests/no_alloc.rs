//! The per-frame scoring path allocates nothing: counted with a wrapping global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use gmmdet::gmm::{fit, EmSettings};
use gmmdet::model::{ClassInfo, Head, ModelMeta, FORMAT_VERSION};
use gmmdet::{Model, Scorer, Verdict};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: ptr came from System.alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn scoring_a_frame_allocates_nothing() {
    // A real fitted model: 3 classes, D = 4 (softmax head), k = 3.
    let d = 4;
    let mut gmms = Vec::new();
    for c in 0..3 {
        let pts: Vec<f64> = (0..200)
            .flat_map(|i| (0..d).map(move |j| if j == c { 5.0 } else { -5.0 } + ((i * 7 + j * 13) % 17) as f64 / 17.0))
            .collect();
        gmms.push(Some(fit(&pts, d, 3, &EmSettings::default()).unwrap().gmm));
    }
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        head: Head::Softmax,
        dim: d,
        num_classes: 3,
        classes: vec![
            ClassInfo {
                name: None,
                has_gmm: true,
                n_correct: None,
                n_fit: None,
                fit_set: None
            };
            3
        ],
        components: Some(3),
        fit: None,
        selection: vec![],
        threshold: Some(-20.0),
        producer: "test".into(),
    };
    let mut scorer = Scorer::new(&Model::new(meta, gmms).unwrap()).unwrap();
    let logits: Vec<f32> = (0..100 * d).map(|i| (i % 11) as f32 - 5.0).collect();
    let mut out = vec![Verdict::default(); 100];
    let mut per_class = vec![0f32; 300];
    scorer
        .score(&logits, &mut out, Some(&mut per_class))
        .unwrap(); // warm-up
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..100 {
        scorer
            .score(&logits, &mut out, Some(&mut per_class))
            .unwrap();
        scorer.score(&logits, &mut out, None).unwrap();
    }
    let after = ALLOCATIONS.load(Ordering::SeqCst);
    assert_eq!(after - before, 0, "the scoring path allocated");
    assert!(out.iter().all(|v| v.valid()));
}
