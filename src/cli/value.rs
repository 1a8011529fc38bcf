//! Value parsers for numeric flags: clap names the flag and the value in its error, so a NaN, an
//! infinity or an out-of-range number never reaches the library.

use clap::builder::RangedU64ValueParser;

/// A whole number in `min..=max`; clap says "<v> is not in <min>..=<max>".
pub fn count(min: u64, max: u64) -> RangedU64ValueParser<usize> {
    RangedU64ValueParser::new().range(min..=max)
}

/// A finite number ("NaN" and "inf" parse as f64 and are refused here).
fn finite(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("\"{s}\" is not a number"))?;
    match v.is_finite() {
        true => Ok(v),
        false => Err(format!("{s} is not a finite number")),
    }
}

/// A number in [0, 1]: a rate, a fraction or an IoU.
pub fn unit_interval(s: &str) -> Result<f64, String> {
    let v = finite(s)?;
    match (0.0..=1.0).contains(&v) {
        true => Ok(v),
        false => Err(format!("{s} is not in [0, 1]")),
    }
}

/// A number in [0, 1).
pub fn fraction_below_one(s: &str) -> Result<f64, String> {
    let v = finite(s)?;
    match (0.0..1.0).contains(&v) {
        true => Ok(v),
        false => Err(format!("{s} is not in [0, 1)")),
    }
}

/// A finite number in `[min, max]`: a rate in Hz or a duration in seconds.
pub fn finite_in(min: f64, max: f64) -> impl Fn(&str) -> Result<f64, String> + Clone {
    move |s: &str| {
        let v = finite(s)?;
        match (min..=max).contains(&v) {
            true => Ok(v),
            false => Err(format!("{s} is not in [{min}, {max}]")),
        }
    }
}

/// A finite number above 0.
pub fn positive_finite(s: &str) -> Result<f64, String> {
    let v = finite(s)?;
    match v > 0.0 {
        true => Ok(v),
        false => Err(format!("{s} is not above 0")),
    }
}

/// A finite number at least 0.
pub fn non_negative_finite(s: &str) -> Result<f64, String> {
    let v = finite(s)?;
    match v >= 0.0 {
        true => Ok(v),
        false => Err(format!("{s} is negative")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_are_finite_and_in_range() {
        assert_eq!(unit_interval("0"), Ok(0.0));
        assert_eq!(unit_interval("1"), Ok(1.0));
        assert_eq!(fraction_below_one("0.2"), Ok(0.2));
        assert_eq!(positive_finite("1e-9"), Ok(1e-9));
        assert_eq!(non_negative_finite("0"), Ok(0.0));
        for bad in ["NaN", "nan", "inf", "-inf", "x", ""] {
            for p in [
                unit_interval,
                fraction_below_one,
                positive_finite,
                non_negative_finite,
            ] {
                assert!(p(bad).is_err(), "{bad:?}");
            }
        }
        assert!(unit_interval("1.0000001").is_err());
        let rate = finite_in(0.01, 100.0);
        assert_eq!(rate("5"), Ok(5.0));
        for bad in ["NaN", "inf", "-1", "1e-320", "101", "x"] {
            assert!(rate(bad).is_err(), "{bad}");
        }
        assert!(unit_interval("-0.1").is_err());
        assert!(fraction_below_one("1").is_err());
        assert!(positive_finite("0").is_err());
        assert!(non_negative_finite("-1e-300").is_err());
        assert_eq!(finite("NaN"), Err("NaN is not a finite number".into()));
    }
}
