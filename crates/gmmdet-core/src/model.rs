//! The model file: safetensors (numpy-readable) holding, for every known class that has a GMM,
//!
//! - `class_{i}.weights`              f64 `[k]`
//! - `class_{i}.means`                f64 `[k, D]`
//! - `class_{i}.precisions_cholesky`  f64 `[k, D, D]`, upper triangular (scikit-learn's layout)
//!
//! and, under the safetensors metadata key `gmmdet`, a JSON [`ModelMeta`]; under `gmmdet.sha256`,
//! the [`content_hash`] of both. Loading verifies the hash, validates every field and tensor and
//! refuses anything else; f64 on disk so a round trip scores identically.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::gmm::{EmSettings, Gmm};
use crate::output::{OutputError, OutputFile};

/// Bumped on any change a reader of the previous version would misread.
pub const FORMAT_VERSION: u32 = 1;
const META_KEY: &str = "gmmdet";
/// Lowercase hex [`content_hash`]; files written before it existed have none (loaded with a
/// warning: docs/model-file.md).
pub const HASH_KEY: &str = "gmmdet.sha256";

/// The detector's classification head, which fixes how logits relate to classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// Faster R-CNN style: D = N + 1 logits, background last.
    Softmax,
    /// RetinaNet / FCOS style: D = N logits, no background.
    Sigmoid,
}

impl Head {
    /// Number of known classes for logit dimension `dim`.
    pub fn known_classes(self, dim: usize) -> usize {
        match self {
            Head::Softmax => dim.saturating_sub(1),
            Head::Sigmoid => dim,
        }
    }
}

/// Which detections a class GMM was fitted on (docs/method.md, "Fitting").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitSetRule {
    /// Correct detections passing the IoU and confidence thresholds.
    Thresholds,
    /// Too few passed the thresholds: all correct detections of the class.
    AllCorrect,
    /// Fewer than k + 2 correct detections: no GMM, left out of the max.
    TooFew,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassInfo {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub has_gmm: bool,
    /// Correct training detections of this class (None for imported models).
    #[serde(default)]
    pub n_correct: Option<usize>,
    /// Detections the GMM was fitted on.
    #[serde(default)]
    pub n_fit: Option<usize>,
    #[serde(default)]
    pub fit_set: Option<FitSetRule>,
}

/// The settings a model was fitted with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitRecord {
    pub iou_thresh: f64,
    pub conf_thresh: f64,
    pub em: EmSettings,
    /// The component counts that were tried.
    pub components_tried: Vec<usize>,
}

/// One row of the component-selection table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SelectionRow {
    pub k: usize,
    /// Validation AUROC, type 0 (correct) against type 1 (misclassified).
    pub val_auroc: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format_version: u32,
    pub head: Head,
    /// Logit dimension D.
    pub dim: usize,
    pub num_classes: usize,
    /// One entry per known class, in class order.
    pub classes: Vec<ClassInfo>,
    /// Components per class GMM, when all classes share one k.
    #[serde(default)]
    pub components: Option<usize>,
    #[serde(default)]
    pub fit: Option<FitRecord>,
    #[serde(default)]
    pub selection: Vec<SelectionRow>,
    /// theta_OSE: a detection whose max log-likelihood is below it is rejected.
    #[serde(default)]
    pub threshold: Option<f64>,
    /// Who wrote the file, e.g. "gmmdet 0.1.0" or "scikit-learn 1.9.1".
    pub producer: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{}: {source}", file.display())]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a gmmdet model file (safetensors: {message}); truncated or corrupt?", file.display())]
    Container { file: PathBuf, message: String },
    #[error("{}: invalid model: {message}", file.display())]
    Invalid { file: PathBuf, message: String },
    #[error("{}: model format version {found} is not supported (this gmmdet reads {FORMAT_VERSION})", file.display())]
    Version { file: PathBuf, found: u32 },
    #[error("{}: not a regular file (a model is read whole; a device, pipe or directory is refused)", file.display())]
    NotAFile { file: PathBuf },
    #[error("{}: {len} bytes, more than a model may hold ({MAX_MODEL_BYTES})", file.display())]
    TooLarge { file: PathBuf, len: u64 },
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error("{}: corrupt model: its content hashes to sha256 {computed}, but the file records {stored:?}", file.display())]
    HashMismatch {
        file: PathBuf,
        stored: String,
        computed: String,
    },
}

