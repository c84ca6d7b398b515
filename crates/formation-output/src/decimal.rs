//! `f64` as text, byte for byte what Rust's `{}` (`Display`) writes, about
//! twice as fast: the shortest round-trip digits come from `zmij`, laid out
//! the way `Display` lays them out (no exponent, no trailing `.0`).
//!
//! A row of `timeseries.csv` at N = 1 000 is about 10 000 floats; with
//! `Display` they were over half of `formation sim`'s instructions there
//! (docs/performance.md), and the plant formats each row on its step's path.

use std::fmt::Write as _;

/// Appends `x` to `out` exactly as `write!(out, "{x}")` would.
///
/// Both algorithms pick the shortest digits that read back as `x`; when two
/// candidates of that length are equally close, `Display` rounds the tie up
/// and `zmij` to even. A tie needs the exact decimal expansion of `x` to be
/// at most one digit longer than the shortest, i.e. short (≤ 18 digits); such
/// values — integers, dyadic fractions with few bits, |x| above ~1e14 —
/// and subnormals go to `Display` itself. Every other value (every full
/// 53-bit mantissa below 1.4e14) takes the fast path.
pub(crate) fn push_f64(out: &mut String, x: f64) {
    let bits = x.to_bits();
    let biased = ((bits >> 52) & 0x7ff) as i32;
    if biased == 0 || biased == 0x7ff {
        // Zero, subnormals, infinities and NaN.
        let _ = write!(out, "{x}");
        return;
    }
    let e2 = biased - 1075; // |x| = m · 2^e2, 2^52 ≤ m < 2^53
    let m = (bits & ((1 << 52) - 1)) | (1 << 52);
    let q = e2 + m.trailing_zeros() as i32; // |x| = odd · 2^q
                                            // Digits of the exact expansion: −q after the point, plus the integer
                                            // part's (floor(log10 |x|) + 1, here with a margin of about one).
    let log10 = ((e2 + 52) as f64 * std::f64::consts::LOG10_2).floor() as i32;
    let exact_digits = -q + log10 + 1;
    if q >= 0 || exact_digits <= 20 {
        let _ = write!(out, "{x}");
        return;
    }
    let mut buf = zmij::Buffer::new();
    let s = buf.format_finite(x);
    let s = match s.strip_prefix('-') {
        Some(rest) => {
            out.push('-');
            rest
        }
        None => s,
    };
    // An exponent is "e" and at most a sign and three digits: look there only.
    let tail = s.len().saturating_sub(5);
    let Some(e) = s.as_bytes()[tail..].iter().position(|&b| b == b'e').map(|i| tail + i) else {
        // Already positional: "0.000015", "1234.5678" ("123.0" cannot occur:
        // integers went to `Display`).
        out.push_str(s);
        return;
    };
    // "d.ddde±X" or "de±X": the point goes after 1 + X digits.
    let exp: i32 = s[e + 1..].parse().unwrap_or(0);
    let (int, frac) = match s.as_bytes()[..e].iter().position(|&b| b == b'.') {
        Some(dot) => (&s[..dot], &s[dot + 1..e]),
        None => (&s[..e], ""),
    };
    let digits = int.len() as i32 + frac.len() as i32;
    let point = int.len() as i32 + exp;
    if point <= 0 {
        out.push_str("0.");
        push_zeros(out, (-point) as usize);
        out.push_str(int);
        out.push_str(frac);
    } else if point >= digits {
        out.push_str(int);
        out.push_str(frac);
        push_zeros(out, (point - digits) as usize);
    } else {
        // int is one digit, so the point falls inside frac.
        let split = (point - int.len() as i32) as usize;
        out.push_str(int);
        out.push_str(&frac[..split]);
        out.push('.');
        out.push_str(&frac[split..]);
    }
}

fn push_zeros(out: &mut String, mut n: usize) {
    const ZEROS: &str = "0000000000000000000000000000000000000000000000000000000000000000";
    while n > 0 {
        let k = n.min(ZEROS.len());
        out.push_str(&ZEROS[..k]);
        n -= k;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn display(x: f64) -> String {
        format!("{x}")
    }

    fn ours(x: f64) -> String {
        let mut s = String::new();
        push_f64(&mut s, x);
        s
    }

    #[test]
    fn writes_what_display_writes_for_every_kind_of_value() {
        // xorshift: the same values every run.
        let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let unit = |r: u64| (r >> 11) as f64 / (1u64 << 53) as f64;
        for i in 0..400_000u64 {
            let r = next();
            let x = match i % 5 {
                0 => f64::from_bits(r),
                1 => unit(r) * 10f64.powi((r % 40) as i32 - 20),
                2 => ((r % 2_000_001) as f64 - 1e6) * 1e-3,
                3 => unit(r) - 0.5,
                // Dyadic fractions with few bits: where ties live.
                _ => {
                    ((r >> 40) | 1) as f64 * 2f64.powi(-((r % 64) as i32)) * if r & (1 << 20) != 0 { -1.0 } else { 1.0 }
                }
            };
            assert_eq!(ours(x), display(x), "bits {:#x}", x.to_bits());
        }
    }

    #[test]
    fn ties_and_edges_match_display() {
        let tie = 201_409_170_638_417.0 + 0.125; // exact; Display: …17.13, round-to-even: …17.12
        let small_tie = 1001.0 / (1u64 << 20) as f64;
        for x in [
            tie,
            small_tie,
            0.0,
            -0.0,
            1.0,
            -1.5,
            0.1,
            1e-7,
            1.5e-5,
            123_456.0,
            1e15,
            1e16,
            1e23,
            5e-324,
            f64::MIN_POSITIVE,
            f64::MAX,
            f64::MIN,
            f64::EPSILON,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            std::f64::consts::PI,
            -std::f64::consts::E * 1e-9,
        ] {
            assert_eq!(ours(x), display(x), "{x:e}");
        }
    }
}
