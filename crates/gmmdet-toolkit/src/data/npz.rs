//! The same keys in a numpy `.npz` archive (`np.savez` or `np.savez_compressed`): `logits` 2-D,
//! the others 1-D, any float, integer or bool dtype, C or Fortran order.
//!
//! Input policy (docs/cli.md, "Inputs"): before anything is allocated for a member, its npy header's
//! shape x itemsize (computed without overflow) must equal the bytes the zip entry says it holds
//! after the header, that size must be one the entry's compressed bytes can hold, and the decoded
//! values must fit the [`Limits`]. The member is then read exactly once into its final vector and
//! its CRC-32 checked at the end, so a corrupt member is an error, never wrong rows.

use std::io::{self, Read, Seek};
use std::path::Path;

use npyz::{Endianness, TypeChar, TypeStr};
use zip::result::ZipError;
use zip::{CompressionMethod, ZipArchive};

use super::{npy_header, Columns, DataError, Limits, RowShape};

/// Deflate expands at most 1032:1 (RFC 1951: 258 bytes from a 2-bit code at best), plus slack
/// for the stream's own framing.
const DEFLATE_MAX_RATIO: u64 = 1032;
const DEFLATE_SLACK: u64 = 1024;
/// numpy refuses headers above 10 000 bytes by default; anything much larger is not numpy's.
const MAX_HEADER: usize = 1 << 16;

/// One member as read: shape, row-major values.
struct Array {
    shape: Vec<u64>,
    values: Vec<f64>,
}

/// Reads the five keys, each within what `limits` leaves of the budget.
pub(super) fn read<R: Read + Seek>(
    reader: R,
    file: &Path,
    limits: &Limits,
) -> Result<Columns, DataError> {
    let mut archive = ZipArchive::new(reader).map_err(|e| DataError::Zip {
        file: file.to_owned(),
        message: e.to_string(),
    })?;
    let mut budget = limits.max_bytes;
    let mut column = |key: &'static str, rank: usize| -> Result<Option<Array>, DataError> {
        let err = |message: String| DataError::Npz {
            file: file.to_owned(),
            key: key.to_owned(),
            message,
        };
        let member = match archive.by_name(&format!("{key}.npy")) {
            Ok(m) => m,
            Err(ZipError::FileNotFound) => return Ok(None),
            Err(e) => return Err(err(e.to_string())),
        };
        read_member(member, rank, &mut budget, limits)
            .map(Some)
            .map_err(err)
    };
    let logits = column("logits", 2)?.ok_or_else(|| DataError::MissingKey {
        file: file.to_owned(),
        key: "logits",
    })?;
    let (n, d) = (logits.shape[0] as usize, logits.shape[1] as usize);
    let mut one_d = |key| Ok::<_, DataError>(column(key, 1)?.map(|a| a.values));
    Ok(Columns {
        logits: logits.values,
        shape: RowShape::uniform(n, d),
        labels: one_d("labels")?,
        types: one_d("type")?,
        scores: one_d("scores")?,
        ious: one_d("ious")?,
    })
}

/// The npy header fields gmmdet uses.
struct Header {
    dtype: TypeStr,
    fortran: bool,
    shape: Vec<u64>,
    /// Bytes before the data: magic, version, length field, header text.
    len: u64,
}

fn read_member(
    mut member: zip::read::ZipFile<'_>,
    rank: usize,
    budget: &mut u64,
    limits: &Limits,
) -> Result<Array, String> {
    let size = member.size();
    check_entry_sizes(member.compression(), member.compressed_size(), size, limits)?;
    let header = read_header(&mut member, size)?;
    if header.shape.len() != rank {
        return Err(format!(
            "expected a {rank}-D array, got shape {:?}",
            header.shape
        ));
    }
    let n = element_count(&header, size)?;
    let decoded = n.checked_mul(8).filter(|&b| b <= *budget).ok_or_else(|| {
        format!(
            "shape {:?} decodes to {} bytes of f64, over the input limit of {} bytes",
            header.shape,
            n.saturating_mul(8),
            limits.max_bytes
        )
    })?;
    *budget -= decoded;
    let n = usize::try_from(n).map_err(|_| "too many values for this machine".to_string())?;
    let mut values = read_values(&mut member, &header.dtype, n).map_err(read_error)?;
    check_crc(&mut member)?;
    if header.fortran && rank == 2 {
        values = transpose(&values, header.shape[1] as usize, header.shape[0] as usize);
    }
    Ok(Array {
        shape: header.shape,
        values,
    })
}

