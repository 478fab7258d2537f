//! The particle engine shared by an agent's own filter (one user) and the paper's centralized
//! filter (every user in one particle): motion, weighting, recovery, clustering and resampling.
//!
//! With one user it is exactly the individual filter; with several, a particle is a tuple of
//! positions, a reading between two users weights the tuple by their distance *within* it, and a
//! step through a wall by any one user kills the whole tuple (§2.6).

use crate::clustering::{Cluster, Grid, cluster_with};
use crate::compass::wrap_angle;
use crate::config::FilterConfig;
use crate::evidence::EvidenceGrid;
use crate::fast_math;
use crate::floor_map::FloorMap;
use crate::geometry::dist_m;
use crate::known::KnownReading;
use crate::motion::StepEvent;
use crate::output::{Recovery, RecoveryKind};
use crate::particles::{Kld, ParticleSet, Spare};
use crate::rng::Stream;
use coloc_types::P2;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;

/// Within this time of a local re-seed, a second collapse means the local re-seed was wrong.
const GLOBAL_RESEED_WINDOW_NS: u64 = 10_000_000_000;

/// One user's marginal belief after a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct UserBelief {
    /// Heaviest first, at most `max_clusters`.
    pub clusters: Vec<Cluster>,
    /// The radius around the estimate (the heaviest cluster's mean) holding 90 % of the weight:
    /// the filter's own 90 % credible disk.
    pub credible90_m: f64,
    /// Mean and covariance of the whole belief (every particle, not only the clusters').
    pub mean_m: P2,
    /// Covariance of the whole belief, m².
    pub cov_m2: [[f64; 2]; 2],
}

/// Lost-track detection (augmented MCL; Thrun, Burgard & Fox, *Probabilistic Robotics*, 2005,
/// §8.3.5): a long- and a short-term average of the likelihood the belief gives each anchor
/// reading. A belief on a wrong corridor explains the readings worse than it used to: the
/// short-term average falls below the long-term one, and the next resampling draws a fraction
/// `1 − fast/slow` of the particles afresh. Recovery by re-seeding only happens when every
/// particle is dead, which a belief locked on a wrong but open corridor never is.
///
/// The long-term average starts from the first reading, taken under the broad start-up belief:
/// at the default slow rate it still remembers half of that after some 700 readings (minutes),
/// so the short one stays above it and nothing fires. `lost_track_warmup_s` lets the long one
/// follow the short one for that long first.
#[derive(Debug, Clone, Copy, Default)]
struct TrackHealth {
    slow: f64,
    fast: f64,
    first_ns: Option<u64>,
}

impl TrackHealth {
    fn observe(&mut self, likelihood: f64, slow_rate: f64, fast_rate: f64, stamp_ns: u64, warmup_s: f64) {
        if !(likelihood.is_finite() && likelihood >= 0.0) {
            return;
        }
        let first_ns = *self.first_ns.get_or_insert(stamp_ns);
        if self.slow == 0.0 {
            (self.slow, self.fast) = (likelihood, likelihood);
            return;
        }
        self.slow += slow_rate * (likelihood - self.slow);
        self.fast += fast_rate * (likelihood - self.fast);
        if (stamp_ns.saturating_sub(first_ns) as f64) * 1e-9 < warmup_s {
            self.slow = self.fast;
        }
    }

    /// The fraction of particles to draw afresh, at most `max`.
    fn fresh_fraction(&self, max: f64) -> f64 {
        if self.slow <= 0.0 {
            return 0.0;
        }
        (1.0 - self.fast / self.slow).clamp(0.0, max)
    }
}

/// The log predictive likelihood of the anchor readings, forgotten with a time constant: how well
/// a belief has been explaining them lately, to compare two beliefs fed the same readings.
#[derive(Debug, Clone, Copy, Default)]
struct AnchorEvidence {
    ln: f64,
    stamp_ns: Option<u64>,
}

impl AnchorEvidence {
    fn observe(&mut self, likelihood: f64, stamp_ns: u64, window_s: f64) {
        if !(likelihood.is_finite() && likelihood > 0.0) {
            return;
        }
        let dt_s = self.stamp_ns.map_or(0.0, |t| stamp_ns.saturating_sub(t) as f64 * 1e-9);
        self.ln = self.ln * (-dt_s / window_s).exp() + likelihood.ln();
        self.stamp_ns = Some(stamp_ns);
    }
}

#[derive(Debug)]
pub struct JointFilter {
    users: usize,
    filter: FilterConfig,
    map: Arc<FloorMap>,
    use_map: bool,
    rng: Stream,
    set: Option<ParticleSet>,
    last_estimate_m: Vec<Option<P2>>,
    last_local_reseed_ns: Vec<Option<u64>>,
    /// Per user: the compass is not trusted (see [`StepEvent::heading_trusted`]), and each
    /// hypothesis's `heading_bias_rad` holds its own walking direction instead of a bias.
    free_heading: Vec<bool>,
    /// Per user: the last trusted compass heading, where a free direction starts from.
    last_trusted_heading_rad: Vec<Option<f64>>,
    health: TrackHealth,
    anchor_evidence: AnchorEvidence,
    /// The anchor readings' evidence that fresh particles are drawn from (one user, lost-track
    /// detection on).
    evidence: Option<EvidenceGrid>,
    /// Effective sample size over the particle count at the last estimate.
    ess_fraction: f64,
    /// Σ e^w over the log-weights as the last anchor reading left them, while nothing else has
    /// changed them since (`None` otherwise): lost-track detection needs it at every reading.
    sum_w: Option<f64>,
    scratch: Scratch,
}

/// The credible radius's buffers: the live particles' (squared distance, weight), one bin's.
type RadiusBuffers = (Vec<(f64, f64)>, Vec<(f64, f64)>);

/// Buffers reused from reading to reading and tick to tick, so that weighting and the estimate
/// allocate nothing once they have grown.
#[derive(Debug, Clone, Default)]
struct Scratch {
    /// A reading's log-likelihood per particle.
    ln: Vec<f64>,
    /// One user's positions out of whole tuples.
    pos: Vec<P2>,
    /// Each particle's linear weight before the reading.
    before: Vec<f64>,
    /// The normalized weights, the clustering grid, the credible radius's and resampling's
    /// buffers.
    weights: Vec<f64>,
    grid: Grid,
    radius: RadiusBuffers,
    spare: Spare,
}

