//! Associated-detection sets: the GMM-Det authors' JSON files and the same keys in `.npz`.
//!
//! Training file: `logits`, `labels`, `scores`, `ious`. Validation / test file: `logits`, `type`,
//! `scores`, `ious` (and optionally `labels`). Loading checks structure (shapes, lengths, integer
//! labels, known types); what a consumer needs beyond that (finite values, labels below the class
//! count) it asks for with the `require_*` methods, so `score` can still take rows with NaN.

pub mod detections;
mod json;
mod npy_header;
mod npz;

use std::fmt;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};

/// How a detection was associated with ground truth (docs/method.md, "Words").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum DetectionType {
    /// IoU >= 0.5 with a known ground truth of the same class.
    Correct = 0,
    /// IoU >= 0.5 with a known ground truth of another class.
    Misclassified = 1,
    /// IoU >= 0.5 with an unknown-class ground truth only.
    OpenSet = 2,
    /// Everything else.
    Background = 3,
}

impl DetectionType {
    pub fn from_code(code: i64) -> Option<Self> {
        Some(match code {
            0 => Self::Correct,
            1 => Self::Misclassified,
            2 => Self::OpenSet,
            3 => Self::Background,
            _ => return None,
        })
    }
}

/// The scores of the detections of type `t` (`scores` and `types` in the same row order).
pub fn scores_of(scores: &[f64], types: &[DetectionType], t: DetectionType) -> Vec<f64> {
    scores
        .iter()
        .zip(types)
        .filter(|(_, &ty)| ty == t)
        .map(|(s, _)| *s)
        .collect()
}

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{}: {source}", file.display())]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not an associated-detections JSON object: {message}", file.display())]
    Json { file: PathBuf, message: String },
    #[error("{}: key \"{key}\": {message}", file.display())]
    Npz {
        file: PathBuf,
        key: String,
        message: String,
    },
    #[error("{}: not a readable npz (zip) archive: {message}", file.display())]
    Zip { file: PathBuf, message: String },
    #[error("{}: key \"{key}\": more than {limit} bytes of values, over the input limit", file.display())]
    TooLarge {
        file: PathBuf,
        key: &'static str,
        limit: u64,
    },
    #[error("{}: unknown extension, expected .json or .npz", file.display())]
    Extension { file: PathBuf },
    #[error("{}: missing key \"{key}\"", file.display())]
    MissingKey { file: PathBuf, key: &'static str },
    #[error("{}: key \"logits\" has no rows", file.display())]
    Empty { file: PathBuf },
    #[error("{}: key \"{key}\" has {got} rows but \"logits\" has {expected}", file.display())]
    Length {
        file: PathBuf,
        key: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{}: key \"{key}\", row {row}: {problem}", file.display())]
    Row {
        file: PathBuf,
        key: &'static str,
        row: usize,
        problem: Problem,
    },
}

/// What is wrong with one row.
#[derive(Debug, Clone, PartialEq)]
pub enum Problem {
    EmptyRow,
    Ragged {
        got: usize,
        expected: usize,
    },
    NotFinite,
    /// Finite in f64 but not in f32, where the scorer computes.
    BeyondF32(f64),
    NotInteger(f64),
    UnknownType(i64),
    LabelOutOfRange {
        label: usize,
        classes: usize,
    },
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Problem::EmptyRow => write!(f, "empty logit row"),
            Problem::Ragged { got, expected } => {
                write!(f, "{got} values, but row 0 has {expected} (ragged logits)")
            }
            Problem::NotFinite => write!(f, "value is NaN, infinite or null"),
            Problem::BeyondF32(v) => write!(
                f,
                "{v:e} is infinite as f32 (|x| > {:e}), where logits are scored",
                f32::MAX
            ),
            Problem::NotInteger(v) => write!(f, "{v} is not a non-negative integer"),
            Problem::UnknownType(t) => {
                write!(f, "unknown detection type {t} (expected 0, 1, 2 or 3)")
            }
            Problem::LabelOutOfRange { label, classes } => {
                write!(
                    f,
                    "label {label} is out of range for {classes} known classes"
                )
            }
        }
    }
}