/// The uncompressed size must be one the compressed bytes can hold, so a lying entry cannot
/// make us allocate more than the archive could expand to.
fn check_entry_sizes(
    method: CompressionMethod,
    compressed: u64,
    size: u64,
    limits: &Limits,
) -> Result<(), String> {
    let most = match method {
        CompressionMethod::Stored => compressed,
        CompressionMethod::Deflated => compressed
            .saturating_mul(DEFLATE_MAX_RATIO)
            .saturating_add(DEFLATE_SLACK),
        other => {
            return Err(format!(
                "compression method {other} is not supported (numpy writes stored or deflated)"
            ))
        }
    };
    if size > most {
        return Err(format!(
            "the zip entry claims {size} bytes, more than its {compressed} compressed bytes can \
             hold ({method})"
        ));
    }
    // Checked again per member once its shape is known; this bounds the header read too.
    if size > limits.max_bytes.saturating_add(MAX_HEADER as u64) {
        return Err(format!(
            "the zip entry holds {size} bytes, over the input limit of {} bytes",
            limits.max_bytes
        ));
    }
    Ok(())
}

/// Reads the npy preamble and header dict (format versions 1 to 3).
fn read_header(r: &mut impl Read, size: u64) -> Result<Header, String> {
    let mut pre = [0u8; 10];
    r.read_exact(&mut pre).map_err(read_error)?;
    if &pre[..6] != b"\x93NUMPY" {
        return Err("not an npy array (no \\x93NUMPY magic)".into());
    }
    let (text_len, pre_len) = match pre[6] {
        1 => (u16::from_le_bytes([pre[8], pre[9]]) as usize, 10),
        2 | 3 => {
            let mut rest = [0u8; 2];
            r.read_exact(&mut rest).map_err(read_error)?;
            let len = u32::from_le_bytes([pre[8], pre[9], rest[0], rest[1]]);
            (len as usize, 12)
        }
        v => return Err(format!("npy format version {v} is not supported")),
    };
    let len = (pre_len + text_len) as u64;
    if text_len > MAX_HEADER || len > size {
        return Err(format!(
            "npy header of {text_len} bytes: larger than {MAX_HEADER} or than the member"
        ));
    }
    let mut text = vec![0u8; text_len];
    r.read_exact(&mut text).map_err(read_error)?;
    let text = std::str::from_utf8(&text).map_err(|_| "npy header is not UTF-8".to_string())?;
    let fields = npy_header::parse(text)?;
    let dtype = fields
        .descr
        .parse::<TypeStr>()
        .map_err(|e| format!("unsupported dtype {}: {e}", fields.descr))?;
    let (fortran, shape) = (fields.fortran_order, fields.shape);
    Ok(Header {
        dtype,
        fortran,
        shape,
        len,
    })
}

/// Elements the header declares, which must fill the member exactly.
fn element_count(header: &Header, size: u64) -> Result<u64, String> {
    let item = item_size(&header.dtype)?;
    let bytes = header
        .shape
        .iter()
        .try_fold(item, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| {
            format!(
                "shape {:?} of {} overflows 64 bits",
                header.shape, header.dtype
            )
        })?;
    let holds = size - header.len;
    if bytes != holds {
        return Err(format!(
            "header declares shape {:?} of {} ({bytes} bytes), but the member holds {holds} bytes \
             after its header",
            header.shape, header.dtype
        ));
    }
    Ok(bytes / item)
}

