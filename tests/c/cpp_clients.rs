//! The C and C++ clients as a user builds them: the examples in `examples`,
//! configured by CMake against the package `scripts/install-c` installed (its prefix in
//! `GMMDET_C_PREFIX`; scripts/test sets it), the plain C example also with gcc through
//! pkg-config, all run against a real `gmmdet serve`. Every verdict is checked against
//! `gmmdet score` on the same logits, run here on files this test writes.

use crate::common;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::{sklearn_fixtures, unique_service, ServeProcess};
use gmmdet_core::Model;
use gmmdet_ipc::schema::{
    ACCEPT, BATCH_DIM_MISMATCH, BATCH_HEAD_MISMATCH, CLASS_DISAGREES, DIM_MISMATCH, INVALID_INPUT,
};

const D: usize = 7;
const THRESHOLD: f64 = -14.0;

/// The installed package: `$GMMDET_C_PREFIX`, which must hold what install-c installs.
fn prefix() -> PathBuf {
    let Some(dir) = std::env::var_os("GMMDET_C_PREFIX") else {
        panic!(
            "GMMDET_C_PREFIX is not set: these tests build against the installed C/C++ package. \
             Run `scripts/install-c --prefix target/c-prefix` and \
             `export GMMDET_C_PREFIX=$PWD/target/c-prefix` (scripts/test does both)"
        );
    };
    let dir = PathBuf::from(dir);
    let config = dir.join("lib/cmake/gmmdet/gmmdetConfig.cmake");
    assert!(
        config.exists(),
        "GMMDET_C_PREFIX={}: no {}; run scripts/install-c --prefix {} first",
        dir.display(),
        config.display(),
        dir.display()
    );
    dir
}

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("cpp_clients")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `cmd` to completion, asserting success; returns stdout.
fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Configures and builds the examples project with CMake from Debian's packages, against the
/// installed package only (find_package through CMAKE_PREFIX_PATH).
fn cmake_build(name: &str, extra: &[&str], targets: &[&str]) -> PathBuf {
    let dir = scratch(name);
    run_ok(
        Command::new("cmake")
            .arg("-S")
            .arg(repo().join("examples"))
            .arg("-B")
            .arg(&dir)
            .arg(format!("-DCMAKE_PREFIX_PATH={}", prefix().display()))
            .arg("-DCMAKE_BUILD_TYPE=Debug")
            .args(extra),
    );
    run_ok(
        Command::new("cmake")
            .arg("--build")
            .arg(&dir)
            .args(["-j", "2", "--target"])
            .args(targets),
    );
    dir
}

/// detector, subscriber, plain_c, plain_c_static against gmmdet::gmmdet(_static).
fn plain_build() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let all = ["detector", "subscriber", "plain_c", "plain_c_static"];
        cmake_build("plain", &[], &all)
    })
}

/// The C++ programs again, under AddressSanitizer and UndefinedBehaviorSanitizer, any finding
/// fatal.
fn sanitized_build() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let flags =
            "-fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer";
        cmake_build(
            "sanitized",
            &[
                &format!("-DCMAKE_CXX_FLAGS={flags}"),
                &format!("-DCMAKE_EXE_LINKER_FLAGS={flags}"),
            ],
            &["detector", "subscriber"],
        )
    })
}

/// The scikit-learn k=5 model (D = 7, softmax, 6 classes) with a threshold, so both verdicts occur.
fn model(dir: &Path) -> PathBuf {
    let mut m = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    m.set_threshold(Some(THRESHOLD)).unwrap();
    let p = dir.join("m.safetensors");
    m.save(&p).unwrap();
    p
}

/// One detection as the detector example reads it: its logits and its meta line.
#[derive(Clone)]
struct Row {
    logits: Vec<f32>,
    label: u32,
}

/// `n` rows of real test-set logits from `start` (cycling), with the detector's labels: the
/// argmax of the known classes, except every seventh, which disagrees.
fn rows(start: usize, n: usize) -> Vec<Row> {
    let t = gmmdet_toolkit::data::Detections::load(&sklearn_fixtures().join("test.json")).unwrap();
    assert_eq!(t.dim, D);
    (0..n)
        .map(|i| {
            let k = (start + i) % t.len();
            let logits: Vec<f32> = t.row(k).iter().map(|&v| v as f32).collect();
            let known = &logits[..D - 1];
            let am = (0..D - 1).fold(0, |b, j| if known[j] > known[b] { j } else { b }) as u32;
            let label = if (start + i).is_multiple_of(7) {
                (am + 1) % 6
            } else {
                am
            };
            Row { logits, label }
        })
        .collect()
}

/// Puts NaN, +inf and -inf into a few rows: they must come back INVALID_INPUT.
fn poison(rows: &mut [Row]) {
    let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
    for (k, i) in (3..rows.len()).step_by(11).enumerate() {
        rows[i].logits[k % D] = bad[k % 3];
    }
}