/// A loaded set. `logits` is row-major `[len, dim]` and may hold non-finite values.
#[derive(Debug, Clone, PartialEq)]
pub struct Detections {
    pub file: PathBuf,
    pub dim: usize,
    pub logits: Vec<f64>,
    pub labels: Option<Vec<usize>>,
    pub types: Option<Vec<DetectionType>>,
    pub scores: Option<Vec<f64>>,
    pub ious: Option<Vec<f64>>,
}

/// What a load may allocate (docs/cli.md, "Inputs").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Decoded values of all keys together, counted as f64: 8 bytes each.
    pub max_bytes: u64,
}

impl Limits {
    /// 8 GiB: a billion values, e.g. 12 million detections of an 81-logit COCO head.
    pub const DEFAULT_MAX_BYTES: u64 = 8 << 30;
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_bytes: Self::DEFAULT_MAX_BYTES,
        }
    }
}

/// The rows of `logits` as a file gives them: how many, the first row's length, and the first
/// row whose length differs from it (so ragged JSON is reported without keeping every length).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct RowShape {
    rows: usize,
    dim: usize,
    /// (row, length) of the first row whose length is not `dim`.
    first_odd: Option<(usize, usize)>,
}

impl RowShape {
    fn uniform(rows: usize, dim: usize) -> Self {
        Self {
            rows,
            dim,
            first_odd: None,
        }
    }

    /// Records one more row of `len` values.
    fn push(&mut self, len: usize) {
        if self.rows == 0 {
            self.dim = len;
        } else if len != self.dim && self.first_odd.is_none() {
            self.first_odd = Some((self.rows, len));
        }
        self.rows += 1;
    }
}

/// The columns as a file gives them, before checks.
#[derive(Debug, Default)]
struct Columns {
    /// Row-major values; `shape` says how the file split them into rows.
    logits: Vec<f64>,
    shape: RowShape,
    labels: Option<Vec<f64>>,
    types: Option<Vec<f64>>,
    scores: Option<Vec<f64>>,
    ious: Option<Vec<f64>>,
}

impl Detections {
    /// Reads `.json` or `.npz` by extension, within the default [`Limits`].
    pub fn load(path: &Path) -> Result<Self, DataError> {
        Self::load_within(path, &Limits::default())
    }

