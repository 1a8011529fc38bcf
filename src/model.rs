//! The model file: safetensors (numpy-readable) holding, for every known class that has a GMM,
//!
//! - `class_{i}.weights`              f64 `[k]`
//! - `class_{i}.means`                f64 `[k, D]`
//! - `class_{i}.precisions_cholesky`  f64 `[k, D, D]`, upper triangular (scikit-learn's layout)
//!
//! and, under the safetensors metadata key `gmmdet`, a JSON [`ModelMeta`]. Loading validates every
//! field and tensor and refuses anything else; f64 on disk so a round trip scores identically.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::gmm::{EmSettings, Gmm};
use crate::output::{OutputError, OutputFile};

/// Bumped on any change a reader of the previous version would misread.
pub const FORMAT_VERSION: u32 = 1;
const META_KEY: &str = "gmmdet";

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

/// Which detections a class GMM was fitted on (REFERENCE.md, "Fitting").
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
    #[error(transparent)]
    Output(#[from] OutputError),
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

    pub fn to_bytes(&self) -> Vec<u8> {
        let bytes_of = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let d = self.meta.dim;
        let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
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
        let views = buffers.iter().map(|(name, shape, data)| {
            let view = safetensors::tensor::TensorView::new(Dtype::F64, shape.clone(), data)
                .expect("shape matches data by construction");
            (name.clone(), view)
        });
        let meta = serde_json::to_string(&self.meta).expect("metadata serialises");
        safetensors::serialize(views, Some(HashMap::from([(META_KEY.to_string(), meta)])))
            .expect("a few small tensors always fit a safetensors header")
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

    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            file: path.to_owned(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses and validates; `file` only names the source in errors.
    pub fn from_bytes(bytes: &[u8], file: &Path) -> Result<Self, ModelError> {
        let invalid = |message: String| ModelError::Invalid {
            file: file.to_owned(),
            message,
        };
        let container = |e: safetensors::SafeTensorError| ModelError::Container {
            file: file.to_owned(),
            message: e.to_string(),
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(container)?;
        let tensors = SafeTensors::deserialize(bytes).map_err(container)?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .ok_or_else(|| {
                invalid(format!(
                    "no \"{META_KEY}\" metadata: a safetensors file, but not a gmmdet model"
                ))
            })?;
        // Read the version alone first, so a newer file gets a version error, not a field error.
        #[derive(Deserialize)]
        struct Version {
            format_version: u32,
        }
        let v: Version =
            serde_json::from_str(meta_json).map_err(|e| invalid(format!("metadata: {e}")))?;
        if v.format_version != FORMAT_VERSION {
            return Err(ModelError::Version {
                file: file.to_owned(),
                found: v.format_version,
            });
        }
        let meta: ModelMeta =
            serde_json::from_str(meta_json).map_err(|e| invalid(format!("metadata: {e}")))?;
        if meta.classes.len() != meta.num_classes {
            return Err(invalid(format!(
                "{} class entries for {} classes",
                meta.classes.len(),
                meta.num_classes
            )));
        }
        let d = meta.dim;
        let mut expected_names = Vec::new();
        let mut gmms = Vec::with_capacity(meta.num_classes);
        for (i, info) in meta.classes.iter().enumerate() {
            if !info.has_gmm {
                gmms.push(None);
                continue;
            }
            let read = |suffix: &str, rank: usize| -> Result<(Vec<usize>, Vec<f64>), ModelError> {
                let name = format!("class_{i}.{suffix}");
                let t = tensors.tensor(&name).map_err(|_| {
                    invalid(format!("class {i} has a GMM but no tensor \"{name}\""))
                })?;
                if t.dtype() != Dtype::F64 || t.shape().len() != rank {
                    return Err(invalid(format!(
                        "tensor \"{name}\": expected f64 of rank {rank}, got {:?} {:?}",
                        t.dtype(),
                        t.shape()
                    )));
                }
                let values = t
                    .data()
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect();
                Ok((t.shape().to_vec(), values))
            };
            let (ws, w) = read("weights", 1)?;
            let (ms, m) = read("means", 2)?;
            let (ps, p) = read("precisions_cholesky", 3)?;
            let k = ws[0];
            if ms != [k, d] || ps != [k, d, d] {
                return Err(invalid(format!(
                    "class {i}: shapes {ws:?} {ms:?} {ps:?} do not fit k = {k}, D = {d}"
                )));
            }
            let g = Gmm::new(d, w, m, p).map_err(|e| invalid(format!("class {i}: {e}")))?;
            gmms.push(Some(g));
            expected_names.extend(
                ["weights", "means", "precisions_cholesky"].map(|s| format!("class_{i}.{s}")),
            );
        }
        if let Some(extra) = tensors
            .names()
            .into_iter()
            .find(|n| !expected_names.iter().any(|e| e == n))
        {
            return Err(invalid(format!("unexpected tensor \"{extra}\"")));
        }
        Model::new(meta, gmms).map_err(invalid)
    }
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
        // Overwrite the first weight with NaN: refused by name.
        let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let m = tiny_model();
        let mut b = m.to_bytes();
        let (_, meta) = SafeTensors::read_metadata(&b).unwrap();
        let off = meta.tensors()["class_0.weights"].data_offsets.0;
        b[8 + header_len + off..8 + header_len + off + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        let e = Model::from_bytes(&b, Path::new("m.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("class 0") && e.contains("weights"), "{e}");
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