/// The detector's input files: raw little-endian f32 logits and the meta lines.
fn write_detector_input(dir: &Path, rows: &[Row], dim: usize) -> (PathBuf, PathBuf) {
    let mut raw = Vec::with_capacity(rows.len() * dim * 4);
    let mut meta = String::new();
    for (i, r) in rows.iter().enumerate() {
        for j in 0..dim {
            raw.extend_from_slice(&r.logits.get(j).copied().unwrap_or(0.5).to_le_bytes());
        }
        let x = i as f32 * 1.5;
        writeln!(meta, "{x:?} 2.25 {:?} 40 0.875 {}", x + 10.0, r.label).unwrap();
    }
    let (l, m) = (dir.join("logits.f32"), dir.join("meta.txt"));
    std::fs::write(&l, raw).unwrap();
    std::fs::write(&m, meta).unwrap();
    (l, m)
}

/// A float as `gmmdet score` reads it (bare NaN/Infinity tokens are accepted): exact, since
/// every f32 is an f64 and the shortest f64 text parses back to it.
fn json_number(v: f32) -> String {
    match v {
        _ if v.is_nan() => "NaN".into(),
        f32::INFINITY => "Infinity".into(),
        f32::NEG_INFINITY => "-Infinity".into(),
        _ => format!("{:?}", v as f64),
    }
}

/// What `gmmdet score --per-class` says about `rows`, as the verdict records `serve` must send.
struct Expected {
    records: Vec<(f32, u32, u32, u32)>,
    per_class: Vec<Option<Vec<f32>>>,
}