impl Scratch {
    /// `ln_each(positions of user u, out)` into `ln`, one entry per particle.
    fn ln_at_user(&mut self, set: &ParticleSet, u: usize, ln_each: impl FnOnce(&[P2], &mut [f64])) {
        self.ln.resize(set.len(), 0.0);
        if set.users == 1 {
            ln_each(&set.pos_m, &mut self.ln);
        } else {
            self.pos.clear();
            self.pos.extend(set.pos_m.iter().skip(u).step_by(set.users));
            ln_each(&self.pos, &mut self.ln);
        }
    }
}

impl JointFilter {
    pub fn new(users: usize, filter: FilterConfig, map: Arc<FloorMap>, use_map: bool, rng: Stream) -> Self {
        let evidence = (users == 1 && filter.lost_track_slow_rate > 0.0).then(|| EvidenceGrid::new(map.bounds_m()));
        JointFilter {
            users,
            filter,
            map,
            use_map,
            rng,
            set: None,
            last_estimate_m: vec![None; users],
            last_local_reseed_ns: vec![None; users],
            free_heading: vec![false; users],
            last_trusted_heading_rad: vec![None; users],
            health: TrackHealth::default(),
            anchor_evidence: AnchorEvidence::default(),
            evidence,
            ess_fraction: 1.0,
            sum_w: None,
            scratch: Scratch::default(),
        }
    }

    /// Effective sample size over the particle count at the last [`JointFilter::estimate`],
    /// before resampling (1 before the first).
    pub fn ess_fraction(&self) -> f64 {
        self.ess_fraction
    }

    pub fn particles(&self) -> Option<&ParticleSet> {
        self.set.as_ref()
    }

    /// The anchor readings' recent log predictive likelihood (kept with `fused_fallback_ln_bf`
    /// on; one user).
    pub fn anchor_evidence_ln(&self) -> f64 {
        self.anchor_evidence.ln
    }

    /// Takes `other`'s belief (particles, track health, evidence) in place of this one's; keeps
    /// its own random stream.
    pub fn adopt(&mut self, other: &JointFilter) {
        self.set.clone_from(&other.set);
        self.sum_w = other.sum_w;
        self.health = other.health;
        self.anchor_evidence = other.anchor_evidence;
        self.evidence.clone_from(&other.evidence);
        self.last_estimate_m.clone_from(&other.last_estimate_m);
        self.free_heading.clone_from(&other.free_heading);
        self.last_trusted_heading_rad
            .clone_from(&other.last_trusted_heading_rad);
    }

    /// Draws the prior on first use: uniform over the walkable area. With sparse anchors the first
    /// RSS fix is a ring or worse, and a wrong confident start takes longer to undo than a flat one.
    pub fn init(&mut self) {
        if self.set.is_none() {
            let bounds = self.map.bounds_m();
            let mut set = ParticleSet::uniform(self.filter.particles, self.users, bounds, &mut self.rng);
            self.draw_hypothesis_states(&mut set);
            self.set = Some(set);
        }
    }

    /// Draws the prior around known positions instead (Gaussian, `sigma_m` per axis; uniform for
    /// a user whose entry is `None`). No effect once the particles exist.
    pub fn init_around(&mut self, centres_m: &[Option<P2>], sigma_m: f64) {
        if self.set.is_none() {
            let bounds = self.map.bounds_m();
            let mut set = ParticleSet::around(self.filter.particles, centres_m, sigma_m, bounds, &mut self.rng);
            self.draw_hypothesis_states(&mut set);
            self.set = Some(set);
        }
    }

    /// Each hypothesis its own step-length error, from its stationary distribution.
    fn draw_step_scales(&mut self, set: &mut ParticleSet) {
        let sigma = self.filter.step_scale_sigma;
        if sigma > 0.0 {
            for s in &mut set.step_scale_ln {
                let n: f64 = StandardNormal.sample(&mut self.rng);
                *s = sigma * n;
            }
        }
    }

    /// Each hypothesis its own compass bias, from the bias's stationary distribution (a direction
    /// drawn uniformly, for a user whose compass is not trusted).
    fn draw_hypothesis_states(&mut self, set: &mut ParticleSet) {
        let users = set.users;
        for (i, b) in set.heading_bias_rad.iter_mut().enumerate() {
            if let Some(v) = self.heading_state_prior(self.free_heading[i % users]) {
                *b = v;
            }
        }
        self.draw_step_scales(set);
        self.draw_velocities(set);
    }

    /// Each hypothesis its own velocity, from the velocity state's stationary distribution.
    fn draw_velocities(&mut self, set: &mut ParticleSet) {
        let sigma = self.filter.velocity_sigma_mps;
        if sigma > 0.0 {
            for v in &mut set.vel_mps {
                let (x, y): (f64, f64) = (
                    StandardNormal.sample(&mut self.rng),
                    StandardNormal.sample(&mut self.rng),
                );
                *v = [sigma * x, sigma * y];
            }
        }
    }

    /// A draw of one hypothesis's heading state from its prior: the compass bias's stationary
    /// distribution, or any direction when `free`. `None` (and no draw, so that the random stream
    /// stays that of a filter without the state) when the bias state is off.
    fn heading_state_prior(&mut self, free: bool) -> Option<f64> {
        let sigma = self.filter.heading_bias_sigma_rad;
        if free {
            Some(std::f64::consts::TAU * self.rng.random::<f64>() - std::f64::consts::PI)
        } else if sigma > 0.0 {
            let n: f64 = StandardNormal.sample(&mut self.rng);
            Some(sigma * n)
        } else {
            None
        }
    }

