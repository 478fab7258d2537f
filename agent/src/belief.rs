//! The belief summary an agent publishes every tick: its heaviest clusters, quantized to `f32`.
//!
//! Quantizing here, in the filter, rather than on the wire means a peer fuses exactly the same
//! numbers whether the summary crossed a process boundary or not.

use crate::clustering::Cluster;
use crate::ids::UserId;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SummaryCluster {
    /// Renormalized over the clusters kept in the summary (they sum to 1).
    pub weight: f32,
    pub mean_m: [f32; 2],
    /// `[xx, xy, yy]`, m².
    pub cov_m2: [f32; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BeliefSummary {
    pub user: UserId,
    /// Counts the summaries this agent has published; a restarted agent starts again at 0.
    pub seq: u64,
    pub stamp_ns: u64,
    /// Heaviest first, at most the configured `summary_max_clusters`.
    pub clusters: Vec<SummaryCluster>,
}

impl BeliefSummary {
    /// The `max_clusters` heaviest of `clusters` (sorted heaviest first), weights renormalized so
    /// the summary is a proper mixture: the mass left out is spread over the kept clusters rather
    /// than lost.
    pub fn from_clusters(user: UserId, seq: u64, stamp_ns: u64, clusters: &[Cluster], max_clusters: usize) -> Self {
        let kept = &clusters[..clusters.len().min(max_clusters)];
        let total: f64 = kept.iter().map(|c| c.weight).sum();
        let clusters = if total > 0.0 && total.is_finite() {
            kept.iter()
                .map(|c| SummaryCluster {
                    weight: (c.weight / total) as f32,
                    mean_m: [c.mean_m[0] as f32, c.mean_m[1] as f32],
                    cov_m2: [c.cov_m2[0][0] as f32, c.cov_m2[0][1] as f32, c.cov_m2[1][1] as f32],
                })
                .collect()
        } else {
            Vec::new()
        };
        BeliefSummary {
            user,
            seq,
            stamp_ns,
            clusters,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(weight: f64, x: f64) -> Cluster {
        Cluster {
            weight,
            mean_m: [x, 1.0],
            cov_m2: [[0.5, 0.1], [0.1, 0.25]],
            particles: 10,
        }
    }

    #[test]
    fn keeps_the_heaviest_and_renormalizes() {
        let s = BeliefSummary::from_clusters(UserId(3), 7, 99, &[c(0.5, 1.0), c(0.3, 2.0), c(0.1, 3.0)], 2);
        assert_eq!(s.clusters.len(), 2);
        assert!((s.clusters[0].weight - 0.625).abs() < 1e-6 && (s.clusters[1].weight - 0.375).abs() < 1e-6);
        assert_eq!(s.clusters[1].mean_m, [2.0, 1.0]);
        assert_eq!(s.clusters[0].cov_m2, [0.5, 0.1, 0.25]);
        assert!(
            BeliefSummary::from_clusters(UserId(3), 0, 0, &[], 8)
                .clusters
                .is_empty()
        );
    }
}
