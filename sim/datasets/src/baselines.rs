//! Plain methods on the real data, shown beside coloc's filters so a user sees what the filter
//! adds: step-counting dead reckoning (xyz10: coloc's own step detector, and issue 13's plain
//! method in [`plain_pdr`]), and per-scan weighted centroid, least-squares multilateration from
//! RSS or RTT ranges and a constant-velocity Kalman smoother (rtt_two_phones).

pub mod plain_pdr;

pub use plain_pdr::{PlainStep, plain_dead_reckoning, plain_steps};

use super::rtt_two_phones::{PhoneLog, PhoneScan};
use super::xyz10::{RotationSample, Xyz10Trace};
use coloc_filter::{
    FitError, PathLossFit, PathLossModel, RangeModel, StepDetector, StepDetectorConfig, dist_m, fit_path_loss,
    weinberg_step_length_m,
};
use coloc_types::P2;

/// A track: stamped positions, time-sorted.
pub type Track = Vec<(u64, P2)>;

/// Linear interpolation of a track at `stamp_ns`, clamped at its ends.
pub fn track_at(track: &[(u64, P2)], stamp_ns: u64) -> Option<P2> {
    let first = track.first()?;
    let last = track.last()?;
    if stamp_ns <= first.0 {
        return Some(first.1);
    }
    if stamp_ns >= last.0 {
        return Some(last.1);
    }
    let k = track.partition_point(|p| p.0 <= stamp_ns);
    let (a, b) = (track[k - 1], track[k]);
    let f = (stamp_ns - a.0) as f64 / (b.0 - a.0).max(1) as f64;
    Some([a.1[0] + f * (b.1[0] - a.1[0]), a.1[1] + f * (b.1[1] - a.1[1])])
}

/// The rotation-vector yaw in effect at `stamp_ns` (the latest sample at or before it).
fn yaw_at(rot: &[RotationSample], stamp_ns: u64) -> Option<f64> {
    let k = rot.partition_point(|r| r.stamp_ns <= stamp_ns);
    rot.get(k.saturating_sub(1)).map(RotationSample::yaw_rad)
}

/// The agent's step detector for an xyz10 trace: its default thresholds, the magnitude smoothed
/// over [`plain_pdr::SMOOTHING_S`] (0.25 s, the window) at the trace's own accelerometer
/// rate instead of the default 5 samples (0.1 s at 50 Hz). With 0.1 s the detector sees the
/// heel-strike ripple: on the three walks it counts 143 / 64 / 127 steps where the 0.25 s window
/// counts 139 / 61 / 110 (the plain method: 139 / 62 / 110), and the swing it measures is larger,
/// so Weinberg's `K = 0.45` (the issue's, which goes with its 0.25 s window) makes each step about
/// 10 % longer (0.76–0.79 m against 0.69–0.71 m).
pub fn xyz10_step_detector(trace: &Xyz10Trace) -> StepDetectorConfig {
    let samples = trace
        .accel_rate_hz()
        .map_or(StepDetectorConfig::default().smoothing_samples, |hz| {
            (plain_pdr::SMOOTHING_S * hz).round().max(1.0) as usize
        });
    StepDetectorConfig {
        smoothing_samples: samples,
        ..StepDetectorConfig::default()
    }
}

/// Step-counting PDR on an xyz10 trace: steps by the agent's detector ([`xyz10_step_detector`])
/// on the accelerometer, Weinberg length with `weinberg_k`, heading = the rotation-vector yaw of
/// the phone's top edge at the step (phone held pointing forward; magnetic declination ignored),
/// started at the first waypoint at its time. Returns the track (one point per step) and the
/// number of steps.
pub fn xyz10_dead_reckoning(trace: &Xyz10Trace, weinberg_k: f64) -> Option<(Track, usize)> {
    xyz10_dead_reckoning_with(trace, weinberg_k, xyz10_step_detector(trace))
}

/// [`xyz10_dead_reckoning`] with the detector's settings given.
pub fn xyz10_dead_reckoning_with(
    trace: &Xyz10Trace,
    weinberg_k: f64,
    detector: StepDetectorConfig,
) -> Option<(Track, usize)> {
    let start = trace.waypoints.first()?;
    let mut det = StepDetector::new(detector);
    let mut pos = start.pos_m;
    let mut track = vec![(start.stamp_ns, pos)];
    let mut steps = 0;
    for a in &trace.accel {
        let Some(step) = det.push(a.stamp_ns, a.accel_mps2) else {
            continue;
        };
        if step.stamp_ns < start.stamp_ns {
            continue;
        }
        let Some(yaw) = yaw_at(&trace.rotation, step.stamp_ns) else {
            continue;
        };
        let len = weinberg_step_length_m(weinberg_k, step.a_max_mps2, step.a_min_mps2);
        pos = [pos[0] + len * yaw.cos(), pos[1] + len * yaw.sin()];
        track.push((step.stamp_ns.max(track.last().map_or(0, |p| p.0)), pos));
        steps += 1;
    }
    Some((track, steps))
}

