//! Checks of the caller's arguments, each failure naming the argument: pointers (NULL,
//! alignment), buffers (length), heads, dimensions, detection counts and service names.

use std::ffi::{c_char, CStr};

use gmmdet_core::model::Head;
use gmmdet_ipc::schema::{HEAD_SIGMOID, HEAD_SOFTMAX, MAX_DETECTIONS};

use crate::status::Error;

/// The largest logit dimension a publisher may state (`GMMDET_MAX_LOGIT_DIM`): the scorer
/// kernel's own limit, so nothing is published that no model could score. It also keeps the
/// largest frame (GMMDET_MAX_DETECTIONS rows) near a gibibyte of shared memory: a larger one
/// could loan a sample bigger than /dev/shm can back, and writing it would end the host with
/// SIGBUS.
pub const MAX_LOGIT_DIM: u32 = gmmdet_core::kernel::MAX_DIM as u32;

/// A required output: non-NULL and aligned.
///
/// # Safety
/// `p` is NULL or points to memory the caller lets this call write as a `T`.
pub(crate) unsafe fn out<'a, T>(p: *mut T, arg: &'static str) -> Result<&'a mut T, Error> {
    if p.is_null() {
        return Err(Error::Null(arg));
    }
    if !p.is_aligned() {
        return Err(Error::Argument(format!("{arg} ({p:p}) is misaligned")));
    }
    // SAFETY: non-NULL and aligned; writable by the contract.
    Ok(unsafe { &mut *p })
}

/// An optional output: NULL is `None`.
///
/// # Safety
/// As [`out`].
pub(crate) unsafe fn out_opt<'a, T>(
    p: *mut T,
    arg: &'static str,
) -> Result<Option<&'a mut T>, Error> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: as this function's contract.
    unsafe { out(p, arg) }.map(Some)
}

fn check_buffer<T>(p: *const T, len: usize, arg: &'static str) -> Result<(), Error> {
    if p.is_null() {
        return Err(Error::Null(arg));
    }
    if !p.is_aligned() {
        return Err(Error::Argument(format!(
            "{arg} ({p:p}) is not aligned to {} bytes",
            std::mem::align_of::<T>()
        )));
    }
    if len
        .checked_mul(std::mem::size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(Error::Size(format!(
            "{arg}: {len} elements cannot be a buffer"
        )));
    }
    Ok(())
}

/// `len` elements from `p`; with `len` 0, `p` may be NULL.
///
/// # Safety
/// When `len > 0`, `p` points to `len` readable `T`s that nothing writes during the call.
pub(crate) unsafe fn slice<'a, T>(
    p: *const T,
    len: usize,
    arg: &'static str,
) -> Result<&'a [T], Error> {
    if len == 0 {
        return Ok(&[]);
    }
    check_buffer(p, len, arg)?;
    // SAFETY: non-NULL, aligned, a size that fits, and readable by the contract.
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

/// `len` writable elements from `p`; with `len` 0, `p` may be NULL.
///
/// # Safety
/// When `len > 0`, `p` points to `len` writable `T`s that nothing else touches during the call.
pub(crate) unsafe fn slice_mut<'a, T>(
    p: *mut T,
    len: usize,
    arg: &'static str,
) -> Result<&'a mut [T], Error> {
    if len == 0 {
        return Ok(&mut []);
    }
    check_buffer(p, len, arg)?;
    // SAFETY: non-NULL, aligned, a size that fits, and writable by the contract.
    Ok(unsafe { std::slice::from_raw_parts_mut(p, len) })
}

/// A buffer's name and byte range, for [`disjoint`].
pub(crate) type Span = (&'static str, usize, usize);

pub(crate) fn span<T>(arg: &'static str, s: &[T]) -> Span {
    (arg, s.as_ptr() as usize, std::mem::size_of_val(s))
}

/// Outputs may not overlap each other or the inputs (Rust's references must not alias);
/// inputs may share memory.
pub(crate) fn disjoint(outputs: &[Span], inputs: &[Span]) -> Result<(), Error> {
    let overlap = |a: &Span, b: &Span| a.2 > 0 && b.2 > 0 && a.1 < b.1 + b.2 && b.1 < a.1 + a.2;
    for (i, a) in outputs.iter().enumerate() {
        if let Some(b) = outputs[i + 1..]
            .iter()
            .chain(inputs)
            .find(|b| overlap(a, b))
        {
            return Err(Error::Argument(format!("{} and {} overlap", a.0, b.0)));
        }
    }
    Ok(())
}

/// A service name: a non-empty UTF-8 C string (iceoryx2 checks the rest when opening).
///
/// # Safety
/// `p` is NULL or a NUL-terminated string.
pub(crate) unsafe fn service<'a>(p: *const c_char) -> Result<&'a str, Error> {
    if p.is_null() {
        return Err(Error::Null("service"));
    }
    // SAFETY: non-NULL and NUL-terminated by the contract.
    let s = unsafe { CStr::from_ptr(p) };
    let s = s
        .to_str()
        .map_err(|e| Error::Argument(format!("service is not UTF-8: {e}")))?;
    if s.is_empty() {
        return Err(Error::Argument("service is an empty name".into()));
    }
    Ok(s)
}

/// A path as a C string: non-NULL, non-empty.
///
/// # Safety
/// As [`service`].
pub(crate) unsafe fn path<'a>(
    p: *const c_char,
    arg: &'static str,
) -> Result<&'a std::path::Path, Error> {
    use std::os::unix::ffi::OsStrExt;
    if p.is_null() {
        return Err(Error::Null(arg));
    }
    // SAFETY: non-NULL and NUL-terminated by the contract.
    let s = unsafe { CStr::from_ptr(p) };
    if s.is_empty() {
        return Err(Error::Argument(format!("{arg} is an empty path")));
    }
    Ok(std::path::Path::new(std::ffi::OsStr::from_bytes(
        s.to_bytes(),
    )))
}

pub(crate) fn head(h: u32) -> Result<Head, Error> {
    gmmdet_ipc::schema::head_of_code(h).ok_or_else(|| {
        Error::Argument(format!(
            "head {h}: expected GMMDET_HEAD_SOFTMAX ({HEAD_SOFTMAX}) or GMMDET_HEAD_SIGMOID ({HEAD_SIGMOID})"
        ))
    })
}

pub(crate) fn logit_dim(d: u32) -> Result<u32, Error> {
    if (1..=MAX_LOGIT_DIM).contains(&d) {
        Ok(d)
    } else {
        Err(Error::Argument(format!(
            "logit_dim {d}: must be in 1..={MAX_LOGIT_DIM}"
        )))
    }
}

pub(crate) fn detections(n: u32) -> Result<usize, Error> {
    if n <= MAX_DETECTIONS {
        Ok(n as usize)
    } else {
        Err(Error::Argument(format!(
            "num_detections {n}: more than GMMDET_MAX_DETECTIONS ({MAX_DETECTIONS})"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlaps_are_found_and_empty_buffers_overlap_nothing() {
        let buf = [0u32; 8];
        let a = span("a", &buf[..4]);
        let b = span("b", &buf[3..]);
        let c = span("c", &buf[4..]);
        let e = span("e", &buf[2..2]);
        assert!(disjoint(&[a, c, e], &[]).is_ok());
        assert!(
            disjoint(&[c], &[a, b, e]).is_err(),
            "an output over an input"
        );
        assert!(disjoint(&[e], &[a, b]).is_ok(), "inputs may share memory");
        let m = disjoint(&[a, b], &[]).unwrap_err().to_string();
        assert_eq!(m, "a and b overlap");
    }
}
