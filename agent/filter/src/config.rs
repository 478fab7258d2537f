//! The filter's configuration: the variant, the tuning a scenario or site file sets (and its
//! validation), and what one agent needs to run (its radio models, anchors, map, peers).

use crate::clustering::ClusterSeed;
use crate::floor_map::FloorMap;
use crate::likelihood::RangeModel;
use crate::link_memory::Coherence;
use crate::path_loss::PathLossModel;
use crate::pdr::StepDetectorConfig;
use coloc_types::{MAX_SUMMARY_CLUSTERS, P2, TagId, UserId};
use serde::{Deserialize, Serialize};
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
    /// Every variant, in the paper's order.
    pub const ALL: [Variant; 4] = [Variant::Rss, Variant::PdrRaw, Variant::Pdr, Variant::PdrMap];

    /// The name used in scenario files, tables and outputs.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Rss => "rss",
            Variant::PdrRaw => "pdr-raw",
            Variant::Pdr => "pdr",
            Variant::PdrMap => "pdr-map",
        }
    }

    /// Whether steps move the particles (all but `rss`).
    pub fn uses_pdr(self) -> bool {
        self != Variant::Rss
    }

    /// Whether the compass is corrected by the ellipse fit.
    pub fn corrects_compass(self) -> bool {
        matches!(self, Variant::Pdr | Variant::PdrMap)
    }

    /// Whether walls kill particles.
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
    /// Particles of the filter (per user).
    pub particles: usize,
    /// K of Weinberg's step length `K·(a_max − a_min)^¼`.
    pub weinberg_k: f64,
    /// σ of each particle's step-length noise.
    pub step_length_sigma_m: f64,
    /// Independent heading noise of each step.
    pub heading_sigma_rad: f64,
    /// Stationary σ of each particle's compass heading bias (0: no bias state).
    pub heading_bias_sigma_rad: f64,
    /// Distance walked over which that bias decorrelates (its Gauss–Markov length).
    pub heading_bias_length_m: f64,
    /// Take `heading_bias_sigma_rad` from the calibration walk instead, per PDR variant: its
    /// front-end replayed on the walk against the true headings (`coloc-sim run`; elsewhere
    /// the value above is used).
    pub heading_bias_calibrated: bool,
    /// Whether an uncorrected compass is trusted only while the field it reads can be the Earth's
    /// (see `motion.rs`); `false` trusts it always, as before issue 12.
    pub compass_intensity_check: bool,
    /// While the compass is not trusted, each hypothesis walks in its own direction instead: σ of
    /// that direction's random walk per step.
    pub free_heading_sigma_rad: f64,
    /// Stationary σ of each particle's step-length error, as a log factor on Weinberg's
    /// length (0: no such state): a walker's true K differs from the configured one, which
    /// per-step noise cannot learn.
    pub step_scale_sigma: f64,
    /// Distance walked over which that error decorrelates (its Gauss–Markov length).
    pub step_scale_length_m: f64,
    /// Isotropic jitter added to every PDR step, so duplicated particles spread out.
    pub step_jitter_sigma_m: f64,
    /// Diffusion of the RSS-only variant: σ of the displacement after one second.
    pub random_walk_sigma_m_per_sqrt_s: f64,
    /// The RSS-only variant's velocity state: its stationary σ per axis (0: none, the random
    /// walk alone). For scan-rate data with no IMU to count steps.
    pub velocity_sigma_mps: f64,
    /// Correlation time of that velocity (how long a pace and a direction persist).
    pub velocity_time_s: f64,
    /// Radius of the §2.7 clusters.
    pub cluster_radius_m: f64,
    /// Where each cluster of the estimate starts (default: the densest place; the paper: the
    /// heaviest particle).
    pub cluster_seed: ClusterSeed,
    /// Most clusters of the estimate.
    pub max_clusters: usize,
    /// Resample when the effective sample size falls below this fraction of the particles.
    pub resample_ess_fraction: f64,
    /// KLD-sampling's largest particle count (Fox 2003; 0: off, always `particles`): each
    /// resampling of an agent's own set keeps between `particles` and this many, as many as
    /// the belief's spread needs (see `kld_epsilon`, `kld_bin_m`). Whole tuples keep theirs.
    pub kld_max_particles: usize,
    /// KLD-sampling's bound on the KL divergence between the sample and the belief.
    pub kld_epsilon: f64,
    /// KLD-sampling's cell side: the belief's spread is counted in cells of it.
    pub kld_bin_m: f64,
    /// σ of the Gaussian re-seed around the last estimate after every particle died.
    pub recovery_sigma_m: f64,
    /// Model RSS readings as truncated at the reader's floor (`AgentConfig::rss_floor_dbm`):
    /// a reading near the floor is one that made it, not a typical one.
    pub rss_censoring: bool,
    /// The coherence time the likelihood assumes of a link's shadowing: readings of one link this
    /// close in time count for less (see `link_memory.rs`); 0: every reading counts in full.
    pub rss_coherence_s: f64,
    /// The distance the reader walks over which a link's shadowing decorrelates (0: the
    /// coherence is in time only); with both, each carries half (see `link_memory.rs`).
    pub rss_decorrelation_m: f64,
    /// The variants whose RSS links are weighted by that coherence (the others count every
    /// reading in full).
    pub rss_coherence_variants: Vec<Variant>,
    /// The share of an anchor link's shadowing that persists as that coherence says, the rest
    /// new with every reading: ρ = share · ρ_coherence. Unset: `coloc-sim run` measures it on
    /// the scenario's calibration walk (readings against the true distances), elsewhere 1.
    pub rss_coherence_share: Option<f64>,
    /// The same for a ranging link's error (one AP's multipath, which a slowly walking phone
    /// keeps for a while): ranges of one AP this close in time count for less; 0: in full.
    pub range_coherence_s: f64,
    /// Probability that a reading is an outlier (a wall or a body in the way): the floor of the
    /// robust likelihood, so one bad reading cannot wipe out the particle set.
    pub rss_outlier_prob: f64,
    /// How often the compass ellipse is refitted.
    pub compass_refit_interval_s: f64,
    /// Level-field samples (taken at 4 Hz) needed before the first ellipse fit.
    pub compass_min_samples: usize,
    /// The step detector's thresholds.
    pub step_detector: StepDetectorConfig,
    /// K: the clusters a belief summary carries (its size budget).
    pub summary_max_clusters: usize,
    /// How peer readings are weighed against double counting (see [`DoubleCounting`]).
    pub double_counting: DoubleCounting,
    /// Lost-track detection (augmented MCL): the per-reading rates of the long- and short-term
    /// averages of how well the belief explains the anchor readings (0: off). When the short one
    /// falls below the long one, a fraction `1 − fast/slow` of the particles is drawn afresh over
    /// the floor at the next resampling.
    pub lost_track_slow_rate: f64,
    /// The short-term rate (see `lost_track_slow_rate`).
    pub lost_track_fast_rate: f64,
    /// Most of the particles one resampling may draw afresh.
    pub lost_track_max_fraction: f64,
    /// For this long after its first anchor reading, the long-term average follows the short
    /// one, so that the start-up's broad belief does not set the level later readings are judged
    /// against (0: from the first reading, as before).
    pub lost_track_warmup_s: f64,
    /// A cooperative agent keeps its anchor-only filter beside the fused one, and when the
    /// anchor readings of the last `fused_fallback_window_s` were predicted better by the
    /// anchor-only belief by more than this log Bayes factor, the fused belief is replaced by it:
    /// peers that pulled the fused belief into a wrong place are outvoted by the anchors
    /// (0: off, no second filter).
    pub fused_fallback_ln_bf: f64,
    /// The time constant over which the anchor readings' evidence is compared (s).
    pub fused_fallback_window_s: f64,
    /// How fast a peer's position uncertainty grows with its summary's age.
    pub peer_drift_sigma_m_per_sqrt_s: f64,
    /// Summaries older than this are ignored (the peer is considered gone).
    pub peer_max_age_s: f64,
    /// Local cooperation: take the summaries of at most this many peers, those whose tags were
    /// read strongest within `peer_max_age_s` (`hearing`); 0: every peer's.
    pub peer_max_fused: usize,
    /// Marginalize a peer reading over each summary cluster by sigma points rather than by
    /// linearization (`RssLikelihood::ln_peer_sigma_points_each`, `PeerSigmaPoints`).
    pub peer_sigma_points: bool,
    /// How far apart two users' position errors stay correlated (0: not modelled). Users close
    /// together hear the same anchors through the same shadows and walls, so a near peer's
    /// belief errs as ours does; a peer reading's weight is scaled by (1 − ρ)/(1 + ρ),
    /// ρ = exp(−d/L), d the distance the reading's RSS reads (the information two estimates of
    /// correlation ρ add to one of them).
    pub peer_correlation_length_m: f64,
}