/// Most components a class's GMM may have (the authors use at most 15): what the scoring
/// kernel takes, and so what a model file may hold.
pub const MAX_COMPONENTS: usize = 64;

/// FNV-1a, 64 bit, of a model file's bytes: a stable model id that any language can recompute
/// (docs/schema.md's `model_id`).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    })
}

/// Largest model file read: far above any model the kernel serves (D <= 4096), low enough that a
/// wrong path cannot exhaust memory.
pub const MAX_MODEL_BYTES: u64 = 8 << 30;

/// Reads a model file whole: a regular file of at most [`MAX_MODEL_BYTES`] whose size is what its
/// safetensors header says, and never more than that size (so `/dev/zero`, a pipe, a file
/// growing while read, or a large file that is not a model cannot block, exhaust memory, or take
/// long; a running scorer reloads through this).
fn read_model_file(path: &Path) -> Result<Vec<u8>, ModelError> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| ModelError::Io {
        file: path.to_owned(),
        source,
    };
    let not_a_file = || ModelError::NotAFile {
        file: path.to_owned(),
    };
    // Checked before opening, since opening a FIFO for reading waits for a writer; and the
    // open does not wait either (O_NONBLOCK), in case the path changed in between.
    if !std::fs::metadata(path).map_err(io)?.is_file() {
        return Err(not_a_file());
    }
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    if !file.metadata().map_err(io)?.is_file() {
        return Err(not_a_file());
    }
    if len > MAX_MODEL_BYTES {
        return Err(ModelError::TooLarge {
            file: path.to_owned(),
            len,
        });
    }
    let mut bytes = Vec::new();
    let (header_len, header) =
        read_safetensors_header(&mut file, len, &mut bytes).map_err(|message| {
            ModelError::Container {
                file: path.to_owned(),
                message,
            }
        })?;
    debug_assert_eq!(bytes.len() as u64, 8 + header_len);
    check_model_header(&header, path)?;
    bytes.reserve_exact((len - bytes.len() as u64) as usize);
    file.take(len - bytes.len() as u64)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    Ok(bytes)
}

/// Largest safetensors header read (JSON of tensor names, shapes and offsets).
const MAX_HEADER_BYTES: u64 = 64 << 20;

/// Reads the 8-byte header length and the JSON header into `bytes`, and checks that the file's
/// `len` is exactly what the header's tensors need; returns the header's length and JSON.
fn read_safetensors_header(
    file: &mut std::fs::File,
    len: u64,
    bytes: &mut Vec<u8>,
) -> Result<(u64, serde_json::Value), String> {
    use std::io::Read;
    let mut n = [0u8; 8];
    file.read_exact(&mut n)
        .map_err(|e| format!("reading the header length: {e}"))?;
    let header_len = u64::from_le_bytes(n);
    if header_len == 0 || header_len > MAX_HEADER_BYTES || 8 + header_len > len {
        return Err(format!(
            "header length {header_len} does not fit a file of {len} bytes"
        ));
    }
    bytes.extend_from_slice(&n);
    bytes.resize(8 + header_len as usize, 0);
    file.read_exact(&mut bytes[8..])
        .map_err(|e| format!("reading the header: {e}"))?;
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..]).map_err(|e| format!("the header is not JSON: {e}"))?;
    let data_end = header
        .as_object()
        .ok_or("the header is not a JSON object")?
        .iter()
        .filter(|(k, _)| k.as_str() != "__metadata__")
        .filter_map(|(_, t)| t["data_offsets"][1].as_u64())
        .max()
        .unwrap_or(0);
    if 8 + header_len + data_end != len {
        return Err(format!(
            "its tensors end at byte {} but the file has {len}",
            8 + header_len + data_end
        ));
    }
    Ok((header_len, header))
}

