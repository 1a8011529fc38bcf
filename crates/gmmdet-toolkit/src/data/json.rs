//! The authors' JSON files. Python's `json.dump` writes NaN and infinities as bare `NaN`,
//! `Infinity` and `-Infinity`, which JSON does not allow; they are read as non-finite values so
//! that `score` can flag those rows instead of refusing the file.
//!
//! Streamed: a [`Read`] adapter rewrites those tokens to `null` as bytes pass, and a serde
//! visitor appends every value straight to its flat column, so the file is never held whole and
//! no per-row vectors exist (docs/cli.md, "Inputs": peak memory within twice the decoded values).

use std::fmt;
use std::io::{self, Read};
use std::path::Path;

use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;

use super::{Columns, DataError, Limits, RowShape};

pub(super) fn read(reader: impl Read, file: &Path, limits: &Limits) -> Result<Columns, DataError> {
    let mut parsed = Parsed {
        budget: limits.max_bytes / 8,
        ..Parsed::default()
    };
    let mut de = serde_json::Deserializer::from_reader(NonFiniteAsNull::new(reader));
    let result = FileSeed(&mut parsed)
        .deserialize(&mut de)
        .and_then(|()| de.end());
    if let Some(key) = parsed.over_limit {
        return Err(DataError::TooLarge {
            file: file.to_owned(),
            key,
            limit: limits.max_bytes,
        });
    }
    result.map_err(|e| match e.io_error_kind() {
        // A read error of the file itself, not of its contents.
        Some(_) => DataError::Io {
            file: file.to_owned(),
            source: e.into(),
        },
        None => DataError::Json {
            file: file.to_owned(),
            message: e.to_string(),
        },
    })?;
    let (logits, shape) = parsed.logits.ok_or_else(|| DataError::MissingKey {
        file: file.to_owned(),
        key: "logits",
    })?;
    Ok(Columns {
        logits,
        shape,
        labels: parsed.labels,
        types: parsed.types,
        scores: parsed.scores,
        ious: parsed.ious,
    })
}

/// What the visitor has read so far.
#[derive(Default)]
struct Parsed {
    logits: Option<(Vec<f64>, RowShape)>,
    labels: Option<Vec<f64>>,
    types: Option<Vec<f64>>,
    scores: Option<Vec<f64>>,
    ious: Option<Vec<f64>>,
    /// Values that may still be read, all keys together.
    budget: u64,
    /// The key being read when the budget ran out.
    over_limit: Option<&'static str>,
}

/// The top-level keys, named as the authors' files name them; others are skipped.
#[derive(Deserialize)]
#[serde(field_identifier, rename_all = "lowercase")]
enum Field {
    Logits,
    Labels,
    Type,
    Scores,
    Ious,
    #[serde(other)]
    Other,
}

/// The whole file: an object (or, as a derived struct would take it, an array in key order).
struct FileSeed<'a>(&'a mut Parsed);

/// serde's derived-struct wording, so messages stay those of the former `RawFile` struct.
const FIELDS: &[&str] = &["logits", "labels", "type", "scores", "ious"];

impl<'de> DeserializeSeed<'de> for FileSeed<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_struct("RawFile", FIELDS, self)
    }
}

impl<'de> Visitor<'de> for FileSeed<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("struct RawFile")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let p = self.0;
        let mut seen = [false; 5];
        while let Some(field) = map.next_key::<Field>()? {
            let (i, key) = match field {
                Field::Logits => (0, "logits"),
                Field::Labels => (1, "labels"),
                Field::Type => (2, "type"),
                Field::Scores => (3, "scores"),
                Field::Ious => (4, "ious"),
                Field::Other => {
                    map.next_value::<IgnoredAny>()?;
                    continue;
                }
            };
            if std::mem::replace(&mut seen[i], true) {
                return Err(de::Error::duplicate_field(key));
            }
            map.next_value_seed(KeySeed { p: &mut *p, key })?;
        }
        Ok(())
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let p = self.0;
        for (i, &key) in FIELDS.iter().enumerate() {
            if seq
                .next_element_seed(KeySeed { p: &mut *p, key })?
                .is_none()
            {
                return Err(de::Error::invalid_length(
                    i,
                    &"struct RawFile with 5 elements",
                ));
            }
        }
        // More elements: serde_json reports them when the visitor returns.
        Ok(())
    }
}

