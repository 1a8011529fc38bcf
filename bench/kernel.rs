//! Kernel benchmark: time per frame (median, p99, p99.9) of every instruction set and of the
//! plain f64 scalar reference, on VOC- and COCO-sized models at batch sizes 1, 10, 100, 1000;
//! achieved GFLOP/s and the share of the FMA peak of the row's own instruction set, measured by
//! `peak.rs` in the same run; and the kernel's inner loop alone in several shapes
//! (`loop_shape`, AVX-512 only), to show what bounds the kernel. The sweep runs three times
//! (once with `--quick`); each configuration reports its round with the lowest median, and each
//! peak is the best of its measurements across the run. A share of peak above 100% means the
//! probe is wrong on this machine: the bench then exits 1 and writes nothing.
//!
//! `cargo bench --bench kernel [-- --quick] [--out DIR]` writes DIR/kernel.json and
//! DIR/kernel.md (default bench/results). Its own harness: the targets are per-frame
//! percentiles, which criterion and divan summarise away.

use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::options;
use std::time::{Duration, Instant};

use gmmdet_core::kernel::Isa;
use gmmdet_core::random_model;
use gmmdet_core::{Scorer, Verdict};
use gmmdet_toolkit::synthetic::World;
use hdrhistogram::Histogram;
use serde_json::json;

mod peak;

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
        if gmmdet_core::kernel::Isa::Avx512.supported() {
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

/// `cargo bench --bench kernel -- [--quick] [--filter TEXT] [--out DIR]`.
#[derive(Debug, clap::Parser)]
#[command(about = "The scorer kernel's per-frame latency on every ISA, against the FMA peak")]
struct Options {
    /// One round, fewer frames: a smoke run whose figures mean nothing.
    #[arg(long)]
    quick: bool,
    /// Only models whose name contains this (for quick experiments).
    #[arg(long, value_name = "TEXT", default_value = "")]
    filter: String,
    #[command(flatten)]
    common: options::Common,
}

/// The best FMA peak of one core measured so far, per instruction set with a probe (AVX-512,
/// AVX2). Measured before each model and at the end, and the best kept: a neighbour on a shared
/// VM can halve one measurement.
struct Peaks {
    seconds: f64,
    best: Vec<(Isa, f64)>,
}

impl Peaks {
    fn new(quick: bool) -> Self {
        let seconds = if quick { 0.05 } else { 0.5 };
        let mut p = Self {
            seconds,
            best: Vec::new(),
        };
        p.remeasure();
        p
    }

    fn remeasure(&mut self) {
        for isa in supported_isas() {
            let Some(g) = peak::gflops(isa, self.seconds) else {
                continue;
            };
            match self.best.iter_mut().find(|(i, _)| *i == isa) {
                Some((_, kept)) => *kept = kept.max(g),
                None => self.best.push((isa, g)),
            }
        }
    }

    /// One core's peak on `isa` (`None` for the portable kernel, which has no probe).
    fn of(&self, isa: Isa) -> Option<f64> {
        self.best.iter().find(|(i, _)| *i == isa).map(|&(_, g)| g)
    }
}

fn supported_isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2, Isa::Portable]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}

const MODELS: [(&str, usize, usize); 4] = [
    ("VOC-sized (15 classes, D=16, k=5)", 15, 5),
    ("VOC-sized, k=15", 15, 15),
    ("COCO-sized (50 classes, D=51, k=5)", 50, 5),
    ("COCO-sized, k=15", 50, 15),
];
const BATCHES: [usize; 4] = [1, 10, 100, 1000];

