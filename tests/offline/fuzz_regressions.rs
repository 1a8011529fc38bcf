//! The fuzz targets' checks (`fuzz/checks.rs`, the same file) over every input kept from a crash
//! (`tests/fuzz_regressions/<target>/`) and over the seed corpus (`fuzz/corpus/<target>/`,
//! written by `fuzz/seed.py`), so both run in the normal `cargo test` without nightly.

#[path = "../../fuzz/checks.rs"]
mod checks;

use std::path::Path;

const TARGETS: [&str; 4] = ["model_loader", "json_loader", "npz_loader", "serve_batch"];

/// (file name, loaded) for every file in `dir`, after its checks passed.
fn check_all(target: &str, dir: &Path) -> Vec<(String, bool)> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().is_some_and(|n| n != ".gitkeep"))
        .collect();
    files.sort();
    files
        .iter()
        .map(|p| {
            let data = std::fs::read(p).unwrap();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, checks::check(target, &data))
        })
        .collect()
}

#[test]
fn kept_crash_inputs_stay_fixed() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions");
    for t in TARGETS {
        for (name, loaded) in check_all(t, &root.join(t)) {
            println!("{t}/{name}: {}", if loaded { "loads" } else { "refused" });
        }
    }
}

#[test]
fn seed_corpus_loads_where_it_is_valid() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    // Seeds named for what is wrong with them are refused; the others load (and round-trip).
    let invalid = [
        "bad_shape",
        "ragged",
        "empty",
        "null",
        "dup",
        "strings",
        "ragged_len",
        "mismatch",
        "malformed",
        "version",
    ];
    for t in TARGETS {
        let results = check_all(t, &root.join(t));
        assert!(results.len() >= 4, "{t}: {} seeds", results.len());
        for (name, loaded) in results {
            let stem = name.split('.').next().unwrap();
            assert_eq!(loaded, !invalid.contains(&stem), "{t}/{name}");
        }
    }
}