/// The double-counting rule. A peer's summary already holds what that peer learnt from us and
/// from the other peers, and peers around one user share its ambiguities (the same anchors, the
/// same walls): their summaries are not independent evidence, and counting each in full makes a
/// group over-confident together.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DoubleCounting {
    /// Each peer reading's log-likelihood is multiplied by `1 / n`, n the peers with a fresh
    /// summary: all peers together count as one independent source, as covariance intersection
    /// would weigh estimates whose correlation is unknown.
    SplitAmongPeers,
    /// As [`DoubleCounting::SplitAmongPeers`], n the peers actually heard (their tag read)
    /// within `peer_max_age_s`, this one included, rather than every peer with a fresh summary:
    /// a summary from across the building is no evidence a reading here re-uses.
    SplitAmongHeard,
    /// Publish the belief of a second, individual filter (same steps, anchors and ranges, no
    /// peer readings) and fuse peers into the estimate only: a summary then never holds what
    /// its receiver told its sender, and peers' summaries are independent of each other, so
    /// every peer reading counts in full. Costs a second filter per agent.
    PublishIndividual,
    /// Split covariance intersection on the peer term (Julier & Uhlmann's split CI; Li et al.
    /// 2013 for cooperative localization): only the peer's position uncertainty is information
    /// that may have been counted before, so only it is inflated, by the number n of peers
    /// heard within `peer_max_age_s` (each peer's position information split n ways); the RSS
    /// noise of the reading, independent of everything else, counts in full. (The centralized
    /// per-user filter, which pairs with sampled partners rather than a Gaussian, applies `1/n`
    /// to the reading instead.)
    SplitPeerPosition,
    /// Every peer reading counts in full (no rule; for comparison).
    None,
}

