//! Measurement likelihoods: RSS of a tag at a known place (an anchor, or a peer inside the same
//! joint particle), RSS of a peer known only through its belief summary, and a range to an
//! anchor (Wi-Fi RTT).
//!
//! All are robust: a Gaussian in the residual mixed with a small uniform floor, so one reading
//! through an unmodelled wall (or one multipath range) cannot kill every particle.

use crate::fast_math::{self, upper_tail};
use crate::lookup;
use crate::path_loss::{MIN_DIST_M, PathLossModel};
use coloc_types::{BeliefSummary, P2};
use std::f64::consts::{LN_10, SQRT_2, TAU};

/// The RSS span over which an outlier reading is uniformly distributed.
const RSS_OUTLIER_SPAN_DB: f64 = 60.0;
/// The range span over which an outlier range is uniformly distributed.
const RANGE_OUTLIER_SPAN_M: f64 = 50.0;

/// A ranging model (e.g. Wi-Fi RTT): measured range = distance + `bias_m` + N(0, `sigma_m`²)
/// plus an excess drawn from an exponential of mean `nlos_mean_m` (0: none). The exponential
/// is the extra path of a reflected or blocked first arrival, which only ever lengthens a
/// range: the sum is the exponentially modified Gaussian.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RangeModel {
    /// Excess of the measured range over the distance before any NLOS excess, m.
    pub bias_m: f64,
    /// σ of the Gaussian part of the range error, m.
    pub sigma_m: f64,
    /// Mean of the exponential NLOS excess, m (0: a Gaussian error).
    #[serde(default)]
    pub nlos_mean_m: f64,
}

impl RangeModel {
    /// A Gaussian range error: `bias_m` and σ `sigma_m`, no NLOS excess.
    pub fn gaussian(bias_m: f64, sigma_m: f64) -> Self {
        RangeModel {
            bias_m,
            sigma_m,
            nlos_mean_m: 0.0,
        }
    }

    /// The density of a range error `e` (measured − distance), without the outlier floor.
    pub fn density(&self, e: f64) -> f64 {
        let z = (e - self.bias_m) / self.sigma_m;
        if self.nlos_mean_m <= 0.0 {
            return (-0.5 * z * z).exp() / (self.sigma_m * TAU.sqrt());
        }
        // λ e^{λ(μ − e) + λ²σ²/2} Φ(z − λσ), written with the normal upper tail.
        let rate = 1.0 / self.nlos_mean_m;
        let ls = rate * self.sigma_m;
        let tail = upper_tail(ls - z);
        if tail <= 0.0 {
            return 0.0;
        }
        rate * (0.5 * ls * ls - ls * z).min(700.0).exp() * tail
    }
}

#[derive(Debug, Clone, Copy)]
pub struct RangeLikelihood {
    model: RangeModel,
    bias_m: f64,
    inv_sigma_m: f64,
    inlier_prob: f64,
    inlier_norm: f64,
    outlier_density: f64,
    ln_outlier_density: f64,
}

impl RangeLikelihood {
    pub fn new(model: RangeModel, outlier_prob: f64) -> Self {
        let outlier_density = outlier_prob / RANGE_OUTLIER_SPAN_M;
        RangeLikelihood {
            model,
            bias_m: model.bias_m,
            inv_sigma_m: 1.0 / model.sigma_m,
            inlier_prob: 1.0 - outlier_prob,
            inlier_norm: (1.0 - outlier_prob) / (model.sigma_m * TAU.sqrt()),
            outlier_density,
            ln_outlier_density: outlier_density.ln(),
        }
    }

