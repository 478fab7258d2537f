//! The phone's motion front-end: accelerometer and magnetometer samples in, steps (stamp, length,
//! heading) out. It holds gravity, the tilt-compensated field and the online §4.3 compass
//! correction. The individual agent and the centralized joint filter run one per user.

use crate::compass::{EllipseCorrection, covers_circle, fit_ellipse, heading_rad, level_components};
use crate::config::{FilterConfig, Variant};
use crate::events::{Event, merge};
use crate::pdr::{StepDetector, weinberg_step_length_m};
use coloc_types::{AccelSample, MagSample, SensorBatch};
use std::collections::VecDeque;

/// Level-field samples for the ellipse fit are taken at this period.
const COMPASS_SAMPLE_PERIOD_NS: u64 = 250_000_000;
const COMPASS_MAX_SAMPLES: usize = 2400;
/// The intensity of the geomagnetic field anywhere on the Earth's surface, µT (the World Magnetic
/// Model's total-intensity chart: about 22 µT over the South Atlantic to 67 µT near the south
/// magnetic pole; NOAA/BGS, *The US/UK World Magnetic Model for 2020–2025*, 2020). A phone that
/// reads a field outside it reads its own hard iron or nearby steel, not north.
const EARTH_FIELD_UT: std::ops::RangeInclusive<f64> = 22.0..=67.0;
/// The magnetometer's light average against sensor noise: the gain of an exponential average
/// (about 0.2 s at 50 Hz).
const MAG_SMOOTHING: f64 = 0.1;

fn smoothed(prev: Option<f64>, x: f64) -> f64 {
    prev.map_or(x, |p| p + MAG_SMOOTHING * (x - p))
}

/// A detected step: when, how long (Weinberg) and which way (the map frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepEvent {
    /// When the step was detected.
    pub stamp_ns: u64,
    /// Weinberg's length.
    pub length_m: f64,
    /// The compass heading (corrected when the variant corrects it), map frame.
    pub heading_rad: f64,
    /// Whether that heading can point north: corrected, or read from a field whose intensity can
    /// be the Earth's. When not, a filter walks each hypothesis in its own direction.
    pub heading_trusted: bool,
}

/// The steps a filter of `variant` would take from one phone's recording: the front-end an agent
/// runs, replayed on its own so the steps can be judged against the truth.
pub fn replay_steps(
    variant: Variant,
    f: &FilterConfig,
    magnetic_north_map_rad: f64,
    accel: &[AccelSample],
    mag: &[MagSample],
) -> Vec<StepEvent> {
    let batch = SensorBatch {
        accel: accel.to_vec(),
        mag: mag.to_vec(),
        ..SensorBatch::default()
    };
    let mut front = MotionFrontEnd::new(variant, f, magnetic_north_map_rad);
    let (mut steps, mut rejected) = (0, 0);
    merge([(0, &batch)])
        .into_iter()
        .filter_map(|(_, ev)| front.feed(ev, &mut steps, &mut rejected))
        .collect()
}

/// What one accelerometer sample gave.
#[derive(Debug, Clone, Copy, PartialEq)]
enum AccelOutcome {
    Nothing,
    /// A step was detected but the variant does not use PDR, or no heading is known yet.
    StepOnly,
    Step(StepEvent),
    /// NaN or infinite values (in the sample or in the step it completed).
    Rejected,
}

#[derive(Debug, Clone)]
pub(crate) struct MotionFrontEnd {
    variant: Variant,
    weinberg_k: f64,
    intensity_check: bool,
    magnetic_north_map_rad: f64,
    compass_refit_ns: u64,
    compass_min_samples: usize,
    steps: StepDetector,
    gravity_mps2: Option<[f64; 3]>,
    last_accel_ns: Option<u64>,
    level_mag_ut: Option<[f64; 2]>,
    /// The distance walked so far, by Weinberg's length of every detected step.
    walked_m: f64,
    /// The field's intensity, averaged as `level_mag_ut`.
    field_ut: Option<f64>,
    compass_samples: VecDeque<[f64; 2]>,
    last_compass_sample_ns: Option<u64>,
    last_compass_fit_ns: Option<u64>,
    correction: Option<EllipseCorrection>,
}

