//! `gmmdet_scorer_*`: a model scored in this process with `gmmdet serve`'s kernel and policy
//! ([`gmmdet_core::Scorer`], then [`Verdict::set_predicted`] per row as the service does from the
//! detector's labels).

use std::cell::UnsafeCell;
use std::ffi::c_char;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_ipc::control::ServedModel;

use crate::args::{self, span};
use crate::handle::{self, Handle};
use crate::status::{gmmdet_status, guard, Error, GMMDET_OK};

/// `gmmdet_model_info`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
#[allow(non_camel_case_types)]
pub struct gmmdet_model_info {
    pub logit_dim: u32,
    pub head: u32,
    pub num_classes: u32,
    pub has_threshold: u32,
    pub threshold: f32,
    pub reserved: u32,
    pub model_id: u64,
}

/// An open scorer: any thread may use it, one at a time (`in_use`, never a lock).
// repr(C): the magic at offset 0 in every kind of handle, so that checking a handle of another
// kind passed here reads only that handle's first word, never past its end.
#[repr(C)]
#[allow(non_camel_case_types)]
pub struct gmmdet_scorer {
    magic: AtomicU64,
    in_use: AtomicBool,
    info: gmmdet_model_info,
    /// Reached only by the thread that set `in_use`.
    scorer: UnsafeCell<Scorer>,
}

// The header lets a scorer move between threads, so what it holds must be Send.
const _: () = {
    const fn send<T: Send>() {}
    send::<Scorer>();
};

impl Handle for gmmdet_scorer {
    const MAGIC: u64 = u64::from_le_bytes(*b"gmmdSCR1");
    const KIND: &'static str = "scorer";
    fn magic(&self) -> &AtomicU64 {
        &self.magic
    }
}

/// Holds a scorer's `in_use` flag for one call.
struct InUse<'a>(&'a AtomicBool);

impl<'a> InUse<'a> {
    fn take(flag: &'a AtomicBool) -> Result<Self, Error> {
        flag.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
            .map(|_| InUse(flag))
            .map_err(|_| {
                Error::Thread(
                    "this scorer is in use by another thread; give each thread its own".into(),
                )
            })
    }
}

impl Drop for InUse<'_> {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

fn info_of(model: &Model, model_id: u64) -> gmmdet_model_info {
    model_info(&ServedModel::of(model), model_id)
}

/// What a model (in process, or served: `gmmdet_served_model`) is, as C sees it.
pub(crate) fn model_info(m: &ServedModel, model_id: u64) -> gmmdet_model_info {
    gmmdet_model_info {
        logit_dim: m.logit_dim,
        head: m.head,
        num_classes: m.num_classes,
        has_threshold: m.threshold.is_some() as u32,
        // As the scorer compares: the f64 threshold rounded to f32.
        threshold: m.threshold.map_or(f32::NEG_INFINITY, |t| t as f32),
        reserved: 0,
        model_id,
    }
}