/// The 2-D error at every waypoint after the first (the start, error 0 by construction), the
/// track interpolated at the waypoint's time.
pub fn score_at_waypoints(trace: &Xyz10Trace, track: &[(u64, P2)]) -> Vec<f64> {
    trace
        .waypoints
        .iter()
        .skip(1)
        .filter_map(|w| track_at(track, w.stamp_ns).map(|p| dist_m(p, w.pos_m)))
        .collect()
}

/// Per-phone calibration from one circle: the RSS path-loss model (all APs pooled, against the
/// true distance), the constant RTT bias (mean of RTT − true distance) for the baselines, and the
/// filter's RTT error model.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PhoneCalibration {
    pub rss: PathLossFit,
    pub rtt_bias_m: f64,
    /// Standard deviation of RTT − true distance − bias.
    pub rtt_sigma_m: f64,
    /// The filter's model of RTT − true distance, fitted by maximum likelihood (with the
    /// filter's outlier floor, [`RTT_OUTLIER_PROB`]): a Gaussian plus an exponential NLOS excess,
    /// its mean 0 among the candidates (a plain Gaussian).
    pub rtt_model: RangeModel,
}

/// The outlier share the filter's range likelihood mixes in (`FilterConfig::rss_outlier_prob`'s
/// default), used in the fit of [`PhoneCalibration::rtt_model`].
pub const RTT_OUTLIER_PROB: f64 = 0.05;

/// The maximum-likelihood RTT error model on a grid: NLOS mean 0–4 m by 0.25, σ 0.3–3 m by 0.1,
/// bias within −3…+1 m of the residuals' median by 0.1 (a 0.1 m grid is finer than the ranges'
/// 0.1–0.2 m resolution of their mean). Uses at most 2 000 residuals, evenly taken.
pub fn fit_rtt_model(residuals_m: &[f64]) -> RangeModel {
    let step = residuals_m.len().div_ceil(2000).max(1);
    let sample: Vec<f64> = residuals_m.iter().copied().step_by(step).collect();
    let mut sorted = sample.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    let floor = RTT_OUTLIER_PROB / 50.0;
    let mut best = (f64::NEG_INFINITY, RangeModel::gaussian(median, 1.0));
    for t in 0..=16 {
        for s in 0..=27 {
            for b in 0..=40 {
                let m = RangeModel {
                    bias_m: median - 3.0 + 0.1 * f64::from(b),
                    sigma_m: 0.3 + 0.1 * f64::from(s),
                    nlos_mean_m: 0.25 * f64::from(t),
                };
                let ll: f64 = sample
                    .iter()
                    .map(|&e| ((1.0 - RTT_OUTLIER_PROB) * m.density(e) + floor).ln())
                    .sum();
                if ll > best.0 {
                    best = (ll, m);
                }
            }
        }
    }
    best.1
}

pub fn calibrate_phone(log: &PhoneLog) -> Result<PhoneCalibration, FitError> {
    let scans = log.fresh_scans();
    let obs = scans.iter().flat_map(|s| s.aps.iter().map(|(_, o)| o));
    let pairs: Vec<(f64, f64)> = obs.clone().map(|o| (o.true_dist_m, o.rss_dbm)).collect();
    let rss = fit_path_loss(&pairs)?;
    let res: Vec<f64> = obs.map(|o| o.rtt_dist_m - o.true_dist_m).collect();
    let n = res.len().max(1) as f64;
    let bias = res.iter().sum::<f64>() / n;
    let var = res.iter().map(|r| (r - bias).powi(2)).sum::<f64>() / n;
    Ok(PhoneCalibration {
        rss,
        rtt_bias_m: bias,
        rtt_sigma_m: var.sqrt(),
        rtt_model: fit_rtt_model(&res),
    })
}

/// Inverts the path-loss model: the distance at which `rss_dbm` is expected.
pub fn rss_range_m(model: &PathLossModel, rss_dbm: f64) -> f64 {
    10f64.powf((model.p0_dbm - rss_dbm) / (10.0 * model.exponent))
}