impl FilterConfig {
    /// The factor on a peer reading's weight for the correlation of the two users' errors, from
    /// the distance the reading of `rss_dbm` reads through `model`
    /// (see [`FilterConfig::peer_correlation_length_m`]).
    pub(crate) fn peer_correlation_factor(&self, model: &PathLossModel, rss_dbm: f64) -> f64 {
        if self.peer_correlation_length_m <= 0.0 {
            return 1.0;
        }
        let dist_m = 10f64.powf((model.p0_dbm - rss_dbm) / (10.0 * model.exponent));
        let rho = (-dist_m / self.peer_correlation_length_m).exp();
        (1.0 - rho) / (1.0 + rho)
    }

    /// How long and how far `variant`'s filter assumes a link's RSS shadowing persists.
    pub fn rss_coherence(&self, variant: Variant) -> Coherence {
        if !self.rss_coherence_variants.contains(&variant) {
            return Coherence {
                time_s: 0.0,
                length_m: 0.0,
                share: 0.0,
            };
        }
        Coherence {
            time_s: self.rss_coherence_s,
            length_m: self.rss_decorrelation_m,
            share: self.rss_coherence_share.unwrap_or(1.0),
        }
    }

    /// How long the filter assumes a ranging link's error persists (in time only).
    pub(crate) fn range_coherence(&self) -> Coherence {
        Coherence {
            time_s: self.range_coherence_s,
            length_m: 0.0,
            share: 1.0,
        }
    }
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            particles: 2000,
            weinberg_k: 0.45,
            step_length_sigma_m: 0.2,
            heading_sigma_rad: 0.3,
            heading_bias_sigma_rad: 0.4,
            heading_bias_length_m: 30.0,
            heading_bias_calibrated: false,
            compass_intensity_check: true,
            free_heading_sigma_rad: 0.8,
            step_scale_sigma: 0.05,
            step_scale_length_m: 200.0,
            step_jitter_sigma_m: 0.15,
            random_walk_sigma_m_per_sqrt_s: 1.5,
            velocity_sigma_mps: 0.0,
            velocity_time_s: 5.0,
            cluster_radius_m: 3.0,
            cluster_seed: ClusterSeed::Densest,
            max_clusters: 8,
            resample_ess_fraction: 0.5,
            kld_max_particles: 0,
            kld_epsilon: 0.05,
            kld_bin_m: 0.5,
            recovery_sigma_m: 3.0,
            rss_outlier_prob: 0.05,
            rss_censoring: false,
            rss_coherence_s: 0.0,
            rss_decorrelation_m: 0.0,
            rss_coherence_variants: Variant::ALL.to_vec(),
            rss_coherence_share: None,
            range_coherence_s: 0.0,
            compass_refit_interval_s: 10.0,
            compass_min_samples: 24,
            step_detector: StepDetectorConfig::default(),
            summary_max_clusters: 8,
            double_counting: DoubleCounting::SplitAmongPeers,
            lost_track_slow_rate: 0.001,
            lost_track_fast_rate: 0.1,
            lost_track_max_fraction: 0.25,
            lost_track_warmup_s: 0.0,
            fused_fallback_ln_bf: 0.0,
            fused_fallback_window_s: 20.0,
            peer_drift_sigma_m_per_sqrt_s: 1.0,
            peer_max_age_s: 5.0,
            peer_max_fused: 0,
            peer_sigma_points: false,
            peer_correlation_length_m: 0.0,
        }
    }
}

