//! The posterior Cramér–Rao bound (Tichavský et al. 1998) along a true trajectory, in
//! covariance form over a state of position and compass bias per user:
//! `P⁻ = F P Fᵀ + Q`, `P = (P⁻⁻¹ + Σ J_z)⁻¹`. A step of length `L` towards `θ` moves the position
//! by `L·(cos(θ + b), sin(θ + b))`, so the bias `b` (an AR(1) process over steps) enters the
//! position through `L·(−sin θ, cos θ)`. One recursion per user with anchors only (the individual
//! mode), or one over all users with the peer-to-peer terms (the cooperative modes). It ignores
//! walls, so a filter that uses the map can beat it.

use coloc_filter::upper_tail;
use coloc_types::P2;
use nalgebra::{DMatrix, Matrix2, Matrix3};

/// Per user: x, y, compass bias.
const DIM: usize = 3;

/// The variance of the bias state when the heading has no bias: the state stays in the
/// recursion (the matrices keep their shape) without carrying information.
const MIN_BIAS_VAR_RAD2: f64 = 1e-6;

/// Fisher information about the mean of one reading of a Gaussian `N(μ, σ²)` that is only
/// reported at or above `floor` (a reader's sensitivity) and otherwise not at all, per `1/σ²`:
/// with `z = (floor − μ)/σ`, `Q(z) + z·φ(z) + φ(z)²/Φ(z)` (the detected part, then what a
/// non-detection says). 1 far above the floor, 0 far below it.
pub fn censored_information_factor(mean_dbm: f64, sigma_db: f64, floor_dbm: f64) -> f64 {
    let z = (floor_dbm - mean_dbm) / sigma_db;
    let pdf = (-0.5 * z * z).exp() / std::f64::consts::TAU.sqrt();
    let (above, below) = (upper_tail(z), upper_tail(-z));
    let missed = if below > 1e-300 { pdf * pdf / below } else { 0.0 };
    (above + z * pdf + missed).clamp(0.0, 1.0)
}

/// Fisher information about the reader's position from one beacon of a tag at `tag_m` whose mean
/// RSS falls by `10·exponent·log10(d)`: `(∂μ/∂p)(∂μ/∂p)ᵀ · factor / σ²`. None inside the near
/// field, where the world's mean stops depending on the distance.
pub fn beacon_information(
    exponent: f64,
    sigma_db: f64,
    factor: f64,
    reader_m: P2,
    tag_m: P2,
    near_field_m: f64,
) -> Matrix2<f64> {
    let (dx, dy) = (reader_m[0] - tag_m[0], reader_m[1] - tag_m[1]);
    let d2 = dx * dx + dy * dy;
    if d2 <= near_field_m * near_field_m {
        return Matrix2::zeros();
    }
    // ∂μ/∂p = −(10·n/ln 10)·(p − tag)/d².
    let k = 10.0 * exponent / std::f64::consts::LN_10 / d2;
    let g = [k * dx, k * dy];
    Matrix2::new(g[0] * g[0], g[0] * g[1], g[0] * g[1], g[1] * g[1]) * (factor / (sigma_db * sigma_db))
}

/// How one user's dead reckoning errs: the statistics of the world's steps as the phone's
/// front-end reads them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepErrors {
    /// RMS of the length error, m.
    pub length_sigma_m: f64,
    /// The heading error's white part, rad.
    pub heading_sigma_rad: f64,
    /// The heading error's slowly varying part: stationary σ and correlation from one step to
    /// the next.
    pub bias_sigma_rad: f64,
    pub bias_rho: f64,
}

impl StepErrors {
    /// The transition of one step of `length_m` towards `heading_rad`: `(F, Q)` on (x, y, b).
    pub fn transition(&self, length_m: f64, heading_rad: f64) -> (Matrix3<f64>, Matrix3<f64>) {
        let (s, c) = heading_rad.sin_cos();
        let rho = self.bias_rho;
        let f = Matrix3::new(1.0, 0.0, -length_m * s, 0.0, 1.0, length_m * c, 0.0, 0.0, rho);
        let (along, across) = (self.length_sigma_m.powi(2), (length_m * self.heading_sigma_rad).powi(2));
        let q_xy = Matrix2::new(c, -s, s, c) * Matrix2::new(along, 0.0, 0.0, across) * Matrix2::new(c, s, -s, c);
        let mut q = Matrix3::zeros();
        q.fixed_view_mut::<2, 2>(0, 0).copy_from(&q_xy);
        q[(2, 2)] = self.bias_var_rad2() * (1.0 - rho * rho);
        (f, q)
    }

    fn bias_var_rad2(&self) -> f64 {
        self.bias_sigma_rad.powi(2).max(MIN_BIAS_VAR_RAD2)
    }
}

/// A transition that is a random walk of the position (no steps): `F = I`, `Q = q·I` on x, y.
pub fn random_walk(var_m2: f64) -> (Matrix3<f64>, Matrix3<f64>) {
    (
        Matrix3::identity(),
        Matrix3::from_diagonal(&nalgebra::Vector3::new(var_m2, var_m2, 0.0)),
    )
}

