//! Kernel benchmark: time per frame (median, p99, p99.9) of every instruction set and of the
//! plain f64 scalar reference, on VOC- and COCO-sized models at batch sizes 1, 10, 100, 1000;
//! achieved GFLOP/s and the share of the FMA peak measured by `peak` in the same run; and the
//! kernel's inner loop alone in several shapes (`loop_shape`), to show what bounds the kernel.
//! The sweep runs three times (once with `--quick`); each configuration reports its round with
//! the lowest median, and the peak is the best of its measurements across the run.
//!
//! `cargo bench --bench kernel [-- --quick] [--out DIR]` writes DIR/kernel.json and
//! DIR/kernel.md (default bench/results). Its own harness: the targets are per-frame
//! percentiles, which criterion and divan summarise away.

use std::time::{Duration, Instant};

use gmmdet::kernel::Isa;
use gmmdet::synthetic::{random_model, World};
use gmmdet::{Scorer, Verdict};
use hdrhistogram::Histogram;
use serde_json::json;

mod peak {
    //! The FMA throughput of one core: independent FMA chains, enough to cover latency x ports.
    use std::time::Instant;

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn avx512(iters: u64) -> f32 {
        use std::arch::x86_64::*;
        let mut acc = [_mm512_set1_ps(1.0); 16];
        let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, a, b);
            }
        }
        acc.iter().map(|v| _mm512_reduce_add_ps(*v)).sum()
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn avx2(iters: u64) -> f32 {
        use std::arch::x86_64::*;
        let mut acc = [_mm256_set1_ps(1.0); 16];
        let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut out = [0f32; 8];
        // SAFETY: out holds 8 floats.
        unsafe {
            _mm256_storeu_ps(
                out.as_mut_ptr(),
                acc.iter()
                    .fold(_mm256_setzero_ps(), |s, v| _mm256_add_ps(s, *v)),
            )
        };
        out.iter().sum()
    }

    /// Best of several runs, GFLOP/s (2 FLOPs per lane per FMA).
    pub fn gflops(isa: gmmdet::kernel::Isa, seconds: f64) -> Option<f64> {
        let lanes = isa.lanes() as f64;
        let run = |iters: u64| -> f64 {
            let t = Instant::now();
            let sink = match isa {
                // SAFETY: only called for instruction sets the CPU supports (`Isa::supported`).
                #[cfg(target_arch = "x86_64")]
                gmmdet::kernel::Isa::Avx512 => unsafe { avx512(iters) },
                // SAFETY: as above.
                #[cfg(target_arch = "x86_64")]
                gmmdet::kernel::Isa::Avx2 => unsafe { avx2(iters) },
                _ => return 0.0,
            };
            std::hint::black_box(sink);
            (iters as f64 * 16.0 * lanes * 2.0) / t.elapsed().as_secs_f64() / 1e9
        };
        if !isa.supported() || isa == gmmdet::kernel::Isa::Portable {
            return None;
        }
        let iters = 2_000_000u64;
        let reps = ((seconds / 0.02).ceil() as usize).max(3);
        Some((0..reps).map(|_| run(iters)).fold(0.0, f64::max))
    }
}

mod loop_shape {
    //! The kernel's inner loop alone: the triangular product of one tile group (rows of column
    //! blocks, W broadcasts and T loads feeding T x W FMA chains per row) at D = 51, its data in
    //! L1. What the loop shape can reach, aligned or not, and with the factors streamed from L2.
    use std::time::Instant;

