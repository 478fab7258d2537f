//! The per-user agent: PDR or random-walk prediction, anchor RSS updates, map matching, resampling,
//! recovery and the clustered estimate, behind one pure `step` function.

use crate::clustering::{Cluster, cluster};
use crate::compass::{EllipseCorrection, covers_circle, fit_ellipse, heading_rad, level_components};
use crate::floor_map::FloorMap;
use crate::geometry::{P2, dist_m};
use crate::ids::{TagId, UserId};
use crate::particles::ParticleSet;
use crate::path_loss::PathLossModel;
use crate::pdr::{StepDetector, StepDetectorConfig, weinberg_step_length_m};
use crate::rng::{Stream, stream};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;
use thiserror::Error;

/// The four columns of the paper's table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Anchor RSS only; particles diffuse as a random walk.
    Rss,
    /// RSS + PDR with the magnetometer heading as measured.
    PdrRaw,
    /// RSS + PDR with the ellipse-fit compass correction.
    Pdr,
    /// RSS + corrected PDR + map matching.
    PdrMap,
}

impl Variant {
    pub const ALL: [Variant; 4] = [Variant::Rss, Variant::PdrRaw, Variant::Pdr, Variant::PdrMap];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Rss => "rss",
            Variant::PdrRaw => "pdr-raw",
            Variant::Pdr => "pdr",
            Variant::PdrMap => "pdr-map",
        }
    }

    pub fn uses_pdr(self) -> bool {
        self != Variant::Rss
    }

    pub fn corrects_compass(self) -> bool {
        matches!(self, Variant::Pdr | Variant::PdrMap)
    }

    pub fn uses_map(self) -> bool {
        self == Variant::PdrMap
    }
}

impl std::str::FromStr for Variant {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| format!("unknown variant `{s}` (expected rss, pdr-raw, pdr or pdr-map)"))
    }
}

/// The filter's tuning, shared by all variants (a variant only switches parts on or off).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterConfig {
    pub particles: usize,
    pub weinberg_k: f64,
    pub step_length_sigma_m: f64,
    pub heading_sigma_rad: f64,
    /// Isotropic jitter added to every PDR step, so duplicated particles spread out.
    pub step_jitter_sigma_m: f64,
    /// Diffusion of the RSS-only variant: σ of the displacement after one second.
    pub random_walk_sigma_m_per_sqrt_s: f64,
    pub cluster_radius_m: f64,
    pub max_clusters: usize,
    /// Resample when the effective sample size falls below this fraction of the particles.
    pub resample_ess_fraction: f64,
    /// σ of the Gaussian re-seed around the last estimate after every particle died.
    pub recovery_sigma_m: f64,
    /// Probability that a reading is an outlier (a wall or a body in the way): the floor of the
    /// robust likelihood, so one bad reading cannot wipe out the particle set.
    pub rss_outlier_prob: f64,
    pub compass_refit_interval_s: f64,
    /// Level-field samples (taken at 4 Hz) needed before the first ellipse fit.
    pub compass_min_samples: usize,
    pub step_detector: StepDetectorConfig,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            particles: 2000,
            weinberg_k: 0.45,
            step_length_sigma_m: 0.1,
            heading_sigma_rad: 0.15,
            step_jitter_sigma_m: 0.05,
            random_walk_sigma_m_per_sqrt_s: 1.0,
            cluster_radius_m: 3.0,
            max_clusters: 8,
            resample_ess_fraction: 0.5,
            recovery_sigma_m: 3.0,
            rss_outlier_prob: 0.05,
            compass_refit_interval_s: 10.0,
            compass_min_samples: 24,
            step_detector: StepDetectorConfig::default(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct AgentConfig {
    pub user: UserId,
    pub variant: Variant,
    pub filter: FilterConfig,
    /// The calibrated anchor→user model (never the simulator's true one).
    pub path_loss: PathLossModel,
    pub anchors: Vec<(TagId, P2)>,
    pub map: Arc<FloorMap>,
    /// Where magnetic north points in the map frame (radians, counter-clockwise from +x).
    pub magnetic_north_map_rad: f64,
    pub seed: u64,
}

#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error("filter.{key} must be {expected}, got {value}")]
    Bad {
        key: &'static str,
        expected: &'static str,
        value: f64,
    },
}