    /// Log-likelihood of `range_m` measured to an anchor `dist_m` away.
    pub fn ln(&self, range_m: f64, dist_m: f64) -> f64 {
        if self.model.nlos_mean_m > 0.0 {
            let d = self.model.density(range_m - dist_m);
            return (self.inlier_prob * d + self.outlier_density).ln();
        }
        let z = (range_m - self.bias_m - dist_m) * self.inv_sigma_m;
        let z2 = z * z;
        if z2 > 60.0 {
            self.ln_outlier_density
        } else {
            (self.inlier_norm * (-0.5 * z2).exp() + self.outlier_density).ln()
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct RssLikelihood {
    pub model: PathLossModel,
    outlier_prob: f64,
    outlier_density: f64,
    ln_outlier_density: f64,
    /// ln(inlier density at its peak / outlier density): the reading's log-likelihood is
    /// `ln_outlier_density + softplus(ln_inlier_over_outlier − z²/2 − ln P(detected))`.
    ln_inlier_over_outlier: f64,
    softplus: lookup::Softplus,
    ln_upper_tail: &'static lookup::CubicTable,
    inv_sigma_db: f64,
    /// Readings below this are never reported: the reading's model is then the Gaussian
    /// truncated there (`None`: untruncated).
    floor_dbm: Option<f64>,
}

/// The smallest detection probability a truncated reading is divided by: a particle so far that
/// the reading is a 1-in-a-million event is not made a likely one.
const MIN_DETECTION_PROB: f64 = 1e-6;
const LN_MIN_DETECTION_PROB: f64 = -13.815_510_557_964_274;

/// The probability that a reading of mean `mean_dbm` and σ `sigma_db` is above `floor_dbm`.
#[inline(always)]
fn detection_above(floor_dbm: f64, mean_dbm: f64, sigma_db: f64) -> f64 {
    upper_tail((floor_dbm - mean_dbm) / sigma_db).max(MIN_DETECTION_PROB)
}

impl RssLikelihood {
    pub fn new(model: PathLossModel, outlier_prob: f64) -> Self {
        let outlier_density = outlier_prob / RSS_OUTLIER_SPAN_DB;
        let inlier_norm = (1.0 - outlier_prob) / (model.sigma_db * TAU.sqrt());
        RssLikelihood {
            softplus: lookup::softplus(),
            ln_upper_tail: lookup::ln_upper_tail(),
            model,
            outlier_prob,
            ln_inlier_over_outlier: (inlier_norm / outlier_density).ln(),
            outlier_density,
            ln_outlier_density: outlier_density.ln(),
            inv_sigma_db: 1.0 / model.sigma_db,
            floor_dbm: None,
        }
    }

    /// The same model for readings truncated at `floor_dbm` (a reader that reports nothing
    /// weaker).
    pub fn truncated(mut self, floor_dbm: Option<f64>) -> Self {
        self.floor_dbm = floor_dbm;
        self
    }

    /// The probability that a tag whose mean RSS is `mean_dbm` (σ `sigma_db`) is heard at all.
    #[cfg(test)]
    fn detection(&self, mean_dbm: f64, sigma_db: f64) -> f64 {
        self.floor_dbm.map_or(1.0, |f| detection_above(f, mean_dbm, sigma_db))
    }

    /// Log-likelihood of `rss_dbm` heard from a tag `dist_m` away.
    pub fn ln_known(&self, rss_dbm: f64, dist_m: f64) -> f64 {
        let dist2_m2 = dist_m * dist_m;
        match self.floor_dbm {
            None => self.ln_untruncated(rss_dbm, dist2_m2),
            Some(floor_dbm) => self.ln_truncated(rss_dbm, dist2_m2, floor_dbm),
        }
    }

    /// [`RssLikelihood::ln_known`] at each of `positions` for a tag at `tag_m`, times `scale`,
    /// into `out` (as long as `positions`). One loop per model, each free of branches, so that
    /// they vectorize.
    pub fn ln_known_each(&self, rss_dbm: f64, tag_m: P2, scale: f64, positions: &[P2], out: &mut [f64]) {
        let dist2 = |p: &P2| (p[0] - tag_m[0]) * (p[0] - tag_m[0]) + (p[1] - tag_m[1]) * (p[1] - tag_m[1]);
        match self.floor_dbm {
            None => {
                // The table's argument first (a loop that vectorizes), then the table four
                // particles at a time: each one's row is one wide load.
                for (o, p) in out.iter_mut().zip(positions) {
                    *o = self.softplus_arg(rss_dbm, dist2(p));
                }
                let mut outs = out.chunks_exact_mut(4);
                for o4 in &mut outs {
                    let sp = self.softplus.at4([o4[0], o4[1], o4[2], o4[3]]);
                    for i in 0..4 {
                        o4[i] = scale * (self.ln_outlier_density + sp[i]);
                    }
                }
                for o in outs.into_remainder() {
                    *o = scale * (self.ln_outlier_density + self.softplus.at(*o));
                }
            }
            Some(floor_dbm) => {
                for (o, p) in out.iter_mut().zip(positions) {
                    *o = scale * self.ln_truncated(rss_dbm, dist2(p), floor_dbm);
                }
            }
        }
    }

    /// `ln(inlier · e^(−z²/2) + outlier)`, the robust mixture, as `ln outlier + softplus(…)`:
    /// no `exp` or `ln` of its own.
    #[inline(always)]
    fn ln_untruncated(&self, rss_dbm: f64, dist2_m2: f64) -> f64 {
        self.ln_outlier_density + self.softplus.at(self.softplus_arg(rss_dbm, dist2_m2))
    }

    /// `ln(inlier / outlier) − z²/2`: what [`RssLikelihood::ln_untruncated`] takes the softplus of.
    #[inline(always)]
    fn softplus_arg(&self, rss_dbm: f64, dist2_m2: f64) -> f64 {
        let mean = self.model.expected_rss_from_dist2_dbm(dist2_m2);
        let z = (rss_dbm - mean) * self.inv_sigma_db;
        self.ln_inlier_over_outlier - 0.5 * z * z
    }

    /// `ln(inlier · e^(−z²/2) / P(detected) + outlier)`, P(detected) at least
    /// [`MIN_DETECTION_PROB`].
    #[inline(always)]
    fn ln_truncated(&self, rss_dbm: f64, dist2_m2: f64, floor_dbm: f64) -> f64 {
        let mean = self.model.expected_rss_from_dist2_dbm(dist2_m2);
        let z = (rss_dbm - mean) * self.inv_sigma_db;
        let ln_detection = self
            .ln_upper_tail
            .at((floor_dbm - mean) * self.inv_sigma_db)
            .max(LN_MIN_DETECTION_PROB);
        self.ln_outlier_density
            + self
                .softplus
                .at(self.ln_inlier_over_outlier - 0.5 * z * z - ln_detection)
    }

    /// [`RssLikelihood::ln_peer_each`] at one reader, written plainly: the tests' reference.
    #[cfg(test)]
    pub fn ln_peer(&self, rss_dbm: f64, reader_m: P2, summary: &BeliefSummary, spread: PeerSpread) -> f64 {
        let k = (10.0 * self.model.exponent / LN_10).powi(2);
        let sigma2 = self.model.sigma_db * self.model.sigma_db;
        let grow = spread.drift_var_m2();
        let mut p = 0.0;
        for c in &summary.clusters {
            let mu = [f64::from(c.mean_m[0]), f64::from(c.mean_m[1])];
            let (dx, dy) = (reader_m[0] - mu[0], reader_m[1] - mu[1]);
            let d2 = (dx * dx + dy * dy).max(MIN_DIST_M * MIN_DIST_M);
            let [sxx, sxy, syy] = c.cov_m2.map(f64::from);
            let u_sigma_u = spread.share * (dx * dx * (sxx + grow) + 2.0 * dx * dy * sxy + dy * dy * (syy + grow)) / d2;
            let var = sigma2 + k * u_sigma_u.max(0.0) / d2;
            let mean = self.model.expected_rss_from_dist2_dbm(d2);
            let r = rss_dbm - mean;
            p += f64::from(c.weight) * fast_math::exp(-0.5 * r * r / var)
                / (TAU * var).sqrt()
                / self.detection(mean, var.sqrt());
        }
        fast_math::ln((1.0 - self.outlier_prob) * p + self.outlier_density)
    }

    /// The log-likelihood of `rss_dbm` heard from a peer's tag, the peer known through `summary`
    /// (its spread grown by `spread`), at each of `readers`, times `scale`, into `out` (as long).
    ///
    /// Linearized marginalization over each cluster (mean μ, covariance Σ): the peer's position
    /// uncertainty along the line of sight becomes extra dB variance,
    /// `σ² + (10·n / ln 10)² · uᵀ Σ' u / d²`, with `Σ' = Σ + drift²·age·I`: one exp per cluster
    /// and particle (sigma points, [`RssLikelihood::ln_peer_sigma_points`], cost four). It is
    /// poor when the peer's spread is comparable to the distance. Cluster by cluster over every
    /// reader, so that the loops vectorize; `sums` is scratch space.
    pub fn ln_peer_each(
        &self,
        rss_dbm: f64,
        summary: &BeliefSummary,
        spread: PeerSpread,
        (readers, scale): (&[P2], f64),
        sums: &mut Vec<f64>,
        out: &mut [f64],
    ) {
        let k = (10.0 * self.model.exponent / LN_10).powi(2);
        let sigma2 = self.model.sigma_db * self.model.sigma_db;
        let grow = spread.drift_var_m2();
        sums.clear();
        sums.resize(readers.len(), 0.0);
        for c in &summary.clusters {
            let mu = [f64::from(c.mean_m[0]), f64::from(c.mean_m[1])];
            let [sxx, sxy, syy] = c.cov_m2.map(f64::from);
            let weight = f64::from(c.weight);
            let term = |reader_m: &P2| {
                let (dx, dy) = (reader_m[0] - mu[0], reader_m[1] - mu[1]);
                let d2 = (dx * dx + dy * dy).max(MIN_DIST_M * MIN_DIST_M);
                let u_sigma_u =
                    spread.share * (dx * dx * (sxx + grow) + 2.0 * dx * dy * sxy + dy * dy * (syy + grow)) / d2;
                let var = sigma2 + k * u_sigma_u.max(0.0) / d2;
                let mean = self.model.expected_rss_from_dist2_dbm(d2);
                let r = rss_dbm - mean;
                (
                    weight * fast_math::exp(-0.5 * r * r / var) / (TAU * var).sqrt(),
                    mean,
                    var,
                )
            };
            match self.floor_dbm {
                None => {
                    for (p, reader_m) in sums.iter_mut().zip(readers) {
                        *p += term(reader_m).0;
                    }
                }
                Some(floor_dbm) => {
                    for (p, reader_m) in sums.iter_mut().zip(readers) {
                        let (t, mean, var) = term(reader_m);
                        *p += t / detection_above(floor_dbm, mean, var.sqrt());
                    }
                }
            }
        }
        for (o, p) in out.iter_mut().zip(sums.iter()) {
            *o = scale * fast_math::ln((1.0 - self.outlier_prob) * p + self.outlier_density);
        }
    }

    /// As [`RssLikelihood::ln_peer_each`], each cluster marginalized over its four sigma points
    /// ([`PeerSigmaPoints`], made once per reading) instead of linearized: four exps per cluster
    /// and particle instead of one. It is no closer to the exact integral than the linearization
    /// on the shapes tested below; what it does to the cooperative filter is measured in the
    /// README. Point by point over every reader, so that the loops vectorize; the sums are
    /// those of [`RssLikelihood::ln_peer_sigma_points`], in its order. `sums` is scratch space.
    pub fn ln_peer_sigma_points_each(
        &self,
        rss_dbm: f64,
        points: &PeerSigmaPoints,
        (readers, scale): (&[P2], f64),
        sums: &mut Vec<f64>,
        out: &mut [f64],
    ) {
        let sigma2 = self.model.sigma_db * self.model.sigma_db;
        let norm = 0.25 / (TAU * sigma2).sqrt();
        sums.clear();
        sums.resize(readers.len(), 0.0);
        // `out` holds each cluster's sum over its points until the last line.
        for (weight, mu, cols) in &points.clusters {
            out.fill(0.0);
            for [cx, cy] in cols {
                for sign in [1.0, -1.0] {
                    let gauss = |reader_m: &P2| {
                        let (dx, dy) = (reader_m[0] - mu[0] - sign * cx, reader_m[1] - mu[1] - sign * cy);
                        let d2 = (dx * dx + dy * dy).max(MIN_DIST_M * MIN_DIST_M);
                        let mean = self.model.expected_rss_from_dist2_dbm(d2);
                        let r = rss_dbm - mean;
                        (fast_math::exp(-0.5 * r * r / sigma2), mean)
                    };
                    match self.floor_dbm {
                        // Dividing by a detection probability of 1 would change no bit.
                        None => {
                            for (q, reader_m) in out.iter_mut().zip(readers) {
                                *q += gauss(reader_m).0;
                            }
                        }
                        Some(floor_dbm) => {
                            for (q, reader_m) in out.iter_mut().zip(readers) {
                                let (g, mean) = gauss(reader_m);
                                *q += g / detection_above(floor_dbm, mean, self.model.sigma_db);
                            }
                        }
                    }
                }
            }
            for (p, q) in sums.iter_mut().zip(out.iter()) {
                *p += weight * norm * q;
            }
        }
        for (o, p) in out.iter_mut().zip(sums.iter()) {
            *o = scale * fast_math::ln((1.0 - self.outlier_prob) * p + self.outlier_density);
        }
    }

    /// [`RssLikelihood::ln_peer_sigma_points_each`] at one reader, written plainly: the tests'
    /// reference.
    #[cfg(test)]
    pub fn ln_peer_sigma_points(&self, rss_dbm: f64, reader_m: P2, points: &PeerSigmaPoints) -> f64 {
        let sigma2 = self.model.sigma_db * self.model.sigma_db;
        let norm = 0.25 / (TAU * sigma2).sqrt();
        let mut p = 0.0;
        for (weight, mu, cols) in &points.clusters {
            let mut q = 0.0;
            for [cx, cy] in cols {
                for sign in [1.0, -1.0] {
                    let (dx, dy) = (reader_m[0] - mu[0] - sign * cx, reader_m[1] - mu[1] - sign * cy);
                    let d2 = (dx * dx + dy * dy).max(MIN_DIST_M * MIN_DIST_M);
                    let mean = self.model.expected_rss_from_dist2_dbm(d2);
                    let r = rss_dbm - mean;
                    q += fast_math::exp(-0.5 * r * r / sigma2) / self.detection(mean, self.model.sigma_db);
                }
            }
            p += weight * norm * q;
        }
        fast_math::ln((1.0 - self.outlier_prob) * p + self.outlier_density)
    }
}

/// A peer summary's clusters as sigma points, μ ± √2·Lᵢ with `Σ' = L Lᵀ` (the cluster's
/// covariance grown by the peer's drift and scaled by its share), weight ¼ each: the unscented
/// rule with κ = 0. They do not depend on the reader, so they are made once per reading.
#[derive(Debug, Clone)]
pub struct PeerSigmaPoints {
    /// (cluster weight, mean, the two scaled Cholesky columns).
    clusters: Vec<(f64, P2, [P2; 2])>,
}

impl PeerSigmaPoints {
    pub fn new(summary: &BeliefSummary, spread: PeerSpread) -> Self {
        let grow = spread.drift_var_m2();
        let clusters = summary
            .clusters
            .iter()
            .map(|c| {
                let [sxx, sxy, syy] = c.cov_m2.map(|v| spread.share * f64::from(v));
                let (sxx, syy) = (sxx + spread.share * grow, syy + spread.share * grow);
                // Cholesky of the 2 × 2 covariance, its columns scaled by √2.
                let l11 = sxx.max(1e-12).sqrt();
                let l21 = sxy / l11;
                let l22 = (syy - l21 * l21).max(0.0).sqrt();
                let cols = [[l11, l21], [0.0, l22]].map(|[x, y]| [x * SQRT_2, y * SQRT_2]);
                let mu = [f64::from(c.mean_m[0]), f64::from(c.mean_m[1])];
                (f64::from(c.weight), mu, cols)
            })
            .collect();
        PeerSigmaPoints { clusters }
    }
}

/// How much a peer may have moved since its summary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerSpread {
    /// The peer's random-walk drift since the summary was issued.
    pub drift_sigma_m_per_sqrt_s: f64,
    pub age_s: f64,
    /// The factor on the peer's position covariance (split covariance intersection: ≥ 1).
    pub share: f64,
}

impl PeerSpread {
    fn drift_var_m2(&self) -> f64 {
        self.drift_sigma_m_per_sqrt_s.powi(2) * self.age_s.max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use coloc_types::{SummaryCluster, UserId};

    const MODEL: PathLossModel = PathLossModel {
        p0_dbm: -45.0,
        exponent: 2.2,
        sigma_db: 4.0,
    };

    fn gaussian_peer(mean: P2, cov: [f32; 3]) -> BeliefSummary {
        BeliefSummary {
            user: UserId(2),
            tags: Vec::new(),
            seq: 0,
            stamp_ns: 0,
            clusters: vec![SummaryCluster {
                weight: 1.0,
                mean_m: [mean[0] as f32, mean[1] as f32],
                cov_m2: cov,
            }],
        }
    }

    /// `∫ N(r; h(|x − y|), σ²) N(y; μ, Σ) dy` on a fine grid over ±6 standard deviations.
    fn brute_force(rss: f64, reader: P2, mean: P2, cov: [f64; 3]) -> f64 {
        let [sxx, sxy, syy] = cov;
        let det = sxx * syy - sxy * sxy;
        let (ixx, ixy, iyy) = (syy / det, -sxy / det, sxx / det);
        let (hx, hy) = (6.0 * sxx.sqrt(), 6.0 * syy.sqrt());
        let n = 600;
        let (ex, ey) = (2.0 * hx / n as f64, 2.0 * hy / n as f64);
        let s2 = MODEL.sigma_db * MODEL.sigma_db;
        let mut total = 0.0;
        for i in 0..n {
            for j in 0..n {
                let dx = -hx + (i as f64 + 0.5) * ex;
                let dy = -hy + (j as f64 + 0.5) * ey;
                let prior = (-0.5 * (ixx * dx * dx + 2.0 * ixy * dx * dy + iyy * dy * dy)).exp() / (TAU * det.sqrt());
                let d = ((reader[0] - mean[0] - dx).powi(2) + (reader[1] - mean[1] - dy).powi(2)).sqrt();
                let r = rss - MODEL.expected_rss_dbm(d);
                total += prior * (-0.5 * r * r / s2).exp() / (TAU * s2).sqrt() * ex * ey;
            }
        }
        total
    }

    /// Total variation between two likelihood surfaces over the reader's position, each
    /// normalized over the grid.
    fn surface_distance(a: &[f64], b: &[f64]) -> f64 {
        let (sa, sb): (f64, f64) = (a.iter().sum(), b.iter().sum());
        0.5 * a.iter().zip(b).map(|(x, y)| (x / sa - y / sb).abs()).sum::<f64>()
    }

    /// The loop over particles (four at a time, and the rest one by one) gives each particle
    /// the bits `ln_known` gives it alone, truncated or not.
    #[test]
    fn the_anchor_likelihood_over_many_particles_is_the_one_particle_one() {
        for floor in [None, Some(-85.0)] {
            let m = RssLikelihood::new(MODEL, 0.05).truncated(floor);
            for n in [1, 3, 4, 9, 1001] {
                let ps: Vec<P2> = (0..n).map(|i| [0.37 * i as f64, 40.0 - 0.11 * i as f64]).collect();
                let mut out = vec![0.0; n];
                m.ln_known_each(-70.0, [3.0, 4.0], 0.8, &ps, &mut out);
                for (o, p) in out.iter().zip(&ps) {
                    let d2 = (p[0] - 3.0) * (p[0] - 3.0) + (p[1] - 4.0) * (p[1] - 4.0);
                    let exact = 0.8
                        * match floor {
                            None => m.ln_untruncated(-70.0, d2),
                            Some(f) => m.ln_truncated(-70.0, d2, f),
                        };
                    assert_eq!(o.to_bits(), exact.to_bits(), "n = {n}, floor {floor:?}");
                }
            }
        }
    }

    #[test]
    fn sigma_points_approximate_the_peer_integral_near_and_far() {
        // What the filter weighs its particles by: the likelihood of one reading as a function
        // of the reader's position, here near a peer whose spread is the distance.
        let l = RssLikelihood::new(MODEL, 1e-12);
        let spread = PeerSpread {
            share: 1.0,
            drift_sigma_m_per_sqrt_s: 0.0,
            age_s: 0.0,
        };
        let (mean, cov) = ([0.0, 0.0], [2.0, 0.0, 2.0]);
        let peer = gaussian_peer(mean, cov.map(|v| v as f32));
        let rss = MODEL.expected_rss_dbm(1.5);
        let readers: Vec<P2> = (0..11)
            .flat_map(|i| (0..11).map(move |j| [-5.0 + i as f64, -5.0 + j as f64]))
            .collect();
        let exact: Vec<f64> = readers.iter().map(|&r| brute_force(rss, r, mean, cov)).collect();
        let lin: Vec<f64> = readers
            .iter()
            .map(|&r| l.ln_peer(rss, r, &peer, spread).exp())
            .collect();
        let sp: Vec<f64> = readers
            .iter()
            .map(|&r| {
                l.ln_peer_sigma_points(rss, r, &PeerSigmaPoints::new(&peer, spread))
                    .exp()
            })
            .collect();
        let (d_lin, d_sp) = (surface_distance(&lin, &exact), surface_distance(&sp, &exact));
        assert!(
            d_sp < 0.2 && d_lin < 0.2,
            "linearized {d_lin:.3}, sigma points {d_sp:.3}"
        );
        // Far from the peer, within 15 % of the integral (measured: 10 % at +8 dB).
        let (far, far_cov) = ([8.0, 0.0], [4.0, 0.0, 4.0]);
        let far_peer = gaussian_peer(far, far_cov.map(|v| v as f32));
        for offset_db in [-6.0, 0.0, 8.0] {
            let rss = MODEL.expected_rss_dbm(8.0) + offset_db;
            let exact = brute_force(rss, [0.0, 0.0], far, far_cov);
            let points = PeerSigmaPoints::new(&far_peer, spread);
            let err = (l.ln_peer_sigma_points(rss, [0.0, 0.0], &points).exp() / exact)
                .ln()
                .abs();
            assert!(err < 0.15, "{offset_db} dB: {err}");
        }
    }

    #[test]
    fn peer_likelihood_matches_the_integral_over_a_gaussian_peer() {
        // A nearly outlier-free model so the comparison is of the Gaussian part alone.
        let l = RssLikelihood::new(MODEL, 1e-12);
        let spread = PeerSpread {
            share: 1.0,
            drift_sigma_m_per_sqrt_s: 0.0,
            age_s: 0.0,
        };
        let reader = [0.0, 0.0];
        for (mean, cov) in [
            ([8.0, 0.0], [4.0, 0.0, 4.0]),
            ([6.0, 3.0], [3.0, 1.0, 1.5]),
            ([0.0, 12.0], [1.0, -0.4, 6.0]),
        ] {
            let peer = gaussian_peer(mean, cov.map(|v| v as f32));
            let d = (mean[0].powi(2) + mean[1].powi(2)).sqrt();
            let (mut approx_err, mut point_err) = (0.0, 0.0);
            for offset_db in [-6.0, -2.0, 0.0, 3.0, 8.0] {
                let rss = MODEL.expected_rss_dbm(d) + offset_db;
                let exact = brute_force(rss, reader, mean, cov);
                let approx = l.ln_peer(rss, reader, &peer, spread).exp();
                let err = (approx / exact).ln().abs();
                assert!(
                    err < 0.1,
                    "mean {mean:?} cov {cov:?} r {offset_db}: {approx} vs {exact}"
                );
                approx_err += err;
                // Treating the peer as a point at its mean, as if it were an anchor.
                point_err += (l.ln_known(rss, d).exp() / exact).ln().abs();
            }
            assert!(
                approx_err < 0.5 * point_err,
                "mean {mean:?}: the spread must matter: {approx_err} vs point {point_err}"
            );
        }
    }

    /// The loops over every reader are the one-reader likelihoods, to the bit, with and without
    /// a floor: linearized and by sigma points.
    #[test]
    fn the_peer_likelihoods_over_many_readers_are_the_one_reader_ones() {
        let mut peer = gaussian_peer([6.0, 3.0], [3.0, 1.0, 1.5]);
        peer.clusters.push(SummaryCluster {
            weight: 0.3,
            mean_m: [-4.0, 8.0],
            cov_m2: [0.5, 0.0, 2.0],
        });
        peer.clusters[0].weight = 0.7;
        let spread = PeerSpread {
            share: 2.0,
            drift_sigma_m_per_sqrt_s: 1.0,
            age_s: 0.7,
        };
        let points = PeerSigmaPoints::new(&peer, spread);
        let readers: Vec<P2> = (0..37)
            .map(|i| [f64::from(i) * 0.7 - 9.0, 12.0 - f64::from(i) * 0.45])
            .collect();
        for l in [
            RssLikelihood::new(MODEL, 0.05),
            RssLikelihood::new(MODEL, 0.05).truncated(Some(-80.0)),
        ] {
            let rss = -68.0;
            let (mut lin, mut sp) = (vec![0.0; readers.len()], vec![0.0; readers.len()]);
            l.ln_peer_each(rss, &peer, spread, (&readers, 0.8), &mut Vec::new(), &mut lin);
            l.ln_peer_sigma_points_each(rss, &points, (&readers, 0.8), &mut Vec::new(), &mut sp);
            for ((a, b), r) in lin.iter().zip(&sp).zip(&readers) {
                assert_eq!(a.to_bits(), (0.8 * l.ln_peer(rss, *r, &peer, spread)).to_bits());
                assert_eq!(b.to_bits(), (0.8 * l.ln_peer_sigma_points(rss, *r, &points)).to_bits());
            }
        }
    }

    #[test]
    fn an_old_summary_is_a_wider_one() {
        let l = RssLikelihood::new(MODEL, 0.05);
        let peer = gaussian_peer([6.0, 0.0], [0.2, 0.0, 0.2]);
        let fresh = PeerSpread {
            share: 1.0,
            drift_sigma_m_per_sqrt_s: 1.0,
            age_s: 0.0,
        };
        let old = PeerSpread { age_s: 30.0, ..fresh };
        // A reading far from what the mean predicts is more plausible when the peer may have moved.
        let rss = MODEL.expected_rss_dbm(6.0) + 12.0;
        assert!(l.ln_peer(rss, [0.0, 0.0], &peer, old) > l.ln_peer(rss, [0.0, 0.0], &peer, fresh));
        // An empty summary carries no information: only the outlier floor is left.
        let empty = BeliefSummary {
            clusters: vec![],
            ..peer.clone()
        };
        assert!((l.ln_peer(rss, [0.0, 0.0], &empty, fresh) - (0.05f64 / 60.0).ln()).abs() < 1e-12);
    }

    #[test]
    fn range_likelihood_peaks_at_the_debiased_range_and_floors_far_off() {
        let l = RangeLikelihood::new(RangeModel::gaussian(0.8, 0.5), 0.05);
        let at = |d: f64| l.ln(5.8, d);
        // Peak at range − bias, symmetric, and one σ off costs about ½ in log-likelihood.
        assert!(at(5.0) > at(4.9) && at(5.0) > at(5.1));
        assert!((at(4.5) - at(5.5)).abs() < 1e-12);
        assert!((at(5.0) - at(5.5) - 0.5).abs() < 0.01, "{}", at(5.0) - at(5.5));
        // Far off, every distance gets the same outlier floor: one bad range cannot kill a
        // particle.
        assert_eq!(at(30.0), at(40.0));
        assert!(at(30.0).is_finite());
    }

    /// A reading just above the floor is what a far tag gives when it is heard at all: the
    /// truncated model makes far positions more likely than the untruncated one does, and leaves
    /// near ones (whose readings are rarely censored) as they were.
    #[test]
    fn truncation_at_the_floor_lifts_far_positions_only() {
        let plain = RssLikelihood::new(MODEL, 0.05);
        let cut = plain.truncated(Some(-85.0));
        let far = 120.0;
        assert!(MODEL.expected_rss_dbm(far) < -85.0);
        assert!(cut.ln_known(-84.0, far) > plain.ln_known(-84.0, far) + 0.5);
        assert!((cut.ln_known(-55.0, 3.0) - plain.ln_known(-55.0, 3.0)).abs() < 1e-6);
    }

    /// Split CI: the peer's position spread is shared out (inflated), so a reading that puts
    /// the reader where the peer's summary makes it unlikely is penalized less; the RSS noise
    /// alone (a peer known exactly) is not touched.
    #[test]
    fn sharing_the_peer_position_widens_only_its_part() {
        let l = RssLikelihood::new(MODEL, 0.05);
        let peer = gaussian_peer([10.0, 0.0], [4.0, 0.0, 4.0]);
        let spread = |share| PeerSpread {
            drift_sigma_m_per_sqrt_s: 0.0,
            age_s: 0.0,
            share,
        };
        let rss = MODEL.expected_rss_dbm(2.0);
        let at = [0.0, 0.0];
        assert!(l.ln_peer(rss, at, &peer, spread(4.0)) > l.ln_peer(rss, at, &peer, spread(1.0)));
        let exact = gaussian_peer([10.0, 0.0], [0.0, 0.0, 0.0]);
        assert_eq!(
            l.ln_peer(rss, at, &exact, spread(4.0)),
            l.ln_peer(rss, at, &exact, spread(1.0))
        );
    }

    #[test]
    fn the_nlos_range_density_integrates_to_one_and_leans_long() {
        let m = RangeModel {
            bias_m: 1.0,
            sigma_m: 0.6,
            nlos_mean_m: 1.5,
        };
        let (mut mass, mut mean) = (0.0, 0.0);
        let de = 0.001;
        for i in -20_000..60_000 {
            let e = f64::from(i) * de;
            mass += m.density(e) * de;
            mean += e * m.density(e) * de;
        }
        assert!((mass - 1.0).abs() < 1e-4, "{mass}");
        // Its mean is the bias plus the NLOS mean; a range shorter than the bias is unlikelier
        // than one as much longer.
        assert!((mean - 2.5).abs() < 1e-3, "{mean}");
        assert!(m.density(0.0) < m.density(2.0));
        let l = RangeLikelihood::new(m, 0.05);
        assert!(l.ln(10.0, 50.0).is_finite() && l.ln(60.0, 1.0).is_finite());
        assert!((l.ln(10.0, 50.0) - (0.05f64 / 50.0).ln()).abs() < 1e-9);
        // Without the excess it is the Gaussian model exactly.
        let g = RangeLikelihood::new(RangeModel::gaussian(1.0, 0.6), 0.05);
        let g_direct = (0.95 * RangeModel::gaussian(1.0, 0.6).density(0.3) + 0.05 / 50.0).ln();
        assert!((g.ln(5.3, 5.0) - g_direct).abs() < 1e-12);
    }
}