    const DP: usize = 52;

    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C, align(64))]
    struct Line([f32; 16]);

    // What a row's FMAs load: both operands (the kernel), or only the factor broadcasts (tile
    // vectors held in registers) or only the tile vectors (broadcasts held). The two
    // diagnostic variants compute wrong sums; they measure what the loads cost.
    const BOTH: u8 = 0;
    const BROADCASTS: u8 = 1;
    const VECTORS: u8 = 2;

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn group<const T: usize, const W: usize, const LOADS: u8>(d: &[f32], p: &[f32]) -> f32 {
        use std::arch::x86_64::*;
        let z = _mm512_setzero_ps();
        // SAFETY: both slices hold more than the 32 and W floats read.
        let held_v = unsafe {
            [
                _mm512_loadu_ps(d.as_ptr()),
                _mm512_loadu_ps(d[16..].as_ptr()),
            ]
        };
        let held_q: [__m512; W] = std::array::from_fn(|c| _mm512_set1_ps(p[c]));
        let mut norm = [z; T];
        let mut off = 0;
        for b in 0..DP.div_ceil(W) {
            let rows = (W * b + W).min(DP);
            let mut acc = [[z; W]; T];
            for (q, drow) in p[off..off + W * rows]
                .chunks_exact(W)
                .zip(d.chunks_exact(T * 16))
            {
                let q: [__m512; W] = if LOADS == VECTORS {
                    held_q
                } else {
                    std::array::from_fn(|c| _mm512_set1_ps(q[c]))
                };
                for (g, a) in acc.iter_mut().enumerate() {
                    let v = if LOADS == BROADCASTS {
                        held_v[g % 2]
                    } else {
                        // SAFETY: the slice holds the 16 floats loaded.
                        unsafe { _mm512_loadu_ps(drow[g * 16..g * 16 + 16].as_ptr()) }
                    };
                    for (ac, qc) in a.iter_mut().zip(q) {
                        *ac = _mm512_fmadd_ps(v, qc, *ac);
                    }
                }
            }
            off += W * rows;
            for (n, a) in norm.iter_mut().zip(&acc) {
                for &y in a {
                    *n = _mm512_fmadd_ps(y, y, *n);
                }
            }
        }
        norm.iter().map(|v| _mm512_reduce_add_ps(*v)).sum()
    }

    fn fmas(t: usize, w: usize) -> usize {
        (0..DP.div_ceil(w))
            .map(|b| ((w * b + w).min(DP) + 1) * w * t)
            .sum()
    }

    /// GFLOP/s of `reps` groups, cycling through `components` factors.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn run<const T: usize, const W: usize>(
        d: &[f32],
        p: &[f32],
        components: usize,
        reps: usize,
    ) -> f64 {
        run_loading::<T, W, BOTH>(d, p, components, reps)
    }

    /// [`run`] with the loads of `LOADS`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn run_loading<const T: usize, const W: usize, const LOADS: u8>(
        d: &[f32],
        p: &[f32],
        components: usize,
        reps: usize,
    ) -> f64 {
        let stride = p.len() / components;
        let t = Instant::now();
        let mut sink = 0.0;
        for r in 0..reps {
            let c = r % components;
            sink += group::<T, W, LOADS>(d, &p[c * stride..(c + 1) * stride]);
        }
        std::hint::black_box(sink);
        (fmas(T, W) * 32 * reps) as f64 / t.elapsed().as_secs_f64() / 1e9
    }

    /// `(shape, GFLOP/s)`, best of three runs each; empty without AVX-512.
    pub fn measure(seconds: f64) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        #[cfg(target_arch = "x86_64")]
        if gmmdet::kernel::Isa::Avx512.supported() {
            // Room for six tiles of DP rows, plus the offset of the misaligned case.
            let mut lines = vec![Line([0.0; 16]); 6 * DP + 1];
            let flat: &mut [f32] = bytemuck::cast_slice_mut(&mut lines);
            for (i, v) in flat.iter_mut().enumerate() {
                *v = (i % 7) as f32 * 0.01;
            }
            let flat = &*flat;
            let per = 8 * DP * DP;
            let p: Vec<f32> = (0..per * 250).map(|i| (i % 5) as f32 * 0.01).collect();
            let reps = ((seconds * 2e5) as usize).max(100);
            let best = |f: &dyn Fn() -> f64| (0..3).map(|_| f()).fold(0.0, f64::max);
            // SAFETY (every call below): AVX-512F was checked above.
            let cases: [(&str, &dyn Fn() -> f64); 9] = [
                (
                    "4 tiles x 4 columns (kernel: 8 tiles as 4 + 4)",
                    &|| unsafe { run::<4, 4>(flat, &p[..per], 1, reps) },
                ),
                (
                    "4 x 4, lane vectors 32 bytes off a cache line",
                    &|| unsafe { run::<4, 4>(&flat[8..], &p[..per], 1, reps) },
                ),
                (
                    "4 x 4, factors of 250 components streamed from L2",
                    &|| unsafe { run::<4, 4>(flat, &p, 250, reps) },
                ),
                (
                    "3 tiles x 4 columns (kernel: 7 tiles as 3 + 4)",
                    &|| unsafe { run::<3, 4>(flat, &p[..per], 1, reps) },
                ),
                ("4 tiles x 6 columns", &|| unsafe {
                    run::<4, 6>(flat, &p[..per], 1, reps)
                }),
                ("3 tiles x 8 columns", &|| unsafe {
                    run::<3, 8>(flat, &p[..per], 1, reps)
                }),
                ("6 tiles x 4 columns (kernel: 6 tiles)", &|| unsafe {
                    run::<6, 4>(flat, &p[..per], 1, reps)
                }),
                (
                    "6 x 4, tile vectors held in registers (only the 4 broadcasts loaded)",
                    &|| unsafe { run_loading::<6, 4, BROADCASTS>(flat, &p[..per], 1, reps) },
                ),
                (
                    "6 x 4, broadcasts held in registers (only the 6 tile vectors loaded)",
                    &|| unsafe { run_loading::<6, 4, VECTORS>(flat, &p[..per], 1, reps) },
                ),
            ];
            for (name, f) in cases {
                out.push((name.to_string(), best(f)));
            }
        }
        out
    }
}