/// What a model's header must say before its tensors are read, so that another safetensors
/// file (a detector checkpoint of gigabytes) or one declaring tensors no model has is refused
/// after its header alone: our metadata, only the tensors of its classes, each F64 and shaped
/// `[k]`, `[k, D]`, `[k, D, D]` for the metadata's D and one k of at most [`MAX_COMPONENTS`].
fn check_model_header(header: &serde_json::Value, file: &Path) -> Result<(), ModelError> {
    let metadata: Option<HashMap<String, String>> = header
        .get("__metadata__")
        .map(|m| serde_json::from_value(m.clone()))
        .transpose()
        .map_err(|e| ModelError::Container {
            file: file.to_owned(),
            message: format!("metadata: {e}"),
        })?;
    let (meta_json, _) = metadata_entries(&metadata, file)?;
    let meta = parse_meta(meta_json, file)?;
    let expected = expected_tensors(&meta);
    let names = header.as_object().into_iter().flat_map(|o| o.keys());
    if let Some(extra) = names
        .filter(|n| n.as_str() != "__metadata__")
        .find(|n| !expected.contains(n))
    {
        return Err(invalid(file, format!("unexpected tensor \"{extra}\"")));
    }
    for class in expected.chunks_exact(3) {
        check_declared_shapes(header, class, meta.dim, file)?;
    }
    Ok(())
}

/// One class's three tensors as the header declares them (weights, means, precisions).
fn check_declared_shapes(
    header: &serde_json::Value,
    names: &[String],
    d: usize,
    file: &Path,
) -> Result<(), ModelError> {
    let declared = |name: &str| -> Result<Vec<u64>, ModelError> {
        let Some(t) = header.get(name) else {
            return Err(invalid(file, format!("tensor \"{name}\" is missing")));
        };
        if t["dtype"] != "F64" {
            return Err(invalid(
                file,
                format!("tensor \"{name}\": dtype {}, not F64", t["dtype"]),
            ));
        }
        t["shape"]
            .as_array()
            .and_then(|s| s.iter().map(|v| v.as_u64()).collect::<Option<Vec<_>>>())
            .ok_or_else(|| invalid(file, format!("tensor \"{name}\": no shape")))
    };
    let (w, m, p) = (
        declared(&names[0])?,
        declared(&names[1])?,
        declared(&names[2])?,
    );
    let k = w.first().copied().unwrap_or(0);
    let d = d as u64;
    let fits = w.len() == 1 && m == [k, d] && p == [k, d, d];
    if !fits || k == 0 || k > MAX_COMPONENTS as u64 {
        return Err(invalid(
            file,
            format!(
                "{}: declared shapes {w:?} {m:?} {p:?} are not k, k x D, k x D x D for D = {d} \
                 and k in 1..={MAX_COMPONENTS}",
                names[0].trim_end_matches(".weights")
            ),
        ));
    }
    Ok(())
}

/// One tensor as the content hash sees it: name, dtype, shape, little-endian bytes.
pub type HashedTensor<'a> = (&'a str, Dtype, &'a [usize], &'a [u8]);

/// SHA-256 (lowercase hex) over, each item preceded by its length in bytes as a little-endian
/// u64: the `gmmdet` metadata string (UTF-8, as stored), then for every tensor in ascending
/// byte order of name: its name, its dtype's safetensors name ("F64"), its shape (each
/// dimension a little-endian u64) and its data. Independent of the file's layout, so any
/// language that reads safetensors can recompute it (docs/model-file.md).
pub fn content_hash<'a>(
    meta_json: &str,
    tensors: impl IntoIterator<Item = HashedTensor<'a>>,
) -> String {
    let mut tensors: Vec<HashedTensor> = tensors.into_iter().collect();
    // str's order is byte order, so Python's sorted() over the names agrees.
    tensors.sort_by(|a, b| a.0.cmp(b.0));
    let mut h = Sha256::new();
    let mut item = |bytes: &[u8]| {
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    item(meta_json.as_bytes());
    for (name, dtype, shape, data) in tensors {
        item(name.as_bytes());
        item(dtype.to_string().as_bytes());
        let dims: Vec<u8> = shape
            .iter()
            .flat_map(|&d| (d as u64).to_le_bytes())
            .collect();
        item(&dims);
        item(data);
    }
    format!("{:x}", h.finalize())
}

/// `bytes` (a safetensors file) with its JSON header's keys in sorted order: safetensors writes
/// the metadata map in a `HashMap`'s order, which changes from run to run, and a model file must
/// be the same bytes for the same model. Offsets count from the data, so they stay valid; the
/// header is padded with spaces to a multiple of 8 bytes, as safetensors pads it.
fn with_sorted_header(bytes: &[u8]) -> Vec<u8> {
    let len = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    // serde_json's map is a BTreeMap here (no preserve_order): parsing sorts the keys.
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + len]).expect("safetensors wrote JSON");
    let mut text = serde_json::to_vec(&header).expect("a JSON value serialises");
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - len);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + len..]);
    out
}