impl MotionFrontEnd {
    pub(crate) fn new(variant: Variant, f: &FilterConfig, magnetic_north_map_rad: f64) -> Self {
        MotionFrontEnd {
            variant,
            weinberg_k: f.weinberg_k,
            intensity_check: f.compass_intensity_check,
            magnetic_north_map_rad,
            compass_refit_ns: (f.compass_refit_interval_s * 1e9) as u64,
            compass_min_samples: f.compass_min_samples,
            steps: StepDetector::new(f.step_detector),
            gravity_mps2: None,
            last_accel_ns: None,
            level_mag_ut: None,
            walked_m: 0.0,
            field_ut: None,
            compass_samples: VecDeque::new(),
            last_compass_sample_ns: None,
            last_compass_fit_ns: None,
            correction: None,
        }
    }

    pub(crate) fn compass_calibrated(&self) -> bool {
        self.correction.is_some()
    }

    /// The distance walked so far (every variant counts its steps).
    pub(crate) fn walked_m(&self) -> f64 {
        self.walked_m
    }

    /// Feeds an accelerometer or magnetometer sample (other events are not motion): counts the
    /// steps detected and the samples rejected, and returns the step to move the particles by.
    pub(crate) fn feed(&mut self, ev: Event<'_>, steps: &mut u32, rejected: &mut u32) -> Option<StepEvent> {
        match ev {
            Event::Accel(s) => match self.on_accel(s) {
                AccelOutcome::Nothing => None,
                AccelOutcome::Rejected => {
                    *rejected += 1;
                    None
                }
                AccelOutcome::StepOnly => {
                    *steps += 1;
                    None
                }
                AccelOutcome::Step(step) => {
                    *steps += 1;
                    Some(step)
                }
            },
            Event::Mag(s) => {
                *rejected += u32::from(!self.on_mag(s));
                None
            }
            Event::Rfid(_) | Event::Range(_) => None,
        }
    }

    fn on_accel(&mut self, s: &AccelSample) -> AccelOutcome {
        if !s.accel_mps2.iter().all(|v| v.is_finite()) {
            return AccelOutcome::Rejected;
        }
        // Gravity by a one-second exponential average: the gait's accelerations average out.
        let dt_s = self
            .last_accel_ns
            .map_or(0.02, |t| s.stamp_ns.saturating_sub(t) as f64 * 1e-9)
            .min(1.0);
        self.last_accel_ns = Some(s.stamp_ns);
        let alpha = (dt_s / 1.0).clamp(0.0, 1.0);
        let g = match self.gravity_mps2 {
            None => s.accel_mps2,
            Some(g) => std::array::from_fn(|i| g[i] + alpha * (s.accel_mps2[i] - g[i])),
        };
        self.gravity_mps2 = Some(g);
        let Some(step) = self.steps.push(s.stamp_ns, s.accel_mps2) else {
            return AccelOutcome::Nothing;
        };
        let length_m = weinberg_step_length_m(self.weinberg_k, step.a_max_mps2, step.a_min_mps2);
        if length_m.is_finite() {
            self.walked_m += length_m;
        }
        if !self.variant.uses_pdr() {
            return AccelOutcome::StepOnly;
        }
        let Some(level) = self.level_mag_ut else {
            return AccelOutcome::StepOnly;
        };
        let (level, heading_trusted) = match (self.variant.corrects_compass(), &self.correction) {
            (true, Some(c)) => (c.apply(level), true),
            _ => (
                level,
                !self.intensity_check || self.field_ut.is_some_and(|f| EARTH_FIELD_UT.contains(&f)),
            ),
        };
        let heading_rad = heading_rad(level, self.magnetic_north_map_rad);
        if !(heading_rad.is_finite() && length_m.is_finite()) {
            return AccelOutcome::Rejected;
        }
        AccelOutcome::Step(StepEvent {
            stamp_ns: step.stamp_ns,
            length_m,
            heading_rad,
            heading_trusted,
        })
    }