/// The heard APs of a scan with their positions.
fn heard<'a>(
    scan: &'a PhoneScan,
    aps: &'a [(u32, P2)],
) -> impl Iterator<Item = (P2, &'a super::rtt_two_phones::ApObs)> {
    scan.aps.iter().filter_map(move |(k, o)| {
        let &(_, p) = aps.iter().find(|(n, _)| n == k)?;
        Some((p, o))
    })
}

/// Weighted centroid of the heard APs, weights `1 / d̂²` with `d̂` the path-loss range (the
/// inverse-square weight, i.e. proportional to the received power for exponent 2).
pub fn weighted_centroid(scan: &PhoneScan, aps: &[(u32, P2)], model: &PathLossModel) -> Option<P2> {
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for (p, o) in heard(scan, aps) {
        let w = 1.0 / rss_range_m(model, o.rss_dbm).max(0.5).powi(2);
        sx += w * p[0];
        sy += w * p[1];
        sw += w;
    }
    (sw > 0.0).then(|| [sx / sw, sy / sw])
}

/// Gauss–Newton least squares of `Σ (|p − a_i| − r_i)²` from the ranges' weighted centroid; `None`
/// with fewer than 3 ranges or if it does not converge to a finite point.
pub fn multilaterate(ranges: &[(P2, f64)]) -> Option<P2> {
    if ranges.len() < 3 {
        return None;
    }
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for &(a, r) in ranges {
        let w = 1.0 / r.max(0.5);
        sx += w * a[0];
        sy += w * a[1];
        sw += w;
    }
    let mut p = [sx / sw, sy / sw];
    for _ in 0..50 {
        // Normal equations JᵀJ δ = −Jᵀ r with a small Levenberg damping.
        let (mut a11, mut a12, mut a22, mut b1, mut b2) = (1e-6, 0.0, 1e-6, 0.0, 0.0);
        for &(a, r) in ranges {
            let d = dist_m(p, a).max(1e-6);
            let (jx, jy) = ((p[0] - a[0]) / d, (p[1] - a[1]) / d);
            let res = d - r;
            a11 += jx * jx;
            a12 += jx * jy;
            a22 += jy * jy;
            b1 -= jx * res;
            b2 -= jy * res;
        }
        let det = a11 * a22 - a12 * a12;
        if det.abs() < 1e-12 {
            break;
        }
        let dx = (a22 * b1 - a12 * b2) / det;
        let dy = (a11 * b2 - a12 * b1) / det;
        p = [p[0] + dx, p[1] + dy];
        if dx.hypot(dy) < 1e-6 {
            break;
        }
    }
    p.iter().all(|v| v.is_finite()).then_some(p)
}

pub fn rss_multilateration(scan: &PhoneScan, aps: &[(u32, P2)], model: &PathLossModel) -> Option<P2> {
    let ranges: Vec<(P2, f64)> = heard(scan, aps)
        .map(|(p, o)| (p, rss_range_m(model, o.rss_dbm)))
        .collect();
    multilaterate(&ranges)
}

pub fn rtt_multilateration(scan: &PhoneScan, aps: &[(u32, P2)], bias_m: f64) -> Option<P2> {
    let ranges: Vec<(P2, f64)> = heard(scan, aps)
        .map(|(p, o)| (p, (o.rtt_dist_m - bias_m).max(0.1)))
        .collect();
    multilaterate(&ranges)
}

/// One axis of a constant-velocity Kalman filter: state `[p, v]`, covariance `[[a, b], [b, c]]`.
#[derive(Debug, Clone, Copy)]
struct CvAxis {
    p: f64,
    v: f64,
    a: f64,
    b: f64,
    c: f64,
}

impl CvAxis {
    fn predict(&mut self, dt: f64, q: f64) {
        self.p += self.v * dt;
        let (a, b, c) = (self.a, self.b, self.c);
        // F P Fᵀ + Q, F = [[1, dt], [0, 1]], Q = q·[[dt³/3, dt²/2], [dt²/2, dt]].
        self.a = a + 2.0 * dt * b + dt * dt * c + q * dt.powi(3) / 3.0;
        self.b = b + dt * c + q * dt * dt / 2.0;
        self.c = c + q * dt;
    }

    fn update(&mut self, z: f64, r: f64) {
        let s = self.a + r;
        let (k0, k1) = (self.a / s, self.b / s);
        let y = z - self.p;
        self.p += k0 * y;
        self.v += k1 * y;
        let (a, b, c) = (self.a, self.b, self.c);
        self.a = (1.0 - k0) * a;
        self.b = (1.0 - k0) * b;
        self.c = c - k1 * b;
    }
}

