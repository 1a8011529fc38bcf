//! The same keys in a numpy `.npz` archive (`np.savez`): `logits` 2-D, the others 1-D, any
//! float, integer or bool dtype, C or Fortran order.

use std::path::Path;

use npyz::npz::NpzArchive;
use npyz::{DType, NpyFile, Order, TypeChar};

use super::{Columns, DataError};

pub(super) fn read(path: &Path) -> Result<Columns, DataError> {
    let err = |key: &str, message: String| DataError::Npz {
        file: path.to_owned(),
        key: key.to_owned(),
        message,
    };
    let mut archive = NpzArchive::open(path).map_err(|source| DataError::Io {
        file: path.to_owned(),
        source,
    })?;
    let mut column = |key: &'static str| -> Result<Option<Array>, DataError> {
        match archive.by_name(key) {
            Ok(None) => Ok(None),
            Ok(Some(npy)) => {
                let shape = npy.shape().to_vec();
                let fortran = npy.order() == Order::Fortran;
                let mut values = as_f64(npy).map_err(|e| err(key, e))?;
                if fortran && shape.len() == 2 {
                    values = transpose(&values, shape[1] as usize, shape[0] as usize);
                }
                Ok(Some((shape, values)))
            }
            Err(e) => Err(err(key, e.to_string())),
        }
    };
    let (shape, logits) = column("logits")?.ok_or_else(|| DataError::MissingKey {
        file: path.to_owned(),
        key: "logits",
    })?;
    if shape.len() != 2 {
        return Err(err(
            "logits",
            format!("expected a 2-D array, got shape {shape:?}"),
        ));
    }
    let (n, d) = (shape[0] as usize, shape[1] as usize);
    let mut one_d = |key: &'static str| -> Result<Option<Vec<f64>>, DataError> {
        match column(key)? {
            None => Ok(None),
            Some((s, v)) if s.len() == 1 => Ok(Some(v)),
            Some((s, _)) => Err(err(key, format!("expected a 1-D array, got shape {s:?}"))),
        }
    };
    Ok(Columns {
        logits,
        row_lens: vec![d; n],
        labels: one_d("labels")?,
        types: one_d("type")?,
        scores: one_d("scores")?,
        ious: one_d("ious")?,
    })
}

/// Shape and row-major values of one array.
type Array = (Vec<u64>, Vec<f64>);

/// Reads any plain numeric dtype as f64 (integers up to 2^53 are exact).
fn as_f64<R: std::io::Read>(npy: NpyFile<R>) -> Result<Vec<f64>, String> {
    let dtype = npy.dtype();
    let DType::Plain(ts) = &dtype else {
        return Err(format!("unsupported dtype {}", dtype.descr()));
    };
    let io = |e: std::io::Error| e.to_string();
    Ok(match (ts.type_char(), ts.size_field()) {
        (TypeChar::Float, 8) => npy.into_vec::<f64>().map_err(io)?,
        (TypeChar::Float, 4) => npy
            .into_vec::<f32>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Int, 8) => npy
            .into_vec::<i64>()
            .map_err(io)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        (TypeChar::Int, 4) => npy
            .into_vec::<i32>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Int, 2) => npy
            .into_vec::<i16>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Int, 1) => npy
            .into_vec::<i8>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Uint, 8) => npy
            .into_vec::<u64>()
            .map_err(io)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        (TypeChar::Uint, 4) => npy
            .into_vec::<u32>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Uint, 2) => npy
            .into_vec::<u16>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Uint, 1) => npy
            .into_vec::<u8>()
            .map_err(io)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Bool, 1) => npy
            .into_vec::<bool>()
            .map_err(io)?
            .into_iter()
            .map(|b| b as u8 as f64)
            .collect(),
        _ => return Err(format!("unsupported dtype {}", dtype.descr())),
    })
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