    /// Returns `false` when the sample was rejected (NaN or infinite values).
    fn on_mag(&mut self, s: &MagSample) -> bool {
        if !s.mag_ut.iter().all(|v| v.is_finite()) {
            return false;
        }
        let [x, y, z] = s.mag_ut;
        let intensity = (x * x + y * y + z * z).sqrt();
        self.field_ut = Some(smoothed(self.field_ut, intensity));
        let Some(g) = self.gravity_mps2 else { return true };
        let Some(level) = level_components(g, s.mag_ut) else {
            return true;
        };
        let prev = self.level_mag_ut;
        self.level_mag_ut = Some([0, 1].map(|i| smoothed(prev.map(|p| p[i]), level[i])));
        if self
            .last_compass_sample_ns
            .is_none_or(|t| s.stamp_ns >= t + COMPASS_SAMPLE_PERIOD_NS)
        {
            self.last_compass_sample_ns = Some(s.stamp_ns);
            if self.compass_samples.len() == COMPASS_MAX_SAMPLES {
                self.compass_samples.pop_front();
            }
            self.compass_samples.push_back(level);
        }
        let due = self
            .last_compass_fit_ns
            .is_none_or(|t| s.stamp_ns >= t + self.compass_refit_ns);
        if due && self.compass_samples.len() >= self.compass_min_samples {
            self.last_compass_fit_ns = Some(s.stamp_ns);
            let pts: Vec<[f64; 2]> = self.compass_samples.iter().copied().collect();
            // Without the field going round the centre the fit is not identifiable: keep the
            // previous correction (or none) rather than a wild one.
            if covers_circle(&pts, 6)
                && let Ok(c) = fit_ellipse(&pts)
            {
                self.correction = Some(c);
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ten seconds of walking east at 2 steps/s on a level phone, the field of `hard_iron_ut`
    /// added to the Earth's (22 µT horizontal, 40 µT down).
    fn walk(hard_iron_ut: [f64; 3]) -> (Vec<AccelSample>, Vec<MagSample>) {
        let stamps = (1..=500u64).map(|i| i * 20_000_000);
        let accel = stamps
            .clone()
            .map(|t| {
                let ph = std::f64::consts::TAU * (t as f64 * 1e-9) * 2.0;
                AccelSample {
                    stamp_ns: t,
                    accel_mps2: [0.0, 0.0, 9.81 + 3.0 * ph.sin()],
                }
            })
            .collect();
        let mag = stamps
            .map(|t| MagSample {
                stamp_ns: t,
                mag_ut: [-22.0 + hard_iron_ut[0], hard_iron_ut[1], -40.0 + hard_iron_ut[2]],
            })
            .collect();
        (accel, mag)
    }

    #[test]
    fn a_compass_reading_a_field_the_earth_cannot_have_is_not_trusted() {
        let on = FilterConfig::default();
        let off = FilterConfig {
            compass_intensity_check: false,
            ..FilterConfig::default()
        };
        // A phone's own hard iron as the xyz10 phone reports it (scenarios/README.md), and the
        // 2 µT of a calibrated one.
        for (hard_iron_ut, earth_like) in [([-56.0, -91.0, -302.0], false), ([2.0, -1.5, 1.5], true)] {
            let (accel, mag) = walk(hard_iron_ut);
            for variant in [Variant::PdrRaw, Variant::Pdr] {
                let steps = replay_steps(variant, &on, std::f64::consts::FRAC_PI_2, &accel, &mag);
                assert!(steps.len() >= 18, "{} steps", steps.len());
                // No turn, so the ellipse fit never corrects the compass: Pdr reads it raw too.
                assert!(
                    steps.iter().all(|s| s.heading_trusted == earth_like),
                    "{variant:?} {hard_iron_ut:?}"
                );
                let steps = replay_steps(variant, &off, std::f64::consts::FRAC_PI_2, &accel, &mag);
                assert!(steps.iter().all(|s| s.heading_trusted), "unchecked: {variant:?}");
            }
        }
    }
}
