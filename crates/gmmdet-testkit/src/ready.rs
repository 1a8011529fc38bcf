//! The `ready:` line: what a gmmdet process (`serve`, `synthetic-detector`, `tail`,
//! `gmmdet-tunnel`, the benches' helpers) prints once it can be used, and the one parser of it.

/// A `ready:` line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ready {
    line: String,
}

impl Ready {
    pub const PREFIX: &'static str = "ready:";

    /// The line, if it is a `ready:` line.
    pub fn parse(line: &str) -> Option<Ready> {
        line.starts_with(Self::PREFIX).then(|| Ready {
            line: line.trim_end().to_string(),
        })
    }

    /// The `ready:` message in a log line (`gmmdet-tunnel` logs it through tracing, after a
    /// timestamp and a level): from the prefix, where it starts a word.
    pub fn find(line: &str) -> Option<Ready> {
        line.match_indices(Self::PREFIX)
            .find(|(i, _)| *i == 0 || line[..*i].ends_with(char::is_whitespace))
            .and_then(|(i, _)| Self::parse(&line[i..]))
    }

    /// The whole line.
    pub fn line(&self) -> &str {
        &self.line
    }

    /// What follows `ready:`.
    pub fn rest(&self) -> &str {
        self.line[Self::PREFIX.len()..].trim_start()
    }

    /// `serve`'s metrics address (`HOST:PORT` of "metrics on http://HOST:PORT/metrics").
    pub fn metrics_addr(&self) -> Option<&str> {
        const AT: &str = "metrics on http://";
        let start = self.line.find(AT)? + AT.len();
        let addr = &self.line[start..];
        Some(addr.split(['/', ' ', ',', ')']).next().unwrap_or(addr))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_line_starting_with_the_prefix_is_ready() {
        assert!(Ready::parse("ready: x/logits -> x/verdicts").is_some());
        assert!(Ready::parse("stopped: 3 batches").is_none());
        assert!(Ready::parse(" ready: indented").is_none());
        assert!(Ready::parse("ready").is_none());
    }

    #[test]
    fn a_logged_ready_message_is_found_after_its_prefix() {
        let r = Ready::find("2026-12-22T12:00:00Z  INFO gmmdet_tunnel: ready: s (Both)").unwrap();
        assert_eq!(r.line(), "ready: s (Both)");
        assert!(Ready::find("INFO: already: no").is_none());
        assert!(Ready::find("no such line").is_none());
    }

    #[test]
    fn the_metrics_address_is_read_from_serves_line() {
        let r = Ready::parse(
            "ready: s/logits -> s/verdicts, model m (D = 7, 6 classes, threshold -3.5), metrics on http://127.0.0.1:39123/metrics\n",
        )
        .unwrap();
        assert_eq!(r.metrics_addr(), Some("127.0.0.1:39123"));
        let none = Ready::parse("ready: s/logits -> s/verdicts").unwrap();
        assert_eq!(none.metrics_addr(), None);
        assert_eq!(none.rest(), "s/logits -> s/verdicts");
    }
}