/// One key's value: `null` (as if absent) or its array, read into `p`.
struct KeySeed<'a> {
    p: &'a mut Parsed,
    key: &'static str,
}

impl<'de> DeserializeSeed<'de> for KeySeed<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_option(self)
    }
}

impl<'de> Visitor<'de> for KeySeed<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("option")
    }

    fn visit_none<E>(self) -> Result<(), E> {
        self.clear();
        Ok(())
    }

    fn visit_unit<E>(self) -> Result<(), E> {
        self.clear();
        Ok(())
    }

    fn visit_some<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        let key = self.key;
        let Parsed {
            logits,
            labels,
            types,
            scores,
            ious,
            budget,
            over_limit,
        } = self.p;
        let mut values = Values {
            out: Vec::new(),
            budget,
            over_limit,
            key,
        };
        let slot = match key {
            "logits" => {
                let mut shape = RowShape::default();
                d.deserialize_seq(Rows {
                    values: &mut values,
                    shape: &mut shape,
                })?;
                *logits = Some((values.out, shape));
                return Ok(());
            }
            "labels" => labels,
            "type" => types,
            "scores" => scores,
            _ => ious,
        };
        d.deserialize_seq(Row(&mut values))?;
        *slot = Some(values.out);
        Ok(())
    }
}

impl KeySeed<'_> {
    /// `null`: the key reads as absent, as `Option` did.
    fn clear(self) {
        let p = self.p;
        match self.key {
            "logits" => p.logits = None,
            "labels" => p.labels = None,
            "type" => p.types = None,
            "scores" => p.scores = None,
            _ => p.ious = None,
        }
    }
}

/// One flat column being filled, within the budget.
struct Values<'a> {
    out: Vec<f64>,
    budget: &'a mut u64,
    over_limit: &'a mut Option<&'static str>,
    key: &'static str,
}

impl Values<'_> {
    /// Appends one value (`null` is NaN). Grows by half when full, not double, so capacity stays
    /// within 1.5x of what was read (the 2x-peak promise).
    fn push<E: de::Error>(&mut self, v: Option<f64>) -> Result<(), E> {
        if *self.budget == 0 {
            *self.over_limit = Some(self.key);
            return Err(E::custom("over the input limit"));
        }
        *self.budget -= 1;
        if self.out.len() == self.out.capacity() {
            self.out.reserve_exact((self.out.capacity() / 2).max(1024));
        }
        self.out.push(v.unwrap_or(f64::NAN));
        Ok(())
    }
}

/// `logits`: an array of rows, each appended to the flat vector.
struct Rows<'a, 'b> {
    values: &'a mut Values<'b>,
    shape: &'a mut RowShape,
}

impl<'de> Visitor<'de> for Rows<'_, '_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a sequence")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        loop {
            let before = self.values.out.len();
            if seq.next_element_seed(RowSeed(&mut *self.values))?.is_none() {
                return Ok(());
            }
            self.shape.push(self.values.out.len() - before);
        }
    }
}

struct RowSeed<'a, 'b>(&'a mut Values<'b>);

impl<'de> DeserializeSeed<'de> for RowSeed<'_, '_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_seq(Row(self.0))
    }
}

/// One array of numbers or `null`, appended to `values`.
struct Row<'a, 'b>(&'a mut Values<'b>);

impl<'de> Visitor<'de> for Row<'_, '_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a sequence")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        while let Some(v) = seq.next_element::<Option<f64>>()? {
            self.0.push(v)?;
        }
        Ok(())
    }
}

