//! `gmmdet_publisher_*`: a detector's logit publisher, with its loans held in fixed slots.

use std::cell::UnsafeCell;
use std::ffi::c_char;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use gmmdet_ipc::schema::DetectionMeta;
use gmmdet_ipc::{DetectorPublisher, LoanedFrame, SignalPolicy};

use crate::args;
use crate::handle::{self, Handle, Owner, Slots};
use crate::qos::{gmmdet_qos, qos_arg};
use crate::status::{gmmdet_status, guard, Error, GMMDET_OK, GMMDET_TIMEOUT};

/// iceoryx2's `publisher_max_loaned_samples` default, which gmmdet keeps.
pub const MAX_LOANS: usize = 2;

/// `gmmdet_loan`: a loaned sample's views and the token that names it.
#[repr(C)]
#[derive(Debug)]
#[allow(non_camel_case_types)]
pub struct gmmdet_loan {
    pub metas: *mut DetectionMeta,
    pub logits: *mut f32,
    pub num_detections: u32,
    pub logit_dim: u32,
    pub token: u64,
}

impl gmmdet_loan {
    const EMPTY: Self = Self {
        metas: std::ptr::null_mut(),
        logits: std::ptr::null_mut(),
        num_detections: 0,
        logit_dim: 0,
        token: 0,
    };
}

/// An open publisher. Only the owning thread reaches `state`.
// repr(C): the magic at offset 0 in every kind of handle, so that checking a handle of another
// kind passed here reads only that handle's first word, never past its end.
#[repr(C)]
#[allow(non_camel_case_types)]
pub struct gmmdet_publisher {
    magic: AtomicU64,
    owner: Owner,
    state: UnsafeCell<State>,
}

struct State {
    /// Declared first: loans go back before the port is dropped.
    loans: Slots<LoanedFrame, MAX_LOANS>,
    port: DetectorPublisher,
}

impl Handle for gmmdet_publisher {
    const MAGIC: u64 = u64::from_le_bytes(*b"gmmdPUB1");
    const KIND: &'static str = "publisher";
    fn magic(&self) -> &AtomicU64 {
        &self.magic
    }
}

impl gmmdet_publisher {
    /// This thread's access to the state.
    ///
    /// # Safety
    /// `self` came from [`live`], so it is a live publisher.
    #[allow(clippy::mut_from_ref)]
    unsafe fn state(&self) -> Result<&mut State, Error> {
        self.owner.check(Self::KIND)?;
        // SAFETY: only the owning thread gets here, and each entry point takes this reference
        // once and drops it before returning, so no other reference to the state exists.
        Ok(unsafe { &mut *self.state.get() })
    }
}

/// The live publisher `p` on its own thread.
///
/// # Safety
/// As [`handle::live`].
unsafe fn live<'a>(p: *const gmmdet_publisher) -> Result<&'a mut State, Error> {
    // SAFETY: as this function's contract.
    let h = unsafe { handle::live(p, "publisher") }?;
    // SAFETY: `h` is live.
    unsafe { h.state() }
}