/// Runs `gmmdet score` on `rows` alone (one frame: the batch serve scores) and turns its JSON
/// into records: valid rows carry its likelihood, best class and accept; invalid ones NaN,
/// u32::MAX and INVALID_INPUT; every one the detector's label and CLASS_DISAGREES where that
/// differs from a valid best class.
fn gmmdet_score(dir: &Path, model: &Path, tag: &str, rows: &[Row]) -> Expected {
    if rows.is_empty() {
        return Expected {
            records: vec![],
            per_class: vec![],
        };
    }
    let mut text = String::from("{\"logits\": [");
    for (i, r) in rows.iter().enumerate() {
        let row: Vec<String> = r.logits.iter().map(|&v| json_number(v)).collect();
        write!(text, "{}[{}]", if i > 0 { "," } else { "" }, row.join(",")).unwrap();
    }
    text.push_str("]}");
    let (input, out) = (
        dir.join(format!("{tag}.json")),
        dir.join(format!("{tag}.out.json")),
    );
    std::fs::write(&input, text).unwrap();
    let [m, i, o] = [model, &input, &out].map(|p| p.to_str().unwrap().to_owned());
    common::gmmdet_ok(&[
        "score",
        "--model",
        &m,
        "--input",
        &i,
        "--out",
        &o,
        "--per-class",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let mut e = Expected {
        records: vec![],
        per_class: vec![],
    };
    for (k, r) in rows.iter().enumerate() {
        if !v["valid"][k].as_bool().unwrap() {
            e.records.push((f32::NAN, u32::MAX, r.label, INVALID_INPUT));
            e.per_class.push(None);
            continue;
        }
        let ll = v["max_log_likelihood"][k].as_f64().unwrap() as f32;
        let best = v["best_class"][k].as_u64().unwrap() as u32;
        let flags = (ACCEPT * v["accept"][k].as_bool().unwrap() as u32)
            | (CLASS_DISAGREES * (best != r.label) as u32);
        e.records.push((ll, best, r.label, flags));
        let pc = v["per_class"][k].as_array().unwrap();
        let pc = pc
            .iter()
            .map(|x| x.as_f64().map_or(f32::NEG_INFINITY, |x| x as f32));
        e.per_class.push(Some(pc.collect()));
    }
    e
}

/// One verdict batch as the subscriber example printed it.
#[derive(Debug, Default)]
struct Batch {
    header: Vec<u64>, // detector, frame, n, classes, batch flags, rejected, invalid, sequence
    records: Vec<(f32, u32, u32, u32)>,
    per_class: Vec<Vec<f32>>,
}

fn f32_of(s: &str) -> f32 {
    s.parse()
        .unwrap_or_else(|e| panic!("{s:?} is not a float: {e}"))
}

fn u32_of(s: &str) -> u32 {
    s.parse()
        .unwrap_or_else(|e| panic!("{s:?} is not a u32: {e}"))
}

/// The subscriber's stdout: batches by (detector, frame), and the counters line.
fn parse_subscriber(stdout: &str) -> (BTreeMap<(u64, u64), Batch>, Vec<u64>) {
    let mut batches: BTreeMap<(u64, u64), Batch> = BTreeMap::new();
    let mut last = None;
    let mut counters = None;
    for line in stdout.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        let current = |last: &Option<(u64, u64)>| {
            let key = last.expect("a record before any batch line");
            assert_eq!(w[1].parse::<u64>().unwrap(), key.1, "{line}");
            key
        };
        match w.first().copied() {
            Some("batch") => {
                let header: Vec<u64> = w[1..9].iter().map(|x| x.parse().unwrap()).collect();
                let key = (header[0], header[1]);
                let old = batches.insert(
                    key,
                    Batch {
                        header,
                        ..Batch::default()
                    },
                );
                assert!(old.is_none(), "two batches for one frame: {line}");
                last = Some(key);
            }
            Some("record") => {
                let b = batches.get_mut(&current(&last)).unwrap();
                assert_eq!(w[2].parse::<usize>().unwrap(), b.records.len(), "{line}");
                b.records
                    .push((f32_of(w[3]), u32_of(w[4]), u32_of(w[5]), u32_of(w[6])));
            }
            Some("per_class") => {
                let b = batches.get_mut(&current(&last)).unwrap();
                assert_eq!(w[2].parse::<usize>().unwrap(), b.per_class.len(), "{line}");
                b.per_class.push(w[3..].iter().map(|x| f32_of(x)).collect());
            }
            Some("counters") => {
                counters = Some(w[1..].iter().map(|x| x.parse().unwrap()).collect());
            }
            _ => {}
        }
    }
    (batches, counters.expect("no counters line"))
}

/// Bit-for-bit equality of records (NaN compared by its bits).
fn same_record(a: &(f32, u32, u32, u32), b: &(f32, u32, u32, u32)) -> bool {
    let bits = |r: &(f32, u32, u32, u32)| (r.0.is_nan(), r.0.to_bits(), r.1, r.2, r.3);
    if a.0.is_nan() && b.0.is_nan() {
        return (a.1, a.2, a.3) == (b.1, b.2, b.3);
    }
    bits(a) == bits(b)
}

/// A child process with its output in files (a pipe could fill and stall it), killed if it
/// outlives its deadline.
struct Proc {
    child: Child,
    stdout: PathBuf,
    stderr: PathBuf,
    what: String,
}

impl Proc {
    fn spawn(dir: &Path, tag: &str, cmd: &mut Command) -> Self {
        let (stdout, stderr) = (
            dir.join(format!("{tag}.out")),
            dir.join(format!("{tag}.err")),
        );
        let child = cmd
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).unwrap())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
        Self {
            child,
            stdout,
            stderr,
            what: format!("{cmd:?}"),
        }
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// Waits for a stdout line starting with `prefix`.
    fn wait_line(&mut self, prefix: &str, secs: u64) {
        let ok = common::wait_until(secs as f64, || {
            self.stdout().lines().any(|l| l.starts_with(prefix))
        });
        assert!(
            ok,
            "{}: no '{prefix}' line: {}\n{}",
            self.what,
            self.stdout(),
            self.stderr()
        );
    }

    /// Waits for the exit, at most `secs` (then kills it and fails).
    fn finish(mut self, secs: u64) -> (ExitStatus, String, String) {
        let end = Instant::now() + Duration::from_secs(secs);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return (status, self.stdout(), self.stderr());
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "{} still running after {secs} s: {}",
                    self.what,
                    self.stderr()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn finish_ok(self, secs: u64) -> String {
        let what = self.what.clone();
        let (status, out, err) = self.finish(secs);
        assert!(status.success(), "{what}: {status}\n{out}\n{err}");
        sanitizers_silent(&what, &err);
        out
    }
}

/// A sanitizer that reports (even without failing the exit status) fails the test.
fn sanitizers_silent(what: &str, stderr: &str) {
    for marker in [
        "ERROR: AddressSanitizer",
        "ERROR: LeakSanitizer",
        "runtime error:",
    ] {
        assert!(!stderr.contains(marker), "{what}: {marker}\n{stderr}");
    }
}

/// The environment of a sanitized run: every finding is an error, with a stack.
fn sanitizer_env(cmd: &mut Command) -> &mut Command {
    cmd.env(
        "ASAN_OPTIONS",
        "detect_leaks=1:abort_on_error=0:halt_on_error=1",
    )
    .env("UBSAN_OPTIONS", "print_stacktrace=1:halt_on_error=1")
}

/// The examples' programs from one build, and how to run them.
struct Programs<'a> {
    build: &'a Path,
    sanitized: bool,
}