    /// Reads `.json` or `.npz` by extension.
    pub fn load_within(path: &Path, limits: &Limits) -> Result<Self, DataError> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let ext = ext.to_ascii_lowercase();
        if ext != "json" && ext != "npz" {
            return Err(DataError::Extension {
                file: path.to_owned(),
            });
        }
        let file = std::fs::File::open(path).map_err(|source| DataError::Io {
            file: path.to_owned(),
            source,
        })?;
        // Buffered: both parsers read in small pieces (the zip directory, JSON byte by byte).
        let reader = BufReader::with_capacity(1 << 16, file);
        match ext.as_str() {
            "json" => Self::from_json_reader(reader, path, limits),
            _ => Self::from_npz_reader(reader, path, limits),
        }
    }

    /// Parses the authors' JSON from `reader`; `file` only names the source in errors.
    pub fn from_json_reader(
        reader: impl Read,
        file: &Path,
        limits: &Limits,
    ) -> Result<Self, DataError> {
        let columns = json::read(reader, file, limits)?;
        Self::from_columns(file, columns)
    }

    /// Parses an `.npz` archive from `reader`; `file` only names the source in errors.
    pub fn from_npz_reader(
        reader: impl Read + Seek,
        file: &Path,
        limits: &Limits,
    ) -> Result<Self, DataError> {
        let columns = npz::read(reader, file, limits)?;
        Self::from_columns(file, columns)
    }

    /// Builds a set in memory (tests, synthetic data); the same checks as a file gets.
    pub fn from_rows(
        name: &str,
        logits: &[Vec<f64>],
        labels: Option<Vec<usize>>,
        types: Option<Vec<DetectionType>>,
        scores: Option<Vec<f64>>,
        ious: Option<Vec<f64>>,
    ) -> Result<Self, DataError> {
        let mut shape = RowShape::default();
        logits.iter().for_each(|row| shape.push(row.len()));
        let columns = Columns {
            logits: logits.iter().flatten().copied().collect(),
            shape,
            labels: labels.map(|v| v.into_iter().map(|l| l as f64).collect()),
            types: types.map(|v| v.into_iter().map(|t| t as u8 as f64).collect()),
            scores,
            ious,
        };
        Self::from_columns(Path::new(name), columns)
    }

    /// Checks the columns' shape (rows, one dimension), lengths and integer codes.
    fn from_columns(file: &Path, c: Columns) -> Result<Self, DataError> {
        let file = file.to_owned();
        let (n, dim) = check_shape(&file, &c)?;
        check_lengths(&file, &c, n)?;
        let labels = match c.labels {
            Some(v) => Some(
                integer_column(&file, "labels", v)?
                    .into_iter()
                    .map(|l| l as usize)
                    .collect(),
            ),
            None => None,
        };
        let types = match c.types {
            Some(v) => Some(type_column(&file, v)?),
            None => None,
        };
        Ok(Self {
            file,
            dim,
            logits: c.logits,
            labels,
            types,
            scores: c.scores,
            ious: c.ious,
        })
    }

    pub fn len(&self) -> usize {
        self.logits.len() / self.dim
    }
    pub fn is_empty(&self) -> bool {
        self.logits.is_empty()
    }
    pub fn row(&self, i: usize) -> &[f64] {
        &self.logits[i * self.dim..(i + 1) * self.dim]
    }

    fn missing(&self, key: &'static str) -> DataError {
        DataError::MissingKey {
            file: self.file.clone(),
            key,
        }
    }

    fn first_non_finite(
        &self,
        key: &'static str,
        values: &[f64],
        width: usize,
    ) -> Result<(), DataError> {
        match values.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(DataError::Row {
                file: self.file.clone(),
                key,
                row: i / width,
                problem: Problem::NotFinite,
            }),
            None => Ok(()),
        }
    }

    /// Every logit finite, in f64 and in f32 (fitting, selection and calibration score with the
    /// f32 kernel; `score` does not need this: it reports such rows invalid).
    pub fn require_finite_logits(&self) -> Result<(), DataError> {
        self.first_non_finite("logits", &self.logits, self.dim)?;
        match self.logits.iter().position(|&v| !(v as f32).is_finite()) {
            Some(i) => Err(DataError::Row {
                file: self.file.clone(),
                key: "logits",
                row: i / self.dim,
                problem: Problem::BeyondF32(self.logits[i]),
            }),
            None => Ok(()),
        }
    }

    /// A column that must be present and finite.
    pub fn require_column(&self, key: &'static str) -> Result<&[f64], DataError> {
        let col = match key {
            "scores" => self.scores.as_deref(),
            "ious" => self.ious.as_deref(),
            _ => unreachable!("only float columns"),
        }
        .ok_or_else(|| self.missing(key))?;
        self.first_non_finite(key, col, 1)?;
        Ok(col)
    }

    /// Labels, each below `classes`.
    pub fn require_labels(&self, classes: usize) -> Result<&[usize], DataError> {
        let labels = self
            .labels
            .as_deref()
            .ok_or_else(|| self.missing("labels"))?;
        if let Some(row) = labels.iter().position(|&l| l >= classes) {
            return Err(DataError::Row {
                file: self.file.clone(),
                key: "labels",
                row,
                problem: Problem::LabelOutOfRange {
                    label: labels[row],
                    classes,
                },
            });
        }
        Ok(labels)
    }

    pub fn require_types(&self) -> Result<&[DetectionType], DataError> {
        self.types.as_deref().ok_or_else(|| self.missing("type"))
    }
}

fn row_error(file: &Path, key: &'static str, row: usize, problem: Problem) -> DataError {
    DataError::Row {
        file: file.to_owned(),
        key,
        row,
        problem,
    }
}

