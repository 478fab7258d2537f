//! `exp`, `ln`, `Σ` and the normal upper tail in plain arithmetic, for loops over every particle.
//!
//! The standard library's calls go to libm one value at a time, and they were most of a filter
//! tick. These are branch-free (selects, not jumps) and use only additions, multiplications, one
//! division and bit moves, so a loop over particles that calls them is vectorized by the compiler
//! on any x86-64 or AArch64. `exp` and `ln` stay within 2 ulp of the correctly rounded result
//! over their whole range (tested below against the standard library), so the filter's
//! arithmetic is that of libm up to the last bits, not an approximation of it. The upper tail is
//! Numerical Recipes' fit (relative error below 1.2·10⁻⁷).

#![allow(
    clippy::excessive_precision,
    reason = "fdlibm's constants, digit for digit as it prints them"
)]

/// 1.5 · 2⁵²: adding it rounds a double of magnitude below 2⁵¹ to an integer, kept in the low
/// bits of the sum's mantissa.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// Below this `exp` returns 0 (the true value is subnormal or smaller); above the other bound it
/// returns +∞ (the true value is within a factor 2 of the largest double, or overflows).
const EXP_MIN_ARG: f64 = -708.0;
const EXP_MAX_ARG: f64 = 709.0;

/// `eˣ`; `exp(−∞) = 0`, `exp(NaN) = NaN`, 0 below −708, +∞ above 709.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    let xc = x.clamp(EXP_MIN_ARG, EXP_MAX_ARG);
    // x = k·ln 2 + r, |r| ≤ ln 2 / 2 (Cody and Waite's two-part ln 2 keeps r exact).
    let shifted = xc * LOG2_E + ROUND_MAGIC;
    let k = shifted - ROUND_MAGIC;
    let (hi, lo) = (xc - k * LN2_HI, k * LN2_LO);
    let r = hi - lo;
    // eʳ as fdlibm's e_exp.c writes it: a rational form whose P1…P5 (its Remez coefficients)
    // keep the error below 2⁻⁵⁹ on |r| ≤ ln 2 / 2.
    let t = r * r;
    let c = r - t
        * (1.666_666_666_666_660_190_37e-1
            + t * (-2.777_777_777_701_559_338_42e-3
                + t * (6.613_756_321_437_934_361_17e-5
                    + t * (-1.653_390_220_546_525_153_90e-6 + t * 4.138_136_797_057_238_460_39e-8))));
    let p = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
    // 2ᵏ: k sits in the low bits of `shifted`, k + 1023 is the exponent field.
    let k_bits = shifted.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    let scale = f64::from_bits(k_bits.wrapping_add(1023) << 52);
    let y = p * scale;
    let y = if x < EXP_MIN_ARG { 0.0 } else { y };
    let y = if x > EXP_MAX_ARG { f64::INFINITY } else { y };
    if x.is_nan() { x } else { y }
}

/// `ln x`; `ln 0 = −∞`, `ln ∞ = ∞`, NaN for negative or NaN `x`.
#[inline(always)]
pub fn ln(x: f64) -> f64 {
    // Subnormals: scale into the normal range first.
    let tiny = x < f64::MIN_POSITIVE;
    let xs = if tiny { x * 18_014_398_509_481_984.0 } else { x };
    let y = ln_scaled(xs, if tiny { 54.0 } else { 0.0 });
    let y = if x == 0.0 { f64::NEG_INFINITY } else { y };
    let y = if x == f64::INFINITY { x } else { y };
    if x < 0.0 || x.is_nan() { f64::NAN } else { y }
}

/// [`ln`] of a positive, finite, normal `x` (at least `f64::MIN_POSITIVE`), to the bit, without
/// the checks for the values it excludes: for the loops whose argument is clamped away from 0.
#[inline(always)]
pub fn ln_normal(x: f64) -> f64 {
    ln_scaled(x, 0.0)
}