impl Programs<'_> {
    fn cmd(&self, program: &str) -> Command {
        let mut cmd = Command::new(self.build.join(program));
        if self.sanitized {
            sanitizer_env(&mut cmd);
        }
        cmd
    }

    /// Starts the subscriber for `frames` batches and waits until it is subscribed.
    fn subscriber(&self, dir: &Path, service: &str, frames: usize) -> Proc {
        let mut sub = Proc::spawn(
            dir,
            "subscriber",
            self.cmd("subscriber")
                .args(["--service", service, "--frames", &frames.to_string()])
                .args(["--timeout", "120"]),
        );
        sub.wait_line("subscribed:", 60);
        sub
    }

    /// Runs the detector `(id, D, head)` to completion on `rows` split as `sizes`.
    fn detector(
        &self,
        dir: &Path,
        service: &str,
        (id, dim, head): (u64, usize, &str),
        rows: &[Row],
        sizes: &[usize],
    ) {
        let (logits, meta) = write_detector_input(dir, rows, dim);
        let sizes: Vec<String> = sizes.iter().map(|n| n.to_string()).collect();
        let mut cmd = self.cmd("detector");
        cmd.args([
            "--service",
            service,
            "--detector-id",
            &id.to_string(),
            "--dim",
            &dim.to_string(),
        ])
        .args([
            "--head",
            head,
            "--frame-size",
            &sizes.join(","),
            "--first-frame",
            "10",
        ])
        .args(["--rate", "50", "--scorer-timeout", "30"])
        .arg("--logits")
        .arg(logits)
        .arg("--meta")
        .arg(meta);
        Proc::spawn(dir, &format!("detector-{id}"), &mut cmd).finish_ok(120);
    }
}

/// Frames of 0, 1, 100 and 1000 detections with NaN and infinite rows: every verdict record
/// and per-class value the C++ subscriber printed equals `gmmdet score` on that frame's
/// logits, bit for bit; the headers count what they should; nothing is counted lost.
fn verdicts_equal_gmmdet_score(p: &Programs, tag: &str) {
    let dir = scratch(tag);
    let model = model(&dir);
    let sizes = [0usize, 1, 100, 1000];
    let mut all = rows(0, sizes.iter().sum());
    poison(&mut all);
    let mut start = 0;
    let frames: Vec<(&[Row], Expected)> = sizes
        .iter()
        .enumerate()
        .map(|(k, &n)| {
            let frame = &all[start..start + n];
            start += n;
            (
                frame,
                gmmdet_score(&dir, &model, &format!("frame{k}"), frame),
            )
        })
        .collect();
    let service = unique_service(tag);
    let serve = ServeProcess::start(&model, &service, &["--per-class"]);
    let sub = p.subscriber(&dir, &service, sizes.len());
    p.detector(&dir, &service, (42, D, "softmax"), &all, &sizes);
    let (batches, counters) = parse_subscriber(&sub.finish_ok(120));
    assert_eq!(batches.len(), sizes.len(), "{batches:?}");
    let mut sequence = None;
    for (k, (frame, want)) in frames.iter().enumerate() {
        let b = &batches[&(42, 10 + k as u64)];
        let n = frame.len() as u64;
        let invalid = want
            .records
            .iter()
            .filter(|r| r.3 & INVALID_INPUT != 0)
            .count() as u64;
        let rejected = want.records.iter().filter(|r| r.3 & ACCEPT == 0).count() as u64;
        let s0 = *sequence.get_or_insert(b.header[7]);
        assert_eq!(
            b.header,
            vec![42, 10 + k as u64, n, 6, 0, rejected, invalid, s0 + k as u64]
        );
        assert_eq!(b.records.len(), want.records.len());
        for (i, (got, w)) in b.records.iter().zip(&want.records).enumerate() {
            assert!(
                same_record(got, w),
                "frame {k} record {i}: {got:?}, gmmdet score {w:?}"
            );
        }
        for (i, (got, w)) in b.per_class.iter().zip(&want.per_class).enumerate() {
            if let Some(w) = w {
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(got),
                    bits(w),
                    "frame {k} per_class {i}: {got:?} vs {w:?}"
                );
            }
        }
        assert_eq!(b.per_class.len(), frame.len());
    }
    assert!(
        invalid_rows(&frames) >= 3,
        "the poisoned rows reached the frames"
    );
    assert_eq!(counters, vec![0; 5], "loss counters");
    serve.stop();
}

fn invalid_rows(frames: &[(&[Row], Expected)]) -> usize {
    frames
        .iter()
        .map(|(_, e)| e.per_class.iter().filter(|p| p.is_none()).count())
        .sum()
}