/// Everything one agent's filter is built from.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// The user this agent localizes.
    pub user: UserId,
    /// Which variant.
    pub variant: Variant,
    /// The tuning.
    pub filter: FilterConfig,
    /// The calibrated anchor→user model (never the simulator's true one).
    pub path_loss: PathLossModel,
    /// The anchors' tags and positions, m.
    pub anchors: Vec<(TagId, P2)>,
    /// The floor map.
    pub map: Arc<FloorMap>,
    /// Where magnetic north points in the map frame (radians, counter-clockwise from +x).
    pub magnetic_north_map_rad: f64,
    /// Seed of the filter's random streams.
    pub seed: u64,
    /// `None`: the individual filter, peers' tags are ignored (and counted as unused).
    pub cooperation: Option<Cooperation>,
    /// The model of `SensorBatch::ranges`; `None`: ranges are counted as unused.
    pub ranging: Option<RangeModel>,
    /// The weakest RSS the reader reports (the calibration's weakest reading); with
    /// `filter.rss_censoring`, readings are modelled as truncated there.
    pub rss_floor_dbm: Option<f64>,
}

/// What an agent needs to fuse readings of its peers' tags.
#[derive(Debug, Clone, PartialEq)]
pub struct Cooperation {
    /// The calibrated user→user model: two bodies in the way, so not the anchor model.
    pub path_loss: PathLossModel,
    /// The tags this agent's user wears, named in its summaries: a peer's reading of one is
    /// fused against them (which peer wears which tag is learnt from the peers' summaries).
    pub tags: Vec<TagId>,
}

/// A configuration the filter cannot run with.
#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    /// A value of the filter's tuning out of range.
    #[error("filter.{key} must be {expected}, got {value}")]
    Bad {
        /// The key, as written in a scenario file.
        key: &'static str,
        /// What it must be.
        expected: &'static str,
        /// What it is.
        value: f64,
    },
    /// A radio or ranging model out of range.
    #[error("{key} must be {expected}, got {value}")]
    Model {
        /// The model's key (`path_loss.sigma_db`, `ranging.sigma_m`, ...).
        key: &'static str,
        /// What it must be.
        expected: &'static str,
        /// What it is.
        value: f64,
    },
}

/// Particles per filter: a thousand times the largest setting used here, well below where an
/// allocation of their state would abort.
pub const MAX_PARTICLES: usize = 10_000_000;