/// # Safety
/// `model_path` is NULL or a NUL-terminated string; `out` NULL or a writable pointer.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_scorer_open(
    model_path: *const c_char,
    out: *mut *mut gmmdet_scorer,
) -> gmmdet_status {
    guard("gmmdet_scorer_open", || {
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = std::ptr::null_mut();
        // SAFETY: as this function's contract.
        let path = unsafe { args::path(model_path, "model_path") }?;
        let (model, model_id) = Model::load_with_id(path)?;
        let scorer = Scorer::new(&model).map_err(|e| Error::Model(e.to_string()))?;
        *out = handle::into_raw(gmmdet_scorer {
            magic: AtomicU64::new(gmmdet_scorer::MAGIC),
            in_use: AtomicBool::new(false),
            info: info_of(&model, model_id),
            scorer: UnsafeCell::new(scorer),
        });
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `scorer` is NULL or a handle from [`gmmdet_scorer_open`]; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_scorer_info(
    scorer: *const gmmdet_scorer,
    out: *mut gmmdet_model_info,
) -> gmmdet_status {
    guard("gmmdet_scorer_info", || {
        // SAFETY: as this function's contract.
        let h = unsafe { handle::live(scorer, "scorer") }?;
        // SAFETY: as this function's contract.
        *unsafe { args::out(out, "out") }? = h.info;
        Ok(GMMDET_OK)
    })
}

/// The caller's buffers of one score call, checked.
struct Buffers<'a> {
    logits: &'a [f32],
    labels: Option<&'a [u32]>,
    records: &'a mut [Verdict],
    per_class: Option<&'a mut [f32]>,
}

/// # Safety
/// `scorer` is NULL or a handle from [`gmmdet_scorer_open`]; each buffer NULL or holding the
/// elements its length (or `num_detections`, `logit_dim`) says, the outputs writable and
/// touched by nothing else during the call.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn gmmdet_scorer_score(
    scorer: *mut gmmdet_scorer,
    logits: *const f32,
    num_detections: u32,
    logit_dim: u32,
    labels: *const u32,
    records: *mut Verdict,
    records_len: usize,
    per_class: *mut f32,
    per_class_len: usize,
) -> gmmdet_status {
    guard("gmmdet_scorer_score", || {
        // SAFETY: as this function's contract.
        let h = unsafe { handle::live(scorer.cast_const(), "scorer") }?;
        let _turn = InUse::take(&h.in_use)?;
        let n = args::detections(num_detections)?;
        if logit_dim != h.info.logit_dim {
            return Err(Error::Argument(format!(
                "logit_dim {logit_dim} is not the model's ({})",
                h.info.logit_dim
            )));
        }
        // SAFETY: as this function's contract.
        let b = unsafe {
            buffers(
                n,
                logit_dim as usize,
                h.info.num_classes as usize,
                (logits, labels),
                (records, records_len),
                (per_class, per_class_len),
            )
        }?;
        // SAFETY: `_turn` holds `in_use`, so this thread alone reaches the scorer until it drops.
        let s = unsafe { &mut *h.scorer.get() };
        s.score(b.logits, b.records, b.per_class)
            .map_err(|e| Error::Size(e.to_string()))?;
        if let Some(labels) = b.labels {
            for (v, &label) in b.records.iter_mut().zip(labels) {
                v.set_predicted(label);
            }
        }
        Ok(GMMDET_OK)
    })
}

/// Checks and borrows the buffers of [`gmmdet_scorer_score`].
///
/// # Safety
/// As [`gmmdet_scorer_score`].
unsafe fn buffers<'a>(
    n: usize,
    d: usize,
    classes: usize,
    (logits, labels): (*const f32, *const u32),
    (records, records_len): (*mut Verdict, usize),
    (per_class, per_class_len): (*mut f32, usize),
) -> Result<Buffers<'a>, Error> {
    if records_len != n {
        return Err(Error::Size(format!(
            "records_len {records_len}: num_detections is {n}"
        )));
    }
    // SAFETY: as this function's contract: n x d readable logits.
    let logits = unsafe { args::slice(logits, n * d, "logits") }?;
    let labels = match labels.is_null() {
        true => None,
        // SAFETY: as this function's contract: n readable labels.
        false => Some(unsafe { args::slice(labels, n, "labels") }?),
    };
    // SAFETY: as this function's contract: records_len (checked: n) writable records.
    let records = unsafe { args::slice_mut(records, n, "records") }?;
    let per_class = match (per_class.is_null(), per_class_len) {
        (true, 0) => None,
        (true, len) => {
            return Err(Error::Size(format!(
                "per_class is NULL but per_class_len is {len}"
            )))
        }
        (false, len) if len != n * classes => {
            return Err(Error::Size(format!(
                "per_class_len {len}: {n} detections x {classes} classes need {}",
                n * classes
            )))
        }
        // SAFETY: as this function's contract: per_class_len (checked) writable floats.
        (false, len) => Some(unsafe { args::slice_mut(per_class, len, "per_class") }?),
    };
    let per_class_span = span("per_class", per_class.as_deref().unwrap_or(&[]));
    args::disjoint(
        &[span("records", records), per_class_span],
        &[
            span("logits", logits),
            span("labels", labels.unwrap_or(&[])),
        ],
    )?;
    Ok(Buffers {
        logits,
        labels,
        records,
        per_class,
    })
}

/// # Safety
/// `scorer` is NULL or points to a pointer that is NULL or a handle from
/// [`gmmdet_scorer_open`].
#[no_mangle]
pub unsafe extern "C" fn gmmdet_scorer_close(scorer: *mut *mut gmmdet_scorer) -> gmmdet_status {
    guard("gmmdet_scorer_close", || {
        // Refused while another thread scores; the flag stays set until the handle is freed.
        let idle = |h: &gmmdet_scorer| InUse::take(&h.in_use).map(std::mem::forget);
        // SAFETY: as this function's contract.
        unsafe { handle::close(scorer, "scorer", idle) }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::status::GMMDET_ERR_THREAD;

    /// A scorer held by one thread (its flag set, as during a score call) refuses to close,
    /// and closes once released.
    #[test]
    fn a_scorer_in_use_refuses_to_close() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        gmmdet_core::random_model(2, 1, 3).save(&path).unwrap();
        let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
        let mut s = std::ptr::null_mut();
        // SAFETY: a valid path and out pointer; then the live handle, closed once.
        unsafe {
            assert_eq!(gmmdet_scorer_open(c.as_ptr(), &mut s), GMMDET_OK);
            let turn = InUse::take(&(*s).in_use).unwrap();
            assert_eq!(gmmdet_scorer_close(&mut s), GMMDET_ERR_THREAD);
            assert!(!s.is_null());
            drop(turn);
            assert_eq!(gmmdet_scorer_close(&mut s), GMMDET_OK);
            assert!(s.is_null());
        }
    }
}
