//! The npy header dict, parsed in one pass.
//!
//! numpy writes `{'descr': '<f8', 'fortran_order': False, 'shape': (3, 4), }` padded with spaces
//! and a newline, and reads it back with `ast.literal_eval`. This parser accepts exactly the
//! literals such a header can hold for the dtypes gmmdet reads: quoted strings without escapes,
//! `True`/`False`, and a flat tuple or list of integers for the shape. A general Python-literal
//! parser is not used: the one tried (py_literal, a PEG grammar) backtracks exponentially on
//! nested tuples, so 118 bytes of a hostile header took it about a minute.

/// The three keys numpy writes, and nothing else.
#[derive(Debug, PartialEq)]
pub(super) struct Fields {
    pub descr: String,
    pub fortran_order: bool,
    pub shape: Vec<u64>,
}

/// Parses the header text (after the preamble); every error names what is wrong.
pub(super) fn parse(text: &str) -> Result<Fields, String> {
    let mut c = Cursor { text, at: 0 };
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    c.expect(b'{')?;
    loop {
        if c.eat(b'}') {
            break;
        }
        let key = c.string()?;
        c.expect(b':')?;
        // Each key's value is read by its own rule, so an error names the key.
        let slot_taken = match key.as_str() {
            "descr" => {
                if !matches!(c.peek(), Some(b'\'' | b'"')) {
                    return Err(
                        "npy header: 'descr' is not a string (structured dtypes are \
                                not supported)"
                            .into(),
                    );
                }
                descr.replace(c.string()?).is_some()
            }
            "fortran_order" => {
                let b = c
                    .bool()
                    .ok_or("npy header: 'fortran_order' is not a bool")?;
                fortran.replace(b).is_some()
            }
            "shape" => shape.replace(c.shape()?).is_some(),
            other => return Err(format!("npy header has an unexpected key '{other}'")),
        };
        if slot_taken {
            return Err(format!("npy header repeats the key '{key}'"));
        }
        if !c.eat(b',') {
            c.expect(b'}')?;
            break;
        }
    }
    c.end()?;
    let missing = |name: &str| format!("npy header has no '{name}'");
    Ok(Fields {
        descr: descr.ok_or_else(|| missing("descr"))?,
        fortran_order: fortran.ok_or_else(|| missing("fortran_order"))?,
        shape: shape.ok_or_else(|| missing("shape"))?,
    })
}

/// A position in the header text; every method skips the whitespace before its token.
struct Cursor<'a> {
    text: &'a str,
    at: usize,
}