/// Checks the tuning a user can set; the key names the field as written in a scenario file.
pub fn validate_filter(f: &FilterConfig) -> Result<(), ConfigError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let non_negative = |v: f64| v.is_finite() && v >= 0.0;
    let pos = |name, v: f64| (name, v, positive(v), "positive");
    let nonneg = |name, v: f64| (name, v, non_negative(v), "≥ 0");
    let d = &f.step_detector;
    let checks: [(&'static str, f64, bool, &'static str); 24] = [
        (
            "particles",
            f.particles as f64,
            (1..=MAX_PARTICLES).contains(&f.particles),
            "between 1 and 10 000 000",
        ),
        ("max_clusters", f.max_clusters as f64, f.max_clusters > 0, "at least 1"),
        (
            "summary_max_clusters",
            f.summary_max_clusters as f64,
            (1..=MAX_SUMMARY_CLUSTERS).contains(&f.summary_max_clusters),
            "between 1 and 32",
        ),
        nonneg("peer_drift_sigma_m_per_sqrt_s", f.peer_drift_sigma_m_per_sqrt_s),
        pos("peer_max_age_s", f.peer_max_age_s),
        nonneg("peer_correlation_length_m", f.peer_correlation_length_m),
        ("weinberg_k", f.weinberg_k, positive(f.weinberg_k), "positive"),
        nonneg("step_length_sigma_m", f.step_length_sigma_m),
        nonneg("heading_sigma_rad", f.heading_sigma_rad),
        nonneg("heading_bias_sigma_rad", f.heading_bias_sigma_rad),
        pos("heading_bias_length_m", f.heading_bias_length_m),
        nonneg("free_heading_sigma_rad", f.free_heading_sigma_rad),
        nonneg("step_jitter_sigma_m", f.step_jitter_sigma_m),
        nonneg("random_walk_sigma_m_per_sqrt_s", f.random_walk_sigma_m_per_sqrt_s),
        nonneg("velocity_sigma_mps", f.velocity_sigma_mps),
        pos("velocity_time_s", f.velocity_time_s),
        pos("cluster_radius_m", f.cluster_radius_m),
        (
            "resample_ess_fraction",
            f.resample_ess_fraction,
            (0.0..=1.0).contains(&f.resample_ess_fraction),
            "in [0, 1]",
        ),
        pos("recovery_sigma_m", f.recovery_sigma_m),
        (
            "rss_outlier_prob",
            f.rss_outlier_prob,
            f.rss_outlier_prob > 0.0 && f.rss_outlier_prob < 1.0,
            "in (0, 1)",
        ),
        pos("compass_refit_interval_s", f.compass_refit_interval_s),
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
    first_bad(&checks)?;
    validate_lost_track(f)?;
    validate_sampling(f)
}

/// KLD-sampling and the links' coherence time.
fn validate_sampling(f: &FilterConfig) -> Result<(), ConfigError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let checks: [(&'static str, f64, bool, &'static str); 7] = [
        ("kld_epsilon", f.kld_epsilon, positive(f.kld_epsilon), "> 0"),
        ("kld_bin_m", f.kld_bin_m, positive(f.kld_bin_m), "> 0"),
        (
            "kld_max_particles",
            f.kld_max_particles as f64,
            f.kld_max_particles == 0 || f.kld_max_particles >= f.particles,
            "0 (off) or at least `particles`",
        ),
        (
            "rss_coherence_s",
            f.rss_coherence_s,
            f.rss_coherence_s.is_finite() && f.rss_coherence_s >= 0.0,
            "≥ 0",
        ),
        (
            "rss_decorrelation_m",
            f.rss_decorrelation_m,
            f.rss_decorrelation_m.is_finite() && f.rss_decorrelation_m >= 0.0,
            "≥ 0",
        ),
        (
            "rss_coherence_share",
            f.rss_coherence_share.unwrap_or(1.0),
            f.rss_coherence_share.is_none_or(|v| (0.0..=1.0).contains(&v)),
            "within [0, 1]",
        ),
        (
            "range_coherence_s",
            f.range_coherence_s,
            f.range_coherence_s.is_finite() && f.range_coherence_s >= 0.0,
            "≥ 0",
        ),
    ];
    first_bad(&checks)
}

/// The lost-track detection's rates and cap, the fused belief's fallback, and the step-length
/// error state.
fn validate_lost_track(f: &FilterConfig) -> Result<(), ConfigError> {
    let (slow, fast) = (f.lost_track_slow_rate, f.lost_track_fast_rate);
    let checks: [(&'static str, f64, bool, &'static str); 8] = [
        (
            "fused_fallback_ln_bf",
            f.fused_fallback_ln_bf,
            f.fused_fallback_ln_bf.is_finite() && f.fused_fallback_ln_bf >= 0.0,
            "≥ 0",
        ),
        (
            "fused_fallback_window_s",
            f.fused_fallback_window_s,
            f.fused_fallback_window_s.is_finite() && f.fused_fallback_window_s > 0.0,
            "positive",
        ),
        (
            "step_scale_sigma",
            f.step_scale_sigma,
            f.step_scale_sigma.is_finite() && f.step_scale_sigma >= 0.0,
            "≥ 0",
        ),
        (
            "step_scale_length_m",
            f.step_scale_length_m,
            f.step_scale_length_m.is_finite() && f.step_scale_length_m > 0.0,
            "positive",
        ),
        ("lost_track_slow_rate", slow, (0.0..1.0).contains(&slow), "in [0, 1)"),
        (
            "lost_track_fast_rate",
            fast,
            (0.0..=1.0).contains(&fast) && (fast == 0.0) == (slow == 0.0) && fast >= slow,
            "in [0, 1], ≥ lost_track_slow_rate, and 0 exactly when it is",
        ),
        (
            "lost_track_max_fraction",
            f.lost_track_max_fraction,
            (0.0..=1.0).contains(&f.lost_track_max_fraction),
            "in [0, 1]",
        ),
        (
            "lost_track_warmup_s",
            f.lost_track_warmup_s,
            f.lost_track_warmup_s.is_finite() && f.lost_track_warmup_s >= 0.0,
            "≥ 0",
        ),
    ];
    first_bad(&checks)
}

