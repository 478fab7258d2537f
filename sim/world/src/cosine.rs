//! `cos` in plain arithmetic, for the shadowing fields' sums of cosines: libm's `cos`, one call at
//! a time, was the largest cost of a crowded run. fdlibm's algorithm (Cody–Waite reduction by
//! π/2 in two parts, its polynomials on [−π/4, π/4]), branch-free, so a loop over a field's
//! features vectorizes; within 2 ulp of libm for |x| up to [`MAX_ARG`] (tested), where the
//! callers fall back to libm.

#![allow(
    clippy::excessive_precision,
    reason = "fdlibm's constants, digit for digit as it prints them"
)]

/// Beyond this the two-part reduction loses accuracy: callers use `f64::cos`.
pub const MAX_ARG: f64 = 1e6;

/// 1.5 · 2⁵²: adding it rounds a double of magnitude below 2⁵¹ to an integer, kept in the low
/// bits of the sum's mantissa.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
/// π/2 in two parts: the first 33 bits (so that n · PIO2_1 is exact for n < 2²⁰), the rest.
const PIO2_1: f64 = 1.570_796_326_734_125_614_17;
const PIO2_1T: f64 = 6.077_100_506_506_192_249_32e-11;

/// `cos x` for |x| ≤ [`MAX_ARG`] (NaN for NaN).
#[inline(always)]
pub fn cos(x: f64) -> f64 {
    // x = n·π/2 + r, |r| ≤ π/4.
    let shifted = x * std::f64::consts::FRAC_2_PI + ROUND_MAGIC;
    let n = shifted - ROUND_MAGIC;
    let r = (x - n * PIO2_1) - n * PIO2_1T;
    let quadrant = shifted.to_bits() & 3;
    let (c, s) = (kernel_cos(r), kernel_sin(r));
    // cos(r + n·π/2) = cos r, −sin r, −cos r, sin r.
    let v = if quadrant & 1 == 0 { c } else { s };
    if quadrant == 1 || quadrant == 2 { -v } else { v }
}

/// fdlibm's `__kernel_cos` without the tail term (r is exact here): on |r| ≤ π/4.
#[inline(always)]
fn kernel_cos(r: f64) -> f64 {
    let z = r * r;
    let p = z
        * (4.166_666_666_666_660_190_37e-02
            + z * (-1.388_888_888_887_410_957_49e-03
                + z * (2.480_158_728_947_672_941_78e-05
                    + z * (-2.755_731_435_139_066_330_35e-07
                        + z * (2.087_572_321_298_174_827_90e-09 + z * -1.135_964_755_778_819_482_65e-11)))));
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    w + (((1.0 - w) - hz) + z * p)
}

/// fdlibm's `__kernel_sin` without the tail term: on |r| ≤ π/4.
#[inline(always)]
fn kernel_sin(r: f64) -> f64 {
    let z = r * r;
    let v = z * r;
    let p = 8.333_333_333_322_489_461_24e-03
        + z * (-1.984_126_982_985_794_931_34e-04
            + z * (2.755_731_370_707_006_767_89e-06
                + z * (-2.505_076_025_340_686_341_95e-08 + z * 1.589_690_995_211_550_102_21e-10)));
    r + v * (-1.666_666_666_666_663_243_48e-01 + z * p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cos_is_within_two_ulp_of_libm() {
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut worst = 0.0f64;
        for range in [1.0, 10.0, 1e3, MAX_ARG] {
            for _ in 0..200_000 {
                let x = (2.0 * uniform() - 1.0) * range;
                let (mine, libm) = (cos(x), x.cos());
                // In ulps of the result; near a zero of cos, of 10⁻¹⁷ (a sum of cosines is
                // judged by its absolute error).
                let ulp = (libm.abs() * f64::EPSILON).max(1e-17);
                worst = worst.max((mine - libm).abs() / ulp);
            }
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(cos(0.0), 1.0);
        assert!(cos(f64::NAN).is_nan());
    }
}