impl<'a> Cursor<'a> {
    fn bytes(&self) -> &'a [u8] {
        self.text.as_bytes()
    }

    fn skip_space(&mut self) {
        while self
            .bytes()
            .get(self.at)
            .is_some_and(u8::is_ascii_whitespace)
        {
            self.at += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_space();
        self.bytes().get(self.at).copied()
    }

    fn eat(&mut self, byte: u8) -> bool {
        let hit = self.peek() == Some(byte);
        self.at += usize::from(hit);
        hit
    }

    fn expect(&mut self, byte: u8) -> Result<(), String> {
        if self.eat(byte) {
            return Ok(());
        }
        Err(self.unexpected(&format!("'{}'", byte as char)))
    }

    fn end(&mut self) -> Result<(), String> {
        match self.peek() {
            None => Ok(()),
            Some(_) => Err(self.unexpected("the end of the header")),
        }
    }

    fn unexpected(&mut self, wanted: &str) -> String {
        match self.peek() {
            Some(b) if b.is_ascii_graphic() => {
                format!(
                    "npy header: expected {wanted} at byte {}, found '{}'",
                    self.at, b as char
                )
            }
            Some(b) => format!(
                "npy header: expected {wanted} at byte {}, found byte 0x{b:02x}",
                self.at
            ),
            None => format!("npy header: expected {wanted}, found the end"),
        }
    }

    fn bool(&mut self) -> Option<bool> {
        self.skip_space();
        if self.word("True") {
            Some(true)
        } else if self.word("False") {
            Some(false)
        } else {
            None
        }
    }

    /// A quoted string; escapes never occur in the keys and dtypes numpy writes.
    fn string(&mut self) -> Result<String, String> {
        let quote = match self.peek() {
            Some(q @ (b'\'' | b'"')) => q,
            _ => return Err(self.unexpected("a quoted string")),
        };
        let start = self.at + 1;
        let len = self.bytes()[start..]
            .iter()
            .position(|&b| b == quote)
            .ok_or("npy header: a string is not closed")?;
        // The quotes are ASCII, so both ends are character boundaries.
        let body = &self.text[start..start + len];
        if body.contains('\\') {
            return Err("npy header: escapes in strings are not supported".into());
        }
        self.at = start + len + 1;
        Ok(body.to_string())
    }

    fn word(&mut self, w: &str) -> bool {
        let hit = self.bytes()[self.at..].starts_with(w.as_bytes())
            && !self
                .bytes()
                .get(self.at + w.len())
                .is_some_and(|b| b.is_ascii_alphanumeric() || *b == b'_');
        if hit {
            self.at += w.len();
        }
        hit
    }

    /// `(a, b, ...)` or `[a, b, ...]` of non-negative integers. As in Python, `(3)` is an int,
    /// not a tuple, so a one-element tuple needs its comma.
    fn shape(&mut self) -> Result<Vec<u64>, String> {
        let (open, close) = match self.peek() {
            Some(b'(') => (b'(', b')'),
            Some(b'[') => (b'[', b']'),
            _ => return Err("npy header: shape is not a tuple".into()),
        };
        self.expect(open)?;
        let mut dims = Vec::new();
        let mut comma_after_last = false;
        while !self.eat(close) {
            dims.push(self.int()?);
            comma_after_last = self.eat(b',');
            if !comma_after_last {
                self.expect(close)?;
                break;
            }
        }
        if open == b'(' && dims.len() == 1 && !comma_after_last {
            return Err("npy header: shape is not a tuple of non-negative integers".into());
        }
        Ok(dims)
    }

    /// Decimal digits, with the `L` suffix Python 2's numpy wrote.
    fn int(&mut self) -> Result<u64, String> {
        self.skip_space();
        let start = self.at;
        while self.bytes().get(self.at).is_some_and(u8::is_ascii_digit) {
            self.at += 1;
        }
        if self.at == start {
            return Err("npy header: shape is not a tuple of non-negative integers".into());
        }
        let digits = &self.text[start..self.at];
        let value = digits
            .parse::<u64>()
            .map_err(|_| format!("npy header: dimension {digits} does not fit 64 bits"))?;
        if self.bytes().get(self.at) == Some(&b'L') {
            self.at += 1;
        }
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields(descr: &str, fortran_order: bool, shape: &[u64]) -> Fields {
        Fields {
            descr: descr.into(),
            fortran_order,
            shape: shape.to_vec(),
        }
    }

    #[test]
    fn reads_what_numpy_writes() {
        let cases = [
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (3, 4), }          \n",
                fields("<f8", false, &[3, 4]),
            ),
            (
                "{'descr': '|b1', 'fortran_order': True, 'shape': (7,), }",
                fields("|b1", true, &[7]),
            ),
            (
                "{'descr': '<i8', 'fortran_order': False, 'shape': (), }",
                fields("<i8", false, &[]),
            ),
            (
                "{\"shape\": [2, 5L], \"descr\": \">u2\", \"fortran_order\": False}",
                fields(">u2", false, &[2, 5]),
            ),
        ];
        for (text, want) in cases {
            assert_eq!(parse(text).unwrap(), want, "{text}");
        }
    }

    #[test]
    fn names_what_is_wrong() {
        let cases = [
            ("", "expected '{', found the end"),
            ("['descr']", "expected '{' at byte 0, found '['"),
            ("{'descr': '<f8', 'fortran_order': False}", "no 'shape'"),
            (
                "{'descr': '<f8', 'fortran_order': 0, 'shape': (1,)}",
                "'fortran_order' is not a bool",
            ),
            (
                "{'descr': [('a', '<f8')], 'fortran_order': False, 'shape': (1,)}",
                "structured dtypes are not supported",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': 3}",
                "shape is not a tuple",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (3)}",
                "not a tuple of non-negative integers",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (-3,)}",
                "not a tuple of non-negative integers",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (99999999999999999999,)}",
                "dimension 99999999999999999999 does not fit 64 bits",
            ),
            (
                "{'descr': '<f8', 'descr': '<f4', 'fortran_order': False, 'shape': (1,)}",
                "repeats the key 'descr'",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (1,), 'x': 1}",
                "unexpected key 'x'",
            ),
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (1,)} x",
                "expected the end of the header",
            ),
            ("{'descr': '<f8", "a string is not closed"),
            ("{'de\\scr': 1}", "escapes in strings are not supported"),
            (
                "{'descr': '<f8', 'fortran_order': Falsely, 'shape': (1,)}",
                "'fortran_order' is not a bool",
            ),
        ];
        for (text, needle) in cases {
            let e = parse(text).unwrap_err();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }

    /// The input that stalled the previous parser for about a minute (fuzz, npz_loader): nested
    /// tuples are refused at the first inner bracket, and a long header takes one pass.
    #[test]
    fn nested_tuples_are_refused_in_one_pass() {
        let nested = format!(
            "{{'descr': '<f4', 'fortran_order': False, 'shape': {}",
            "(6,".repeat(20_000)
        );
        let e = parse(&nested).unwrap_err();
        assert!(e.contains("not a tuple of non-negative integers"), "{e}");
        let long = format!(
            "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}), }}",
            "1, ".repeat(20_000)
        );
        assert_eq!(parse(&long).unwrap().shape.len(), 20_000);
    }
}
