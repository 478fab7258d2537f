//! Smooth functions of one variable read from a table, for the loops over every particle: the
//! robust RSS likelihood is `ln B + softplus(c − z²/2 − ln D)`, and an `exp` and a `ln` per
//! particle and reading (each with a division) become a cubic read from a cell.
//!
//! Each cell holds the cubic that matches the function's value and slope at both of its ends
//! (Hermite): the error is at most `h⁴/384 · max|f⁗|` for cells of width h (below 10⁻¹⁰ for
//! both tables here; tested below), and the pieces join without a step. The tables are built
//! from this crate's own `exp` and `ln`, so they are the same bits on every machine.

use crate::fast_math::{self, upper_tail};
use std::sync::LazyLock;

/// A power of two: an index masked by `CELLS − 1` needs no bounds check, so the loops that read
/// the tables still vectorize (the reads become gathers).
const CELLS: usize = 4096;
/// 1.5 · 2⁵², as in `fast_math`: adding it rounds to an integer kept in the mantissa's low bits.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

pub(crate) struct CubicTable {
    lo: f64,
    cells_per_unit: f64,
    /// Per cell, the cubic's coefficients in the position within the cell, s ∈ [0, 1].
    coef: Box<[[f64; 4]; CELLS]>,
}

impl std::fmt::Debug for CubicTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hi = self.lo + (CELLS - 1) as f64 / self.cells_per_unit;
        write!(f, "CubicTable({CELLS} cells on [{}, {hi}])", self.lo)
    }
}

impl CubicTable {
    /// `f(v)` = (value, slope) on `[lo, hi]`; outside it the table holds the value at the end.
    fn new(lo: f64, hi: f64, f: impl Fn(f64) -> (f64, f64)) -> Self {
        let h = (hi - lo) / (CELLS - 1) as f64;
        let mut coef = vec![[0.0; 4]; CELLS];
        for (k, c) in coef.iter_mut().enumerate() {
            let v0 = lo + k as f64 * h;
            let ((f0, d0), (f1, d1)) = (f(v0), f(v0 + h));
            let (d0, d1) = (d0 * h, d1 * h);
            *c = [f0, d0, 3.0 * (f1 - f0) - 2.0 * d0 - d1, 2.0 * (f0 - f1) + d0 + d1];
        }
        CubicTable {
            lo,
            cells_per_unit: 1.0 / h,
            coef: coef.into_boxed_slice().try_into().expect("CELLS cells"),
        }
    }

    /// The function at `v` (NaN for NaN).
    #[inline(always)]
    pub(crate) fn at(&self, v: f64) -> f64 {
        let (cell, s) = self.locate(v);
        cubic(self.coef[cell], s)
    }

    /// [`CubicTable::at`] at four values, the same bits: the four cells found first, so each
    /// row is read as one wide load.
    #[inline(always)]
    pub(crate) fn at4(&self, v: [f64; 4]) -> [f64; 4] {
        let found = v.map(|v| self.locate(v));
        let rows = found.map(|(cell, _)| self.coef[cell]);
        std::array::from_fn(|i| cubic(rows[i], found[i].1))
    }

    /// The cell of `v` and the position within it, s ∈ [0, 1].
    #[inline(always)]
    fn locate(&self, v: f64) -> (usize, f64) {
        let x = ((v - self.lo) * self.cells_per_unit).clamp(0.0, (CELLS - 1) as f64);
        // ⌊x⌋ without a conversion to an integer (which would not vectorize): round x − ½ to an
        // integer in the mantissa; for x an integer it may round down one, and s is then 1.
        let shifted = (x - 0.5) + ROUND_MAGIC;
        let k = shifted - ROUND_MAGIC;
        let cell = (shifted.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as usize) & (CELLS - 1);
        (cell, x - k)
    }
}

/// A cell's cubic at s.
#[inline(always)]
fn cubic([c0, c1, c2, c3]: [f64; 4], s: f64) -> f64 {
    c0 + s * (c1 + s * (c2 + s * c3))
}

/// Where `softplus(v) = ln(1 + eᵛ)` is tabulated; below, it is under 5·10⁻¹⁸ (0 to a double
/// added to a log-likelihood); above, it is `v` to the last bit.
const SOFTPLUS_LO: f64 = -40.0;
const SOFTPLUS_HI: f64 = 40.0;