/// Checks the tuning a user can set; the key names the field as written in a scenario file.
pub fn validate_filter(f: &FilterConfig) -> Result<(), ConfigError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let non_negative = |v: f64| v.is_finite() && v >= 0.0;
    let d = &f.step_detector;
    let checks: [(&'static str, f64, bool, &'static str); 15] = [
        ("particles", f.particles as f64, f.particles > 0, "at least 1"),
        ("max_clusters", f.max_clusters as f64, f.max_clusters > 0, "at least 1"),
        ("weinberg_k", f.weinberg_k, positive(f.weinberg_k), "positive"),
        (
            "step_length_sigma_m",
            f.step_length_sigma_m,
            non_negative(f.step_length_sigma_m),
            "≥ 0",
        ),
        (
            "heading_sigma_rad",
            f.heading_sigma_rad,
            non_negative(f.heading_sigma_rad),
            "≥ 0",
        ),
        (
            "step_jitter_sigma_m",
            f.step_jitter_sigma_m,
            non_negative(f.step_jitter_sigma_m),
            "≥ 0",
        ),
        (
            "random_walk_sigma_m_per_sqrt_s",
            f.random_walk_sigma_m_per_sqrt_s,
            non_negative(f.random_walk_sigma_m_per_sqrt_s),
            "≥ 0",
        ),
        (
            "cluster_radius_m",
            f.cluster_radius_m,
            positive(f.cluster_radius_m),
            "positive",
        ),
        (
            "resample_ess_fraction",
            f.resample_ess_fraction,
            (0.0..=1.0).contains(&f.resample_ess_fraction),
            "in [0, 1]",
        ),
        (
            "recovery_sigma_m",
            f.recovery_sigma_m,
            positive(f.recovery_sigma_m),
            "positive",
        ),
        (
            "rss_outlier_prob",
            f.rss_outlier_prob,
            f.rss_outlier_prob > 0.0 && f.rss_outlier_prob < 1.0,
            "in (0, 1)",
        ),
        (
            "compass_refit_interval_s",
            f.compass_refit_interval_s,
            positive(f.compass_refit_interval_s),
            "positive",
        ),
        (
            "compass_min_samples",
            f.compass_min_samples as f64,
            f.compass_min_samples >= 6,
            "at least 6",
        ),
        (
            "step_detector.peak_threshold_mps2",
            d.peak_threshold_mps2,
            positive(d.peak_threshold_mps2),
            "positive",
        ),
        (
            "step_detector.min_step_interval_s",
            d.min_step_interval_s,
            non_negative(d.min_step_interval_s),
            "≥ 0",
        ),
    ];
    for (key, value, ok, expected) in checks {
        if !ok {
            return Err(ConfigError::Bad { key, expected, value });
        }
    }
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AccelSample {
    pub stamp_ns: u64,
    pub accel_mps2: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MagSample {
    pub stamp_ns: u64,
    pub mag_ut: [f64; 3],
}

/// One beacon of a tag as heard by the user's reader; `None` on an antenna that heard nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RfidReading {
    pub stamp_ns: u64,
    pub tag: TagId,
    pub rss_dbm: [Option<f64>; 2],
}

impl RfidReading {
    /// The mean over the antennas that heard the tag: the two antennas see the same shadowing,
    /// so the mean is one reading, not two independent ones.
    pub fn mean_rss_dbm(&self) -> Option<f64> {
        let heard: Vec<f64> = self.rss_dbm.iter().flatten().copied().collect();
        (!heard.is_empty()).then(|| heard.iter().sum::<f64>() / heard.len() as f64)
    }
}

