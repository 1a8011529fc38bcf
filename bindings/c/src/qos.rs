//! `gmmdet_qos`: the C mirror of [`gmmdet_ipc::Qos`].

use gmmdet_ipc::Qos;

use crate::status::{gmmdet_status, Error, GMMDET_OK};

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[allow(non_camel_case_types)]
pub struct gmmdet_qos {
    pub max_detectors: u32,
    pub max_verdict_subscribers: u32,
    pub buffer: u32,
    pub max_nodes: u32,
}

impl From<Qos> for gmmdet_qos {
    fn from(q: Qos) -> Self {
        let c = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        Self {
            max_detectors: c(q.max_detectors),
            max_verdict_subscribers: c(q.max_verdict_subscribers),
            buffer: c(q.buffer),
            max_nodes: c(q.max_nodes),
        }
    }
}

/// The QoS a caller passed (NULL: the defaults), checked against the ranges gmmdet allows.
///
/// # Safety
/// `p` is NULL or points to a readable `gmmdet_qos`.
pub(crate) unsafe fn qos_arg(p: *const gmmdet_qos) -> Result<Qos, Error> {
    if p.is_null() {
        return Ok(Qos::default());
    }
    if !p.is_aligned() {
        return Err(Error::Argument(format!("qos ({p:p}) is misaligned")));
    }
    // SAFETY: non-NULL, aligned, readable by the contract; every bit pattern is a valid struct
    // of four u32.
    let q = unsafe { *p };
    let qos = Qos {
        max_detectors: q.max_detectors as usize,
        max_verdict_subscribers: q.max_verdict_subscribers as usize,
        buffer: q.buffer as usize,
        max_nodes: q.max_nodes as usize,
    };
    qos.check()
        .map_err(|e| Error::Argument(format!("qos: {e}")))?;
    Ok(qos)
}

pub(crate) fn write_default(out: &mut gmmdet_qos) -> gmmdet_status {
    *out = Qos::default().into();
    GMMDET_OK
}