static SOFTPLUS: LazyLock<CubicTable> = LazyLock::new(|| {
    CubicTable::new(SOFTPLUS_LO, SOFTPLUS_HI, |v| {
        let e = fast_math::exp(-v.abs());
        let value = v.max(0.0) + fast_math::ln(1.0 + e);
        let slope = if v >= 0.0 { 1.0 / (1.0 + e) } else { e / (1.0 + e) };
        (value, slope)
    })
});

/// The table of `ln(1 + eᵛ)`, fetched once before a loop (a lazy static checked inside the loop
/// would keep it from vectorizing).
pub(crate) fn softplus() -> Softplus {
    Softplus(&SOFTPLUS)
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Softplus(&'static CubicTable);

impl Softplus {
    /// `ln(1 + eᵛ)`.
    #[inline(always)]
    pub(crate) fn at(self, v: f64) -> f64 {
        let t = self.0.at(v);
        if v > SOFTPLUS_HI { v } else { t }
    }

    /// [`Softplus::at`] at four values.
    #[inline(always)]
    pub(crate) fn at4(self, v: [f64; 4]) -> [f64; 4] {
        let t = self.0.at4(v);
        std::array::from_fn(|i| if v[i] > SOFTPLUS_HI { v[i] } else { t[i] })
    }
}

/// Where `ln P(X ≥ x)` (X standard normal) is tabulated: below, P is 1 to a double; above, it
/// is below 10⁻⁹, under every floor its callers clamp it to.
const LN_TAIL_LO: f64 = -10.0;
const LN_TAIL_HI: f64 = 6.0;

static LN_UPPER_TAIL: LazyLock<CubicTable> = LazyLock::new(|| {
    // The slope of the fit itself (a central difference), not the normal density over P: the
    // fit's slope differs from that by more than the tables' error.
    let f = |x: f64| fast_math::ln(upper_tail(x));
    const DX: f64 = 1e-5;
    CubicTable::new(LN_TAIL_LO, LN_TAIL_HI, |x| (f(x), (f(x + DX) - f(x - DX)) / (2.0 * DX)))
});

/// The table of `ln P(X ≥ x)` for a standard normal X, from [`upper_tail`]; at most
/// `ln P(X ≥ 6)` (about −20.7) beyond 6.
pub(crate) fn ln_upper_tail() -> &'static CubicTable {
    &LN_UPPER_TAIL
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points spread over `[lo, hi]`, and an even grid over it that lands on cell ends.
    fn points(lo: f64, hi: f64) -> impl Iterator<Item = f64> {
        let grid = (0..=50_000).map(move |i| lo + (hi - lo) * f64::from(i) / 50_000.0);
        crate::fast_math::tests::samples(lo, hi).chain(grid)
    }

    #[test]
    fn softplus_is_within_1e_10_of_the_function_everywhere() {
        let exact = |v: f64| v.max(0.0) + (-v.abs()).exp().ln_1p();
        let softplus = |v| softplus().at(v);
        let worst = points(-60.0, 60.0)
            .map(|v| (softplus(v) - exact(v)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-10, "{worst}");
        assert_eq!(softplus(45.0), 45.0);
        assert!(softplus(-50.0).abs() < 1e-17);
        assert!(softplus(f64::NAN).is_nan());
    }

    /// Within the error of the fit it is made from (relative 1.2·10⁻⁷, and a step of that size
    /// at 0 where the fit's two halves meet), away from 0 within 10⁻¹⁰ of it.
    #[test]
    fn the_ln_upper_tail_is_that_of_upper_tail() {
        let worst = |near_zero: bool| {
            points(LN_TAIL_LO, LN_TAIL_HI)
                .filter(|x| (x.abs() < 0.01) == near_zero)
                .map(|x| (ln_upper_tail().at(x) - upper_tail(x).ln()).abs())
                .fold(0.0, f64::max)
        };
        assert!(worst(false) < 1e-10, "{}", worst(false));
        assert!(worst(true) < 1.2e-7, "{}", worst(true));
        assert_eq!(ln_upper_tail().at(-20.0), 0.0);
        assert!(ln_upper_tail().at(8.0) < (1e-9f64).ln());
    }
}
