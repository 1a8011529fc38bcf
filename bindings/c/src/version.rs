//! Versions, status names, the last error and the QoS defaults: the calls that touch no port.

use std::ffi::c_char;

use gmmdet_ipc::schema::SCHEMA_VERSION;

use crate::args;
use crate::qos::{self, gmmdet_qos};
use crate::status::{self, gmmdet_status, guard};

include!(concat!(env!("OUT_DIR"), "/abi.rs"));

/// `(major << 16) | minor`.
pub const ABI_VERSION: u32 = (ABI_MAJOR << 16) | ABI_MINOR;

#[no_mangle]
pub extern "C" fn gmmdet_abi_version() -> u32 {
    ABI_VERSION
}

#[no_mangle]
pub extern "C" fn gmmdet_schema_version() -> u32 {
    SCHEMA_VERSION
}

#[no_mangle]
pub extern "C" fn gmmdet_version_string() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

#[no_mangle]
pub extern "C" fn gmmdet_status_name(status: gmmdet_status) -> *const c_char {
    status::status_name(status).as_ptr()
}

/// Never NULL; "" after a success on this thread.
#[no_mangle]
pub extern "C" fn gmmdet_last_error() -> *const c_char {
    status::last_error_ptr()
}

/// # Safety
/// `out` is NULL or points to a writable `gmmdet_qos`.
#[no_mangle]
pub unsafe extern "C" fn gmmdet_qos_default(out: *mut gmmdet_qos) -> gmmdet_status {
    guard("gmmdet_qos_default", || {
        // SAFETY: as this function's contract.
        Ok(qos::write_default(unsafe { args::out(out, "out") }?))
    })
}
