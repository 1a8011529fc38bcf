//! `gmmdet_subscriber_*`: a verdict subscriber, with its views held in fixed slots.

use std::cell::UnsafeCell;
use std::ffi::c_char;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use gmmdet_ipc::schema::{Verdict, VerdictBatchHeader};
use gmmdet_ipc::{Received, SignalPolicy, VerdictBatch, VerdictSubscriber};

use crate::args;
use crate::handle::{self, Handle, Owner, Slots};
use crate::qos::{gmmdet_qos, qos_arg};
use crate::status::{gmmdet_status, guard, Error, GMMDET_INTERRUPTED, GMMDET_OK, GMMDET_TIMEOUT};

/// iceoryx2's `subscriber_max_borrowed_samples` default, which gmmdet keeps.
pub const MAX_VIEWS: usize = 2;

/// `gmmdet_verdict_view`: a received batch in shared memory and the token that names it.
#[repr(C)]
#[derive(Debug)]
#[allow(non_camel_case_types)]
pub struct gmmdet_verdict_view {
    pub header: *const VerdictBatchHeader,
    pub records: *const Verdict,
    pub per_class: *const f32,
    pub num_detections: u32,
    pub num_classes: u32,
    pub token: u64,
}

impl gmmdet_verdict_view {
    const EMPTY: Self = Self {
        header: std::ptr::null(),
        records: std::ptr::null(),
        per_class: std::ptr::null(),
        num_detections: 0,
        num_classes: 0,
        token: 0,
    };
}

/// `gmmdet_loss_counters`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
#[allow(non_camel_case_types)]
pub struct gmmdet_loss_counters {
    pub lost_frames: u64,
    pub lost_batches: u64,
    pub scorer_restarts: u64,
    pub detector_restarts: u64,
    pub rejected_batches: u64,
}

/// An open subscriber. Only the owning thread reaches `state`.
// repr(C): the magic at offset 0 in every kind of handle, so that checking a handle of another
// kind passed here reads only that handle's first word, never past its end.
#[repr(C)]
#[allow(non_camel_case_types)]
pub struct gmmdet_subscriber {
    magic: AtomicU64,
    owner: Owner,
    state: UnsafeCell<State>,
}

struct State {
    /// Declared first: views go back before the port is dropped.
    views: Slots<VerdictBatch, MAX_VIEWS>,
    port: VerdictSubscriber,
}

impl Handle for gmmdet_subscriber {
    const MAGIC: u64 = u64::from_le_bytes(*b"gmmdSUB1");
    const KIND: &'static str = "subscriber";
    fn magic(&self) -> &AtomicU64 {
        &self.magic
    }
}

impl gmmdet_subscriber {
    /// # Safety
    /// `self` came from [`handle::live`].
    #[allow(clippy::mut_from_ref)]
    unsafe fn state(&self) -> Result<&mut State, Error> {
        self.owner.check(Self::KIND)?;
        // SAFETY: only the owning thread gets here, and each entry point takes this reference
        // once and drops it before returning, so no other reference to the state exists.
        Ok(unsafe { &mut *self.state.get() })
    }
}

/// # Safety
/// As [`handle::live`].
unsafe fn live<'a>(p: *const gmmdet_subscriber) -> Result<&'a mut State, Error> {
    // SAFETY: as this function's contract.
    let h = unsafe { handle::live(p, "subscriber") }?;
    // SAFETY: `h` is live.
    unsafe { h.state() }
}