/// (rows, dimension) of the logits: some rows, none empty, all of row 0's length (the first row
/// that is empty or differs is the one a row-by-row scan finds).
fn check_shape(file: &Path, c: &Columns) -> Result<(usize, usize), DataError> {
    let RowShape {
        rows: n,
        dim,
        first_odd,
    } = c.shape;
    if n == 0 {
        return Err(DataError::Empty {
            file: file.to_owned(),
        });
    }
    if dim == 0 {
        return Err(row_error(file, "logits", 0, Problem::EmptyRow));
    }
    match first_odd {
        Some((row, 0)) => Err(row_error(file, "logits", row, Problem::EmptyRow)),
        Some((row, got)) => Err(row_error(
            file,
            "logits",
            row,
            Problem::Ragged { got, expected: dim },
        )),
        None => {
            debug_assert_eq!(c.logits.len(), n * dim, "rows of equal length fill logits");
            Ok((n, dim))
        }
    }
}

/// Every other column present has one value per row.
fn check_lengths(file: &Path, c: &Columns, n: usize) -> Result<(), DataError> {
    for (key, col) in [
        ("labels", &c.labels),
        ("type", &c.types),
        ("scores", &c.scores),
        ("ious", &c.ious),
    ] {
        if let Some(v) = col {
            if v.len() != n {
                return Err(DataError::Length {
                    file: file.to_owned(),
                    key,
                    got: v.len(),
                    expected: n,
                });
            }
        }
    }
    Ok(())
}

/// A column of non-negative integers below 10^15, stored as f64.
fn integer_column(file: &Path, key: &'static str, v: Vec<f64>) -> Result<Vec<i64>, DataError> {
    v.into_iter()
        .enumerate()
        .map(|(row, x)| {
            if x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x < 1e15 {
                Ok(x as i64)
            } else {
                Err(row_error(file, key, row, Problem::NotInteger(x)))
            }
        })
        .collect()
}