/// A detector with the wrong D, and one with the wrong head: every record is DIM_MISMATCH with
/// the detector's label echoed and nothing scored; the batch says which mismatch.
fn mismatches_are_flagged(p: &Programs, tag: &str) {
    let dir = scratch(tag);
    let model = model(&dir);
    let service = unique_service(tag);
    let serve = ServeProcess::start(&model, &service, &["--per-class"]);
    let sub = p.subscriber(&dir, &service, 3);
    let wide = rows(5, 8);
    p.detector(&dir, &service, (5, D + 1, "softmax"), &wide, &[3, 5]);
    let sigmoid = rows(20, 4);
    p.detector(&dir, &service, (6, D, "sigmoid"), &sigmoid, &[4]);
    let (batches, counters) = parse_subscriber(&sub.finish_ok(120));
    let mut seen = 0;
    for b in batches.values() {
        let (detector, frame) = (b.header[0], b.header[1] as usize - 10);
        let (rows, flag, first) = match detector {
            5 => (&wide, BATCH_DIM_MISMATCH, [0, 3][frame]),
            6 => (&sigmoid, BATCH_HEAD_MISMATCH, 0),
            _ => panic!("a batch from detector {detector}"),
        };
        let n = b.records.len();
        assert_eq!(b.header[2] as usize, n);
        assert!(
            b.header[4] as u32 & flag != 0,
            "batch flags {:#x}",
            b.header[4]
        );
        assert_eq!(
            (b.header[3], b.header[5]),
            (0, n as u64),
            "no classes, all rejected"
        );
        for (i, r) in b.records.iter().enumerate() {
            let label = rows[first + i].label;
            assert!(
                same_record(r, &(f32::NAN, u32::MAX, label, DIM_MISMATCH)),
                "{r:?}"
            );
        }
        seen += n;
    }
    assert_eq!((batches.len(), seen), (3, 12));
    assert_eq!(counters, vec![0; 5], "loss counters");
    serve.stop();
}

#[test]
fn cpp_detector_and_subscriber_verdicts_equal_gmmdet_score() {
    let p = Programs {
        build: plain_build(),
        sanitized: false,
    };
    verdicts_equal_gmmdet_score(&p, "plain-verdicts");
}

#[test]
fn cpp_examples_see_a_wrong_dimension_or_head_flagged() {
    let p = Programs {
        build: plain_build(),
        sanitized: false,
    };
    mismatches_are_flagged(&p, "plain-mismatch");
}

#[test]
fn cpp_examples_run_clean_under_address_and_undefined_behaviour_sanitizers() {
    let p = Programs {
        build: sanitized_build(),
        sanitized: true,
    };
    verdicts_equal_gmmdet_score(&p, "asan-verdicts");
    mismatches_are_flagged(&p, "asan-mismatch");
}

/// pkg-config's flags for the installed package (`--static` too when asked).
fn pkg_config(args: &[&str]) -> Vec<String> {
    let out = run_ok(
        Command::new("pkg-config")
            .env("PKG_CONFIG_PATH", prefix().join("lib/pkgconfig"))
            .args(args)
            .arg("gmmdet"),
    );
    out.split_whitespace().map(str::to_owned).collect()
}

/// Compiles one source with the system compiler through pkg-config, the strict warnings on.
fn compile(dir: &Path, compiler: &str, std: &str, source: &str, extra: &[&str]) -> PathBuf {
    let exe = dir.join(Path::new(source).file_stem().unwrap());
    let mut cmd = Command::new(compiler);
    cmd.args([std, "-Wall", "-Wextra", "-Werror", "-pedantic", "-g"])
        .args(extra)
        .arg(repo().join(source))
        .args(pkg_config(&["--cflags", "--libs"]))
        .arg(format!("-Wl,-rpath,{}", prefix().join("lib").display()))
        .args(["-lm", "-lpthread", "-o"])
        .arg(&exe);
    run_ok(&mut cmd);
    exe
}

/// The header's ABI version, the package's version.
fn abi_version() -> (u32, u32) {
    let h = std::fs::read_to_string(repo().join("bindings/c/include/gmmdet.h")).unwrap();
    let get = |name: &str| {
        let line = h
            .lines()
            .find(|l| l.starts_with(&format!("#define {name} ")))
            .unwrap();
        line.split_whitespace()
            .nth(2)
            .unwrap()
            .trim_end_matches('u')
            .parse()
            .unwrap()
    };
    (
        get("GMMDET_ABI_VERSION_MAJOR"),
        get("GMMDET_ABI_VERSION_MINOR"),
    )
}

/// valgrind memcheck: any error, or a definite or indirect leak, is a failing exit status.
fn valgrind(exe: &Path) -> Command {
    let mut cmd = Command::new("valgrind");
    cmd.args([
        "--error-exitcode=99",
        "--leak-check=full",
        "--show-leak-kinds=definite,indirect",
    ])
    .args([
        "--errors-for-leak-kinds=definite,indirect",
        "--num-callers=30",
    ])
    .arg(format!(
        "--suppressions={}",
        repo().join("bindings/cxx/tests/valgrind.supp").display()
    ))
    .arg(exe);
    // valgrind's CPU has no AVX-512: give both sides the same kernel on a machine that has it,
    // so the in-process scores can equal the scorer's bit for bit.
    if std::fs::read_to_string("/proc/cpuinfo")
        .unwrap_or_default()
        .contains("avx512f")
    {
        cmd.env("GMMDET_ISA", "avx2");
    }
    cmd
}

