//! Exact decimal-seconds <-> nanosecond conversion for text trajectory formats.
//!
//! TUM files store seconds as decimals (`1403715540.412142992`, `1.403715524907143116e+09`).
//! Parsing them through `f64` loses ~0.2 us at epoch-sized values; parsing the digits keeps the
//! nanoseconds the recorder wrote, so association never depends on rounding.

use super::super::types::TimestampNs;

/// Parses a decimal number of seconds (optional sign, fraction and exponent) to nanoseconds,
/// rounding half away from zero below 1 ns. Returns `None` for anything that is not a finite
/// decimal number in range.
pub fn parse_seconds_to_ns(text: &str) -> Option<TimestampNs> {
    let s = text.trim();
    let (neg, s) = match s.as_bytes().first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    let (mantissa, exp) = match s.find(['e', 'E']) {
        Some(i) => (&s[..i], s[i + 1..].parse::<i32>().ok()?),
        None => (s, 0),
    };
    let (int_part, frac_part) = match mantissa.find('.') {
        Some(i) => (&mantissa[..i], &mantissa[i + 1..]),
        None => (mantissa, ""),
    };
    if int_part.is_empty() && frac_part.is_empty() {
        return None;
    }
    if !int_part
        .bytes()
        .chain(frac_part.bytes())
        .all(|b| b.is_ascii_digit())
    {
        return None;
    }
    // value = digits * 10^(exp - frac_len) seconds = digits * 10^(exp - frac_len + 9) ns.
    let digits = format!("{int_part}{frac_part}");
    let digits = digits.trim_start_matches('0');
    let shift = exp as i64 - frac_part.len() as i64 + 9;
    if digits.len() > 36 {
        return None;
    }
    let value: i128 = if digits.is_empty() {
        0
    } else {
        digits.parse().ok()?
    };
    let ns: i128 = if shift >= 0 {
        if shift > 30 {
            return if value == 0 { Some(0) } else { None };
        }
        value.checked_mul(10i128.pow(shift as u32))?
    } else {
        let down = -shift;
        if down > 38 {
            0
        } else {
            let div = 10i128.pow(down as u32);
            (value + div / 2) / div
        }
    };
    let ns = if neg { -ns } else { ns };
    TimestampNs::try_from(ns).ok()
}

/// Formats nanoseconds as exact decimal seconds with nine fractional digits.
pub fn format_ns_as_seconds(t: TimestampNs) -> String {
    let sign = if t < 0 { "-" } else { "" };
    let a = t.unsigned_abs();
    format!("{sign}{}.{:09}", a / 1_000_000_000, a % 1_000_000_000)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_forms_found_in_real_files() {
        assert_eq!(
            parse_seconds_to_ns("1403715540.412142992"),
            Some(1_403_715_540_412_142_992)
        );
        assert_eq!(
            parse_seconds_to_ns("1.403715524907143116e+09"),
            Some(1_403_715_524_907_143_116)
        );
        assert_eq!(
            parse_seconds_to_ns("1403715540.4621429443"),
            Some(1_403_715_540_462_142_944)
        );
        assert_eq!(parse_seconds_to_ns("12"), Some(12_000_000_000));
        assert_eq!(parse_seconds_to_ns("-0.5"), Some(-500_000_000));
        assert_eq!(parse_seconds_to_ns(".25"), Some(250_000_000));
        assert_eq!(parse_seconds_to_ns("2.5E-9"), Some(3));
        assert_eq!(parse_seconds_to_ns("0"), Some(0));
    }

    #[test]
    fn rejects_garbage() {
        for bad in [
            "", "abc", "1.2.3", "nan", "inf", "1e", "--1", ".", "1e99", "12a",
        ] {
            assert_eq!(parse_seconds_to_ns(bad), None, "{bad}");
        }
    }

    #[test]
    fn format_round_trips() {
        for t in [0i64, 1, 1_403_715_540_412_142_992, -500_000_000] {
            assert_eq!(parse_seconds_to_ns(&format_ns_as_seconds(t)), Some(t));
        }
    }
}
