//! Log-distance path loss with log-normal shadowing, and its least-squares calibration.

use crate::fast_math;
use serde::{Deserialize, Serialize};
use std::f64::consts::LN_10;
use thiserror::Error;

/// `rss_dbm = p0_dbm − 10·exponent·log10(d / 1 m) + N(0, sigma_db²)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathLossModel {
    /// RSS at 1 m, dBm.
    pub p0_dbm: f64,
    /// Path-loss exponent n.
    pub exponent: f64,
    /// σ of the log-normal shadowing, dB.
    pub sigma_db: f64,
}

/// Distances below this are clamped: the model is meaningless in the near field.
pub const MIN_DIST_M: f64 = 0.5;

impl PathLossModel {
    /// The model's mean RSS at `dist_m` (distances below [`MIN_DIST_M`] count as that).
    pub fn expected_rss_dbm(&self, dist_m: f64) -> f64 {
        self.p0_dbm - 10.0 * self.exponent * dist_m.max(MIN_DIST_M).log10()
    }

    /// [`PathLossModel::expected_rss_dbm`] from the squared distance, without a square root.
    #[inline(always)]
    pub fn expected_rss_from_dist2_dbm(&self, dist2_m2: f64) -> f64 {
        // 10·n·log10(d) = (5·n / ln 10)·ln(d²); the clamp keeps 0 and NaN (`max` passes over
        // NaN) away from the logarithm.
        self.p0_dbm - 5.0 * self.exponent / LN_10 * fast_math::ln_normal(dist2_m2.max(MIN_DIST_M * MIN_DIST_M))
    }
}

/// Why a path-loss fit failed.
#[derive(Debug, Error, PartialEq)]
pub enum FitError {
    /// Fewer pairs than the fit needs (how many there were).
    #[error("need at least 3 finite (distance, RSS) pairs, got {0}")]
    TooFewPairs(usize),
    /// Every pair at (nearly) the same distance: the exponent is not identifiable.
    #[error("all calibration distances are (nearly) equal: the exponent cannot be identified")]
    DegenerateDistances,
}

/// The fitted model and how well it fits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathLossFit {
    /// The fitted model.
    pub model: PathLossModel,
    /// Pairs used.
    pub pairs: usize,
    /// Mean residual: zero for least squares up to rounding; kept as a sanity figure.
    pub residual_mean_db: f64,
    /// Largest absolute residual, dB.
    pub residual_max_abs_db: f64,
}

/// Least squares of `rss = p0 − 10·n·log10(d)` over `(dist_m, rss_dbm)` pairs; sigma is the residual
/// standard deviation (with two degrees of freedom removed). Non-finite pairs are ignored.
pub fn fit_path_loss(pairs: &[(f64, f64)]) -> Result<PathLossFit, FitError> {
    let pts: Vec<(f64, f64)> = pairs
        .iter()
        .filter(|(d, r)| d.is_finite() && r.is_finite() && *d > 0.0)
        .map(|&(d, r)| (-10.0 * d.max(MIN_DIST_M).log10(), r))
        .collect();
    let m = pts.len();
    if m < 3 {
        return Err(FitError::TooFewPairs(m));
    }
    let mf = m as f64;
    let mean_x = pts.iter().map(|p| p.0).sum::<f64>() / mf;
    let mean_y = pts.iter().map(|p| p.1).sum::<f64>() / mf;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mean_x).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mean_x) * (p.1 - mean_y)).sum();
    if sxx < 1e-9 * mf {
        return Err(FitError::DegenerateDistances);
    }
    let exponent = sxy / sxx;
    let p0_dbm = mean_y - exponent * mean_x;
    let residuals = pts.iter().map(|p| p.1 - (p0_dbm + exponent * p.0));
    let (mut ss, mut sum, mut max_abs) = (0.0, 0.0, 0.0f64);
    for r in residuals {
        ss += r * r;
        sum += r;
        max_abs = max_abs.max(r.abs());
    }
    Ok(PathLossFit {
        model: PathLossModel {
            p0_dbm,
            exponent,
            sigma_db: (ss / (mf - 2.0)).sqrt(),
        },
        pairs: m,
        residual_mean_db: sum / mf,
        residual_max_abs_db: max_abs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn fit_recovers_known_parameters_from_noisy_samples() {
        let truth = PathLossModel {
            p0_dbm: -48.0,
            exponent: 2.3,
            sigma_db: 4.0,
        };
        let mut rng = crate::rng::stream(7, "test", 0);
        let noise = Normal::new(0.0, truth.sigma_db).expect("valid sigma");
        let pairs: Vec<(f64, f64)> = (0..4000)
            .map(|_| {
                let d = rng.random_range(1.0..40.0);
                (d, truth.expected_rss_dbm(d) + noise.sample(&mut rng))
            })
            .collect();
        let fit = fit_path_loss(&pairs).expect("fit");
        assert!((fit.model.p0_dbm - truth.p0_dbm).abs() < 0.6, "{fit:?}");
        assert!((fit.model.exponent - truth.exponent).abs() < 0.05, "{fit:?}");
        assert!((fit.model.sigma_db - truth.sigma_db).abs() < 0.2, "{fit:?}");
        assert_eq!(fit.pairs, 4000);
    }

    #[test]
    fn fit_rejects_degenerate_input() {
        assert_eq!(
            fit_path_loss(&[(1.0, -40.0), (f64::NAN, -50.0)]),
            Err(FitError::TooFewPairs(1))
        );
        assert_eq!(
            fit_path_loss(&[(5.0, -40.0), (5.0, -50.0), (5.0, -45.0)]),
            Err(FitError::DegenerateDistances)
        );
    }
}