/// Per-class mixtures and what is known about them.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    meta: ModelMeta,
    gmms: Vec<Option<Gmm>>,
}

impl Model {
    /// Checks that `meta` and `gmms` agree; the only way to build a model.
    pub fn new(meta: ModelMeta, gmms: Vec<Option<Gmm>>) -> Result<Self, String> {
        if meta.format_version != FORMAT_VERSION {
            return Err(format!(
                "format_version {} != {FORMAT_VERSION}",
                meta.format_version
            ));
        }
        if meta.dim == 0 || meta.head.known_classes(meta.dim) != meta.num_classes {
            return Err(format!(
                "head {:?} with logit dimension {} cannot have {} classes",
                meta.head, meta.dim, meta.num_classes
            ));
        }
        if meta.classes.len() != meta.num_classes || gmms.len() != meta.num_classes {
            return Err(format!(
                "{} class entries and {} GMMs for {} classes",
                meta.classes.len(),
                gmms.len(),
                meta.num_classes
            ));
        }
        for (i, (info, g)) in meta.classes.iter().zip(&gmms).enumerate() {
            if info.has_gmm != g.is_some() {
                return Err(format!(
                    "class {i}: has_gmm is {} but the GMM is {}",
                    info.has_gmm,
                    if g.is_some() { "present" } else { "absent" }
                ));
            }
            if let Some(g) = g {
                if g.dim() != meta.dim {
                    return Err(format!(
                        "class {i}: GMM dimension {} != {}",
                        g.dim(),
                        meta.dim
                    ));
                }
                if meta.components.is_some_and(|k| k != g.n_components()) {
                    return Err(format!(
                        "class {i}: {} components, metadata says {:?}",
                        g.n_components(),
                        meta.components
                    ));
                }
            }
        }
        if gmms.iter().all(Option::is_none) {
            return Err("no class has a GMM".into());
        }
        if meta.threshold.is_some_and(|t| !t.is_finite()) {
            return Err("threshold is not finite".into());
        }
        Ok(Self { meta, gmms })
    }

    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }
    pub fn dim(&self) -> usize {
        self.meta.dim
    }
    pub fn num_classes(&self) -> usize {
        self.meta.num_classes
    }
    pub fn threshold(&self) -> Option<f64> {
        self.meta.threshold
    }
    pub fn set_threshold(&mut self, t: Option<f64>) -> Result<(), String> {
        if t.is_some_and(|t| !t.is_finite()) {
            return Err("threshold is not finite".into());
        }
        self.meta.threshold = t;
        Ok(())
    }
    pub fn gmm(&self, class: usize) -> Option<&Gmm> {
        self.gmms[class].as_ref()
    }
    pub fn gmms(&self) -> &[Option<Gmm>] {
        &self.gmms
    }

    /// Reference per-class log-likelihoods (f64); `-inf` for a class without a GMM.
    pub fn log_likelihoods(&self, x: &[f64], out: &mut [f64]) {
        for (o, g) in out.iter_mut().zip(&self.gmms) {
            *o = g
                .as_ref()
                .map_or(f64::NEG_INFINITY, |g| g.log_likelihood(x));
        }
    }

    /// Reference uncertainty score: `(max_i log p(x; G_i), argmax)`, first class on ties.
    pub fn max_log_likelihood(&self, x: &[f64]) -> (f64, usize) {
        let mut best = (f64::NEG_INFINITY, 0);
        for (i, g) in self.gmms.iter().enumerate() {
            if let Some(g) = g {
                let ll = g.log_likelihood(x);
                if ll > best.0 || best.0 == f64::NEG_INFINITY {
                    best = (ll, i);
                }
            }
        }
        best
    }

    /// The tensors as written: name, shape, little-endian f64 bytes.
    fn tensor_bytes(&self) -> Vec<(String, Vec<usize>, Vec<u8>)> {
        let bytes_of = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let d = self.meta.dim;
        let mut buffers = Vec::new();
        for (i, g) in self.gmms.iter().enumerate() {
            if let Some(g) = g {
                let k = g.n_components();
                buffers.push((format!("class_{i}.weights"), vec![k], bytes_of(g.weights())));
                buffers.push((format!("class_{i}.means"), vec![k, d], bytes_of(g.means())));
                buffers.push((
                    format!("class_{i}.precisions_cholesky"),
                    vec![k, d, d],
                    bytes_of(g.precisions_cholesky()),
                ));
            }
        }
        buffers
    }

    /// The [`content_hash`] of this model as [`Model::to_bytes`] writes it.
    pub fn content_hash(&self) -> String {
        let meta = serde_json::to_string(&self.meta).expect("metadata serialises");
        hash_of(&meta, &self.tensor_bytes())
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let buffers = self.tensor_bytes();
        let meta = serde_json::to_string(&self.meta).expect("metadata serialises");
        let hash = hash_of(&meta, &buffers);
        let views = buffers.iter().map(|(name, shape, data)| {
            let view = safetensors::tensor::TensorView::new(Dtype::F64, shape.clone(), data)
                .expect("shape matches data by construction");
            (name.clone(), view)
        });
        let metadata = HashMap::from([(META_KEY.to_string(), meta), (HASH_KEY.to_string(), hash)]);
        let bytes = safetensors::serialize(views, Some(metadata))
            .expect("a few small tensors always fit a safetensors header");
        with_sorted_header(&bytes)
    }

    /// Writes atomically through [`crate::output`]: a crash or error never leaves half a model,
    /// a symlink's target is replaced, a non-regular file is refused.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        self.save_to(&OutputFile::check(path, &[])?)
    }

    /// Writes to an output checked before the work that made the model.
    pub fn save_to(&self, out: &OutputFile) -> Result<(), ModelError> {
        Ok(out.write_bytes(&self.to_bytes())?)
    }

    /// Reads, verifies and validates; a file without a content hash loads with a warning.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let (model, integrity) = Self::load_checked(path)?;
        warn_if_unhashed(integrity, path);
        Ok(model)
    }

    /// As [`Model::load`], saying whether the content hash was verified instead of warning.
    pub fn load_checked(path: &Path) -> Result<(Self, Integrity), ModelError> {
        let bytes = read_model_file(path)?;
        Self::from_bytes_checked(&bytes, path)
    }

    /// [`Model::load`], with the model's id: FNV-1a 64 of the file's bytes
    /// ([`fnv1a`]), as `gmmdet serve` puts it in every verdict header.
    pub fn load_with_id(path: &Path) -> Result<(Self, u64), ModelError> {
        let bytes = read_model_file(path)?;
        let model = Self::from_bytes(&bytes, path)?;
        Ok((model, fnv1a(&bytes)))
    }

    /// Parses, verifies and validates; `file` only names the source in errors and the warning.
    pub fn from_bytes(bytes: &[u8], file: &Path) -> Result<Self, ModelError> {
        let (model, integrity) = Self::from_bytes_checked(bytes, file)?;
        warn_if_unhashed(integrity, file);
        Ok(model)
    }

    /// As [`Model::from_bytes`], saying whether the content hash was verified. In order: the
    /// container, our metadata keys, the content hash, the format version, the metadata, each
    /// class's tensors, no tensor beyond them.
    pub fn from_bytes_checked(bytes: &[u8], file: &Path) -> Result<(Self, Integrity), ModelError> {
        let container = |e: safetensors::SafeTensorError| ModelError::Container {
            file: file.to_owned(),
            message: e.to_string(),
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(container)?;
        let tensors = SafeTensors::deserialize(bytes).map_err(container)?;
        let (meta_json, stored_hash) = metadata_entries(header.metadata(), file)?;
        let integrity = verify_content_hash(meta_json, stored_hash, &tensors, file)?;
        let meta = parse_meta(meta_json, file)?;
        let gmms = (0..meta.num_classes)
            .map(|i| read_class_gmm(&tensors, &meta, i, file))
            .collect::<Result<Vec<_>, _>>()?;
        reject_unexpected_tensors(&tensors, &meta, file)?;
        let model = Model::new(meta, gmms).map_err(|m| invalid(file, m))?;
        Ok((model, integrity))
    }
}

