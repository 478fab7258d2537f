//! What an agent reports for one step: its estimate and the step's counters, as one
//! [`EstimateReport`].

use coloc_filter::AgentOutput;
use coloc_proto::{EstimateReport, SummaryRef};
use coloc_types::{BeliefSummary, Estimate, UserId};

/// The report of `user`'s step `o`, given the summaries `peers`; `summary_bytes` is the size of
/// the belief envelope it published for that step (0: none), `filter_ns` the time the step took.
pub fn estimate_report(
    user: UserId,
    o: &AgentOutput,
    peers: &[BeliefSummary],
    summary_bytes: usize,
    filter_ns: u64,
) -> EstimateReport {
    EstimateReport {
        estimate: Estimate {
            user,
            stamp_ns: o.stamp_ns,
            position_m: o.estimate_m,
            credible90_m: o.credible90_m,
            heading_rad: o.heading_rad,
            clusters: o.summary.clusters.clone(),
        },
        steps: o.steps,
        recoveries: u32::try_from(o.recoveries.len()).unwrap_or(u32::MAX),
        rejected_samples: o.rejected_samples,
        peer_updates: o.peer_updates,
        unused_readings: o.unused_readings,
        summary_bytes: u32::try_from(summary_bytes).unwrap_or(u32::MAX),
        filter_ns,
        peer_summaries: peers
            .iter()
            .map(|s| SummaryRef {
                agent: s.user,
                seq: s.seq,
                stamp_ns: s.stamp_ns,
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use coloc_filter::{Cluster, summarize};
    use coloc_proto::{HEADER_LEN, Message, decode, encode, encoded_len};
    use coloc_types::UserId;

    #[test]
    fn a_full_summary_stays_within_its_byte_budget_and_round_trips() {
        let clusters: Vec<Cluster> = (0..20)
            .map(|i| Cluster {
                weight: 1.0 / 20.0,
                mean_m: [123.456 + f64::from(i), -98.7],
                cov_m2: [[2.5, -0.3], [-0.3, 1.25]],
                particles: 100,
            })
            .collect();
        for k in [1, 4, 8] {
            let whole = ([150.0, -98.7], [[40.0, 0.0], [0.0, 2.0]]);
            let s = summarize(UserId(4_000_000), u64::MAX, u64::MAX, &clusters, whole, k);
            assert_eq!(s.clusters.len(), k);
            // The budget: the envelope header, the id, the (empty) tag list, seq and stamp,
            // 24 bytes per cluster, then the envelope's tag.
            let budget = HEADER_LEN + 5 + 1 + 2 * 9 + 1 + 24 * k + coloc_proto::TAG_LEN;
            let msg = Message::Belief(s);
            let bytes = encoded_len(&msg).expect("encodes");
            assert!(
                bytes > 24 * k && bytes <= budget,
                "K = {k}: {bytes} bytes, budget {budget}"
            );
            let header = coloc_proto::Header::for_message(&msg, coloc_proto::Origin::World, 0, 0);
            let key = coloc_proto::MessageKey::public();
            let back = decode(&encode(&header, &msg, &key).expect("encodes"), &key)
                .expect("decodes")
                .1;
            assert_eq!(back, msg);
        }
    }
}
