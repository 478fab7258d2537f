//! Pedestrian dead reckoning: steps from the acceleration magnitude, Weinberg step length.

use serde::{Deserialize, Serialize};

/// Standard gravity, m/s².
pub const GRAVITY_MPS2: f64 = 9.806_65;

/// Weinberg's model: `L = K · (a_max − a_min)^(1/4)` over one step's vertical acceleration.
pub fn weinberg_step_length_m(k: f64, a_max_mps2: f64, a_min_mps2: f64) -> f64 {
    k * (a_max_mps2 - a_min_mps2).max(0.0).powf(0.25)
}

/// The step detector's thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StepDetectorConfig {
    /// The smoothed `|a| − g` must rise above this for a peak to count.
    pub peak_threshold_mps2: f64,
    /// Two steps closer than this are one step (double peaks of a heel strike).
    pub min_step_interval_s: f64,
    /// Moving-average window on the magnitude: removes sensor noise but not the ~2 Hz gait.
    pub smoothing_samples: usize,
}

impl Default for StepDetectorConfig {
    fn default() -> Self {
        StepDetectorConfig {
            peak_threshold_mps2: 1.0,
            min_step_interval_s: 0.3,
            smoothing_samples: 5,
        }
    }
}

/// One detected step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// When the bounce peaked, ns: the middle of the smoothing window at the smoothed peak.
    pub stamp_ns: u64,
    /// Largest smoothed acceleration magnitude minus g during the step, m/s².
    pub a_max_mps2: f64,
    /// Smallest, m/s².
    pub a_min_mps2: f64,
}

/// Peak detector with hysteresis on the smoothed magnitude: a step is the excursion above the
/// threshold, reported when the signal falls back through zero; its swing is the peak minus the
/// deepest trough since the previous step.
#[derive(Debug, Clone)]
pub struct StepDetector {
    cfg: StepDetectorConfig,
    /// The last `smoothing_samples` magnitudes and their stamps.
    window: std::collections::VecDeque<(u64, f64)>,
    window_sum: f64,
    above: bool,
    peak: f64,
    peak_ns: u64,
    trough: f64,
    last_step_ns: Option<u64>,
}

impl StepDetector {
    /// A detector with thresholds `cfg`.
    pub fn new(cfg: StepDetectorConfig) -> Self {
        StepDetector {
            cfg,
            window: std::collections::VecDeque::new(),
            window_sum: 0.0,
            above: false,
            peak: f64::NEG_INFINITY,
            peak_ns: 0,
            trough: 0.0,
            last_step_ns: None,
        }
    }