/// `gmmdet serve --per-class`, with GMMDET_ISA when given (ServeProcess::start without it).
fn serve_with_isa(model: &Path, service: &str, isa: Option<String>) -> ServeProcess {
    match isa {
        Some(isa) => {
            ServeProcess::start_with_env(model, service, &["--per-class"], &[("GMMDET_ISA", &isa)])
        }
        None => ServeProcess::start(model, service, &["--per-class"]),
    }
}

#[test]
fn plain_c_built_through_pkg_config_runs_clean_under_valgrind() {
    let dir = scratch("valgrind");
    let exe = compile(&dir, "gcc", "-std=c99", "examples/c/plain_c.c", &[]);
    let model = model(&dir);
    let service = unique_service("valgrind");
    let mut cmd = valgrind(&exe);
    let isa = cmd
        .get_envs()
        .find(|(k, _)| *k == "GMMDET_ISA")
        .and_then(|(_, v)| v);
    let serve = serve_with_isa(
        &model,
        &service,
        isa.map(|v| v.to_str().unwrap().to_owned()),
    );
    let out = Proc::spawn(&dir, "plain_c", cmd.arg(&service).arg(&model)).finish(600);
    let (status, stdout, stderr) = out;
    assert!(
        status.success(),
        "plain_c under valgrind: {status}\n{stdout}\n{stderr}"
    );
    assert!(stderr.contains("ERROR SUMMARY: 0 errors"), "{stderr}");
    assert_eq!(
        stdout
            .matches("bit-identical to the in-process scorer")
            .count(),
        2,
        "{stdout}"
    );
    let (major, minor) = abi_version();
    assert!(
        stdout.contains(&format!("ABI {major}.{minor},")),
        "{stdout}"
    );
    assert_eq!(
        pkg_config(&["--modversion"]),
        vec![format!("{major}.{minor}")]
    );
    serve.stop();
}

#[test]
fn plain_c_linked_against_the_static_library_runs() {
    let exe = plain_build().join("plain_c_static");
    let dynamic = run_ok(Command::new("readelf").arg("-d").arg(&exe));
    assert!(
        !dynamic.contains("libgmmdet_c"),
        "plain_c_static needs libgmmdet_c.so:\n{dynamic}"
    );
    let dir = scratch("static");
    let model = model(&dir);
    let service = unique_service("static");
    let serve = ServeProcess::start(&model, &service, &[]);
    let out = Proc::spawn(
        &dir,
        "plain_c_static",
        Command::new(&exe).arg(&service).arg(&model),
    );
    let stdout = out.finish_ok(60);
    assert_eq!(
        stdout
            .matches("bit-identical to the in-process scorer")
            .count(),
        2,
        "{stdout}"
    );
    serve.stop();
}

#[test]
fn the_cpp_wrapper_reports_every_misuse_as_a_typed_error() {
    let dir = scratch("wrapper");
    let source = "bindings/cxx/tests/wrapper_check.cpp";
    let strict = ["-Wshadow", "-Wconversion", "-Wsign-conversion"];
    let plain = compile(&dir, "g++", "-std=c++17", source, &strict);
    let model = model(&dir);
    let asan_dir = dir.join("asan");
    std::fs::create_dir_all(&asan_dir).unwrap();
    let flags = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"];
    let sanitized = compile(
        &asan_dir,
        "g++",
        "-std=c++17",
        source,
        &[&strict[..], &flags].concat(),
    );
    for (exe, tag) in [(plain, "wrapper"), (sanitized, "wrapper-asan")] {
        let mut cmd = Command::new(&exe);
        sanitizer_env(&mut cmd).arg(unique_service(tag)).arg(&model);
        let out = Proc::spawn(&dir, tag, &mut cmd).finish_ok(60);
        assert!(out.contains("checks passed"), "{out}");
    }
}

/// A CMake project asking for `find_package(gmmdet ${WANT} REQUIRED)`, printing where the
/// imported target points, with one C program on it.
fn version_project(dir: &Path) -> PathBuf {
    let project = dir.join("project");
    std::fs::create_dir_all(&project).unwrap();
    std::fs::write(
        project.join("CMakeLists.txt"),
        "cmake_minimum_required(VERSION 3.16)\nproject(v C)\n\
         find_package(gmmdet ${WANT} REQUIRED)\n\
         get_target_property(loc gmmdet::gmmdet IMPORTED_LOCATION)\n\
         message(STATUS \"gmmdet at ${loc}, version ${gmmdet_VERSION}\")\n\
         add_executable(version version.c)\ntarget_link_libraries(version PRIVATE gmmdet::gmmdet)\n",
    )
    .unwrap();
    std::fs::write(
        project.join("version.c"),
        "#include <gmmdet/gmmdet.h>\n#include <stdio.h>\nint main(void) {\n\
         uint32_t v = gmmdet_abi_version();\nprintf(\"abi %u.%u\\n\", v >> 16, v & 0xffffu);\n\
         return GMMDET_ABI_COMPATIBLE(v) ? 0 : 1;\n}\n",
    )
    .unwrap();
    project
}