/// The dtypes gmmdet reads, by size in bytes.
fn item_size(dtype: &TypeStr) -> Result<u64, String> {
    match (dtype.type_char(), dtype.size_field()) {
        (TypeChar::Float, s @ (4 | 8))
        | (TypeChar::Int | TypeChar::Uint, s @ (1 | 2 | 4 | 8))
        | (TypeChar::Bool, s @ 1) => Ok(s),
        _ => Err(format!("unsupported dtype {dtype}")),
    }
}

/// Reads `n` values of `dtype` as f64 (integers up to 2^53 are exact). f64 is read straight
/// into the result; narrower types through one vector of their own size.
fn read_values(r: &mut impl Read, dtype: &TypeStr, n: usize) -> io::Result<Vec<f64>> {
    let big = dtype.endianness() == Endianness::Big;
    Ok(match (dtype.type_char(), dtype.size_field()) {
        (TypeChar::Float, 8) => {
            let mut v = vec![0f64; n];
            r.read_exact(bytemuck::cast_slice_mut(&mut v))?;
            if big {
                v.iter_mut()
                    .for_each(|x| *x = f64::from_bits(x.to_bits().swap_bytes()));
            }
            v
        }
        (TypeChar::Float, 4) => widen(r, n, big, u32::swap_bytes, |b| f32::from_bits(b).into())?,
        (TypeChar::Int, 8) => widen(r, n, big, i64::swap_bytes, |v| v as f64)?,
        (TypeChar::Int, 4) => widen(r, n, big, i32::swap_bytes, f64::from)?,
        (TypeChar::Int, 2) => widen(r, n, big, i16::swap_bytes, f64::from)?,
        (TypeChar::Int, 1) => widen(r, n, big, i8::swap_bytes, f64::from)?,
        (TypeChar::Uint, 8) => widen(r, n, big, u64::swap_bytes, |v| v as f64)?,
        (TypeChar::Uint, 4) => widen(r, n, big, u32::swap_bytes, f64::from)?,
        (TypeChar::Uint, 2) => widen(r, n, big, u16::swap_bytes, f64::from)?,
        (TypeChar::Uint, 1) => widen(r, n, big, u8::swap_bytes, f64::from)?,
        (TypeChar::Bool, 1) => {
            let v = widen(r, n, false, u8::swap_bytes, f64::from)?;
            if let Some(b) = v.iter().find(|&&b| b > 1.0) {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!("bool byte {b} is neither 0 nor 1"),
                ));
            }
            v
        }
        _ => unreachable!("item_size admitted only these"),
    })
}

/// Reads `n` little- (or big-) endian `T` and converts each to f64.
fn widen<T: bytemuck::Pod>(
    r: &mut impl Read,
    n: usize,
    big: bool,
    swap: fn(T) -> T,
    to_f64: fn(T) -> f64,
) -> io::Result<Vec<f64>> {
    let mut raw = vec![T::zeroed(); n];
    r.read_exact(bytemuck::cast_slice_mut(&mut raw))?;
    Ok(raw
        .into_iter()
        .map(|v| to_f64(if big { swap(v) } else { v }))
        .collect())
}

/// The member must end where its header said; the zip reader checks the CRC-32 at that end.
fn check_crc(member: &mut impl Read) -> Result<(), String> {
    let mut extra = [0u8; 1];
    match member.read(&mut extra) {
        Ok(0) => Ok(()),
        Ok(_) => Err("the member holds more bytes than its size says".into()),
        Err(e) if e.to_string().contains("Invalid checksum") => {
            Err("CRC-32 mismatch: the member is corrupt".into())
        }
        Err(e) => Err(read_error(e)),
    }
}

fn read_error(e: io::Error) -> String {
    match e.kind() {
        io::ErrorKind::UnexpectedEof => {
            "the member ends before its header's shape is filled".into()
        }
        _ => format!("corrupt member: {e}"),
    }
}

/// `values` holds `rows x cols` in column-major order; returns it row-major.
fn transpose(values: &[f64], cols: usize, rows: usize) -> Vec<f64> {
    let mut out = vec![0.0; values.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] = values[c * rows + r];
        }
    }
    out
}