    /// Moves user `u` by one PDR step, with the filter's length, heading and jitter noise and each
    /// hypothesis's own compass bias. The bias is a first-order Gauss–Markov process over the
    /// distance walked: a building's magnetic disturbances, and what the compass calibration
    /// absorbed of them where it was fitted, bend many consecutive steps the same way, which
    /// independent per-step noise cannot represent.
    ///
    /// A step whose heading is not trusted (a compass reading its own hard iron) moves each
    /// hypothesis in its own direction, a random walk over steps started from where it last
    /// walked: the anchors then tell the directions apart, as they tell positions apart.
    pub fn step_user(&mut self, u: usize, step: &StepEvent, recoveries: &mut Vec<Recovery>) {
        if self.set.is_none() {
            return;
        }
        self.sum_w = None;
        let trusted = step.heading_trusted;
        if trusted == self.free_heading[u] {
            self.switch_heading_state(u, !trusted);
        }
        if trusted {
            self.last_trusted_heading_rad[u] = Some(step.heading_rad);
        }
        let f = &self.filter;
        let map = self.use_map.then_some(&*self.map);
        let bounds = self.map.bounds_m();
        let Some(set) = self.set.as_mut() else { return };
        let users = set.users;
        let keep = (-step.length_m.max(0.0) / f.heading_bias_length_m).exp();
        let renew = f.heading_bias_sigma_rad * (1.0 - keep * keep).sqrt();
        let keep_scale = (-step.length_m.max(0.0) / f.step_scale_length_m).exp();
        let renew_scale = f.step_scale_sigma * (1.0 - keep_scale * keep_scale).sqrt();
        for (p, w) in set.log_w.iter_mut().enumerate() {
            let pos = &mut set.pos_m[p * users + u];
            let bias = &mut set.heading_bias_rad[p * users + u];
            let scale_ln = &mut set.step_scale_ln[p * users + u];
            let n: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(&mut self.rng));
            let l = (step.length_m * scale_ln.exp() + f.step_length_sigma_m * n[0]).max(0.0);
            // As for the bias: without the state, no draw.
            if renew_scale > 0.0 {
                let m: f64 = StandardNormal.sample(&mut self.rng);
                *scale_ln = keep_scale * *scale_ln + renew_scale * m;
            }
            let h = if trusted {
                let h = step.heading_rad + *bias + f.heading_sigma_rad * n[1];
                // Without the bias state, no draw: the random stream stays that of the filter before it.
                if renew > 0.0 {
                    let m: f64 = StandardNormal.sample(&mut self.rng);
                    *bias = keep * *bias + renew * m;
                }
                h
            } else {
                let h = *bias + f.heading_sigma_rad * n[1];
                let m: f64 = StandardNormal.sample(&mut self.rng);
                *bias += f.free_heading_sigma_rad * m;
                h
            };
            let next = [
                pos[0] + l * h.cos() + f.step_jitter_sigma_m * n[2],
                pos[1] + l * h.sin() + f.step_jitter_sigma_m * n[3],
            ];
            // Without the map variant the building outline is not used either: leaving it clamps.
            if map.is_some_and(|m| m.crosses_wall(*pos, next) || !m.contains(next)) {
                *w = f64::NEG_INFINITY;
            }
            *pos = [next[0].clamp(bounds[0], bounds[2]), next[1].clamp(bounds[1], bounds[3])];
        }
        self.ensure_alive(step.stamp_ns, recoveries);
    }

    /// Turns user `u`'s heading state from a compass bias into a free direction (`free`) or back.
    /// A free direction starts where the hypothesis last walked (the last trusted heading plus its
    /// bias; any direction before the compass was ever trusted); a bias starts afresh.
    fn switch_heading_state(&mut self, u: usize, free: bool) {
        self.free_heading[u] = free;
        let start = self.last_trusted_heading_rad[u];
        let Some(mut set) = self.set.take() else { return };
        let users = set.users;
        for b in set.heading_bias_rad.iter_mut().skip(u).step_by(users) {
            match (free, start) {
                (true, Some(h)) => *b = wrap_angle(h + *b),
                _ => *b = self.heading_state_prior(free).unwrap_or(0.0),
            }
        }
        self.set = Some(set);
    }

    /// Where to re-seed user `u` locally, or `None` for a global re-seed: no estimate yet, or a
    /// local re-seed failed again within the window. Records the local re-seed.
    fn local_reseed_centre(&mut self, u: usize, stamp_ns: u64) -> Option<P2> {
        let recent = self.last_local_reseed_ns[u].is_some_and(|t| stamp_ns.saturating_sub(t) < GLOBAL_RESEED_WINDOW_NS);
        let centre = self.last_estimate_m[u].filter(|_| !recent)?;
        self.last_local_reseed_ns[u] = Some(stamp_ns);
        Some(centre)
    }

    /// The motion of the RSS-only variant, for every user, over `dt_s`: a random walk, plus,
    /// when `velocity_sigma_mps` > 0, each hypothesis's velocity, an Ornstein–Uhlenbeck process
    /// (stationary σ `velocity_sigma_mps` per axis, correlation time `velocity_time_s`, sampled
    /// exactly over `dt_s`), the position moving by the mean of its velocities over the step.
    /// A pedestrian keeps a pace and a direction for seconds, which a random walk does not know.
    pub fn diffuse(&mut self, dt_s: f64) {
        let dt_s = dt_s.max(0.0);
        let sigma = self.filter.random_walk_sigma_m_per_sqrt_s * dt_s.sqrt();
        let vel_sigma = self.filter.velocity_sigma_mps;
        let phi = (-dt_s / self.filter.velocity_time_s).exp();
        let kick = vel_sigma * (1.0 - phi * phi).max(0.0).sqrt();
        let bounds = self.map.bounds_m();
        let Some(set) = self.set.as_mut() else { return };
        for (p, v) in set.pos_m.iter_mut().zip(&mut set.vel_mps) {
            if vel_sigma > 0.0 {
                let (ax, ay): (f64, f64) = (
                    StandardNormal.sample(&mut self.rng),
                    StandardNormal.sample(&mut self.rng),
                );
                let next = [phi * v[0] + kick * ax, phi * v[1] + kick * ay];
                *p = [
                    p[0] + 0.5 * (v[0] + next[0]) * dt_s,
                    p[1] + 0.5 * (v[1] + next[1]) * dt_s,
                ];
                *v = next;
            }
            let dx: f64 = StandardNormal.sample(&mut self.rng);
            let dy: f64 = StandardNormal.sample(&mut self.rng);
            *p = [
                (p[0] + sigma * dx).clamp(bounds[0], bounds[2]),
                (p[1] + sigma * dy).clamp(bounds[1], bounds[3]),
            ];
        }
    }

    /// As [`JointFilter::weight_each`], for a reading of something at a known place (an anchor, a
    /// range): also feeds lost-track detection with how likely the belief found the reading.
    /// The likelihood is taken at every particle in one call, so that its loop vectorizes.
    pub(crate) fn weight_known(
        &mut self,
        u: usize,
        reading: &KnownReading,
        stamp_ns: u64,
        recoveries: &mut Vec<Recovery>,
    ) {
        let (slow, fast) = (self.filter.lost_track_slow_rate, self.filter.lost_track_fast_rate);
        let Some(set) = self.set.as_mut() else { return };
        let scratch = &mut self.scratch;
        scratch.ln_at_user(set, u, |ps, ln| reading.ln_each(ps, ln));
        let compare = self.filter.fused_fallback_ln_bf > 0.0;
        let cached_sum = self.sum_w.take();
        let watch = (slow > 0.0 || compare) && set.users == 1;
        let mut sum_after = None;
        let max_log_w;
        if watch {
            // The belief's predictive likelihood of the reading: Σ w·L over normalized weights.
            let before_sum = |before: &mut Vec<f64>| {
                before.clear();
                before.extend(set.log_w.iter().map(|w| fast_math::exp(*w)));
                fast_math::sum(before)
            };
            // Σ e^w is what the previous reading left, unless something changed the weights since.
            let sw = match cached_sum {
                Some(sw) => {
                    debug_assert!((sw - before_sum(&mut scratch.before)).abs() <= 1e-9 * sw, "stale Σ e^w");
                    sw
                }
                None => before_sum(&mut scratch.before),
            };
            let (swl, top, max) = set.add_ln_summing_exp(&scratch.ln);
            max_log_w = max;
            if sw > 0.0 && slow > 0.0 {
                self.health
                    .observe(swl / sw, slow, fast, stamp_ns, self.filter.lost_track_warmup_s);
            }
            if sw > 0.0 && compare {
                self.anchor_evidence
                    .observe(swl / sw, stamp_ns, self.filter.fused_fallback_window_s);
            }
            if let Some(e) = self.evidence.as_mut() {
                e.add(*reading, stamp_ns);
            }
            // Normalizing divides every e^w by the largest.
            sum_after = (top > 0.0 && top.is_finite()).then(|| swl / top);
        } else {
            max_log_w = set.add_ln(&scratch.ln);
        }
        let reseeds = recoveries.len();
        self.ensure_alive_by(max_log_w, stamp_ns, recoveries);
        self.sum_w = sum_after.filter(|_| recoveries.len() == reseeds);
    }

    /// Adds to every particle's log-weight what `ln_each(positions of user u, out)` writes: one
    /// call for every particle, so that the likelihood's loop vectorizes.
    pub fn weight_each(
        &mut self,
        u: usize,
        ln_each: impl FnOnce(&[P2], &mut [f64]),
        stamp_ns: u64,
        recoveries: &mut Vec<Recovery>,
    ) {
        self.sum_w = None;
        let Some(set) = self.set.as_mut() else { return };
        let scratch = &mut self.scratch;
        scratch.ln_at_user(set, u, ln_each);
        for (w, l) in set.log_w.iter_mut().zip(&scratch.ln) {
            *w += l;
        }
        self.ensure_alive(stamp_ns, recoveries);
    }

    /// Adds `ln_likelihood(particle index, position of user u)`: for a likelihood that also
    /// depends on something paired with each particle (another filter's particle, say).
    pub fn weight_indexed(
        &mut self,
        u: usize,
        ln_likelihood: impl Fn(usize, P2) -> f64,
        stamp_ns: u64,
        recoveries: &mut Vec<Recovery>,
    ) {
        self.sum_w = None;
        let Some(set) = self.set.as_mut() else { return };
        let users = set.users;
        for (p, w) in set.log_w.iter_mut().enumerate() {
            *w += ln_likelihood(p, set.pos_m[p * users + u]);
        }
        self.ensure_alive(stamp_ns, recoveries);
    }

    /// Adds `ln_likelihood(distance between users u and v within the particle)`.
    pub fn weight_pair(
        &mut self,
        u: usize,
        v: usize,
        ln_likelihood: impl Fn(f64) -> f64,
        stamp_ns: u64,
        recoveries: &mut Vec<Recovery>,
    ) {
        self.sum_w = None;
        let Some(set) = self.set.as_mut() else { return };
        let users = set.users;
        for (p, w) in set.log_w.iter_mut().enumerate() {
            *w += ln_likelihood(dist_m(set.pos_m[p * users + u], set.pos_m[p * users + v]));
        }
        self.ensure_alive(stamp_ns, recoveries);
    }

    /// Normalizes the weights; when no particle is left alive (or NaN crept in), re-seeds every
    /// user and records why.
    fn ensure_alive(&mut self, stamp_ns: u64, recoveries: &mut Vec<Recovery>) {
        if !self.set.as_mut().is_none_or(ParticleSet::normalize) {
            self.reseed(stamp_ns, recoveries);
        }
    }

    /// [`JointFilter::ensure_alive`] when the largest log-weight, `max_log_w`, is known.
    fn ensure_alive_by(&mut self, max_log_w: f64, stamp_ns: u64, recoveries: &mut Vec<Recovery>) {
        if !self.set.as_mut().is_none_or(|s| s.normalize_by(max_log_w)) {
            self.reseed(stamp_ns, recoveries);
        }
    }

    /// Every particle is dead: a new set around the last estimates (or over the floor).
    fn reseed(&mut self, stamp_ns: u64, recoveries: &mut Vec<Recovery>) {
        let Some(set) = self.set.as_ref() else { return };
        self.sum_w = None;
        let n = set.len();
        let bounds = self.map.bounds_m();
        let centres: Vec<Option<P2>> = (0..self.users).map(|u| self.local_reseed_centre(u, stamp_ns)).collect();
        let kind = if centres.iter().any(Option::is_some) {
            RecoveryKind::ReseedLocal
        } else {
            RecoveryKind::ReseedGlobal
        };
        let mut set = ParticleSet::around(n, &centres, self.filter.recovery_sigma_m, bounds, &mut self.rng);
        self.draw_hypothesis_states(&mut set);
        self.set = Some(set);
        recoveries.push(Recovery { stamp_ns, kind });
    }

    /// Every user's clusters and credible radius, then resampling if the effective sample size
    /// fell below the configured fraction. Returns the beliefs and whether it resampled.
    pub fn estimate(&mut self) -> (Vec<UserBelief>, bool) {
        let f = &self.filter;
        let map = self.use_map.then_some(&*self.map);
        let Some(set) = self.set.as_mut() else {
            return (Vec::new(), false);
        };
        let scratch = &mut self.scratch;
        set.weights_into(&mut scratch.weights);
        let weights = &scratch.weights;
        let mut beliefs = Vec::with_capacity(self.users);
        for u in 0..self.users {
            let own;
            let positions: &[P2] = if self.users == 1 {
                &set.pos_m
            } else {
                own = set.user_positions(u);
                &own
            };
            let clusters = cluster_with(
                &mut scratch.grid,
                positions,
                weights,
                (f.cluster_radius_m, f.max_clusters),
                map,
                f.cluster_seed,
            );
            let credible90_m = clusters.first().map_or(f64::INFINITY, |best| {
                credible_radius_m(positions, weights, best.mean_m, 0.9, &mut scratch.radius)
            });
            if let Some(best) = clusters.first() {
                self.last_estimate_m[u] = Some(best.mean_m);
            }
            let (mean_m, cov_m2) = moments(positions, weights);
            beliefs.push(UserBelief {
                clusters,
                credible90_m,
                mean_m,
                cov_m2,
            });
        }
        let ess = ParticleSet::ess(weights);
        // Equal weights give 1 + a few ulps.
        self.ess_fraction = if ess.is_finite() {
            (ess / set.len() as f64).min(1.0)
        } else {
            0.0
        };
        let resampled = ess < f.resample_ess_fraction * set.len() as f64;
        if resampled {
            self.sum_w = None;
            if self.users == 1 && f.kld_max_particles > 0 {
                let kld = Kld {
                    epsilon: f.kld_epsilon,
                    bin_m: f.kld_bin_m,
                    min: f.particles,
                    max: f.kld_max_particles,
                };
                set.resample_kld(weights, kld, &mut self.rng);
            } else {
                set.resample_systematic_with(weights, &mut self.rng, &mut scratch.spare);
            }
            self.draw_afresh();
        }
        (beliefs, resampled)
    }
}