#[test]
fn the_package_works_from_a_moved_prefix_and_matches_versions_by_abi() {
    let dir = scratch("relocated");
    let moved = dir.join("elsewhere/prefix");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    run_ok(Command::new("cp").arg("-a").arg(prefix()).arg(&moved));
    let project = version_project(&dir);
    let (major, minor) = abi_version();
    let wants = [
        (format!("{major}.{minor}"), true),
        (format!("{major}"), true),
        (format!("{major}.{}", minor + 1), false),
        (format!("{}.0", major + 1), false),
        (format!("{}", major.saturating_sub(1)), false),
    ];
    for (k, (want, ok)) in wants.iter().enumerate() {
        let out = Command::new("cmake")
            .arg("-S")
            .arg(&project)
            .arg("-B")
            .arg(dir.join(format!("build{k}")))
            .arg(format!("-DCMAKE_PREFIX_PATH={}", moved.display()))
            .arg(format!("-DWANT={want}"))
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        assert_eq!(
            out.status.success(),
            *ok,
            "find_package(gmmdet {want}):\n{text}"
        );
        if *ok {
            let at = format!(
                "gmmdet at {}/lib/libgmmdet_c.so.{major}, version {major}.{minor}",
                moved.display()
            );
            assert!(text.contains(&at), "{text}");
        } else {
            assert!(
                text.contains(&format!("{major}.{minor}")),
                "names the version found:\n{text}"
            );
        }
    }
    run_ok(Command::new("cmake").arg("--build").arg(dir.join("build0")));
    let exe = dir.join("build0/version");
    let runpath = run_ok(Command::new("readelf").arg("-d").arg(&exe));
    assert!(
        runpath.contains(&format!("{}/lib", moved.display())),
        "{runpath}"
    );
    assert_eq!(
        run_ok(&mut Command::new(&exe)).trim(),
        format!("abi {major}.{minor}")
    );
    let cflags = run_ok(
        Command::new("pkg-config")
            .env("PKG_CONFIG_PATH", moved.join("lib/pkgconfig"))
            .args(["--cflags", "--libs", "gmmdet"]),
    );
    assert!(cflags.contains(&moved.display().to_string()), "{cflags}");
    std::fs::remove_dir_all(&moved).unwrap(); // a copy of the libraries, >100 MB
}

/// Runs `cmd`; asserts its exit code and that stderr says `says`.
fn refused(cmd: &mut Command, code: i32, says: &str) {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{cmd:?}: {stderr}");
    assert!(
        stderr.contains(says),
        "{cmd:?}: stderr does not say {says:?}:\n{stderr}"
    );
}

/// Each case: the program's arguments, the exit code, what stderr must say.
type Refusal = (Vec<String>, i32, &'static str);

fn v(args: &[&str]) -> Vec<String> {
    args.iter().map(|a| a.to_string()).collect()
}

fn refusals(program: &Path, cases: &[Refusal]) {
    for (args, code, says) in cases {
        refused(Command::new(program).args(args), *code, says);
    }
}

/// The detector names every bad flag: exit 2.
fn detector_flag_refusals(b: &Path, dir: &Path) {
    let (logits, _) = write_detector_input(dir, &rows(0, 10), D);
    let l = logits.to_str().unwrap();
    let base = ["--dim", "7", "--logits", l];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter().chain(extra).map(|a| a.to_string()).collect()
    };
    let cases: Vec<Refusal> = vec![
        (v(&[]), 2, "--dim, --logits and --frame-size are required"),
        (v(&["--dim", "0"]), 2, "--dim: 0 is not in 1..4096"),
        (
            v(&["--dim", "-3"]),
            2,
            "--dim: '-3' is not an unsigned integer",
        ),
        (v(&["--bogus", "1"]), 2, "unknown flag '--bogus'"),
        (v(&["--dim"]), 2, "--dim needs a value"),
        (with(&["--frame-size", "70000"]), 2, "more than 65536"),
        (with(&["--frame-size", "1,"]), 2, "is not N or N1,N2"),
        (
            with(&["--frame-size", "1", "--head", "tanh"]),
            2,
            "neither softmax nor sigmoid",
        ),
        (
            with(&["--frame-size", "1", "--rate", "nan"]),
            2,
            "--rate: 'nan' is not a number",
        ),
    ];
    refusals(&b.join("detector"), &cases);
}