fn invalid(file: &Path, message: String) -> ModelError {
    ModelError::Invalid {
        file: file.to_owned(),
        message,
    }
}

/// The metadata JSON and the stored content hash, if any. Only our two keys: a changed byte in
/// the hash's key must not pass for a file without one.
fn metadata_entries<'h>(
    metadata: &'h Option<HashMap<String, String>>,
    file: &Path,
) -> Result<(&'h str, Option<&'h String>), ModelError> {
    let meta_json = metadata
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| {
            invalid(
                file,
                format!("no \"{META_KEY}\" metadata: a safetensors file, but not a gmmdet model"),
            )
        })?;
    if let Some(other) = metadata
        .iter()
        .flat_map(|m| m.keys())
        .find(|k| *k != META_KEY && *k != HASH_KEY)
    {
        return Err(invalid(file, format!("unexpected metadata key {other:?}")));
    }
    Ok((meta_json, metadata.as_ref().and_then(|m| m.get(HASH_KEY))))
}

/// The metadata, after its version alone (so a newer file gets a version error, not a field
/// error); its class entries must number its classes.
fn parse_meta(meta_json: &str, file: &Path) -> Result<ModelMeta, ModelError> {
    #[derive(Deserialize)]
    struct Version {
        format_version: u32,
    }
    let v: Version =
        serde_json::from_str(meta_json).map_err(|e| invalid(file, format!("metadata: {e}")))?;
    if v.format_version != FORMAT_VERSION {
        return Err(ModelError::Version {
            file: file.to_owned(),
            found: v.format_version,
        });
    }
    let meta: ModelMeta =
        serde_json::from_str(meta_json).map_err(|e| invalid(file, format!("metadata: {e}")))?;
    if meta.classes.len() != meta.num_classes {
        return Err(invalid(
            file,
            format!(
                "{} class entries for {} classes",
                meta.classes.len(),
                meta.num_classes
            ),
        ));
    }
    Ok(meta)
}