/// Chains transitions: first `a`, then `b`.
pub fn then(a: (Matrix3<f64>, Matrix3<f64>), b: (Matrix3<f64>, Matrix3<f64>)) -> (Matrix3<f64>, Matrix3<f64>) {
    (b.0 * a.0, b.0 * a.1 * b.0.transpose() + b.1)
}

/// The recursion's state over `users` users: the covariance bound of the stacked states.
#[derive(Debug, Clone)]
pub struct Pcrb {
    cov: DMatrix<f64>,
}

impl Pcrb {
    /// The filter's prior: the position uniform over the bounds (variance `w²/12`, `h²/12`), the
    /// bias at its stationary variance (`bias_var_rad2[u]`).
    pub fn uniform_prior(bounds_m: [f64; 4], bias_var_rad2: &[f64]) -> Self {
        let (w, h) = (bounds_m[2] - bounds_m[0], bounds_m[3] - bounds_m[1]);
        let mut cov = DMatrix::zeros(DIM * bias_var_rad2.len(), DIM * bias_var_rad2.len());
        for (u, b) in bias_var_rad2.iter().enumerate() {
            cov[(DIM * u, DIM * u)] = w * w / 12.0;
            cov[(DIM * u + 1, DIM * u + 1)] = h * h / 12.0;
            cov[(DIM * u + 2, DIM * u + 2)] = b.max(MIN_BIAS_VAR_RAD2);
        }
        Pcrb { cov }
    }

    fn users(&self) -> usize {
        self.cov.nrows() / DIM
    }

    /// `transitions[u]`: user u's `(F, Q)` over the window; users move independently.
    pub fn predict(&mut self, transitions: &[(Matrix3<f64>, Matrix3<f64>)]) {
        let n = self.users();
        let mut f = DMatrix::zeros(DIM * n, DIM * n);
        let mut q = DMatrix::zeros(DIM * n, DIM * n);
        for (u, (fu, qu)) in transitions.iter().enumerate() {
            f.view_mut((DIM * u, DIM * u), (DIM, DIM)).copy_from(fu);
            q.view_mut((DIM * u, DIM * u), (DIM, DIM)).copy_from(qu);
        }
        self.cov = &f * &self.cov * f.transpose() + q;
    }

    /// Adds the information of a window's readings: `anchor[u]` on user u's position, and per
    /// pair `(k, l, J)` a reading that informs the difference of their positions.
    pub fn update(&mut self, anchor: &[Matrix2<f64>], pairs: &[(usize, usize, Matrix2<f64>)]) {
        let Some(mut info) = self.cov.clone().try_inverse() else {
            return;
        };
        for (u, j) in anchor.iter().enumerate() {
            let mut block = info.view_mut((DIM * u, DIM * u), (2, 2));
            block += j;
        }
        for (k, l, j) in pairs {
            for (r, c, sign) in [(*k, *k, 1.0), (*l, *l, 1.0), (*k, *l, -1.0), (*l, *k, -1.0)] {
                let mut block = info.view_mut((DIM * r, DIM * c), (2, 2));
                block += j * sign;
            }
        }
        if let Some(cov) = info.try_inverse() {
            self.cov = cov;
        }
    }

    /// User u's position block of the covariance bound.
    pub fn position_cov(&self, u: usize) -> Matrix2<f64> {
        self.cov.fixed_view::<2, 2>(DIM * u, DIM * u).into_owned()
    }

