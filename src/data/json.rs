//! The authors' JSON files. Python's `json.dump` writes NaN and infinities as bare `NaN`,
//! `Infinity` and `-Infinity`, which JSON does not allow; they are read as non-finite values so
//! that `score` can flag those rows instead of refusing the file.

use std::borrow::Cow;
use std::path::Path;

use serde::Deserialize;

use super::{Columns, DataError};

#[derive(Deserialize)]
struct RawFile {
    logits: Option<Vec<Vec<Option<f64>>>>,
    labels: Option<Vec<Option<f64>>>,
    #[serde(rename = "type")]
    types: Option<Vec<Option<f64>>>,
    scores: Option<Vec<Option<f64>>>,
    ious: Option<Vec<Option<f64>>>,
}

pub(super) fn read(path: &Path) -> Result<Columns, DataError> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io {
        file: path.to_owned(),
        source,
    })?;
    let raw: RawFile =
        serde_json::from_slice(&non_finite_to_null(&bytes)).map_err(|e| DataError::Json {
            file: path.to_owned(),
            message: e.to_string(),
        })?;
    let logits = raw.logits.ok_or_else(|| DataError::MissingKey {
        file: path.to_owned(),
        key: "logits",
    })?;
    let column = |v: Option<Vec<Option<f64>>>| {
        v.map(|v| v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    };
    Ok(Columns {
        row_lens: logits.iter().map(Vec::len).collect(),
        logits: logits
            .into_iter()
            .flatten()
            .map(|x| x.unwrap_or(f64::NAN))
            .collect(),
        labels: column(raw.labels),
        types: column(raw.types),
        scores: column(raw.scores),
        ious: column(raw.ious),
    })
}

/// Replaces the bare tokens `NaN`, `Infinity`, `-Infinity` outside strings by `null`.
fn non_finite_to_null(bytes: &[u8]) -> Cow<'_, [u8]> {
    const TOKENS: [&[u8]; 3] = [b"-Infinity", b"Infinity", b"NaN"];
    let mut out: Option<Vec<u8>> = None;
    let (mut in_string, mut escaped, mut i) = (false, false, 0);
    while i < bytes.len() {
        let b = bytes[i];
        if in_string {
            match (escaped, b) {
                (true, _) => escaped = false,
                (false, b'\\') => escaped = true,
                (false, b'"') => in_string = false,
                _ => {}
            }
        } else if b == b'"' {
            in_string = true;
        } else if let Some(t) = TOKENS.iter().find(|t| bytes[i..].starts_with(t)) {
            let o = out.get_or_insert_with(|| bytes[..i].to_vec());
            o.extend_from_slice(b"null");
            i += t.len();
            continue;
        }
        if let Some(o) = out.as_mut() {
            o.push(b);
        }
        i += 1;
    }
    match out {
        Some(o) => Cow::Owned(o),
        None => Cow::Borrowed(bytes),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bare_non_finite_tokens_become_null_outside_strings() {
        let s = br#"{"a": [NaN, -Infinity, Infinity, 1.5], "NaN": "x NaN \" Infinity"}"#;
        let got = non_finite_to_null(s);
        assert_eq!(
            std::str::from_utf8(&got).unwrap(),
            r#"{"a": [null, null, null, 1.5], "NaN": "x NaN \" Infinity"}"#
        );
        assert!(matches!(non_finite_to_null(b"[1, 2]"), Cow::Borrowed(_)));
    }
}