/// # Safety
/// `service` is NULL or a NUL-terminated string; `qos` NULL or a readable `gmmdet_qos`; `out`
/// NULL or a writable pointer.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_open(
    service: *const c_char,
    qos: *const gmmdet_qos,
    out: *mut *mut gmmdet_subscriber,
) -> gmmdet_status {
    guard("gmmdet_subscriber_open", || {
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = std::ptr::null_mut();
        // SAFETY: as this function's contract.
        let service = unsafe { args::service(service) }?;
        // SAFETY: as this function's contract.
        let qos = unsafe { qos_arg(qos) }?;
        crate::quiet_iceoryx_once();
        let port = VerdictSubscriber::open(service, qos, SignalPolicy::LeaveToHost)?;
        *out = handle::into_raw(gmmdet_subscriber {
            magic: AtomicU64::new(gmmdet_subscriber::MAGIC),
            owner: Owner::here(),
            state: UnsafeCell::new(State {
                views: Slots::new(),
                port,
            }),
        });
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `subscriber` is NULL or a handle from [`gmmdet_subscriber_open`]; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_wait(
    subscriber: *mut gmmdet_subscriber,
    timeout_ns: u64,
    out: *mut gmmdet_verdict_view,
) -> gmmdet_status {
    guard("gmmdet_subscriber_wait", || {
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = gmmdet_verdict_view::EMPTY;
        // SAFETY: as this function's contract.
        let st = unsafe { live(subscriber) }?;
        if st.views.is_full() {
            return Err(Error::Limit(format!(
                "{MAX_VIEWS} views are held: release one first"
            )));
        }
        let batch = match st.port.wait_for(Duration::from_nanos(timeout_ns))? {
            Received::Batch(b) => b,
            Received::Timeout => return Ok(GMMDET_TIMEOUT),
            Received::Interrupted => return Ok(GMMDET_INTERRUPTED),
        };
        let (token, batch) = st.views.insert(batch);
        *out = view_of(batch, token);
        Ok(GMMDET_OK)
    })
}

/// The C view of a held batch; empty arrays are NULL.
fn view_of(batch: &VerdictBatch, token: u64) -> gmmdet_verdict_view {
    let h = batch.header();
    let records = batch.verdicts();
    let per_class = batch.per_class().unwrap_or(&[]);
    gmmdet_verdict_view {
        header: h,
        records: if records.is_empty() {
            std::ptr::null()
        } else {
            records.as_ptr()
        },
        per_class: if per_class.is_empty() {
            std::ptr::null()
        } else {
            per_class.as_ptr()
        },
        num_detections: h.num_detections,
        num_classes: h.num_classes,
        token,
    }
}

/// # Safety
/// `subscriber` as [`gmmdet_subscriber_wait`]; `view` NULL or a writable view.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_release(
    subscriber: *mut gmmdet_subscriber,
    view: *mut gmmdet_verdict_view,
) -> gmmdet_status {
    guard("gmmdet_subscriber_release", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(subscriber) }?;
        // SAFETY: as this function's contract.
        let view = unsafe { args::out(view, "view") }?;
        // A token that names no view of this subscriber leaves `*view` as it was (it may be
        // another subscriber's, still held).
        let token = view.token;
        match st.views.take(token) {
            Some(batch) => {
                drop(batch);
                *view = gmmdet_verdict_view::EMPTY;
                Ok(GMMDET_OK)
            }
            None => Err(Error::Handle(format!(
                "view token {token:#x} is not a view held by this subscriber (released, copied, or another subscriber's)"
            ))),
        }
    })
}

/// # Safety
/// `subscriber` as [`gmmdet_subscriber_wait`]; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_counters(
    subscriber: *const gmmdet_subscriber,
    out: *mut gmmdet_loss_counters,
) -> gmmdet_status {
    guard("gmmdet_subscriber_counters", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(subscriber) }?;
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        let p = &st.port;
        *out = gmmdet_loss_counters {
            lost_frames: p.lost(),
            lost_batches: p.lost_batches(),
            scorer_restarts: p.scorer_restarts(),
            detector_restarts: p.detector_restarts(),
            rejected_batches: p.rejected_batches(),
        };
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `subscriber` as [`gmmdet_subscriber_wait`]; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_scorers(
    subscriber: *const gmmdet_subscriber,
    out: *mut u32,
) -> gmmdet_status {
    guard("gmmdet_subscriber_scorers", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(subscriber) }?;
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = u32::try_from(st.port.scorers()).unwrap_or(u32::MAX);
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `subscriber` as [`gmmdet_subscriber_wait`]; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_fd(
    subscriber: *const gmmdet_subscriber,
    out: *mut std::ffi::c_int,
) -> gmmdet_status {
    guard("gmmdet_subscriber_fd", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(subscriber) }?;
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        *out = std::os::fd::AsRawFd::as_raw_fd(&std::os::fd::AsFd::as_fd(&st.port));
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `subscriber` as [`gmmdet_subscriber_wait`].
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_clear_wakeups(
    subscriber: *const gmmdet_subscriber,
) -> gmmdet_status {
    guard("gmmdet_subscriber_clear_wakeups", || {
        // SAFETY: as this function's contract.
        let st = unsafe { live(subscriber) }?;
        st.port.clear_wakeups()?;
        Ok(GMMDET_OK)
    })
}

/// # Safety
/// `subscriber` is NULL or points to a pointer that is NULL or a handle from
/// [`gmmdet_subscriber_open`].
#[no_mangle]
pub unsafe extern "C" fn gmmdet_subscriber_close(
    subscriber: *mut *mut gmmdet_subscriber,
) -> gmmdet_status {
    guard("gmmdet_subscriber_close", || {
        let give_back_views = |h: &gmmdet_subscriber| {
            // SAFETY: `h` is live (checked by `close`); the views go back before the port.
            unsafe { h.state() }?.views.clear();
            Ok(())
        };
        // SAFETY: as this function's contract.
        unsafe { handle::close(subscriber, "subscriber", give_back_views) }
    })
}