impl JointFilter {
    /// After a resampling, replaces the fraction of the particles lost-track detection asks for
    /// with particles drawn from the latest anchor readings' evidence, each with a heading bias
    /// from its stationary distribution. One user's sets only.
    fn draw_afresh(&mut self) {
        let fraction = self.health.fresh_fraction(self.filter.lost_track_max_fraction);
        if fraction <= 0.0 || self.evidence.is_none() {
            return;
        }
        let (Some(mut set), Some(evidence)) = (self.set.take(), self.evidence.as_mut()) else {
            return;
        };
        let n = (fraction * set.len() as f64).round() as usize;
        let fresh = evidence.draw(n, &mut self.rng);
        // Resampled particles are in random order of ancestry: overwrite every k-th.
        let stride = (set.len() / n.max(1)).max(1);
        for (p, pos) in (0..set.len()).step_by(stride).zip(fresh) {
            set.pos_m[p] = pos;
            if let Some(b) = self.heading_state_prior(self.free_heading[0]) {
                set.heading_bias_rad[p] = b;
            }
        }
        self.set = Some(set);
        // The fresh particles start the averages anew: the next readings judge the new belief.
        self.health.fast = self.health.slow;
    }
}

/// Weighted mean and covariance (normalized weights).
fn moments(positions: &[P2], weights: &[f64]) -> (P2, [[f64; 2]; 2]) {
    let (mut sx, mut sy) = (0.0, 0.0);
    for (p, w) in positions.iter().zip(weights) {
        sx += w * p[0];
        sy += w * p[1];
    }
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for (p, w) in positions.iter().zip(weights) {
        let (dx, dy) = (p[0] - sx, p[1] - sy);
        sxx += w * dx * dx;
        sxy += w * dx * dy;
        syy += w * dy * dy;
    }
    ([sx, sy], [[sxx, sxy], [sxy, syy]])
}

