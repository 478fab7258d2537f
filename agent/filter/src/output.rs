//! What one step of a filter reports.

use crate::clustering::Cluster;
use coloc_types::{BeliefSummary, P2, UserId};
use serde::{Deserialize, Serialize};

/// How a filter recovered from a degenerate state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RecoveryKind {
    /// Every particle died or the weights became non-finite; re-seeded around the last estimate.
    ReseedLocal,
    /// A local re-seed had failed shortly before (or there was no estimate yet): re-seeded over
    /// the whole walkable area.
    ReseedGlobal,
    /// The fused belief was replaced by the anchor-only one, which the anchor readings preferred
    /// (`fused_fallback_ln_bf`).
    AdoptIndividual,
}

/// One recovery.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    /// When, ns.
    pub stamp_ns: u64,
    /// How.
    pub kind: RecoveryKind,
}

/// What one step of an agent returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentOutput {
    /// The step's time (the batch's), ns.
    pub stamp_ns: u64,
    /// The heaviest cluster's mean.
    pub estimate_m: P2,
    /// The radius around the estimate that holds 90 % of the belief.
    pub credible90_m: f64,
    /// The belief, heaviest first (at most `max_clusters`).
    pub clusters: Vec<Cluster>,
    /// What to publish to the peers: the belief after this tick, at most `summary_max_clusters`.
    pub summary: BeliefSummary,
    /// Steps detected.
    pub steps: u32,
    /// Anchor readings fused.
    pub rss_updates: u32,
    /// Ranges fused.
    pub range_updates: u32,
    /// Peer readings fused against a summary.
    pub peer_updates: u32,
    /// The same, per peer (in the order first fused during the step).
    pub peer_updates_by: Vec<(UserId, u32)>,
    /// Readings that could not be fused: tags that are not anchors (no cooperation, an unknown
    /// tag, or no recent summary of its wearer), ranges without a ranging model or to an
    /// unknown anchor.
    pub unused_readings: u32,
    /// Recoveries during the step.
    pub recoveries: Vec<Recovery>,
    /// Samples ignored because they held NaN or infinite values.
    pub rejected_samples: u32,
    /// Whether the compass ellipse fit has been made.
    pub compass_calibrated: bool,
    /// Whether the particles were resampled.
    pub resampled: bool,
    /// Effective sample size over the particle count before resampling (1: all weights equal).
    pub ess_fraction: f64,
    /// The compass heading of the last step, rad, counter-clockwise from the map's x axis
    /// (`None`: no step yet, or a variant without dead reckoning).
    pub heading_rad: Option<f64>,
}

impl AgentOutput {
    /// The output of a step that has not run yet: no estimate, nothing counted.
    pub(crate) fn empty(user: UserId, seq: u64, stamp_ns: u64) -> Self {
        AgentOutput {
            stamp_ns,
            estimate_m: [0.0, 0.0],
            credible90_m: f64::INFINITY,
            clusters: Vec::new(),
            summary: BeliefSummary {
                user,
                tags: Vec::new(),
                seq,
                stamp_ns,
                clusters: Vec::new(),
            },
            steps: 0,
            rss_updates: 0,
            range_updates: 0,
            peer_updates: 0,
            unused_readings: 0,
            recoveries: Vec::new(),
            rejected_samples: 0,
            compass_calibrated: false,
            resampled: false,
            ess_fraction: 1.0,
            heading_rad: None,
            peer_updates_by: Vec::new(),
        }
    }
}