    /// Feeds one accelerometer sample (phone frame, m/s²); returns a step when one completes.
    pub fn push(&mut self, stamp_ns: u64, accel_mps2: [f64; 3]) -> Option<Step> {
        let mag = accel_mps2.iter().map(|a| a * a).sum::<f64>().sqrt() - GRAVITY_MPS2;
        self.window.push_back((stamp_ns, mag));
        self.window_sum += mag;
        if self.window.len() > self.cfg.smoothing_samples.max(1) {
            self.window_sum -= self.window.pop_front().map_or(0.0, |(_, m)| m);
        }
        let a = self.window_sum / self.window.len() as f64;
        // A trailing average lags its input by half its window: the smoothed value belongs to
        // the window's middle sample, so a peak is stamped there, not at the newest sample.
        let stamp_ns = self.window[(self.window.len() - 1) / 2].0;
        if !self.above {
            self.trough = self.trough.min(a);
            if a > self.cfg.peak_threshold_mps2 {
                self.above = true;
                self.peak = a;
                self.peak_ns = stamp_ns;
            }
            return None;
        }
        if a > self.peak {
            self.peak = a;
            self.peak_ns = stamp_ns;
        }
        if a >= 0.0 {
            return None;
        }
        self.above = false;
        let min_gap_ns = (self.cfg.min_step_interval_s * 1e9) as u64;
        let step = Step {
            stamp_ns: self.peak_ns,
            a_max_mps2: self.peak,
            a_min_mps2: self.trough,
        };
        self.trough = a;
        match self.last_step_ns {
            Some(last) if self.peak_ns.saturating_sub(last) < min_gap_ns => None,
            _ => {
                self.last_step_ns = Some(self.peak_ns);
                Some(step)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_distr::{Distribution, Normal};

    /// A synthetic walk: one sinusoidal bounce per step, varying cadence and amplitude, noise and
    /// a tilted phone, as the simulator produces.
    fn walk(steps: usize, seed: u64) -> Vec<(u64, [f64; 3])> {
        let mut rng = crate::rng::stream(seed, "test-walk", 0);
        let noise = Normal::new(0.0, 0.35).expect("sigma");
        let tilt = 0.6f64;
        let mut out = Vec::new();
        let mut t = 0.0f64;
        // Stand still for a second first: no steps there.
        let dt = 0.02;
        while t < 1.0 {
            out.push(t);
            t += dt;
        }
        let mut samples: Vec<(u64, [f64; 3])> = out
            .iter()
            .map(|&t| {
                (
                    (t * 1e9) as u64,
                    [0.0, GRAVITY_MPS2 * tilt.sin(), GRAVITY_MPS2 * tilt.cos()],
                )
            })
            .collect();
        for _ in 0..steps {
            let period = 1.0 / rng.random_range(1.5..2.2);
            let amp = rng.random_range(2.0..4.0);
            let start = t;
            while t < start + period {
                let v = GRAVITY_MPS2 + amp * (2.0 * std::f64::consts::PI * (t - start) / period).sin();
                let f = [
                    noise.sample(&mut rng),
                    v * tilt.sin() + noise.sample(&mut rng),
                    v * tilt.cos() + noise.sample(&mut rng),
                ];
                samples.push(((t * 1e9) as u64, f));
                t += dt;
            }
        }
        samples
    }

    #[test]
    fn step_count_within_two_percent() {
        for seed in 0..5 {
            let mut det = StepDetector::new(StepDetectorConfig::default());
            let n = walk(400, seed).into_iter().filter_map(|(t, a)| det.push(t, a)).count();
            assert!((392..=408).contains(&n), "seed {seed}: {n} steps detected, 400 walked");
        }
    }

    #[test]
    fn weinberg_inverts_the_bounce() {
        // A bounce of ±A gives a swing of 2A; L = K (2A)^(1/4).
        let l = weinberg_step_length_m(0.45, 3.0, -3.0);
        assert!((l - 0.45 * 6f64.powf(0.25)).abs() < 1e-12);
        assert_eq!(weinberg_step_length_m(0.45, -1.0, 1.0), 0.0);
    }

    #[test]
    fn a_step_is_stamped_at_its_bounce_not_half_a_window_later() {
        // Noiseless 2 Hz bounces sampled at 50 Hz, peaks at 0.125 s + k·0.5 s; a 13-sample
        // (0.24 s) average would report them 0.12 s late without the lag correction.
        let cfg = StepDetectorConfig {
            smoothing_samples: 13,
            ..StepDetectorConfig::default()
        };
        let mut det = StepDetector::new(cfg);
        let mut stamps = Vec::new();
        for i in 0..500u64 {
            let t = i as f64 * 0.02;
            let v = GRAVITY_MPS2 + 3.0 * (2.0 * std::f64::consts::PI * 2.0 * t).sin();
            if let Some(s) = det.push(i * 20_000_000, [0.0, 0.0, v]) {
                stamps.push(s.stamp_ns as f64 * 1e-9);
            }
        }
        assert!(stamps.len() >= 18, "{} steps in 10 s of 2 Hz bounces", stamps.len());
        // The first bounce is seen through a half-filled window.
        for t in stamps.into_iter().skip(1) {
            let off = (t - 0.125).rem_euclid(0.5);
            let off = off.min(0.5 - off);
            assert!(
                off <= 0.021,
                "step stamped at {t:.3} s, {off:.3} s from its bounce's peak"
            );
        }
    }
}
