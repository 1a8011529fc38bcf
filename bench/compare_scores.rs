//! Bit identity across builds: scores the same synthetic models and frames with two `gmmdet`
//! binaries (`gmmdet score --per-class`) on every instruction set this CPU has (forced with
//! `GMMDET_ISA`) and checks that their outputs are the same bytes. The frame sizes hit every
//! kernel path (whole tiles, component lanes held and streamed, quad, a tile of its own, several
//! chunks); the models range from D = 4 to COCO-like D = 81, k = 1 to 15.
//!
//! `cargo bench --bench compare_scores -- --old OLD_BIN --new NEW_BIN [--out DIR]`
//! (bench/compare_scores.sh builds both) writes DIR/compare_scores.md and exits 1 on any
//! difference. An old binary that does not read `GMMDET_ISA` scores on the best ISA whatever
//! it is told, so pass `--isas` to compare only the ones it runs (e.g. `--isas avx2`).

use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::options;
use std::path::{Path, PathBuf};
use std::process::Command;

use gmmdet_core::kernel::Isa;
use gmmdet_core::random_model;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `(classes, k)`: D = classes + 1 (softmax head). The kernel bench's four models (15 and 50
/// classes, k = 5 and 15) among them.
const MODELS: [(usize, usize); 9] = [
    (3, 1),
    (6, 3),
    (11, 2),
    (15, 5),
    (15, 15),
    (20, 4),
    (50, 5),
    (50, 15),
    (80, 5),
];
/// Detections per frame: every size from 1 to 40 (a partial tile alone, on 8 and 16 lanes; then
/// whole tiles with every remainder: component lanes, quad or a tile of its own, whichever the
/// plan takes for the model), 100 and 105 (whole tiles and a partial one), 128 (one whole
/// chunk), 129 (a chunk and one), 1000 and 1001 (several chunks, the last whole or not).
fn frames() -> impl Iterator<Item = usize> {
    (1..=40).chain([100, 105, 128, 129, 1000, 1001])
}

struct Args {
    old: PathBuf,
    new: PathBuf,
    out: options::Common,
    isas: Vec<Isa>,
}

#[derive(Debug, clap::Parser)]
#[command(about = "Bit identity of `gmmdet score --per-class` between two builds, on every ISA")]
struct Flags {
    /// The base build's gmmdet binary.
    #[arg(long, value_name = "BIN")]
    old: Option<PathBuf>,
    /// This tree's gmmdet binary.
    #[arg(long, value_name = "BIN")]
    new: Option<PathBuf>,
    /// The ISAs to force, comma-separated [default: every one this CPU has].
    #[arg(long, value_name = "LIST", value_delimiter = ',', value_parser = isa)]
    isas: Option<Vec<Isa>>,
    #[command(flatten)]
    common: options::Common,
}

fn isa(name: &str) -> Result<Isa, String> {
    Isa::from_name(name).ok_or_else(|| format!("unknown ISA {name:?} (avx512, avx2, portable)"))
}

/// The command line, or `None` when `--old` or `--new` is missing (a plain `cargo bench`, which
/// runs every bench with no arguments).
fn args() -> Option<Args> {
    let f = <Flags as clap::Parser>::parse();
    let isas = f
        .isas
        .unwrap_or_else(|| [Isa::Avx512, Isa::Avx2, Isa::Portable].to_vec());
    Some(Args {
        old: f.old?,
        new: f.new?,
        out: f.common,
        isas: isas.into_iter().filter(|i| i.supported()).collect(),
    })
}

/// A frame of `n` rows of dimension `d` as `gmmdet score` reads it, near and far from the
/// anchors, with a NaN row where the frame has a fourth row.
fn frame_json(n: usize, d: usize, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let rows: Vec<String> = (0..n)
        .map(|r| {
            let spread = if r % 2 == 0 { 1.0 } else { 30.0 };
            let row: Vec<String> = (0..d)
                .map(|j| {
                    if r == 3 && j == 0 {
                        return "NaN".to_string();
                    }
                    let anchor = if j == r % (d - 1) { 5.0 } else { -5.0 };
                    let v = (anchor + spread * rng.random_range(-1.0..1.0)) as f32;
                    format!("{}", v as f64)
                })
                .collect();
            format!("[{}]", row.join(","))
        })
        .collect();
    format!("{{\"logits\": [{}]}}", rows.join(",\n"))
}

/// The output file of `bin score` on `isa`.
fn score(bin: &Path, isa: Isa, model: &Path, input: &Path, out: &Path) -> Vec<u8> {
    let status = Command::new(bin)
        .env("GMMDET_ISA", isa.name())
        .args(["score", "--per-class", "--model"])
        .arg(model)
        .arg("--input")
        .arg(input)
        .arg("--out")
        .arg(out)
        .status()
        .expect("running gmmdet");
    assert!(
        status.success(),
        "{} score failed on {}",
        bin.display(),
        input.display()
    );
    std::fs::read(out).expect("reading the scores")
}

fn main() {
    let Some(a) = args() else {
        eprintln!("compare_scores: needs --old OLD_BIN --new NEW_BIN (bench/compare_scores.sh); nothing compared");
        return;
    };
    let work = tempfile::tempdir().expect("a temporary directory");
    let mut md = String::from(
        "| ISA | classes | D | k | frames compared | identical | sizes that differ |\n|---|---|---|---|---|---|---|\n",
    );
    let (mut same, mut differ) = (0, 0);
    for &(classes, k) in &MODELS {
        let d = classes + 1;
        let model_path = work.path().join(format!("m{classes}_{k}.safetensors"));
        random_model(classes, k, 1)
            .save(&model_path)
            .expect("writing a model");
        let inputs: Vec<(usize, PathBuf)> = frames()
            .map(|n| {
                let input = work.path().join(format!("f{classes}_{k}_{n}.json"));
                std::fs::write(&input, frame_json(n, d, n as u64)).expect("writing a frame");
                (n, input)
            })
            .collect();
        for &isa in &a.isas {
            let mut differing = Vec::new();
            for (n, input) in &inputs {
                let [old, new] =
                    ["old", "new"].map(|which| work.path().join(format!("{which}.json")));
                let old = score(&a.old, isa, &model_path, input, &old);
                let new = score(&a.new, isa, &model_path, input, &new);
                if old == new {
                    same += 1;
                } else {
                    differ += 1;
                    differing.push(n.to_string());
                }
            }
            md += &format!(
                "| {} | {classes} | {d} | {k} | {} | {} | {} |\n",
                isa.name(),
                inputs.len(),
                inputs.len() - differing.len(),
                if differing.is_empty() {
                    "none".to_string()
                } else {
                    differing.join(", ")
                }
            );
        }
    }
    let names: Vec<&str> = a.isas.iter().map(|i| i.name()).collect();
    let summary = format!(
        "`gmmdet score --per-class` of {} against {}, ISAs {}: {same} outputs byte-identical, {differ} different.\n\n",
        a.new.display(),
        a.old.display(),
        names.join(", ")
    );
    let machine = Machine::this();
    let run = a.out.run_dir(&machine);
    let written = run
        .write(
            "compare_scores.md",
            format!("{}\n\n{summary}{md}", machine.describe()),
        )
        .expect("writing compare_scores.md");
    print!("{summary}");
    if differ > 0 || same == 0 {
        eprintln!("compare_scores: outputs differ (see {})", written.display());
        std::process::exit(1);
    }
}