/// Everything the phone delivered since the previous tick, up to `stamp_ns`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AgentInput {
    pub stamp_ns: u64,
    pub accel: Vec<AccelSample>,
    pub mag: Vec<MagSample>,
    pub rfid: Vec<RfidReading>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RecoveryKind {
    /// Every particle died or the weights became non-finite; re-seeded around the last estimate.
    ReseedLocal,
    /// A local re-seed had failed shortly before (or there was no estimate yet): re-seeded over
    /// the whole walkable area.
    ReseedGlobal,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    pub stamp_ns: u64,
    pub kind: RecoveryKind,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentOutput {
    pub stamp_ns: u64,
    /// The heaviest cluster's mean.
    pub estimate_m: P2,
    /// The belief, heaviest first (at most `max_clusters`).
    pub clusters: Vec<Cluster>,
    pub steps: u32,
    pub rss_updates: u32,
    pub recoveries: Vec<Recovery>,
    /// Samples ignored because they held NaN or infinite values.
    pub rejected_samples: u32,
    pub compass_calibrated: bool,
    pub resampled: bool,
}

/// Within this time of a local re-seed, a second collapse means the local re-seed was wrong.
const GLOBAL_RESEED_WINDOW_NS: u64 = 10_000_000_000;
/// Level-field samples for the ellipse fit are taken at this period.
const COMPASS_SAMPLE_PERIOD_NS: u64 = 250_000_000;
const COMPASS_MAX_SAMPLES: usize = 2400;
/// The RSS span over which an outlier reading is uniformly distributed.
const RSS_OUTLIER_SPAN_DB: f64 = 60.0;

#[derive(Debug)]
pub struct Agent {
    cfg: AgentConfig,
    rng: Stream,
    particles: Option<ParticleSet>,
    steps: StepDetector,
    gravity_mps2: Option<[f64; 3]>,
    last_accel_ns: Option<u64>,
    level_mag_ut: Option<[f64; 2]>,
    compass_samples: VecDeque<[f64; 2]>,
    last_compass_sample_ns: Option<u64>,
    last_compass_fit_ns: Option<u64>,
    correction: Option<EllipseCorrection>,
    last_tick_ns: Option<u64>,
    last_estimate_m: Option<P2>,
    last_local_reseed_ns: Option<u64>,
}

enum Event<'a> {
    Accel(&'a AccelSample),
    Mag(&'a MagSample),
    Rfid(&'a RfidReading),
}

impl Agent {
    pub fn new(cfg: AgentConfig) -> Result<Self, ConfigError> {
        validate_filter(&cfg.filter)?;
        let sigma = cfg.path_loss.sigma_db;
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(ConfigError::Bad {
                key: "path_loss.sigma_db",
                expected: "positive",
                value: sigma,
            });
        }
        let rng = stream(cfg.seed, "filter", u64::from(cfg.user.0) << 8 | cfg.variant as u64);
        Ok(Agent {
            steps: StepDetector::new(cfg.filter.step_detector),
            cfg,
            rng,
            particles: None,
            gravity_mps2: None,
            last_accel_ns: None,
            level_mag_ut: None,
            compass_samples: VecDeque::new(),
            last_compass_sample_ns: None,
            last_compass_fit_ns: None,
            correction: None,
            last_tick_ns: None,
            last_estimate_m: None,
            last_local_reseed_ns: None,
        })
    }

    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    /// The particles as they stand (for plots and the bound); `None` before the first step.
    pub fn particles(&self) -> Option<&ParticleSet> {
        self.particles.as_ref()
    }

    pub fn step(&mut self, input: &AgentInput) -> AgentOutput {
        let mut out = AgentOutput {
            stamp_ns: input.stamp_ns,
            estimate_m: [0.0, 0.0],
            clusters: Vec::new(),
            steps: 0,
            rss_updates: 0,
            recoveries: Vec::new(),
            rejected_samples: 0,
            compass_calibrated: false,
            resampled: false,
        };
        if self.particles.is_none() {
            // Uniform over the walkable area: with sparse anchors the first RSS fix is a ring or
            // worse, and a wrong confident start would take longer to undo than a flat one.
            let bounds = self.cfg.map.bounds_m();
            self.particles = Some(ParticleSet::uniform(self.cfg.filter.particles, bounds, &mut self.rng));
        }
        let mut events: Vec<(u64, u8, Event<'_>)> =
            Vec::with_capacity(input.accel.len() + input.mag.len() + input.rfid.len());
        events.extend(input.accel.iter().map(|s| (s.stamp_ns, 0, Event::Accel(s))));
        events.extend(input.mag.iter().map(|s| (s.stamp_ns, 1, Event::Mag(s))));
        events.extend(input.rfid.iter().map(|s| (s.stamp_ns, 2, Event::Rfid(s))));
        events.sort_by_key(|e| (e.0, e.1));
        for (_, _, ev) in events {
            match ev {
                Event::Accel(s) => self.on_accel(s, &mut out),
                Event::Mag(s) => self.on_mag(s, &mut out),
                Event::Rfid(r) => self.on_rfid(r, &mut out),
            }
        }
        if !self.cfg.variant.uses_pdr() {
            self.diffuse(input.stamp_ns);
        }
        self.last_tick_ns = Some(input.stamp_ns);
        self.ensure_alive(input.stamp_ns, &mut out);
        self.estimate(&mut out);
        out.compass_calibrated = self.correction.is_some();
        out
    }

    fn on_accel(&mut self, s: &AccelSample, out: &mut AgentOutput) {
        if !s.accel_mps2.iter().all(|v| v.is_finite()) {
            out.rejected_samples += 1;
            return;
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
            return;
        };
        out.steps += 1;
        if !self.cfg.variant.uses_pdr() {
            return;
        }
        let Some(level) = self.level_mag_ut else {
            return;
        };
        let level = match (self.cfg.variant.corrects_compass(), &self.correction) {
            (true, Some(c)) => c.apply(level),
            _ => level,
        };
        let heading = heading_rad(level, self.cfg.magnetic_north_map_rad);
        let length = weinberg_step_length_m(self.cfg.filter.weinberg_k, step.a_max_mps2, step.a_min_mps2);
        if !(heading.is_finite() && length.is_finite()) {
            out.rejected_samples += 1;
            return;
        }
        self.move_particles(length, heading, step.stamp_ns, out);
    }

    fn on_mag(&mut self, s: &MagSample, out: &mut AgentOutput) {
        if !s.mag_ut.iter().all(|v| v.is_finite()) {
            out.rejected_samples += 1;
            return;
        }
        let Some(g) = self.gravity_mps2 else { return };
        let Some(level) = level_components(g, s.mag_ut) else {
            return;
        };
        // A light average (about 0.2 s at 50 Hz) against sensor noise.
        self.level_mag_ut = Some(match self.level_mag_ut {
            None => level,
            Some(p) => [p[0] + 0.1 * (level[0] - p[0]), p[1] + 0.1 * (level[1] - p[1])],
        });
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
        let refit_ns = (self.cfg.filter.compass_refit_interval_s * 1e9) as u64;
        let due = self.last_compass_fit_ns.is_none_or(|t| s.stamp_ns >= t + refit_ns);
        if due && self.compass_samples.len() >= self.cfg.filter.compass_min_samples {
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
    }

    fn on_rfid(&mut self, r: &RfidReading, out: &mut AgentOutput) {
        if r.rss_dbm.iter().flatten().any(|v| !v.is_finite()) {
            out.rejected_samples += 1;
            return;
        }
        let Some(rss) = r.mean_rss_dbm() else { return };
        let Some(&(_, anchor)) = self.cfg.anchors.iter().find(|(t, _)| *t == r.tag) else {
            return;
        };
        let model = self.cfg.path_loss;
        let eps = self.cfg.filter.rss_outlier_prob;
        let inlier = (1.0 - eps) / (model.sigma_db * (std::f64::consts::TAU).sqrt());
        let outlier = eps / RSS_OUTLIER_SPAN_DB;
        let inv_sigma = 1.0 / model.sigma_db;
        // Far in the tail the Gaussian term is below 1e-13 of the outlier floor: skip exp and ln.
        let ln_outlier = outlier.ln();
        let Some(set) = self.particles.as_mut() else { return };
        for (p, w) in set.pos_m.iter().zip(set.log_w.iter_mut()) {
            let z = (rss - model.expected_rss_dbm(dist_m(*p, anchor))) * inv_sigma;
            let z2 = z * z;
            *w += if z2 > 60.0 {
                ln_outlier
            } else {
                (inlier * (-0.5 * z2).exp() + outlier).ln()
            };
        }
        out.rss_updates += 1;
        self.ensure_alive(r.stamp_ns, out);
    }

    fn move_particles(&mut self, length_m: f64, heading_rad: f64, stamp_ns: u64, out: &mut AgentOutput) {
        let f = &self.cfg.filter;
        let map = self.cfg.variant.uses_map().then_some(&*self.cfg.map);
        let bounds = self.cfg.map.bounds_m();
        let Some(set) = self.particles.as_mut() else {
            return;
        };
        for (p, w) in set.pos_m.iter_mut().zip(set.log_w.iter_mut()) {
            let n: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(&mut self.rng));
            let l = (length_m + f.step_length_sigma_m * n[0]).max(0.0);
            let h = heading_rad + f.heading_sigma_rad * n[1];
            let next = [
                p[0] + l * h.cos() + f.step_jitter_sigma_m * n[2],
                p[1] + l * h.sin() + f.step_jitter_sigma_m * n[3],
            ];
            // Without the map variant the building outline is not used either: leaving it clamps.
            if map.is_some_and(|m| m.crosses_wall(*p, next) || !m.contains(next)) {
                *w = f64::NEG_INFINITY;
            }
            *p = [next[0].clamp(bounds[0], bounds[2]), next[1].clamp(bounds[1], bounds[3])];
        }
        self.ensure_alive(stamp_ns, out);
    }

    fn diffuse(&mut self, stamp_ns: u64) {
        let Some(last) = self.last_tick_ns else {
            return;
        };
        let dt_s = stamp_ns.saturating_sub(last) as f64 * 1e-9;
        let sigma = self.cfg.filter.random_walk_sigma_m_per_sqrt_s * dt_s.sqrt();
        let bounds = self.cfg.map.bounds_m();
        let Some(set) = self.particles.as_mut() else {
            return;
        };
        for p in &mut set.pos_m {
            let dx: f64 = StandardNormal.sample(&mut self.rng);
            let dy: f64 = StandardNormal.sample(&mut self.rng);
            *p = [
                (p[0] + sigma * dx).clamp(bounds[0], bounds[2]),
                (p[1] + sigma * dy).clamp(bounds[1], bounds[3]),
            ];
        }
    }

    /// Normalizes the weights; when no particle is left alive, re-seeds and records why.
    fn ensure_alive(&mut self, stamp_ns: u64, out: &mut AgentOutput) {
        let Some(set) = self.particles.as_mut() else {
            return;
        };
        if set.normalize() {
            return;
        }
        let n = self.cfg.filter.particles;
        let bounds = self.cfg.map.bounds_m();
        let recent_local = self
            .last_local_reseed_ns
            .is_some_and(|t| stamp_ns.saturating_sub(t) < GLOBAL_RESEED_WINDOW_NS);
        let kind = match self.last_estimate_m {
            Some(centre) if !recent_local => {
                self.last_local_reseed_ns = Some(stamp_ns);
                *set = ParticleSet::around(n, centre, self.cfg.filter.recovery_sigma_m, bounds, &mut self.rng);
                RecoveryKind::ReseedLocal
            }
            _ => {
                *set = ParticleSet::uniform(n, bounds, &mut self.rng);
                RecoveryKind::ReseedGlobal
            }
        };
        out.recoveries.push(Recovery { stamp_ns, kind });
    }

    fn estimate(&mut self, out: &mut AgentOutput) {
        let f = &self.cfg.filter;
        let map = self.cfg.variant.uses_map().then_some(&*self.cfg.map);
        let Some(set) = self.particles.as_mut() else {
            return;
        };
        let weights = set.weights();
        out.clusters = cluster(&set.pos_m, &weights, f.cluster_radius_m, f.max_clusters, map);
        if let Some(best) = out.clusters.first() {
            out.estimate_m = best.mean_m;
            self.last_estimate_m = Some(best.mean_m);
        }
        if ParticleSet::ess(&weights) < f.resample_ess_fraction * set.len() as f64 {
            set.resample_systematic(&weights, &mut self.rng);
            out.resampled = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pdr::GRAVITY_MPS2;

    fn agent(variant: Variant, walls: Vec<[P2; 2]>, bounds: [f64; 4]) -> Agent {
        let map = Arc::new(FloorMap::new(walls, bounds, 2.0).expect("map"));
        let cfg = AgentConfig {
            user: UserId(1),
            variant,
            filter: FilterConfig {
                particles: 300,
                ..FilterConfig::default()
            },
            path_loss: PathLossModel {
                p0_dbm: -40.0,
                exponent: 2.0,
                sigma_db: 4.0,
            },
            anchors: vec![(TagId(1), [1.0, 1.0])],
            map,
            magnetic_north_map_rad: std::f64::consts::FRAC_PI_2,
            seed: 5,
        };
        Agent::new(cfg).expect("valid config")
    }

    /// Half a second of a flat phone walking east (map +x, north is +y): one bounce, field ahead-left.
    fn tick(k: u64, bounce: bool) -> AgentInput {
        let t0 = k * 500_000_000;
        let accel = (1..=25)
            .map(|i| {
                let ph = std::f64::consts::TAU * i as f64 / 25.0;
                let a = if bounce { 3.0 * ph.sin() } else { 0.0 };
                AccelSample {
                    stamp_ns: t0 + i * 20_000_000,
                    accel_mps2: [0.0, 0.0, GRAVITY_MPS2 + a],
                }
            })
            .collect();
        // Heading 0 with north at +90°: the field points to the walker's left.
        let mag = (1..=25)
            .map(|i| MagSample {
                stamp_ns: t0 + i * 20_000_000,
                mag_ut: [-22.0, 0.0, -40.0],
            })
            .collect();
        AgentInput {
            stamp_ns: t0 + 500_000_000,
            accel,
            mag,
            rfid: Vec::new(),
        }
    }

    #[test]
    fn nan_samples_are_rejected_and_counted() {
        let mut a = agent(Variant::PdrMap, vec![], [0.0, 0.0, 20.0, 20.0]);
        let mut input = tick(1, true);
        input.accel[3].accel_mps2[1] = f64::NAN;
        input.mag[2].mag_ut[0] = f64::INFINITY;
        input.rfid.push(RfidReading {
            stamp_ns: input.stamp_ns,
            tag: TagId(1),
            rss_dbm: [Some(f64::NAN), Some(-60.0)],
        });
        let out = a.step(&input);
        assert_eq!(out.rejected_samples, 3);
        assert_eq!(out.rss_updates, 0);
        assert!(out.estimate_m.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn steps_move_the_particles_east_by_weinberg_lengths() {
        let mut a = agent(Variant::Pdr, vec![], [0.0, 0.0, 400.0, 20.0]);
        a.step(&tick(0, false));
        let mean = |a: &Agent| {
            let p = &a.particles().expect("initialized").pos_m;
            [
                p.iter().map(|p| p[0]).sum::<f64>() / p.len() as f64,
                p.iter().map(|p| p[1]).sum::<f64>() / p.len() as f64,
            ]
        };
        let start = mean(&a);
        let steps: u32 = (1..=20).map(|k| a.step(&tick(k, true)).steps).sum();
        let end = mean(&a);
        assert!((19..=20).contains(&steps), "{steps} steps");
        // Each bounce swings about 6 m/s², so a step is about 0.45·6^¼ ≈ 0.70 m, heading east.
        let expected = f64::from(steps) * 0.45 * 6f64.powf(0.25);
        assert!(
            (end[0] - start[0] - expected).abs() < 0.1 * expected,
            "moved {:.2} m, expected {expected:.2} m",
            end[0] - start[0]
        );
        assert!((end[1] - start[1]).abs() < 0.5, "{start:?} -> {end:?}");
    }

    #[test]
    fn walking_into_a_closed_box_recovers_instead_of_failing() {
        // A 3 m box: walking east kills every particle within a few steps.
        let walls = vec![
            [[0.0, 0.0], [3.0, 0.0]],
            [[3.0, 0.0], [3.0, 3.0]],
            [[3.0, 3.0], [0.0, 3.0]],
            [[0.0, 3.0], [0.0, 0.0]],
        ];
        let mut a = agent(Variant::PdrMap, walls, [0.0, 0.0, 3.0, 3.0]);
        let mut recoveries = Vec::new();
        for k in 0..30 {
            let o = a.step(&tick(k, k > 0));
            assert!(
                o.estimate_m.iter().all(|v| v.is_finite()),
                "tick {k}: {:?}",
                o.estimate_m
            );
            recoveries.extend(o.recoveries);
        }
        assert!(!recoveries.is_empty(), "walking through a wall must force a re-seed");
        assert!(recoveries.iter().any(|r| r.kind == RecoveryKind::ReseedLocal));
        assert!(
            recoveries.iter().any(|r| r.kind == RecoveryKind::ReseedGlobal),
            "repeated collapses escalate: {recoveries:?}"
        );
    }

    #[test]
    fn same_seed_same_output() {
        let run = || {
            let mut a = agent(
                Variant::PdrMap,
                vec![[[10.0, 0.0], [10.0, 8.0]]],
                [0.0, 0.0, 20.0, 20.0],
            );
            (0..10).map(|k| a.step(&tick(k, true))).collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn bad_config_is_an_error() {
        let map = Arc::new(FloorMap::new(vec![], [0.0, 0.0, 1.0, 1.0], 1.0).expect("map"));
        let cfg = AgentConfig {
            user: UserId(1),
            variant: Variant::Rss,
            filter: FilterConfig {
                particles: 0,
                ..FilterConfig::default()
            },
            path_loss: PathLossModel {
                p0_dbm: -40.0,
                exponent: 2.0,
                sigma_db: 4.0,
            },
            anchors: vec![],
            map,
            magnetic_north_map_rad: 0.0,
            seed: 1,
        };
        assert_eq!(
            Agent::new(cfg).err(),
            Some(ConfigError::Bad {
                key: "particles",
                expected: "at least 1",
                value: 0.0
            })
        );
    }
}