/// Records that `peer` was heard at `stamp_ns`, forgets those last heard more than `max_age_s`
/// before it, and returns how many remain (this one included): the n of
/// [`DoubleCounting::SplitAmongHeard`] and [`DoubleCounting::SplitPeerPosition`].
pub(crate) fn heard_within<K: Ord>(
    heard: &mut std::collections::BTreeMap<K, u64>,
    peer: K,
    stamp_ns: u64,
    max_age_s: f64,
) -> usize {
    let max_age_ns = (max_age_s * 1e9) as u64;
    heard.retain(|_, t| stamp_ns.saturating_sub(*t) <= max_age_ns);
    heard.insert(peer, stamp_ns);
    heard.len()
}

impl DoubleCounting {
    /// The weight of one peer reading's log-likelihood when `peers` other users count (fresh
    /// or heard, see the variants).
    pub(crate) fn peer_weight(self, peers: usize) -> f64 {
        match self {
            DoubleCounting::SplitAmongPeers | DoubleCounting::SplitAmongHeard | DoubleCounting::SplitPeerPosition => {
                1.0 / peers.max(1) as f64
            }
            DoubleCounting::PublishIndividual | DoubleCounting::None => 1.0,
        }
    }
}

/// Checks the radio models a filter fuses with (a σ must be a positive number).
pub(crate) fn validate_models<'a>(
    models: impl IntoIterator<Item = (&'static str, &'a PathLossModel)>,
) -> Result<(), ConfigError> {
    for (key, model) in models {
        if !(model.sigma_db.is_finite() && model.sigma_db > 0.0) {
            return Err(ConfigError::Model {
                key,
                expected: "positive",
                value: model.sigma_db,
            });
        }
    }
    Ok(())
}

/// The first check that failed, as its error.
fn first_bad(checks: &[(&'static str, f64, bool, &'static str)]) -> Result<(), ConfigError> {
    match checks.iter().find(|c| !c.2) {
        Some(&(key, value, _, expected)) => Err(ConfigError::Bad { key, expected, value }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_near_peer_weighs_less_than_a_far_one_by_the_error_correlation() {
        let model = PathLossModel {
            p0_dbm: -50.0,
            exponent: 2.0,
            sigma_db: 6.0,
        };
        let mut f = FilterConfig::default();
        assert_eq!(f.peer_correlation_factor(&model, -50.0), 1.0, "off by default");
        f.peer_correlation_length_m = 5.0;
        // Read at 1 m: ρ = e^(−0.2); at 100 m, ρ ≈ 2e−9.
        let rho = (-0.2f64).exp();
        assert!((f.peer_correlation_factor(&model, -50.0) - (1.0 - rho) / (1.0 + rho)).abs() < 1e-12);
        assert!((f.peer_correlation_factor(&model, model.expected_rss_dbm(100.0)) - 1.0).abs() < 1e-8);
        let at = |d: f64| f.peer_correlation_factor(&model, model.expected_rss_dbm(d));
        assert!(at(2.0) < at(5.0) && at(5.0) < at(20.0));
    }

    #[test]
    fn only_the_listed_variants_weight_their_links() {
        let f = FilterConfig {
            rss_coherence_s: 5.0,
            rss_decorrelation_m: 2.0,
            rss_coherence_variants: vec![Variant::Pdr, Variant::PdrMap],
            ..FilterConfig::default()
        };
        let s = 1_000_000_000;
        for v in Variant::ALL {
            let mut m = crate::link_memory::LinkMemory::default();
            m.weight(0, coloc_types::TagId(1), 0, 0.0, f.rss_coherence(v));
            let repeated = m.weight(0, coloc_types::TagId(1), s / 2, 0.5, f.rss_coherence(v));
            assert_eq!(
                repeated < 0.5,
                f.rss_coherence_variants.contains(&v),
                "{}: {repeated}",
                v.name()
            );
        }
    }
}
