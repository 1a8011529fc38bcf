//! Asking a running scorer: what model it serves, so a publisher learns D and head without
//! the model file (the control service's status reply, `docs/schema.md`).

use std::ffi::c_char;
use std::time::Duration;

use gmmdet_ipc::control;

use crate::args;
use crate::qos::qos_arg;
use crate::scorer::{gmmdet_model_info, model_info};
use crate::status::{gmmdet_status, guard, Error, GMMDET_OK, GMMDET_TIMEOUT};

/// # Safety
/// `service` is NULL or a NUL-terminated string; `qos` NULL or a readable `gmmdet_qos`; `out`
/// NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_served_model(
    service: *const c_char,
    qos: *const crate::qos::gmmdet_qos,
    timeout_ns: u64,
    out: *mut gmmdet_model_info,
) -> gmmdet_status {
    guard("gmmdet_served_model", || {
        // SAFETY: as this function's contract.
        let out = unsafe { args::out(out, "out") }?;
        // SAFETY: as this function's contract.
        let service = unsafe { args::service(service) }?;
        // SAFETY: as this function's contract.
        let qos = unsafe { qos_arg(qos) }?;
        crate::quiet_iceoryx_once();
        let Some(status) = control::status(service, &qos, Duration::from_nanos(timeout_ns))? else {
            return Ok(GMMDET_TIMEOUT);
        };
        let served = status.model.ok_or_else(|| {
            Error::Transport(format!(
                "the scorer of {service} (version {}) does not say what it serves",
                status.version
            ))
        })?;
        let model_id = u64::from_str_radix(&status.model_id, 16).map_err(|e| {
            Error::Transport(format!("the scorer's model id {:?}: {e}", status.model_id))
        })?;
        *out = model_info(&served, model_id);
        Ok(GMMDET_OK)
    })
}