/// `ln(xs) − scale_log2 · ln 2` for a positive normal `xs`.
#[inline(always)]
fn ln_scaled(xs: f64, scale_log2: f64) -> f64 {
    let bits = xs.to_bits();
    // x = m·2ᵉ with m in [√½, √2): take the exponent field, and if the mantissa is above √2
    // halve it and count one more.
    let m1 = f64::from_bits((bits & 0x000F_FFFF_FFFF_FFFF) | 0x3FF0_0000_0000_0000);
    let big = m1 > std::f64::consts::SQRT_2;
    let m = if big { 0.5 * m1 } else { m1 };
    // The exponent field as a double without an integer conversion (which would not vectorize).
    let field = f64::from_bits((bits >> 52) | 0x4330_0000_0000_0000) - 4_503_599_627_370_496.0;
    let e = field - 1023.0 + if big { 1.0 } else { 0.0 } - scale_log2;
    // ln m = ln(1 + f) = 2 atanh(s), s = f / (2 + f), as in fdlibm's e_log.c (Lg1…Lg7: its
    // minimax coefficients, error below 2⁻⁵⁸·⁴⁵).
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (3.999_999_999_940_941_908e-1 + w * (2.222_219_843_214_978_396e-1 + w * 1.531_383_769_920_937_332e-1));
    let t2 = z
        * (6.666_666_666_666_735_130e-1
            + w * (2.857_142_874_366_239_149e-1
                + w * (1.818_357_216_161_805_012e-1 + w * 1.479_819_860_511_658_591e-1)));
    let r = t2 + t1;
    let hfsq = 0.5 * f * f;
    e * LN2_HI - ((hfsq - (s * (hfsq + r) + e * LN2_LO)) - f)
}

/// `P(X ≥ x)` for a standard normal X (`erfc` by the Chebyshev fit of Numerical Recipes,
/// relative error below 1.2e-7).
#[inline(always)]
pub fn upper_tail(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * exp(poly);
    if x >= 0.0 { 0.5 * erfc } else { 1.0 - 0.5 * erfc }
}

/// `Σ xs` in eight interleaved partial sums: independent additions that pipeline and vectorize
/// (one running sum waits on every addition), in a fixed order, so the result is deterministic.
#[inline]
pub(crate) fn sum(xs: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let chunks = xs.chunks_exact(8);
    let rest: f64 = chunks.remainder().iter().sum();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f64>() + rest
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The distance in units in the last place between two finite doubles of one sign.
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    /// Values spread evenly in bit pattern (so in magnitude) and uniformly in [lo, hi].
    pub(crate) fn samples(lo: f64, hi: f64) -> impl Iterator<Item = f64> {
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        (0..400_000).map(move |_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            lo + (hi - lo) * ((state >> 11) as f64 / (1u64 << 53) as f64)
        })
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        let mut worst = 0;
        for x in samples(-708.0, 709.0)
            .chain(samples(-40.0, 1.0))
            .chain(samples(-1e-6, 1e-6))
        {
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        assert!(worst <= 2, "{worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp(-800.0), 0.0);
        assert_eq!(exp(800.0), f64::INFINITY);
        assert!(exp(f64::NAN).is_nan());
    }

    #[test]
    fn ln_is_within_two_ulp_of_libm() {
        let mut worst = 0;
        let tiny = samples(0.0, 1.0).map(|u| f64::from_bits((u * 4.4e15) as u64 + 1));
        let wide = samples(-700.0, 700.0).map(f64::exp);
        for x in samples(0.5, 2.0).chain(samples(0.999, 1.001)).chain(wide).chain(tiny) {
            worst = worst.max(ulps(ln(x), x.ln()));
        }
        assert!(worst <= 2, "{worst} ulp");
        assert_eq!(ln(1.0), 0.0);
        assert_eq!(ln(0.0), f64::NEG_INFINITY);
        assert_eq!(ln(f64::INFINITY), f64::INFINITY);
        assert_eq!(ln(f64::MAX), f64::MAX.ln());
        assert!(ln(-1.0).is_nan() && ln(f64::NAN).is_nan());
    }

    #[test]
    fn ln_normal_is_ln_to_the_bit() {
        for x in samples(-700.0, 700.0).map(f64::exp).chain(samples(0.25, 1e4)) {
            assert_eq!(ln_normal(x).to_bits(), ln(x).to_bits(), "{x}");
        }
        assert_eq!(ln_normal(f64::MIN_POSITIVE), ln(f64::MIN_POSITIVE));
    }

    #[test]
    fn the_upper_tail_is_the_normal_one() {
        assert!((upper_tail(0.0) - 0.5).abs() < 1e-7);
        assert!((upper_tail(1.959_964) - 0.025).abs() < 1e-6);
        assert!((upper_tail(-1.0) - 0.841_344_7).abs() < 1e-6);
        assert!(upper_tail(40.0) >= 0.0 && upper_tail(-40.0) <= 1.0);
    }
}