/// Class `i`'s GMM from its three tensors (weights k, means k x D, precisions_cholesky
/// k x D x D), or `None` when the metadata says it has none.
fn read_class_gmm(
    tensors: &SafeTensors,
    meta: &ModelMeta,
    i: usize,
    file: &Path,
) -> Result<Option<Gmm>, ModelError> {
    if !meta.classes[i].has_gmm {
        return Ok(None);
    }
    let d = meta.dim;
    let (ws, w) = read_f64_tensor(tensors, i, "weights", 1, file)?;
    let (ms, m) = read_f64_tensor(tensors, i, "means", 2, file)?;
    let (ps, p) = read_f64_tensor(tensors, i, "precisions_cholesky", 3, file)?;
    let k = ws[0];
    if ms != [k, d] || ps != [k, d, d] {
        return Err(invalid(
            file,
            format!("class {i}: shapes {ws:?} {ms:?} {ps:?} do not fit k = {k}, D = {d}"),
        ));
    }
    let g = Gmm::new(d, w, m, p).map_err(|e| invalid(file, format!("class {i}: {e}")))?;
    Ok(Some(g))
}

/// Tensor `class_{i}.{suffix}`: its shape and values, which must be f64 of `rank`.
fn read_f64_tensor(
    tensors: &SafeTensors,
    i: usize,
    suffix: &str,
    rank: usize,
    file: &Path,
) -> Result<(Vec<usize>, Vec<f64>), ModelError> {
    let name = format!("class_{i}.{suffix}");
    let t = tensors.tensor(&name).map_err(|_| {
        invalid(
            file,
            format!("class {i} has a GMM but no tensor \"{name}\""),
        )
    })?;
    if t.dtype() != Dtype::F64 || t.shape().len() != rank {
        return Err(invalid(
            file,
            format!(
                "tensor \"{name}\": expected f64 of rank {rank}, got {:?} {:?}",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    let values = t
        .data()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    Ok((t.shape().to_vec(), values))
}

/// The tensors a model holds: the three of each class with a GMM.
fn expected_tensors(meta: &ModelMeta) -> Vec<String> {
    (0..meta.num_classes)
        .filter(|&i| meta.classes[i].has_gmm)
        .flat_map(|i| ["weights", "means", "precisions_cholesky"].map(|s| format!("class_{i}.{s}")))
        .collect()
}

/// Refuses any tensor other than the three of each class with a GMM.
fn reject_unexpected_tensors(
    tensors: &SafeTensors,
    meta: &ModelMeta,
    file: &Path,
) -> Result<(), ModelError> {
    let expected = expected_tensors(meta);
    match tensors
        .names()
        .into_iter()
        .find(|n| !expected.iter().any(|e| e == n))
    {
        Some(extra) => Err(invalid(file, format!("unexpected tensor \"{extra}\""))),
        None => Ok(()),
    }
}

/// Whether a loaded file's content hash was checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Integrity {
    /// The stored hash matched the content.
    Verified,
    /// The file has none (written before gmmdet recorded one): corruption goes undetected.
    NoHash,
}

fn warn_if_unhashed(integrity: Integrity, file: &Path) {
    if integrity == Integrity::NoHash {
        tracing::warn!(
            "{}: model has no content hash, so corruption cannot be detected; `gmmdet rehash` \
             adds one",
            file.display()
        );
    }
}

fn hash_of(meta_json: &str, buffers: &[(String, Vec<usize>, Vec<u8>)]) -> String {
    content_hash(
        meta_json,
        buffers.iter().map(|(name, shape, data)| {
            (name.as_str(), Dtype::F64, shape.as_slice(), data.as_slice())
        }),
    )
}

/// Compares the stored hash with the content's; a file without one (written before hashes
/// existed) is [`Integrity::NoHash`], so models already in the field keep working.
fn verify_content_hash(
    meta_json: &str,
    stored: Option<&String>,
    tensors: &SafeTensors,
    file: &Path,
) -> Result<Integrity, ModelError> {
    let Some(stored) = stored else {
        return Ok(Integrity::NoHash);
    };
    let views = tensors.tensors();
    let computed = content_hash(
        meta_json,
        views
            .iter()
            .map(|(name, t)| (name.as_str(), t.dtype(), t.shape(), t.data())),
    );
    // Exact string comparison: an upper-case or padded digit is a changed byte too.
    if *stored != computed {
        return Err(ModelError::HashMismatch {
            file: file.to_owned(),
            stored: stored.clone(),
            computed,
        });
    }
    Ok(Integrity::Verified)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn tiny_model() -> Model {
        // Softmax head, D = 3, two known classes; class 1 has no GMM.
        let g = Gmm::new(
            3,
            vec![0.25, 0.75],
            vec![5.0, -5.0, -5.0, 4.0, -4.0, -6.0],
            vec![
                1.0, 0.2, 0.0, 0.0, 2.0, 0.1, 0.0, 0.0, 0.5, //
                0.7, 0.0, 0.3, 0.0, 1.1, 0.0, 0.0, 0.0, 0.9,
            ],
        )
        .unwrap();
        let info = |has| ClassInfo {
            name: None,
            has_gmm: has,
            n_correct: Some(10),
            n_fit: Some(if has { 8 } else { 0 }),
            fit_set: Some(if has {
                FitSetRule::Thresholds
            } else {
                FitSetRule::TooFew
            }),
        };
        let meta = ModelMeta {
            format_version: FORMAT_VERSION,
            head: Head::Softmax,
            dim: 3,
            num_classes: 2,
            classes: vec![info(true), info(false)],
            components: Some(2),
            fit: None,
            selection: vec![],
            threshold: Some(-12.5),
            producer: "test".into(),
        };
        Model::new(meta, vec![Some(g), None]).unwrap()
    }

    #[test]
    fn round_trip_is_exact() {
        let m = tiny_model();
        let back = Model::from_bytes(&m.to_bytes(), Path::new("m")).unwrap();
        assert_eq!(back, m);
        let x = [4.2, -4.9, -5.3];
        assert_eq!(back.max_log_likelihood(&x), m.max_log_likelihood(&x));
        assert_eq!(m.max_log_likelihood(&x).1, 0);
    }

    #[test]
    fn every_truncation_is_refused_without_panic() {
        let bytes = tiny_model().to_bytes();
        for len in 0..bytes.len() {
            assert!(
                Model::from_bytes(&bytes[..len], Path::new("m")).is_err(),
                "length {len}"
            );
        }
    }

    #[test]
    fn flipped_bytes_never_panic_and_bad_values_are_caught() {
        let bytes = tiny_model().to_bytes();
        for i in 0..bytes.len() {
            for flip in [0x01u8, 0x80, 0xff] {
                let mut b = bytes.clone();
                b[i] ^= flip;
                let _ = Model::from_bytes(&b, Path::new("m"));
            }
        }
        // Overwrite the first weight with NaN in a file without a hash (which would refuse it
        // first): validation refuses it by name.
        let mut b = without_hash(&tiny_model().to_bytes());
        let header_len = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        let (_, meta) = SafeTensors::read_metadata(&b).unwrap();
        let off = meta.tensors()["class_0.weights"].data_offsets.0;
        b[8 + header_len + off..8 + header_len + off + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        let e = Model::from_bytes(&b, Path::new("m.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("class 0") && e.contains("weights"), "{e}");
    }

    /// The same file as written before content hashes existed.
    fn without_hash(bytes: &[u8]) -> Vec<u8> {
        let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
        let mut metadata = header.metadata().clone().unwrap();
        assert!(metadata.remove(HASH_KEY).is_some());
        safetensors::serialize(
            SafeTensors::deserialize(bytes).unwrap().tensors(),
            Some(metadata),
        )
        .unwrap()
    }

    #[test]
    fn every_flipped_byte_is_refused_naming_the_file() {
        let bytes = tiny_model().to_bytes();
        let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&bytes[8..8 + header_len]).unwrap();
        // The gmmdet metadata as it sits in the header: a JSON-escaped string value.
        let escaped = serde_json::to_string(tiny_model().meta()).unwrap();
        let escaped = serde_json::to_string(&escaped).unwrap();
        let meta_at = 8 + header.find(&escaped).expect("metadata in the header");
        let meta_region = meta_at + 1..meta_at + escaped.len() - 1;
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x01;
            let Err(e) = Model::from_bytes(&b, Path::new("m.safetensors")) else {
                panic!(
                    "byte {i} flipped: loads ({:?})",
                    String::from_utf8_lossy(
                        &bytes[i.saturating_sub(20)..(i + 20).min(bytes.len())]
                    )
                );
            };
            assert!(
                e.to_string().starts_with("m.safetensors: "),
                "byte {i}: {e}"
            );
            // Tensor data: the hash catches it, whatever the value became. Metadata: the hash,
            // unless the flip broke the header's JSON around it (an escaped quote, say).
            let caught_by_hash = matches!(e, ModelError::HashMismatch { .. });
            if i >= 8 + header_len {
                assert!(caught_by_hash, "byte {i}: {e}");
            }
            if meta_region.contains(&i) {
                assert!(
                    caught_by_hash || matches!(e, ModelError::Container { .. }),
                    "byte {i}: {e}"
                );
            }
        }
    }

    #[test]
    fn files_without_a_hash_load_and_gain_one_when_written() {
        let m = tiny_model();
        let old = without_hash(&m.to_bytes());
        let (back, integrity) = Model::from_bytes_checked(&old, Path::new("m")).unwrap();
        assert_eq!((&back, integrity), (&m, Integrity::NoHash));
        let (_, integrity) = Model::from_bytes_checked(&m.to_bytes(), Path::new("m")).unwrap();
        assert_eq!(integrity, Integrity::Verified);
        let (_, header) = SafeTensors::read_metadata(&back.to_bytes()).unwrap();
        assert!(header.metadata().as_ref().unwrap().contains_key(HASH_KEY));
    }

    #[test]
    fn foreign_and_future_files_are_refused() {
        let data = vec![0u8; 8];
        let view = safetensors::tensor::TensorView::new(Dtype::F64, vec![1], &data).unwrap();
        let foreign = safetensors::serialize([("x", view.clone())], None).unwrap();
        let e = Model::from_bytes(&foreign, Path::new("f"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a gmmdet model"), "{e}");
        let mut meta = serde_json::to_value(tiny_model().meta()).unwrap();
        meta["format_version"] = 99.into();
        let future = safetensors::serialize(
            [("x", view)],
            Some(HashMap::from([(META_KEY.to_string(), meta.to_string())])),
        )
        .unwrap();
        let e = Model::from_bytes(&future, Path::new("f")).unwrap_err();
        assert!(matches!(e, ModelError::Version { found: 99, .. }), "{e}");
        let e = Model::from_bytes(b"hello world, not a model", Path::new("f")).unwrap_err();
        assert!(matches!(e, ModelError::Container { .. }), "{e}");
    }
}