/// Reads `inner` with the bare tokens `NaN`, `Infinity` and `-Infinity` outside strings replaced
/// by `null`, a chunk at a time; a token cut by a chunk's end waits for the next chunk.
pub(super) struct NonFiniteAsNull<R> {
    inner: R,
    /// Bytes read but not yet rewritten: a chunk, or the start of a token cut by its end.
    input: Vec<u8>,
    out: Vec<u8>,
    pos: usize,
    in_string: bool,
    escaped: bool,
    eof: bool,
}

const TOKENS: [&[u8]; 3] = [b"-Infinity", b"Infinity", b"NaN"];
const CHUNK: usize = 1 << 16;

impl<R: Read> NonFiniteAsNull<R> {
    pub(super) fn new(inner: R) -> Self {
        Self {
            inner,
            input: Vec::with_capacity(CHUNK + 16),
            out: Vec::with_capacity(CHUNK * 4 / 3 + 16),
            pos: 0,
            in_string: false,
            escaped: false,
            eof: false,
        }
    }

    /// Reads the next chunk and rewrites what can be rewritten of it into `out`.
    fn refill(&mut self) -> io::Result<()> {
        let start = self.input.len();
        self.input.resize(start + CHUNK, 0);
        let got = loop {
            match self.inner.read(&mut self.input[start..]) {
                Ok(n) => break n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    self.input.truncate(start);
                    return Err(e);
                }
            }
        };
        self.input.truncate(start + got);
        self.eof = got == 0;
        self.out.clear();
        self.pos = 0;
        let used = self.rewrite();
        self.input.drain(..used);
        Ok(())
    }

    /// Moves `input` to `out` with the tokens replaced; returns how much of `input` it used
    /// (all of it, unless it ends inside what may be a token and more input is to come).
    fn rewrite(&mut self) -> usize {
        let bytes = &self.input;
        let mut i = 0;
        while i < bytes.len() {
            let b = bytes[i];
            if self.in_string {
                match (self.escaped, b) {
                    (true, _) => self.escaped = false,
                    (false, b'\\') => self.escaped = true,
                    (false, b'"') => self.in_string = false,
                    _ => {}
                }
            } else if b == b'"' {
                self.in_string = true;
            } else if let Some(t) = TOKENS.iter().find(|t| t[0] == b) {
                // The tokens start with distinct bytes: `t` is the only candidate here.
                let rest = &bytes[i..];
                if rest.starts_with(t) {
                    self.out.extend_from_slice(b"null");
                    i += t.len();
                    continue;
                }
                if !self.eof && rest.len() < t.len() && t.starts_with(rest) {
                    break;
                }
            }
            self.out.push(b);
            i += 1;
        }
        i
    }
}

impl<R: Read> Read for NonFiniteAsNull<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        while self.pos == self.out.len() {
            if self.eof && self.input.is_empty() {
                return Ok(0);
            }
            self.refill()?;
        }
        let n = buf.len().min(self.out.len() - self.pos);
        buf[..n].copy_from_slice(&self.out[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hands out one byte per read, so every token is cut by a chunk's end somewhere.
    struct OneByte<'a>(&'a [u8]);
    impl Read for OneByte<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            match self.0.split_first() {
                Some((&b, rest)) if !buf.is_empty() => {
                    buf[0] = b;
                    self.0 = rest;
                    Ok(1)
                }
                _ => Ok(0),
            }
        }
    }

    fn rewritten(inner: impl Read) -> String {
        let mut s = String::new();
        NonFiniteAsNull::new(inner).read_to_string(&mut s).unwrap();
        s
    }

    #[test]
    fn bare_non_finite_tokens_become_null_outside_strings() {
        let s = br#"{"a": [NaN, -Infinity, Infinity, 1.5, -1], "NaN": "x NaN \" Infinity"}"#;
        let want = r#"{"a": [null, null, null, 1.5, -1], "NaN": "x NaN \" Infinity"}"#;
        assert_eq!(rewritten(&s[..]), want);
        assert_eq!(rewritten(OneByte(s)), want);
        // A token's prefix at the very end is passed on as it is (the parser refuses it).
        assert_eq!(rewritten(OneByte(b"[1, -Inf")), "[1, -Inf");
        assert_eq!(rewritten(OneByte(b"[Na")), "[Na");
    }
}