/// The `type` column: integer codes of [`DetectionType`].
fn type_column(file: &Path, v: Vec<f64>) -> Result<Vec<DetectionType>, DataError> {
    integer_column(file, "type", v)?
        .into_iter()
        .enumerate()
        .map(|(row, t)| {
            DetectionType::from_code(t)
                .ok_or_else(|| row_error(file, "type", row, Problem::UnknownType(t)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detects_ragged_empty_and_length_mismatch() {
        let e = Detections::from_rows(
            "t.json",
            &[vec![1.0, 2.0], vec![1.0]],
            None,
            None,
            None,
            None,
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "t.json: key \"logits\", row 1: 1 values, but row 0 has 2 (ragged logits)"
        );
        let e = Detections::from_rows("t.json", &[vec![]], None, None, None, None).unwrap_err();
        assert!(e.to_string().contains("row 0: empty logit row"));
        let e = Detections::from_rows("t.json", &[], None, None, None, None).unwrap_err();
        assert!(matches!(e, DataError::Empty { .. }));
        let e = Detections::from_rows("t.json", &[vec![1.0]], Some(vec![0, 1]), None, None, None)
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "t.json: key \"labels\" has 2 rows but \"logits\" has 1"
        );
    }

    #[test]
    fn requirements_name_the_first_bad_row() {
        let d = Detections::from_rows(
            "v.json",
            &[vec![1.0], vec![f64::NAN], vec![f64::INFINITY]],
            Some(vec![0, 3, 1]),
            None,
            Some(vec![0.9, 0.8, f64::NAN]),
            None,
        )
        .unwrap();
        assert!(d
            .require_finite_logits()
            .unwrap_err()
            .to_string()
            .contains("row 1: value is NaN"));
        let big =
            Detections::from_rows("b.json", &[vec![1.0], vec![-1e39]], None, None, None, None)
                .unwrap();
        assert_eq!(
            big.require_finite_logits().unwrap_err().to_string(),
            "b.json: key \"logits\", row 1: -1e39 is infinite as f32 (|x| > 3.4028235e38), \
             where logits are scored"
        );
        // f32::MAX itself is finite as f32.
        let edge =
            Detections::from_rows("e.json", &[vec![f32::MAX as f64]], None, None, None, None)
                .unwrap();
        assert!(edge.require_finite_logits().is_ok());
        assert!(d
            .require_column("scores")
            .unwrap_err()
            .to_string()
            .contains("\"scores\", row 2"));
        assert!(d
            .require_column("ious")
            .unwrap_err()
            .to_string()
            .contains("missing key \"ious\""));
        let e = d.require_labels(2).unwrap_err().to_string();
        assert!(
            e.contains("\"labels\", row 1: label 3 is out of range for 2"),
            "{e}"
        );
        assert!(d.require_types().is_err());
    }
}

#[cfg(test)]
mod limit_tests {
    use std::io::{Cursor, Write};

    use npyz::WriterBuilder;

    use super::*;

    fn json(text: &str, max_bytes: u64) -> Result<Detections, DataError> {
        Detections::from_json_reader(text.as_bytes(), Path::new("j.json"), &Limits { max_bytes })
    }

    /// The DOM struct the streaming reader replaced, as the reference for its messages.
    #[derive(serde::Deserialize)]
    #[allow(dead_code)]
    struct RawFile {
        logits: Option<Vec<Vec<Option<f64>>>>,
        labels: Option<Vec<Option<f64>>>,
        #[serde(rename = "type")]
        types: Option<Vec<Option<f64>>>,
        scores: Option<Vec<Option<f64>>>,
        ious: Option<Vec<Option<f64>>>,
    }

    #[test]
    fn json_errors_are_those_of_the_former_derived_struct() {
        let d = json(
            r#"{"x": {"logits": 1}, "logits": [[1, null], [NaN, 2]], "scores": null}"#,
            1 << 20,
        )
        .unwrap();
        assert_eq!((d.len(), d.dim, d.scores.is_none()), (2, 2, true));
        assert!(d.logits[1].is_nan() && d.logits[2].is_nan() && d.logits[3] == 2.0);
        for text in [
            r#"{"logits": [[1]], "logits": [[2]]}"#,
            r#"{"logits": [[1, "a"]]}"#,
            r#"{"logits": [[1]]} x"#,
            r#"{"logits": 5}"#,
            r#"{"logits": [null]}"#,
            r#"{"labels": {"a": 1}}"#,
            r#"[[[1, 2]], null, [3]]"#,
            r#"[[[1]], null, null, null, null, null]"#,
            "42",
            r#"{"logits": [[1e999]]}"#,
            r#"{"logits": [[1, 2]"#,
        ] {
            // Exactly the struct's message when read as a stream; the former whole-file read
            // (from_slice) placed some errors one column earlier (serde_json's stream reader
            // counts the byte it peeked), with the same words.
            let want = serde_json::from_reader::<_, RawFile>(text.as_bytes())
                .err()
                .unwrap();
            let slice = serde_json::from_str::<RawFile>(text)
                .err()
                .unwrap()
                .to_string();
            let words = |m: &str| m.split(" at line ").next().unwrap().to_string();
            assert_eq!(words(&want.to_string()), words(&slice), "{text}");
            let got = json(text, 1 << 20).unwrap_err().to_string();
            assert_eq!(
                got,
                format!("j.json: not an associated-detections JSON object: {want}"),
                "{text}"
            );
        }
    }

    #[test]
    fn values_past_the_limit_are_refused() {
        let text = r#"{"logits": [[1, 2], [3, 4]], "scores": [1, 2]}"#;
        assert!(json(text, 6 * 8).is_ok());
        let e = json(text, 5 * 8).unwrap_err();
        assert_eq!(
            e.to_string(),
            "j.json: key \"scores\": more than 40 bytes of values, over the input limit"
        );
        // npz: refused from the header, before the member is read.
        let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
        zip.start_file("logits.npy", zip::write::FileOptions::default())
            .unwrap();
        let mut npy = Vec::new();
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[2, 2])
            .writer(&mut npy)
            .begin_nd()
            .unwrap();
        w.extend([1.0f64, 2.0, 3.0, 4.0]).unwrap();
        w.finish().unwrap();
        zip.write_all(&npy).unwrap();
        let bytes = zip.finish().unwrap().into_inner();
        let npz = |max_bytes| {
            Detections::from_npz_reader(
                Cursor::new(&bytes),
                Path::new("n.npz"),
                &Limits { max_bytes },
            )
        };
        assert_eq!(npz(4 * 8).unwrap().logits, [1.0, 2.0, 3.0, 4.0]);
        let e = npz(3 * 8).unwrap_err();
        assert!(
            e.to_string()
                .contains("decodes to 32 bytes of f64, over the input limit of 24"),
            "{e}"
        );
    }
}