/// The detector names every bad input file, and a missing scorer: exit 1.
fn detector_input_refusals(b: &Path, dir: &Path) {
    let (logits, _) = write_detector_input(dir, &rows(0, 10), D);
    let short_meta = dir.join("short.txt");
    std::fs::write(&short_meta, "0 0 1 1 0.5 0\n0 0 1 1 0.5 1\n").unwrap();
    let (l, m) = (logits.to_str().unwrap(), short_meta.to_str().unwrap());
    let nobody = unique_service("nobody");
    let base = ["--dim", "7", "--logits", l];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter().chain(extra).map(|a| a.to_string()).collect()
    };
    let cases: Vec<Refusal> = vec![
        (
            with(&["--frame-size", "3"]),
            1,
            "10 rows, not a multiple of it",
        ),
        (
            with(&["--frame-size", "4,4"]),
            1,
            "add up to 8 rows, the logits hold 10",
        ),
        (
            with(&["--frame-size", "1", "--meta", m]),
            1,
            "has 2 lines, the logits 10 rows",
        ),
        (
            with(&["--frame-size", "1", "--service", ""]),
            1,
            "gmmdet_publisher_open",
        ),
        (
            v(&["--dim", "6", "--logits", l, "--frame-size", "1"]),
            1,
            "not a whole number of rows of D = 6",
        ),
        (
            v(&[
                "--dim",
                "7",
                "--logits",
                "/nonexistent.f32",
                "--frame-size",
                "1",
            ]),
            1,
            "cannot open /nonexistent.f32",
        ),
        (
            with(&[
                "--frame-size",
                "5",
                "--scorer-timeout",
                "0.2",
                "--service",
                &nobody,
            ]),
            1,
            "no scorer on",
        ),
    ];
    refusals(&b.join("detector"), &cases);
}

#[test]
fn the_examples_and_install_c_refuse_bad_arguments_by_name() {
    let b = plain_build();
    let dir = scratch("bad-args");
    detector_flag_refusals(b, &dir);
    detector_input_refusals(b, &dir);
    let nobody = unique_service("nobody");
    let subscriber: Vec<Refusal> = vec![
        (v(&["--timeout", "-1"]), 2, "--timeout: '-1'"),
        (v(&["--frames", "x"]), 2, "--frames: 'x' is not a count"),
        (
            v(&["--service", &nobody, "--frames", "1", "--timeout", "0.2"]),
            1,
            "0 of 1 batches",
        ),
    ];
    refusals(&b.join("subscriber"), &subscriber);
    let plain_c: Vec<Refusal> = vec![
        (v(&[]), 2, "usage: plain_c SERVICE MODEL"),
        (
            v(&[&nobody, "/nonexistent.safetensors"]),
            1,
            "gmmdet_scorer_open",
        ),
    ];
    refusals(&b.join("plain_c"), &plain_c);
    let install_c: Vec<Refusal> = vec![
        (v(&[]), 2, "--prefix DIR is required"),
        (v(&["--prefix"]), 2, "--prefix needs a directory"),
        (v(&["--frob"]), 2, "unknown argument '--frob'"),
    ];
    refusals(&repo().join("scripts/install-c"), &install_c);
}

/// A program built against a newer header than the library it runs with is refused by the C++
/// wrapper with GMMDET_ERR_VERSION, naming both ABIs, before any call.
#[test]
fn a_library_older_than_the_header_is_a_version_error() {
    let dir = scratch("older-library");
    let (major, minor) = abi_version();
    let include = dir.join("include/gmmdet");
    std::fs::create_dir_all(&include).unwrap();
    for name in ["gmmdet.h", "gmmdet_ipc.h", "gmmdet.hpp"] {
        let text = std::fs::read_to_string(prefix().join("include/gmmdet").join(name)).unwrap();
        let text = text.replace(
            &format!("#define GMMDET_ABI_VERSION_MINOR {minor}u"),
            &format!("#define GMMDET_ABI_VERSION_MINOR {}u", minor + 1),
        );
        std::fs::write(include.join(name), text).unwrap();
    }
    let source = dir.join("newer.cpp");
    std::fs::write(
        &source,
        "#include <gmmdet/gmmdet.hpp>\n#include <cstdio>\nint main() {\n\
         try { gmmdet::Publisher p(\"older-library\", 1, 7, gmmdet::Head::softmax); return 3; }\n\
         catch (const gmmdet::Error &e) { std::printf(\"%s: %s\\n\", e.status_name(), e.what());\n\
         return e.status() == GMMDET_ERR_VERSION ? 0 : 1; }\n}\n",
    )
    .unwrap();
    let exe = dir.join("newer");
    let libs = pkg_config(&["--libs"]);
    run_ok(
        Command::new("g++")
            .args(["-std=c++17", "-Wall", "-Wextra", "-Werror"])
            .arg(format!("-I{}", dir.join("include").display()))
            .arg(&source)
            .args(libs)
            .arg(format!("-Wl,-rpath,{}", prefix().join("lib").display()))
            .arg("-o")
            .arg(&exe),
    );
    let out = run_ok(&mut Command::new(&exe));
    assert!(
        out.contains("GMMDET_ERR_VERSION")
            && out.contains(&format!("has ABI {major}.{minor}"))
            && out.contains(&format!("needs {major}.x with x >= {}", minor + 1)),
        "{out}"
    );
}