/// # Safety
/// `service` is NULL or a NUL-terminated string; `qos` NULL or a readable `gmmdet_qos`; `out`
/// NULL or a writable pointer.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_open(
    service: *const c_char,
    detector_id: u64,
    logit_dim: u32,
    head: u32,
    qos: *const gmmdet_qos,
    out: *mut *mut gmmdet_publisher,
) -> gmmdet_status {
    guard("gmmdet_publisher_open", || {
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = std::ptr::null_mut();
        // SAFETY: as this function's contract.
        let service = unsafe { args::service(service) }?;
        let logit_dim = args::logit_dim(logit_dim)?;
        let head = args::head(head)?;
        // SAFETY: as this function's contract.
        let qos = unsafe { qos_arg(qos) }?;
        crate::quiet_iceoryx_once();
        let port = DetectorPublisher::open(
            service,
            detector_id,
            head,
            logit_dim,
            qos,
            SignalPolicy::LeaveToHost,
        )?;
        *out = handle::into_raw(gmmdet_publisher {
            magic: AtomicU64::new(gmmdet_publisher::MAGIC),
            owner: Owner::here(),
            state: UnsafeCell::new(State {
                loans: Slots::new(),
                port,
            }),
        });
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `publisher` is NULL or a handle from [`gmmdet_publisher_open`]; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_loan(
    publisher: *mut gmmdet_publisher,
    num_detections: u32,
    out: *mut gmmdet_loan,
) -> gmmdet_status {
    guard("gmmdet_publisher_loan", || {
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = gmmdet_loan::EMPTY;
        // SAFETY: as this function's contract.
        let st = unsafe { live(publisher) }?;
        let n = args::detections(num_detections)?;
        if st.loans.is_full() {
            return Err(too_many_loans());
        }
        let frame = st.port.loan(n)?;
        let (token, frame) = st.loans.insert(frame);
        let (metas, logits) = frame.parts_mut();
        // Empty views are NULL (no dangling pointer reaches C).
        let (metas, logits) = match n {
            0 => (std::ptr::null_mut(), std::ptr::null_mut()),
            _ => (metas.as_mut_ptr(), logits.as_mut_ptr()),
        };
        *out = gmmdet_loan {
            metas,
            logits,
            num_detections,
            logit_dim: st.port.logit_dim(),
            token,
        };
        Ok(GMMDET_OK)
    })
}

fn too_many_loans() -> Error {
    Error::Limit(format!(
        "{MAX_LOANS} loans are outstanding: send or discard one first"
    ))
}

/// Takes the loan `*loan` names out of its slot and zeroes `*loan`. A token that names no
/// loan of this publisher leaves `*loan` as it was (it may be another publisher's, still live).
fn take_loan(st: &mut State, loan: &mut gmmdet_loan) -> Result<LoanedFrame, Error> {
    let token = loan.token;
    let frame = st.loans.take(token).ok_or_else(|| {
        Error::Handle(format!(
            "loan token {token:#x} is not an outstanding loan of this publisher (sent, discarded, copied, or another publisher's)"
        ))
    })?;
    *loan = gmmdet_loan::EMPTY;
    Ok(frame)
}

/// # Safety
/// `publisher` is NULL or a handle from [`gmmdet_publisher_open`]; `loan` NULL or a writable
/// `gmmdet_loan`; `subscribers` NULL or a writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_send(
    publisher: *mut gmmdet_publisher,
    loan: *mut gmmdet_loan,
    frame_id: u64,
    capture_ns: u64,
    subscribers: *mut u32,
) -> gmmdet_status {
    guard("gmmdet_publisher_send", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(publisher) }?;
        // SAFETY: as this function's contract.
        let loan = unsafe { args::out(loan, "loan") }?;
        // The loan first: once it names one of this publisher's loans, it is consumed whatever
        // fails next (gmmdet.h).
        let frame = take_loan(st, loan)?;
        // SAFETY: as this function's contract.
        let subscribers = unsafe { args::out_opt(subscribers, "subscribers") }?;
        let heard = st.port.send(frame, frame_id, capture_ns)?;
        if let Some(s) = subscribers {
            *s = u32::try_from(heard).unwrap_or(u32::MAX);
        }
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// As [`gmmdet_publisher_send`].
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_discard(
    publisher: *mut gmmdet_publisher,
    loan: *mut gmmdet_loan,
) -> gmmdet_status {
    guard("gmmdet_publisher_discard", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(publisher) }?;
        // SAFETY: as this function's contract.
        let loan = unsafe { args::out(loan, "loan") }?;
        drop(take_loan(st, loan)?);
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `publisher` as [`gmmdet_publisher_send`]; `metas` NULL or `num_detections` readable
/// records; `logits` NULL or `logits_len` readable floats; `subscribers` NULL or writable.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn gmmdet_publisher_publish(
    publisher: *mut gmmdet_publisher,
    frame_id: u64,
    capture_ns: u64,
    num_detections: u32,
    metas: *const DetectionMeta,
    logits: *const f32,
    logits_len: usize,
    subscribers: *mut u32,
) -> gmmdet_status {
    guard("gmmdet_publisher_publish", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(publisher) }?;
        let n = args::detections(num_detections)?;
        let d = st.port.logit_dim() as usize;
        if logits_len != n * d {
            return Err(Error::Size(format!(
                "logits_len {logits_len}: {n} detections x logit_dim {d} need {}",
                n * d
            )));
        }
        // SAFETY: as this function's contract.
        let metas = unsafe { args::slice(metas, n, "metas") }?;
        // SAFETY: as this function's contract.
        let logits = unsafe { args::slice(logits, logits_len, "logits") }?;
        // SAFETY: as this function's contract.
        let subscribers = unsafe { args::out_opt(subscribers, "subscribers") }?;
        if st.loans.is_full() {
            return Err(too_many_loans());
        }
        let mut frame = st.port.loan(n)?;
        let (m, l) = frame.parts_mut();
        m.copy_from_slice(metas);
        l.copy_from_slice(logits);
        let heard = st.port.send(frame, frame_id, capture_ns)?;
        if let Some(s) = subscribers {
            *s = u32::try_from(heard).unwrap_or(u32::MAX);
        }
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `publisher` as [`gmmdet_publisher_send`]; `out` NULL or a writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_scorers(
    publisher: *const gmmdet_publisher,
    out: *mut u32,
) -> gmmdet_status {
    guard("gmmdet_publisher_scorers", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(publisher) }?;
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = u32::try_from(st.port.scorers()).unwrap_or(u32::MAX);
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `publisher` as [`gmmdet_publisher_send`].
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_wait_for_scorer(
    publisher: *const gmmdet_publisher,
    timeout_ns: u64,
) -> gmmdet_status {
    guard("gmmdet_publisher_wait_for_scorer", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(publisher) }?;
        Ok(
            if st.port.wait_for_scorer(Duration::from_nanos(timeout_ns)) {
                GMMDET_OK
            } else {
                GMMDET_TIMEOUT
            },
        )
    })
}

/// # Safety
/// `publisher` is NULL or points to a pointer that is NULL or a handle from
/// [`gmmdet_publisher_open`].
#[no_mangle]
pub unsafe extern "C" fn gmmdet_publisher_close(
    publisher: *mut *mut gmmdet_publisher,
) -> gmmdet_status {
    guard("gmmdet_publisher_close", || {
        let give_back_loans = |h: &gmmdet_publisher| {
            // SAFETY: `h` is live (checked by `close`); the loans go back before the port.
            unsafe { h.state() }?.loans.clear();
            Ok(())
        };
        // SAFETY: as this function's contract.
        unsafe { handle::close(publisher, "publisher", give_back_loans) }
    })
}
