//! Value parsers for numeric flags: every count and duration is range-checked by clap, so a
//! bad value is a usage error naming the flag, never a panic further down.

use clap::builder::{RangedU64ValueParser, TypedValueParser};

/// A whole number in `min..=max`.
pub fn count(min: u64, max: u64) -> impl TypedValueParser<Value = usize> {
    RangedU64ValueParser::<usize>::new().range(min..=max)
}

/// A finite number in `[min, max]` (rates in Hz, durations in seconds).
pub fn finite_in(min: f64, max: f64) -> impl Fn(&str) -> Result<f64, String> + Clone {
    move |s: &str| {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("\"{s}\" is not a number"))?;
        if v.is_finite() && (min..=max).contains(&v) {
            Ok(v)
        } else {
            Err(format!("{s} is not in [{min}, {max}]"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finite_in_refuses_nan_inf_and_out_of_range() {
        let p = finite_in(0.01, 100.0);
        assert_eq!(p("5"), Ok(5.0));
        for bad in ["NaN", "inf", "-1", "1e-320", "101", "x"] {
            assert!(p(bad).is_err(), "{bad}");
        }
    }
}