/// The smallest radius around `centre_m` holding `mass` of the (normalized) weight.
///
/// Not by sorting every particle by distance: their weights are binned by squared distance, and
/// only the bin where the cumulative weight crosses `mass` is sorted. The same radius as a full
/// sort, up to the rounding of sums taken in another order.
/// `buffers` are scratch space: the live particles' (squared distance, weight), and one bin's.
fn credible_radius_m(positions: &[P2], weights: &[f64], centre_m: P2, mass: f64, buffers: &mut RadiusBuffers) -> f64 {
    const BINS: usize = 1024;
    let (live, members) = (&mut buffers.0, &mut buffers.1);
    live.clear();
    live.extend(
        positions
            .iter()
            .zip(weights)
            .filter(|(_, w)| **w > 0.0)
            .map(|(p, w)| ((p[0] - centre_m[0]).powi(2) + (p[1] - centre_m[1]).powi(2), *w))
            .filter(|(d2, _)| d2.is_finite()),
    );
    let Some(max_d2) = live.iter().map(|(d2, _)| *d2).reduce(f64::max) else {
        return f64::INFINITY;
    };
    // A hair of slack so that ten weights of 0.1 do reach 0.9 despite rounding.
    let target = mass - 1e-12;
    let per_bin = if max_d2 > 0.0 { BINS as f64 / max_d2 } else { 0.0 };
    let bin = |d2: f64| ((d2 * per_bin) as usize).min(BINS - 1);
    let mut mass_in = [0.0; BINS];
    for &(d2, w) in live.iter() {
        mass_in[bin(d2)] += w;
    }
    let mut acc = 0.0;
    for (b, m) in mass_in.iter().enumerate() {
        if acc + m < target {
            acc += m;
            continue;
        }
        members.clear();
        members.extend(live.iter().copied().filter(|(d2, _)| bin(*d2) == b));
        members.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(d2, w) in members.iter() {
            acc += w;
            if acc >= target {
                return d2.sqrt();
            }
        }
        break;
    }
    max_d2.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credible_radius_is_that_of_a_full_sort() {
        use rand::Rng;
        let mut rng = crate::rng::stream(5, "test", 0);
        for case in 0..40 {
            let n = [1, 7, 300, 5000][case % 4];
            let spread = [0.1, 3.0, 40.0][case % 3];
            let positions: Vec<P2> = (0..n)
                .map(|_| [spread * rng.random::<f64>(), spread * rng.random::<f64>()])
                .collect();
            let mut weights: Vec<f64> = (0..n).map(|i| if i % 5 == 1 { 0.0 } else { rng.random() }).collect();
            let total: f64 = weights.iter().sum();
            weights.iter_mut().for_each(|w| *w /= total.max(1e-300));
            let centre = [0.4 * spread, 0.6 * spread];
            for mass in [0.5, 0.9, 1.0] {
                let mut by_dist: Vec<(f64, f64)> = positions
                    .iter()
                    .zip(&weights)
                    .filter(|(_, w)| **w > 0.0)
                    .map(|(p, w)| (dist_m(*p, centre), *w))
                    .collect();
                by_dist.sort_by(|a, b| a.0.total_cmp(&b.0));
                let mut acc = 0.0;
                let want = by_dist
                    .iter()
                    .find(|(_, w)| {
                        acc += w;
                        acc >= mass - 1e-12
                    })
                    .or(by_dist.last())
                    .map_or(f64::INFINITY, |l| l.0);
                let got = credible_radius_m(&positions, &weights, centre, mass, &mut Default::default());
                assert!(
                    (got - want).abs() <= 1e-12 * want.max(1.0),
                    "case {case} mass {mass}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn credible_radius_holds_the_requested_mass() {
        let positions: Vec<P2> = (0..10).map(|i| [f64::from(i), 0.0]).collect();
        let weights = vec![0.1; 10];
        let mut buffers = RadiusBuffers::default();
        assert_eq!(
            credible_radius_m(&positions, &weights, [0.0, 0.0], 0.9, &mut buffers),
            8.0
        );
        assert_eq!(
            credible_radius_m(&positions, &weights, [0.0, 0.0], 0.05, &mut buffers),
            0.0
        );
    }

    #[test]
    fn the_velocity_state_is_stationary_and_moves_the_particles_as_an_ou_process() {
        let map = Arc::new(FloorMap::new(vec![], [-1000.0, -1000.0, 1000.0, 1000.0], 50.0).expect("map"));
        let filter = FilterConfig {
            particles: 4000,
            random_walk_sigma_m_per_sqrt_s: 0.0,
            velocity_sigma_mps: 1.0,
            velocity_time_s: 5.0,
            ..FilterConfig::default()
        };
        let mut j = JointFilter::new(1, filter, map, false, crate::rng::stream(9, "test", 0));
        j.init_around(&[Some([0.0, 0.0])], 1e-9);
        for _ in 0..40 {
            j.diffuse(0.5);
        }
        let set = j.particles().expect("set");
        let n = set.pos_m.len() as f64;
        let var = |f: &dyn Fn(usize) -> f64| (0..set.pos_m.len()).map(|i| f(i).powi(2)).sum::<f64>() / n;
        let vel_sd = var(&|i| set.vel_mps[i][0]).sqrt();
        assert!((vel_sd - 1.0).abs() < 0.05, "stationary σ 1 m/s, got {vel_sd}");
        // Started stationary: the displacement after T = 20 s has variance 2σ²τ²(T/τ − 1 + e^(−T/τ)).
        let expected = 2.0 * 25.0 * (4.0 - 1.0 + (-4.0f64).exp());
        let got = var(&|i| set.pos_m[i][0]);
        assert!(
            (got / expected - 1.0).abs() < 0.1,
            "displacement variance {got}, expected {expected}"
        );
    }

    fn open_floor_filter(bias_sigma_rad: f64, bias_length_m: f64) -> JointFilter {
        let map = Arc::new(FloorMap::new(vec![], [-100.0, -100.0, 100.0, 100.0], 1.0).expect("map"));
        let filter = FilterConfig {
            particles: 4000,
            step_length_sigma_m: 0.0,
            step_scale_sigma: 0.0,
            heading_sigma_rad: 0.0,
            step_jitter_sigma_m: 0.0,
            heading_bias_sigma_rad: bias_sigma_rad,
            heading_bias_length_m: bias_length_m,
            ..FilterConfig::default()
        };
        let mut j = JointFilter::new(1, filter, map, false, crate::rng::stream(3, "test", 0));
        j.init();
        j.set.as_mut().expect("set").pos_m.fill([0.0, 0.0]);
        j
    }

    fn std_dev(v: &[f64]) -> f64 {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    }

    #[test]
    fn each_particle_walks_with_its_own_persistent_heading_bias() {
        let step = |k: u64| StepEvent {
            stamp_ns: k,
            length_m: 0.7,
            heading_rad: 0.0,
            heading_trusted: true,
        };
        // A bias that never decorrelates: every particle walks a straight line at its own angle.
        let mut j = open_floor_filter(0.2, f64::INFINITY);
        let before = j.particles().expect("set").heading_bias_rad.clone();
        assert!(
            (std_dev(&before) - 0.2).abs() < 0.01,
            "drawn from N(0, 0.2²): {}",
            std_dev(&before)
        );
        for k in 0..20 {
            j.step_user(0, &step(k), &mut Vec::new());
        }
        let set = j.particles().expect("set");
        assert_eq!(set.heading_bias_rad, before);
        for (p, b) in set.pos_m.iter().zip(&before) {
            assert!((p[1].atan2(p[0]) - b).abs() < 1e-9, "{p:?} should point at {b} rad");
            assert!((dist_m(*p, [0.0, 0.0]) - 14.0).abs() < 1e-9);
        }
        // Without the bias state every particle takes the measured heading.
        let mut j = open_floor_filter(0.0, 30.0);
        j.step_user(0, &step(0), &mut Vec::new());
        assert!(j.particles().expect("set").pos_m.iter().all(|p| *p == [0.7, 0.0]));
    }

    #[test]
    fn the_heading_bias_decorrelates_over_its_length_and_keeps_its_spread() {
        let mut j = open_floor_filter(0.2, 7.0);
        let start = j.particles().expect("set").heading_bias_rad.clone();
        // 10 steps of 0.7 m: one correlation length, so the correlation falls to e^-1.
        for k in 0..10 {
            let step = StepEvent {
                stamp_ns: k,
                length_m: 0.7,
                heading_rad: 1.0,
                heading_trusted: true,
            };
            j.step_user(0, &step, &mut Vec::new());
        }
        let end = &j.particles().expect("set").heading_bias_rad;
        assert!((std_dev(end) - 0.2).abs() < 0.01, "stationary σ: {}", std_dev(end));
        let corr = start.iter().zip(end).map(|(a, b)| a * b).sum::<f64>() / start.len() as f64 / 0.04;
        assert!((corr - (-1.0f64).exp()).abs() < 0.05, "correlation {corr}");
    }

    #[test]
    fn an_untrusted_compass_leaves_each_particle_walking_its_own_way() {
        let step = |k: u64, heading_rad: f64, heading_trusted: bool| StepEvent {
            stamp_ns: k,
            length_m: 0.7,
            heading_rad,
            heading_trusted,
        };
        // Never trusted: every direction alike, each particle straight on (no turn noise).
        let mut j = open_floor_filter(0.2, f64::INFINITY);
        j.filter.free_heading_sigma_rad = 0.0;
        for k in 0..20 {
            j.step_user(0, &step(k, 1.0, false), &mut Vec::new());
        }
        let set = j.particles().expect("set");
        let n = set.pos_m.len() as f64;
        let mean = [0, 1].map(|i| set.pos_m.iter().map(|p| p[i]).sum::<f64>() / n);
        assert!(dist_m(mean, [0.0, 0.0]) < 0.5, "no preferred direction: mean {mean:?}");
        assert!(set.pos_m.iter().all(|p| (dist_m(*p, [0.0, 0.0]) - 14.0).abs() < 1e-9));
        // Trusted east, then a compass that reads north but is not trusted: the particles keep
        // going east, each at its own bias, and the compass is taken again once it is trusted.
        let mut j = open_floor_filter(0.2, f64::INFINITY);
        j.filter.free_heading_sigma_rad = 0.0;
        for k in 0..10 {
            j.step_user(0, &step(k, 0.0, true), &mut Vec::new());
        }
        let bias = j.particles().expect("set").heading_bias_rad.clone();
        let at_switch = j.particles().expect("set").pos_m.clone();
        for k in 10..20 {
            j.step_user(0, &step(k, std::f64::consts::FRAC_PI_2, false), &mut Vec::new());
        }
        let before_trusted = j.particles().expect("set").pos_m.clone();
        for ((p, q), b) in before_trusted.iter().zip(&at_switch).zip(&bias) {
            let d = [p[0] - q[0], p[1] - q[1]];
            assert!((d[1].atan2(d[0]) - b).abs() < 1e-9, "{d:?} should point at {b} rad");
        }
        j.step_user(0, &step(20, std::f64::consts::FRAC_PI_2, true), &mut Vec::new());
        let set = j.particles().expect("set");
        assert!(
            (std_dev(&set.heading_bias_rad) - 0.2).abs() < 0.01,
            "a fresh bias: {}",
            std_dev(&set.heading_bias_rad)
        );
        for ((p, q), b) in set.pos_m.iter().zip(&before_trusted).zip(&set.heading_bias_rad) {
            let d = [p[0] - q[0], p[1] - q[1]];
            let want = std::f64::consts::FRAC_PI_2 + b;
            assert!(
                (d[1].atan2(d[0]) - want).abs() < 1e-9,
                "{d:?} should point at {want} rad"
            );
        }
    }

    #[test]
    fn a_wall_crossed_by_one_user_kills_the_whole_tuple() {
        // A wall at x = 5; user 0 is left of it in every particle, user 1 far to the right.
        let map = Arc::new(FloorMap::new(vec![[[5.0, 0.0], [5.0, 10.0]]], [0.0, 0.0, 30.0, 10.0], 1.0).expect("map"));
        let filter = FilterConfig {
            particles: 50,
            step_length_sigma_m: 0.0,
            heading_sigma_rad: 0.0,
            step_jitter_sigma_m: 0.0,
            ..FilterConfig::default()
        };
        let mut j = JointFilter::new(2, filter, map, true, crate::rng::stream(1, "test", 0));
        j.set = Some(ParticleSet {
            users: 2,
            pos_m: (0..50)
                .flat_map(|i| [[3.98 - 0.05 * f64::from(i), 5.0], [20.0, 5.0]])
                .collect(),
            heading_bias_rad: vec![0.0; 100],
            step_scale_ln: vec![0.0; 100],
            vel_mps: vec![[0.0, 0.0]; 100],
            log_w: vec![0.0; 50],
        });
        let mut rec = Vec::new();
        // A 1.5 m step east takes the particles with x > 3.5 through the wall.
        let step = StepEvent {
            stamp_ns: 1,
            length_m: 1.5,
            heading_rad: 0.0,
            heading_trusted: true,
        };
        j.step_user(0, &step, &mut rec);
        let set = j.particles().expect("set");
        let alive: Vec<bool> = set.log_w.iter().map(|w| w.is_finite()).collect();
        assert!(rec.is_empty());
        assert_eq!(
            alive.iter().filter(|a| !**a).count(),
            10,
            "particles 0..=9 start within 0.5 m"
        );
        assert!(alive[10..].iter().all(|a| *a));
        // User 1 did not move in any particle.
        assert!(set.user_positions(1).iter().all(|p| *p == [20.0, 5.0]));
    }

    /// A start-up belief that explains its first readings badly sets the long-term level low:
    /// without a warm-up, a later drop to a third of what the belief explained for five minutes
    /// draws nothing afresh; with 60 s of warm-up it draws close to half.
    #[test]
    fn a_warm_up_keeps_the_start_up_from_setting_the_long_term_level() {
        let s = 1_000_000_000;
        let run = |warmup_s: f64| {
            let mut h = TrackHealth::default();
            let feed = |h: &mut TrackHealth, from: u64, to: u64, likelihood: f64| {
                for k in from..to {
                    h.observe(likelihood, 0.001, 0.1, k * s, warmup_s);
                }
            };
            feed(&mut h, 0, 30, 0.01);
            feed(&mut h, 30, 330, 0.1);
            let steady = h.fresh_fraction(1.0);
            feed(&mut h, 330, 340, 0.03);
            (steady, h.fresh_fraction(1.0))
        };
        assert_eq!(run(0.0), (0.0, 0.0), "the start-up's level hides the drop");
        let (steady, dropped) = run(60.0);
        assert!(steady < 0.01, "{steady}");
        assert!(dropped > 0.3, "{dropped}");
    }

    /// A belief sure of a wrong place: the readings it explains well at first, then badly; the
    /// short-term average falls, and resampling draws fresh particles, some near the truth.
    #[test]
    fn a_belief_that_stops_explaining_the_readings_draws_fresh_particles() {
        let map = Arc::new(FloorMap::new(vec![], [0.0, 0.0, 40.0, 40.0], 2.0).expect("map"));
        let filter = FilterConfig {
            particles: 1000,
            lost_track_slow_rate: 0.01,
            lost_track_fast_rate: 0.3,
            ..FilterConfig::default()
        };
        let mut j = JointFilter::new(1, filter, map, false, crate::rng::stream(5, "test", 0));
        j.init();
        // Everyone at (5, 5), the truth at (35, 35).
        j.set.as_mut().expect("set").pos_m.fill([5.0, 5.0]);
        let near_start = KnownReading::Fn(|p| -0.5 * (dist_m(p, [5.0, 5.0]) / 2.0).powi(2));
        let near_truth = KnownReading::Fn(|p| -0.5 * (dist_m(p, [35.0, 35.0]) / 2.0).powi(2));
        let mut rec = Vec::new();
        let s = 1_000_000_000;
        for k in 0..50 {
            j.weight_known(0, &near_start, k * s, &mut rec);
        }
        assert_eq!(j.health.fresh_fraction(1.0), 0.0, "explained as well as ever");
        for k in 50..60 {
            j.weight_known(0, &near_truth, k * s, &mut rec);
        }
        assert!(j.health.fresh_fraction(1.0) > 0.5, "{:?}", j.health);
        // Everything died and was re-seeded around the last estimate, or is still at (5, 5):
        // either way a resampling now draws fresh particles where the latest readings point (the
        // faded older readings still pull that a few metres their way).
        j.set.as_mut().expect("set").log_w[0] = 5.0;
        j.set.as_mut().expect("set").normalize();
        let (_, resampled) = j.estimate();
        assert!(resampled);
        let set = j.particles().expect("set");
        let fresh = set.pos_m.iter().filter(|p| dist_m(**p, [35.0, 35.0]) < 10.0).count();
        assert!(
            (150..=260).contains(&fresh),
            "{fresh} of 1000 drawn afresh near the truth (at most 25 %)"
        );
        // Off by default: the same filter without the rates never draws afresh.
        let mut off = JointFilter::new(
            1,
            FilterConfig {
                particles: 1000,
                ..FilterConfig::default()
            },
            Arc::new(FloorMap::new(vec![], [0.0, 0.0, 40.0, 40.0], 2.0).expect("map")),
            false,
            crate::rng::stream(5, "test", 0),
        );
        off.init();
        off.set.as_mut().expect("set").pos_m.fill([5.0, 5.0]);
        for k in 0..60 {
            off.weight_known(0, &near_truth, k, &mut rec);
        }
        off.set.as_mut().expect("set").log_w[0] = 5.0;
        off.set.as_mut().expect("set").normalize();
        off.estimate();
        let moved = off
            .particles()
            .expect("set")
            .pos_m
            .iter()
            .filter(|p| dist_m(**p, [5.0, 5.0]) > 10.0)
            .count();
        assert_eq!(moved, 0);
    }

    /// With the step-length state, each particle walks its own scale of the measured steps, and
    /// keeps it (here it never decorrelates); the scales spread as configured.
    #[test]
    fn each_particle_walks_with_its_own_step_length_error() {
        let map = Arc::new(FloorMap::new(vec![], [-100.0, -100.0, 100.0, 100.0], 1.0).expect("map"));
        let filter = FilterConfig {
            particles: 4000,
            step_length_sigma_m: 0.0,
            heading_sigma_rad: 0.0,
            step_jitter_sigma_m: 0.0,
            heading_bias_sigma_rad: 0.0,
            step_scale_sigma: 0.1,
            step_scale_length_m: f64::INFINITY,
            ..FilterConfig::default()
        };
        let mut j = JointFilter::new(1, filter, map, false, crate::rng::stream(3, "test", 0));
        j.init();
        j.set.as_mut().expect("set").pos_m.fill([0.0, 0.0]);
        let scales = j.particles().expect("set").step_scale_ln.clone();
        assert!((std_dev(&scales) - 0.1).abs() < 0.01, "{}", std_dev(&scales));
        for k in 0..20 {
            let step = StepEvent {
                stamp_ns: k,
                length_m: 0.7,
                heading_rad: 0.0,
                heading_trusted: true,
            };
            j.step_user(0, &step, &mut Vec::new());
        }
        let set = j.particles().expect("set");
        for (p, s) in set.pos_m.iter().zip(&scales) {
            assert!((p[0] - 14.0 * s.exp()).abs() < 1e-9, "{p:?} for scale {}", s.exp());
        }
    }
}