/// Constant-velocity Kalman filter over position fixes (x and y independent): white-acceleration
/// process noise of density `accel_sigma_mps2²`, fix noise `fix_sigma_m`, starting at rest at the
/// first fix (velocity σ 1 m/s). Gaps (`None`) are predicted only.
pub fn cv_kalman(fixes: &[(u64, Option<P2>)], accel_sigma_mps2: f64, fix_sigma_m: f64) -> Vec<(u64, Option<P2>)> {
    let q = accel_sigma_mps2 * accel_sigma_mps2;
    let r = fix_sigma_m * fix_sigma_m;
    let mut state: Option<([CvAxis; 2], u64)> = None;
    let mut out = Vec::with_capacity(fixes.len());
    for &(t, fix) in fixes {
        match (&mut state, fix) {
            (None, None) => out.push((t, None)),
            (None, Some(z)) => {
                let axis = |p: f64| CvAxis {
                    p,
                    v: 0.0,
                    a: r,
                    b: 0.0,
                    c: 1.0,
                };
                state = Some(([axis(z[0]), axis(z[1])], t));
                out.push((t, Some(z)));
            }
            (Some((axes, last)), z) => {
                let dt = t.saturating_sub(*last) as f64 * 1e-9;
                *last = t;
                for (k, ax) in axes.iter_mut().enumerate() {
                    ax.predict(dt, q);
                    if let Some(z) = z {
                        ax.update(z[k], r);
                    }
                }
                out.push((t, Some([axes[0].p, axes[1].p])));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multilateration_is_exact_on_exact_ranges() {
        let aps = [[0.0, 0.0], [10.0, 0.0], [0.0, 8.0], [9.0, 9.0]];
        let truth = [3.0, 4.0];
        let ranges: Vec<(P2, f64)> = aps.iter().map(|&a| (a, dist_m(a, truth))).collect();
        let p = multilaterate(&ranges).expect("fix");
        assert!(dist_m(p, truth) < 1e-6, "{p:?}");
        assert!(multilaterate(&ranges[..2]).is_none());
    }

    #[test]
    fn range_inverts_the_model() {
        let m = PathLossModel {
            p0_dbm: -40.0,
            exponent: 2.5,
            sigma_db: 4.0,
        };
        assert!((rss_range_m(&m, m.expected_rss_dbm(7.0)) - 7.0).abs() < 1e-9);
    }

    #[test]
    fn kalman_follows_a_constant_velocity_and_smooths_noise() {
        let fixes: Vec<(u64, Option<P2>)> = (0..200)
            .map(|i| {
                let t = i as f64 * 0.5;
                let noise = if i % 2 == 0 { 1.0 } else { -1.0 };
                let fix = (i % 7 != 3).then_some([0.1 * t + noise, 2.0 - noise]);
                (i * 500_000_000, fix)
            })
            .collect();
        let out = cv_kalman(&fixes, 0.05, 1.0);
        let last = out.last().and_then(|o| o.1).expect("estimate");
        assert!(
            (last[0] - 0.1 * 99.5).abs() < 0.5 && (last[1] - 2.0).abs() < 0.5,
            "{last:?}"
        );
    }

    #[test]
    fn track_interpolates() {
        let tr = vec![(0, [0.0, 0.0]), (10, [10.0, 0.0])];
        assert_eq!(track_at(&tr, 5), Some([5.0, 0.0]));
        assert_eq!(track_at(&tr, 50), Some([10.0, 0.0]));
    }

    /// Residuals drawn from a known model: `bias + N(0, σ²) + Exp(mean)` (a xorshift stream,
    /// Box–Muller and an inverted exponential).
    fn draws(bias: f64, sigma: f64, nlos_mean: f64, n: usize) -> Vec<f64> {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut unit = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let g = (-2.0 * unit().ln()).sqrt() * (std::f64::consts::TAU * unit()).cos();
                bias + sigma * g - nlos_mean * unit().ln()
            })
            .collect()
    }

    #[test]
    fn the_rtt_fit_finds_the_nlos_excess_and_none_where_there_is_none() {
        let m = fit_rtt_model(&draws(0.5, 0.6, 2.0, 4000));
        assert!((m.bias_m - 0.5).abs() <= 0.2 && (m.sigma_m - 0.6).abs() <= 0.2, "{m:?}");
        assert!((m.nlos_mean_m - 2.0).abs() <= 0.5, "{m:?}");
        let g = fit_rtt_model(&draws(1.0, 0.8, 0.0, 4000));
        assert!(g.nlos_mean_m <= 0.25 && (g.bias_m - 1.0).abs() <= 0.2, "{g:?}");
    }
}