    /// Every user's `sqrt(tr)` of the position block, metres.
    pub fn bounds_m(&self) -> Vec<f64> {
        (0..self.users())
            .map(|u| {
                (self.cov[(DIM * u, DIM * u)] + self.cov[(DIM * u + 1, DIM * u + 1)])
                    .max(0.0)
                    .sqrt()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOUNDS: [f64; 4] = [0.0, 0.0, 40.0, 20.0];
    const ERRORS: StepErrors = StepErrors {
        length_sigma_m: 0.1,
        heading_sigma_rad: 0.1,
        bias_sigma_rad: 0.2,
        bias_rho: 0.98,
    };

    fn info(reader: P2, tag: P2) -> Matrix2<f64> {
        beacon_information(2.2, 6.0, 1.0, reader, tag, 0.5)
    }

    #[test]
    fn the_censoring_factor_is_one_above_the_floor_zero_below_and_in_between_at_it() {
        assert!((censored_information_factor(-60.0, 6.0, -95.0) - 1.0).abs() < 1e-6);
        assert!(censored_information_factor(-130.0, 6.0, -95.0) < 1e-6);
        let at = censored_information_factor(-95.0, 6.0, -95.0);
        // z = 0: 1/2 + 0 + φ(0)²/(1/2) = 0.5 + 0.318.
        assert!((at - (0.5 + 2.0 / std::f64::consts::TAU)).abs() < 1e-6, "{at}");
    }

    #[test]
    fn one_beacon_informs_along_the_line_to_the_tag_and_not_in_the_near_field() {
        let j = beacon_information(2.0, 4.0, 1.0, [5.0, 0.0], [0.0, 0.0], 0.5);
        let k = 20.0 / std::f64::consts::LN_10 / 5.0;
        assert!((j[(0, 0)] - k * k / 16.0).abs() < 1e-12 && j[(1, 1)].abs() < 1e-15 && j[(0, 1)].abs() < 1e-15);
        assert_eq!(
            beacon_information(2.0, 4.0, 1.0, [0.3, 0.0], [0.0, 0.0], 0.5),
            Matrix2::zeros()
        );
    }

    #[test]
    fn joint_bound_without_peer_readings_is_the_individual_one_and_peers_only_help() {
        let (a, pos) = ([5.0, 5.0], [[8.0, 6.0], [20.0, 12.0]]);
        let bias = [0.04, 0.04];
        let mut single: Vec<Pcrb> = (0..2).map(|_| Pcrb::uniform_prior(BOUNDS, &bias[..1])).collect();
        let mut joint = Pcrb::uniform_prior(BOUNDS, &bias);
        let t = ERRORS.transition(0.7, 0.3);
        for _ in 0..5 {
            for (u, s) in single.iter_mut().enumerate() {
                s.predict(&[t]);
                s.update(&[info(pos[u], a)], &[]);
            }
            joint.predict(&[t, t]);
            joint.update(&[info(pos[0], a), info(pos[1], a)], &[]);
        }
        let alone: Vec<f64> = single.iter().map(|s| s.bounds_m()[0]).collect();
        let together = joint.bounds_m();
        for u in 0..2 {
            assert!(
                (alone[u] - together[u]).abs() < 1e-9 * alone[u],
                "{alone:?} {together:?}"
            );
        }
        joint.update(&[Matrix2::zeros(); 2], &[(0, 1, info(pos[0], pos[1]))]);
        let with_peer = joint.bounds_m();
        assert!(
            with_peer[0] < together[0] && with_peer[1] < together[1],
            "{with_peer:?}"
        );
    }

    #[test]
    fn a_compass_bias_makes_the_error_grow_faster_than_white_heading_noise() {
        // 100 steps east with no readings: with the bias the cross-track spread grows about
        // linearly in the distance, without it as its square root.
        let no_bias = StepErrors {
            bias_sigma_rad: 0.0,
            ..ERRORS
        };
        let walk = |e: StepErrors| {
            let mut b = Pcrb::uniform_prior([0.0, 0.0, 1e-3, 1e-3], &[e.bias_sigma_rad.powi(2)]);
            for _ in 0..100 {
                b.predict(&[e.transition(0.7, 0.0)]);
            }
            b.cov[(1, 1)]
        };
        let (with, without) = (walk(ERRORS), walk(no_bias));
        // White: 100·(0.07)² = 0.49 m². The bias adds Var(Σ L·b_k) = L²σ_b²·Σ_jk ρ^|j−k|.
        assert!((without - 0.49).abs() < 0.01, "{without}");
        let rho = ERRORS.bias_rho;
        let pairs: f64 = (0..100)
            .flat_map(|j: i32| (0..100).map(move |k: i32| rho.powi((j - k).abs())))
            .sum();
        let expected = 0.49 + 0.49 * 0.04 * pairs;
        assert!(
            (with - expected).abs() < 1e-3 * expected && with > 100.0 * without,
            "{with} vs {expected}"
        );
    }

    #[test]
    fn chained_transitions_are_one_transition_of_the_product() {
        let (a, b) = (ERRORS.transition(0.7, 0.1), ERRORS.transition(0.6, 1.2));
        let mut one = Pcrb::uniform_prior(BOUNDS, &[0.04]);
        let mut two = one.clone();
        one.predict(&[then(a, b)]);
        two.predict(&[a]);
        two.predict(&[b]);
        assert!((&one.cov - &two.cov).abs().max() < 1e-9);
    }

    #[test]
    fn static_bound_shrinks_as_one_over_root_n() {
        let anchors = [[0.0, 0.0], [10.0, 0.0], [5.0, 8.0]];
        let p = [5.0, 3.0];
        let j1: Matrix2<f64> = anchors.iter().map(|a| info(p, *a)).sum();
        let mut crb = Pcrb::uniform_prior([0.0, 0.0, 1e6, 1e6], &[0.0]);
        crb.update(&[j1], &[]);
        let one = crb.bounds_m()[0];
        for _ in 1..16 {
            crb.update(&[j1], &[]);
        }
        assert!((crb.bounds_m()[0] - one / 4.0).abs() < 1e-6 * one);
        let direct = j1.try_inverse().expect("invertible").trace().sqrt();
        assert!((one - direct).abs() < 1e-6 * direct);
    }
}