/// One configuration's timings: of the round whose median was lowest.
struct Measured {
    name: &'static str,
    classes: usize,
    d: usize,
    k: usize,
    n: usize,
    isa: Isa,
    two_cores: bool,
    flops: f64,
    st: Stats,
    reference_us: f64,
}

struct Stats {
    median_us: f64,
    p99_us: f64,
    p999_us: f64,
    frames: u64,
}

/// Times `f` once per frame until `budget` is spent (at least `min_frames`).
fn time_frames(budget: Duration, min_frames: u64, mut f: impl FnMut()) -> Stats {
    for _ in 0..min_frames.min(20) {
        f(); // warm caches and clocks
    }
    let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds");
    let start = Instant::now();
    let mut frames = 0;
    while frames < min_frames || start.elapsed() < budget {
        let t = Instant::now();
        f();
        h.saturating_record(t.elapsed().as_nanos().max(1) as u64);
        frames += 1;
    }
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    Stats {
        median_us: us(0.5),
        p99_us: us(0.99),
        p999_us: us(0.999),
        frames,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let out_dir = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1))
        .map_or("bench/results", |s| s.as_str())
        .to_string();
    let budget = Duration::from_secs_f64(if quick { 0.03 } else { 0.6 });
    // `--filter TEXT`: only models whose name contains TEXT (for quick experiments).
    let filter = args
        .iter()
        .position(|a| a == "--filter")
        .and_then(|i| args.get(i + 1))
        .cloned()
        .unwrap_or_default();

    let best = Isa::detect();
    // The peak is measured before each model and at the end, and the best is kept: a
    // neighbour on this shared VM can halve one measurement.
    let peak_seconds = if quick { 0.05 } else { 0.5 };
    let remeasure = |p: Option<f64>| match (p, peak::gflops(best, peak_seconds)) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    };
    let mut peak = remeasure(None);
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    println!("cpu: {cpu}; best kernel: {}", best.name());

    let models = [
        ("VOC-sized (15 classes, D=16, k=5)", 15, 5),
        ("VOC-sized, k=15", 15, 15),
        ("COCO-sized (50 classes, D=51, k=5)", 50, 5),
        ("COCO-sized, k=15", 50, 15),
    ];
    let batches = [1usize, 10, 100, 1000];
    let isas: Vec<Isa> = [Isa::Avx512, Isa::Avx2, Isa::Portable]
        .into_iter()
        .filter(|i| i.supported())
        .collect();
    // The whole sweep runs `rounds` times and each configuration keeps its round with the
    // lowest median: a noisy neighbour on this shared VM comes and goes over seconds, so
    // rounds minutes apart see different neighbours where back-to-back repeats would not.
    let rounds = if quick { 1 } else { 3 };
    let mut measured: Vec<Measured> = Vec::new();
    for round in 0..rounds {
        let mut slot = 0;
        for &(name, classes, k) in models.iter().filter(|m| m.0.contains(&filter)) {
            peak = remeasure(peak);
            let model = random_model(classes, k, 1);
            let d = model.dim();
            let mut world = World::new(classes, 3);
            let pool: Vec<f32> = world
                .frame(1000)
                .iter()
                .flat_map(|x| x.logits.clone())
                .collect();
            let flops_per_detection = Scorer::new(&model)
                .expect("model fits the kernel")
                .flops_per_detection();
            for &n in &batches {
                let logits = &pool[..n * d];
                let mut out = vec![Verdict::default(); n];
                let flops = flops_per_detection * n as f64;
                // The plain scalar reference (f64, one detection at a time).
                let rows64: Vec<f64> = logits.iter().map(|&v| v as f64).collect();
                let reference = time_frames(budget / 2, 3, || {
                    let s: f64 = rows64
                        .chunks_exact(d)
                        .map(|x| model.max_log_likelihood(x).0)
                        .sum();
                    std::hint::black_box(s);
                });
                // The best instruction set on one core each, then on two for the largest frames
                // (`Scorer::with_second_core`; its % of peak is of ONE core's peak).
                let runs: Vec<(Isa, bool)> = isas
                    .iter()
                    .map(|&i| (i, false))
                    .chain((n >= 1000).then_some((best, true)))
                    .collect();
                for &(isa, two_cores) in &runs {
                    let mut scorer = Scorer::with_isa(&model, isa).expect("supported");
                    if two_cores {
                        scorer = scorer.with_second_core(256);
                    }
                    let st = time_frames(budget, 10, || {
                        scorer.score(logits, &mut out, None).expect("shapes match")
                    });
                    let m = Measured {
                        name,
                        classes,
                        d,
                        k,
                        n,
                        isa,
                        two_cores,
                        flops,
                        st,
                        reference_us: reference.median_us,
                    };
                    match measured.get_mut(slot) {
                        None => measured.push(m),
                        Some(kept) => {
                            kept.reference_us = kept.reference_us.min(m.reference_us);
                            if m.st.median_us < kept.st.median_us {
                                kept.st = m.st;
                            }
                        }
                    }
                    slot += 1;
                }
                println!("round {}/{rounds}: {name}, batch {n}: done", round + 1);
            }
        }
    }
    let shapes = loop_shape::measure(if quick { 0.02 } else { 0.3 });
    peak = remeasure(peak);

    let mut rows = Vec::new();
    let mut md = String::from("| model | batch | kernel | median us | p99 us | p99.9 us | p99.9/p50 | GFLOP/s | % of peak | x vs f64 scalar |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for m in measured {
        let Measured {
            name,
            classes,
            d,
            k,
            n,
            isa,
            two_cores,
            flops,
            st,
            reference_us,
        } = m;
        let label = if two_cores {
            format!("{} x 2 cores", isa.name())
        } else {
            isa.name().to_string()
        };
        let gflops = flops / (st.median_us * 1e3);
        let pct = peak.map(|p| 100.0 * gflops / p);
        let speedup = reference_us / st.median_us;
        md += &format!(
            "| {name} | {n} | {label} | {:.2} | {:.2} | {:.2} | {:.2} | {gflops:.1} | {} | {speedup:.0} |\n",
            st.median_us,
            st.p99_us,
            st.p999_us,
            st.p999_us / st.median_us,
            pct.map_or("-".into(), |p| format!("{p:.0}%"))
        );
        rows.push(json!({
            "model": name, "classes": classes, "dim": d, "k": k, "batch": n, "kernel": isa.name(), "cores": if two_cores { 2 } else { 1 },
            "median_us": st.median_us, "p99_us": st.p99_us, "p999_us": st.p999_us, "frames": st.frames,
            "gflops": gflops, "percent_of_peak": pct, "fma_limit_us": peak.map(|p| flops / p / 1e3),
            "reference_f64_median_us": reference_us, "speedup_vs_f64_scalar": speedup,
        }));
    }
    let mut shape_rows = Vec::new();
    if !shapes.is_empty() {
        md += "\nThe inner loop alone (`loop_shape`: one tile group's triangular product at D = 51, data in L1 unless said, all FMAs counted):\n\n| loop shape | GFLOP/s | % of peak |\n|---|---|---|\n";
        for (shape, gflops) in &shapes {
            let pct = peak.map(|p| 100.0 * gflops / p);
            md += &format!(
                "| {shape} | {gflops:.1} | {} |\n",
                pct.map_or("-".into(), |p| format!("{p:.0}%"))
            );
            shape_rows.push(json!({"shape": shape, "gflops": gflops, "percent_of_peak": pct}));
        }
    }
    std::fs::create_dir_all(&out_dir).expect("creating the results directory");
    let result = json!({ "cpu": cpu, "best_kernel": best.name(), "fma_peak_gflops": peak, "quick": quick, "results": rows, "loop_shape": shape_rows });
    std::fs::write(
        format!("{out_dir}/kernel.json"),
        serde_json::to_string_pretty(&result).expect("json"),
    )
    .expect("writing kernel.json");
    let header = format!(
        "Kernel benchmark on {cpu}, one thread (\"x 2 cores\" rows: two); FMA peak ({}) of one core measured in the same run (best of the measurements before each model and at the end): {}.\n\n",
        best.name(),
        peak.map_or("n/a".into(), |p| format!("{p:.1} GFLOP/s"))
    );
    std::fs::write(format!("{out_dir}/kernel.md"), header + &md).expect("writing kernel.md");
    println!("{md}");
}