/// The whole sweep, `rounds` times; each configuration keeps its round with the lowest median:
/// a noisy neighbour on a shared VM comes and goes over seconds, so rounds minutes apart see
/// different neighbours where back-to-back repeats would not.
fn sweep(o: &Options, peaks: &mut Peaks) -> Vec<Measured> {
    let budget = Duration::from_secs_f64(if o.quick { 0.03 } else { 0.6 });
    let rounds = if o.quick { 1 } else { 3 };
    let mut measured: Vec<Measured> = Vec::new();
    for round in 0..rounds {
        let mut slot = 0;
        for &(name, classes, k) in MODELS.iter().filter(|m| m.0.contains(&o.filter)) {
            peaks.remeasure();
            for m in measure_model(name, classes, k, budget) {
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
            println!("round {}/{rounds}: {name}: done", round + 1);
        }
    }
    measured
}

/// One model at every batch size: the f64 scalar reference, every instruction set on one core,
/// and the best on two cores for the largest frames (`Scorer::with_second_core`).
fn measure_model(name: &'static str, classes: usize, k: usize, budget: Duration) -> Vec<Measured> {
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
    let mut out_rows = Vec::new();
    for &n in &BATCHES {
        let logits = &pool[..n * d];
        let mut out = vec![Verdict::default(); n];
        let rows64: Vec<f64> = logits.iter().map(|&v| v as f64).collect();
        let reference = time_frames(budget / 2, 3, || {
            let s: f64 = rows64
                .chunks_exact(d)
                .map(|x| model.max_log_likelihood(x).0)
                .sum();
            std::hint::black_box(s);
        });
        let runs = supported_isas()
            .into_iter()
            .map(|i| (i, false))
            .chain((n >= 1000).then_some((Isa::detect(), true)));
        for (isa, two_cores) in runs {
            let mut scorer = Scorer::with_isa(&model, isa).expect("supported");
            if two_cores {
                scorer = scorer.with_second_core(256);
            }
            let st = time_frames(budget, 10, || {
                scorer.score(logits, &mut out, None).expect("shapes match")
            });
            out_rows.push(Measured {
                name,
                classes,
                d,
                k,
                n,
                isa,
                two_cores,
                flops: flops_per_detection * n as f64,
                st,
                reference_us: reference.median_us,
            });
        }
    }
    out_rows
}

/// A share of a peak, refused above 100%: the probe would then be wrong, not the kernel fast.
fn share(gflops: f64, peak: Option<f64>, what: &str, over: &mut Vec<String>) -> Option<f64> {
    let pct = peak.map(|p| 100.0 * gflops / p)?;
    if pct > 100.0 {
        over.push(format!(
            "{what}: {gflops:.1} GFLOP/s is {pct:.0}% of the probe's peak"
        ));
    }
    Some(pct)
}

/// The kernel table (markdown) and its JSON rows; shares of peak above 100% go to `over`.
fn kernel_table(
    measured: &[Measured],
    peaks: &Peaks,
    over: &mut Vec<String>,
) -> (String, Vec<serde_json::Value>) {
    let mut md = String::from("| model | batch | kernel | median us | p99 us | p99.9 us | p99.9/p50 | GFLOP/s | peak GFLOP/s (probe) | % of peak | x vs f64 scalar |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    let mut rows = Vec::new();
    for m in measured {
        let cores = if m.two_cores { 2 } else { 1 };
        let label = match m.two_cores {
            true => format!("{} x 2 cores", m.isa.name()),
            false => m.isa.name().to_string(),
        };
        // The peak of the row's own instruction set, times the cores it ran on.
        let peak = peaks.of(m.isa).map(|p| p * cores as f64);
        let gflops = m.flops / (m.st.median_us * 1e3);
        let what = format!("{} batch {} {label}", m.name, m.n);
        let pct = share(gflops, peak, &what, over);
        let speedup = m.reference_us / m.st.median_us;
        let st = &m.st;
        md += &format!(
            "| {} | {} | {label} | {:.2} | {:.2} | {:.2} | {:.2} | {gflops:.1} | {} | {} | {speedup:.0} |\n",
            m.name,
            m.n,
            st.median_us,
            st.p99_us,
            st.p999_us,
            st.p999_us / st.median_us,
            peak.map_or("- (no probe)".into(), |p| format!("{p:.1} ({}, {cores} core{})", m.isa.name(), if cores > 1 { "s" } else { "" })),
            pct.map_or("-".into(), |p| format!("{p:.0}%"))
        );
        rows.push(json!({
            "model": m.name, "classes": m.classes, "dim": m.d, "k": m.k, "batch": m.n, "kernel": m.isa.name(), "cores": cores,
            "median_us": st.median_us, "p99_us": st.p99_us, "p999_us": st.p999_us, "frames": st.frames,
            "gflops": gflops, "peak_gflops": peak, "peak_isa": peak.map(|_| m.isa.name()), "percent_of_peak": pct,
            "fma_limit_us": peak.map(|p| m.flops / p / 1e3),
            "reference_f64_median_us": m.reference_us, "speedup_vs_f64_scalar": speedup,
        }));
    }
    (md, rows)
}

/// The `loop_shape` table (AVX-512 only), against the AVX-512 peak.
fn shape_table(
    shapes: &[(String, f64)],
    peaks: &Peaks,
    over: &mut Vec<String>,
) -> (String, Vec<serde_json::Value>) {
    if shapes.is_empty() {
        return (String::new(), Vec::new());
    }
    let peak = peaks.of(Isa::Avx512);
    let mut md = String::from("\nThe inner loop alone (`loop_shape`: one tile group's triangular product at D = 51, data in L1 unless said, all FMAs counted; against the avx512 peak):\n\n| loop shape | GFLOP/s | % of peak |\n|---|---|---|\n");
    let mut rows = Vec::new();
    for (shape, gflops) in shapes {
        let pct = share(*gflops, peak, shape, over);
        md += &format!(
            "| {shape} | {gflops:.1} | {} |\n",
            pct.map_or("-".into(), |p| format!("{p:.0}%"))
        );
        rows.push(json!({"shape": shape, "gflops": gflops, "percent_of_peak": pct}));
    }
    (md, rows)
}

fn main() {
    let o = <Options as clap::Parser>::parse();
    let machine = Machine::this();
    let cpu = machine.describe();
    println!("cpu: {cpu}; best kernel: {}", Isa::detect().name());
    let mut peaks = Peaks::new(o.quick);
    let measured = sweep(&o, &mut peaks);
    let shapes = loop_shape::measure(if o.quick { 0.02 } else { 0.3 });
    peaks.remeasure();

    let mut over = Vec::new();
    let (md, rows) = kernel_table(&measured, &peaks, &mut over);
    let (shape_md, shape_rows) = shape_table(&shapes, &peaks, &mut over);
    if !over.is_empty() {
        eprintln!(
            "kernel bench: a share of the FMA peak above 100%, so the peak probe is wrong on this machine (nothing written):"
        );
        for line in &over {
            eprintln!("  {line}");
        }
        std::process::exit(1);
    }
    let probe: Vec<String> = peaks
        .best
        .iter()
        .map(|(isa, g)| {
            format!(
                "{} {g:.1} GFLOP/s ({} chains)",
                isa.name(),
                peak::fmas(*isa)
            )
        })
        .collect();
    let probe = if probe.is_empty() {
        "none".to_string()
    } else {
        probe.join(", ")
    };
    let peaks_json: serde_json::Map<String, serde_json::Value> = peaks
        .best
        .iter()
        .map(|(isa, g)| (isa.name().to_string(), json!(g)))
        .collect();
    let result = json!({ "cpu": cpu, "best_kernel": Isa::detect().name(), "fma_peak_gflops": peaks_json, "quick": o.quick, "results": rows, "loop_shape": shape_rows });
    let run = o.common.run_dir(&machine);
    run.write(
        "kernel.json",
        serde_json::to_string_pretty(&result).expect("json"),
    )
    .expect("writing kernel.json");
    let header = format!(
        "Kernel benchmark on {cpu}, one thread (\"x 2 cores\" rows: two, against twice one core's peak); FMA peak of one core per instruction set, measured in the same run (best of the measurements before each model and at the end): {probe}.\n\n"
    );
    let md = md + &shape_md;
    run.write("kernel.md", header + &md)
        .expect("writing kernel.md");
    println!("{md}");
}
