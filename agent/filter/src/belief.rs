//! The belief summary an agent publishes every tick: its heaviest clusters, quantized to `f32`.
//!
//! Quantizing here, in the filter, rather than on the wire means a peer fuses exactly the same
//! numbers whether the summary crossed a process boundary or not.

use crate::clustering::Cluster;
use coloc_types::{BeliefSummary, P2, SummaryCluster, UserId};

/// The summary of a belief: at most `max_clusters` components: the heaviest clusters (sorted
/// heaviest first), and, when they leave more than 1 % of the weight out, a last component holding the rest (its weight,
/// mean and covariance, from the whole belief's `mean_m`/`cov_m2` minus the kept clusters').
/// Without it a broad belief would be published as a few tight clusters, renormalized: an
/// over-confident summary that drags the peers along.
pub fn summarize(
    user: UserId,
    seq: u64,
    stamp_ns: u64,
    clusters: &[Cluster],
    whole: (P2, [[f64; 2]; 2]),
    max_clusters: usize,
) -> BeliefSummary {
    let mut kept: Vec<Cluster> = clusters.iter().take(max_clusters).copied().collect();
    let mut rest = remainder(&kept, whole);
    if rest.is_some() && kept.len() == max_clusters {
        kept.pop();
        rest = remainder(&kept, whole);
    }
    kept.extend(rest);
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
        tags: Vec::new(),
        seq,
        stamp_ns,
        clusters,
    }
}

/// The part of the belief outside `kept`, as one Gaussian component; `None` below 1 % weight.
fn remainder(kept: &[Cluster], (mean, cov): (P2, [[f64; 2]; 2])) -> Option<Cluster> {
    // Second moments about the whole belief's mean keep the subtraction well conditioned.
    let mut w = 1.0;
    let (mut s1, mut s2) = ([0.0; 2], [[0.0; 2]; 2]);
    for i in 0..2 {
        for j in 0..2 {
            s2[i][j] = cov[i][j];
        }
    }
    for c in kept {
        let d = [c.mean_m[0] - mean[0], c.mean_m[1] - mean[1]];
        w -= c.weight;
        for i in 0..2 {
            s1[i] -= c.weight * d[i];
            for j in 0..2 {
                s2[i][j] -= c.weight * (c.cov_m2[i][j] + d[i] * d[j]);
            }
        }
    }
    if w < 0.01 {
        return None;
    }
    let m = [s1[0] / w, s1[1] / w];
    let cov_m2 = [
        [s2[0][0] / w - m[0] * m[0], s2[0][1] / w - m[0] * m[1]],
        [s2[1][0] / w - m[1] * m[0], s2[1][1] / w - m[1] * m[1]],
    ];
    // Rounding can leave a slightly indefinite matrix: keep variances non-negative.
    let cov_m2 = [
        [cov_m2[0][0].max(0.0), cov_m2[0][1]],
        [cov_m2[1][0], cov_m2[1][1].max(0.0)],
    ];
    Some(Cluster {
        weight: w,
        mean_m: [mean[0] + m[0], mean[1] + m[1]],
        cov_m2,
        particles: 0,
    })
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
    fn keeps_the_heaviest_and_summarizes_the_rest_in_one_component() {
        // Three point-like clusters at x = 1, 2, 3 carrying all the weight.
        let all = [c(0.5, 1.0), c(0.3, 2.0), c(0.2, 3.0)];
        let mean: P2 = [0.5 + 0.6 + 0.6, 1.0];
        let var_x = 0.5 * (1.0 - mean[0]).powi(2) + 0.3 * (2.0 - mean[0]).powi(2) + 0.2 * (3.0 - mean[0]).powi(2) + 0.5;
        let whole = (mean, [[var_x, 0.1], [0.1, 0.25]]);
        let s = summarize(UserId(3), 7, 99, &all, whole, 2);
        assert_eq!(s.clusters.len(), 2);
        // The heaviest is kept; the other two become one component of weight 0.5 at x = 2.4.
        assert!((s.clusters[0].weight - 0.5).abs() < 1e-6 && (s.clusters[1].weight - 0.5).abs() < 1e-6);
        assert_eq!(s.clusters[0].mean_m, [1.0, 1.0]);
        assert!((s.clusters[1].mean_m[0] - 2.4).abs() < 1e-5, "{:?}", s.clusters[1]);
        // Its variance: the two clusters' own 0.5 plus their spread about 2.4.
        let spread = (0.3 * 0.16 + 0.2 * 0.36) / 0.5;
        assert!(
            (f64::from(s.clusters[1].cov_m2[0]) - (0.5 + spread)).abs() < 1e-5,
            "{:?}",
            s.clusters[1]
        );
        // Everything fits: the clusters are published as they are.
        let full = summarize(UserId(3), 7, 99, &all, whole, 8);
        assert_eq!(full.clusters.len(), 3);
        assert_eq!(full.clusters[2].mean_m, [3.0, 1.0]);
        assert!(
            summarize(UserId(3), 0, 0, &[], ([0.0; 2], [[0.0; 2]; 2]), 8)
                .clusters
                .len()
                == 1
        );
    }
}
