//! Loading a detections file holds at most twice the decoded values: measured with a counting
//! global allocator over generated npz (written by npyz and the zip crate, stored, deflated and
//! Fortran-ordered) and JSON (bare NaN tokens and nulls included) inputs.

use crate::common;

use std::io::Write;
use std::path::Path;

use gmmdet_toolkit::data::Detections;
use npyz::WriterBuilder;

const ROWS: usize = 60_000;
const DIM: usize = 21;

fn logit(i: usize) -> f64 {
    ((i * 7919) % 2001) as f64 / 100.0 - 10.0
}

/// Peak bytes held during `load` above what was held before it (the result included), and
/// the decoded values' bytes (every key's values as f64).
fn peak_of(load: impl FnOnce() -> Detections) -> (usize, usize) {
    let before = common::alloc::reset_peak();
    let d = load();
    let peak = common::alloc::peak_bytes() - before;
    let columns = [
        d.labels.is_some(),
        d.types.is_some(),
        d.scores.is_some(),
        d.ious.is_some(),
    ];
    let values = d.logits.len() + d.len() * columns.iter().filter(|&&c| c).count();
    assert_eq!((d.len(), d.dim), (ROWS, DIM));
    (peak, values * 8)
}

fn write_npz(path: &Path, method: zip::CompressionMethod, order: npyz::Order) {
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts = zip::write::FileOptions::default()
        .compression_method(method)
        .large_file(true);
    zip.start_file("logits.npy", opts).unwrap();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[ROWS as u64, DIM as u64])
        .order(order)
        .writer(&mut zip)
        .begin_nd()
        .unwrap();
    // Written in the file's order: for Fortran, column by column.
    let at = |i: usize| match order {
        npyz::Order::C => logit(i),
        npyz::Order::Fortran => logit((i % ROWS) * DIM + i / ROWS),
    };
    w.extend((0..ROWS * DIM).map(at)).unwrap();
    w.finish().unwrap();
    zip.start_file("type.npy", opts).unwrap();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[ROWS as u64])
        .writer(&mut zip)
        .begin_nd()
        .unwrap();
    w.extend((0..ROWS).map(|i| (i % 4) as u8)).unwrap();
    w.finish().unwrap();
    zip.start_file("scores.npy", opts).unwrap();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[ROWS as u64])
        .writer(&mut zip)
        .begin_nd()
        .unwrap();
    w.extend((0..ROWS).map(|i| (i % 100) as f32 / 100.0))
        .unwrap();
    w.finish().unwrap();
    zip.finish().unwrap();
}

fn write_json(path: &Path) {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    write!(f, "{{\"logits\": [").unwrap();
    for r in 0..ROWS {
        let row: Vec<String> = (0..DIM)
            .map(|c| match (r * DIM + c) % 1000 {
                0 => "NaN".to_string(),
                1 => "null".to_string(),
                _ => logit(r * DIM + c).to_string(),
            })
            .collect();
        write!(f, "{}[{}]", if r > 0 { ", " } else { "" }, row.join(", ")).unwrap();
    }
    let col = |f: &mut dyn Write, key: &str, v: &dyn Fn(usize) -> String| {
        let vals: Vec<String> = (0..ROWS).map(v).collect();
        write!(f, "], \"{key}\": [{}", vals.join(", ")).unwrap();
    };
    col(&mut f, "labels", &|i| (i % 20).to_string());
    col(&mut f, "scores", &|i| format!("0.{}", i % 100));
    col(&mut f, "ious", &|i| format!("0.{}", i % 97));
    write!(f, "]}}").unwrap();
    f.flush().unwrap();
}

// One test: the counters are global and the tests of one binary run in parallel.
#[test]
fn loading_holds_at_most_twice_the_decoded_values() {
    let _peak_watch = common::alloc::alone();
    let dir = tempfile::tempdir().unwrap();
    let mut report = Vec::new();
    for (name, method, order) in [
        ("stored.npz", zip::CompressionMethod::Stored, npyz::Order::C),
        (
            "deflated.npz",
            zip::CompressionMethod::Deflated,
            npyz::Order::C,
        ),
        (
            "fortran.npz",
            zip::CompressionMethod::Stored,
            npyz::Order::Fortran,
        ),
    ] {
        let p = dir.path().join(name);
        write_npz(&p, method, order);
        let (peak, decoded) = peak_of(|| Detections::load(&p).unwrap());
        report.push((name, peak, decoded));
    }
    // The npz reader and the generator agree on every value (the transpose included).
    let c = Detections::load(&dir.path().join("stored.npz")).unwrap();
    let f = Detections::load(&dir.path().join("fortran.npz")).unwrap();
    assert_eq!(c.logits, f.logits);
    assert_eq!(c.row(3)[5], logit(3 * DIM + 5));

    let p = dir.path().join("d.json");
    write_json(&p);
    let (peak, decoded) = peak_of(|| Detections::load(&p).unwrap());
    report.push(("d.json", peak, decoded));
    let j = Detections::load(&p).unwrap();
    assert!(j.logits[0].is_nan() && j.logits[1].is_nan() && j.logits[2] == logit(2));

    for (name, peak, decoded) in report {
        let ratio = peak as f64 / decoded as f64;
        println!("{name}: peak {peak} bytes for {decoded} decoded ({ratio:.3}x)");
        assert!(peak <= 2 * decoded, "{name}: peak {peak} > 2 x {decoded}");
    }
}
