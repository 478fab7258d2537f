//! What only a field agent keeps: its status (published once a second as JSON on
//! `coloc/SITE/ID/status`) and the clocks of its phone and its peers.
//!
//! # Clocks
//!
//! Every phone stamps its samples with its own clock (Unix ns, but phones disagree by seconds
//! or more), and every agent stamps its envelopes with its host's wall clock. For each batch
//! the agent notes `wall at arrival − batch stamp`; for each peer summary, `the peer's wall at
//! sending − the summary's stamp`. The smallest of the recent values (the least delayed one) is
//! that clock's offset to wall time. Their difference is the peer's sensor clock minus ours:
//! reported on the status, and used to move the peer's summary stamps onto our clock before
//! they are fused, so two phones whose clocks differ still cooperate. This assumes the agents'
//! hosts agree on wall time (NTP), which is where agents run: beside their phone, or on one
//! machine.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use coloc_filter::AgentOutput;
use coloc_proto::{FilterHealth, InputStatus, JSON_VERSION, PeerStatus, SCHEMA_VERSION, Status, Versions};
use coloc_types::{SensorBatch, UserId};

/// How many recent offsets a clock keeps (its offset is their minimum).
const OFFSET_WINDOW: usize = 32;

/// A clock's offset to wall time, ns: the minimum of the recent `wall − stamp` values.
#[derive(Debug, Default)]
struct Offset {
    recent: VecDeque<i128>,
}

impl Offset {
    fn observe(&mut self, wall_ns: u64, stamp_ns: u64) {
        if self.recent.len() == OFFSET_WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back(i128::from(wall_ns) - i128::from(stamp_ns));
    }

    fn ns(&self) -> Option<i128> {
        self.recent.iter().copied().min()
    }
}

#[derive(Debug, Default)]
struct PeerClock {
    offset: Offset,
    summaries: u64,
    last: Option<Duration>,
    alive: bool,
    fused: u64,
    last_fused: Option<Duration>,
}

/// A field agent's bookkeeping.
#[derive(Debug)]
pub(crate) struct Field {
    started: Duration,
    next_status: Duration,
    own: Offset,
    peers: BTreeMap<UserId, PeerClock>,
    batches: u64,
    period: (Duration, u64, u64),
    last_batch: Option<Duration>,
    health: FilterHealth,
    /// Refusals the node itself makes (`wrong-agent`, `wrong-kind`, `unknown-peer`,
    /// `rejected-samples`).
    rejected: BTreeMap<&'static str, u64>,
}

/// How often the status goes out.
pub(crate) const STATUS_EVERY: Duration = Duration::from_secs(1);

fn samples(b: &SensorBatch) -> u64 {
    (b.accel.len() + b.mag.len() + b.rfid.len() + b.ranges.len()) as u64
}

impl Field {
    pub(crate) fn new(now: Duration, peers: &[UserId]) -> Self {
        Field {
            started: now,
            next_status: now,
            own: Offset::default(),
            peers: peers.iter().map(|&p| (p, PeerClock::default())).collect(),
            batches: 0,
            period: (now, 0, 0),
            last_batch: None,
            health: FilterHealth {
                ess_fraction: 1.0,
                ..FilterHealth::default()
            },
            rejected: BTreeMap::new(),
        }
    }

    pub(crate) fn reject(&mut self, reason: &'static str) {
        *self.rejected.entry(reason).or_default() += 1;
    }

    /// A batch arrived at wall time `wall_ns`.
    pub(crate) fn on_batch(&mut self, now: Duration, wall_ns: u64, b: &SensorBatch) {
        self.own.observe(wall_ns, b.stamp_ns);
        self.batches += 1;
        self.period.1 += 1;
        self.period.2 += samples(b);
        self.last_batch = Some(now);
    }

    /// A summary of `peer` stamped `stamp_ns` (its sensor clock) that it sent at its wall time
    /// `sent_ns`: returns the stamp on this agent's sensor clock (unchanged until both clocks
    /// are known).
    pub(crate) fn on_summary(&mut self, now: Duration, peer: UserId, sent_ns: u64, stamp_ns: u64) -> u64 {
        let own = self.own.ns();
        let p = self.peers.entry(peer).or_default();
        p.offset.observe(sent_ns, stamp_ns);
        p.summaries += 1;
        p.last = Some(now);
        match (p.offset.ns(), own) {
            (Some(theirs), Some(ours)) => {
                let moved = i128::from(stamp_ns) + theirs - ours;
                u64::try_from(moved.max(0)).unwrap_or(u64::MAX)
            }
            _ => stamp_ns,
        }
    }

    pub(crate) fn set_alive(&mut self, peer: UserId, alive: bool) {
        self.peers.entry(peer).or_default().alive = alive;
    }

    /// Discovery: `present` are the peers whose tokens are there; returns the peers that were
    /// alive and are not any more (they left).
    pub(crate) fn set_present(&mut self, present: &[UserId]) -> Vec<UserId> {
        let mut gone = Vec::new();
        for (&peer, p) in &mut self.peers {
            let alive = present.contains(&peer);
            if p.alive && !alive {
                gone.push(peer);
            }
            p.alive = alive;
        }
        for &peer in present {
            self.peers.entry(peer).or_default().alive = true;
        }
        gone
    }

    pub(crate) fn on_step(&mut self, now: Duration, o: &AgentOutput) {
        for &(peer, n) in &o.peer_updates_by {
            let p = self.peers.entry(peer).or_default();
            p.fused += u64::from(n);
            p.last_fused = Some(now);
        }
        let h = &mut self.health;
        h.steps += 1;
        h.ess_fraction = o.ess_fraction;
        h.recoveries += o.recoveries.len() as u64;
        h.peer_updates += u64::from(o.peer_updates);
        h.radius90_m = o.credible90_m.is_finite().then_some(o.credible90_m);
        if o.rejected_samples > 0 {
            *self.rejected.entry("rejected-samples").or_default() += u64::from(o.rejected_samples);
        }
    }

    /// Whether a status is due at `now` (once a second).
    pub(crate) fn status_due(&self, now: Duration) -> bool {
        now >= self.next_status
    }

    /// The status at `now`; `decoding` holds the subscriptions' refusals by reason. The next one
    /// is due [`STATUS_EVERY`] later.
    pub(crate) fn status(&mut self, now: Duration, decoding: &BTreeMap<&'static str, u64>) -> Status {
        self.next_status = now + STATUS_EVERY;
        let secs = |d: Duration| d.as_secs_f64();
        let (since, batches, samples) = self.period;
        let period_s = secs(now.saturating_sub(since)).max(1e-3);
        self.period = (now, 0, 0);
        let own = self.own.ns();
        let mut rejected: BTreeMap<String, u64> = BTreeMap::new();
        for (reason, n) in decoding.iter().chain(self.rejected.iter()) {
            *rejected.entry((*reason).to_string()).or_default() += n;
        }
        let peers = self
            .peers
            .iter()
            .map(|(&agent, p)| PeerStatus {
                agent,
                alive: p.alive,
                summaries: p.summaries,
                last_summary_age_s: p.last.map(|t| secs(now.saturating_sub(t))),
                fused: p.fused,
                last_fused_age_s: p.last_fused.map(|t| secs(now.saturating_sub(t))),
                clock_offset_s: match (p.offset.ns(), own) {
                    (Some(theirs), Some(ours)) => Some((ours - theirs) as f64 * 1e-9),
                    _ => None,
                },
            })
            .collect();
        Status {
            uptime_s: secs(now.saturating_sub(self.started)),
            versions: Versions {
                coloc: env!("CARGO_PKG_VERSION").to_string(),
                json: JSON_VERSION,
                binary: SCHEMA_VERSION,
            },
            inputs: InputStatus {
                batches: self.batches,
                batches_per_s: batches as f64 / period_s,
                samples_per_s: samples as f64 / period_s,
                last_batch_age_s: self.last_batch.map(|t| secs(now.saturating_sub(t))),
            },
            rejected,
            peers,
            filter: self.health,
            sensor_clock_offset_s: own.map(|o| -(o as f64) * 1e-9),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn batch(stamp_ns: u64) -> SensorBatch {
        SensorBatch {
            stamp_ns,
            ..SensorBatch::default()
        }
    }

    #[test]
    fn a_peer_whose_phone_runs_30_s_ahead_is_reported_and_moved_onto_our_clock() {
        let wall0 = 1_765_950_000 * S;
        let mut f = Field::new(Duration::ZERO, &[UserId(2)]);
        // Our phone's clock is 1 s behind wall time; the batches arrive 10–90 ms late.
        for (k, late_ms) in [40u64, 10, 90, 25].into_iter().enumerate() {
            let k = k as u64;
            f.on_batch(
                Duration::from_secs(k),
                wall0 + k * S + late_ms * 1_000_000,
                &batch(wall0 - S + k * S),
            );
        }
        // The peer's phone is 29 s ahead of wall time (30 s ahead of ours); its summaries leave
        // its host 20–60 ms after their stamp.
        let mut moved = 0;
        for (k, late_ms) in [60u64, 20, 35].into_iter().enumerate() {
            let stamp = wall0 + 29 * S + k as u64 * S;
            moved = f.on_summary(
                Duration::from_secs(4),
                UserId(2),
                stamp - 29 * S + late_ms * 1_000_000,
                stamp,
            );
        }
        // On our clock the last summary is stamped 2 s + (−1 s) after wall0, give or take the
        // difference of the two smallest delays (20 − 10 ms).
        let expected = wall0 + 2 * S - S;
        assert_eq!(moved, expected + 10_000_000);
        assert!(f.status_due(Duration::from_secs(5)));
        let st = f.status(Duration::from_secs(5), &BTreeMap::new());
        let off = st.peers[0].clock_offset_s.expect("known");
        assert!((off - 30.0).abs() < 0.02, "{off}");
        let own = st.sensor_clock_offset_s.expect("known");
        assert!((own + 1.01).abs() < 1e-9, "{own}");
        assert_eq!(st.inputs.batches, 4);
        assert!(!f.status_due(Duration::from_millis(5500)), "1 Hz");
        assert!(f.status_due(Duration::from_secs(6)));
    }

    #[test]
    fn refusals_of_the_node_and_of_the_decoder_add_up_by_reason() {
        let mut f = Field::new(Duration::ZERO, &[]);
        f.reject("wrong-agent");
        f.reject("wrong-agent");
        let decoding = BTreeMap::from([("truncated", 3), ("wrong-agent", 1)]);
        let st = f.status(Duration::ZERO, &decoding);
        assert_eq!(st.rejected["truncated"], 3);
        assert_eq!(st.rejected["wrong-agent"], 3);
        assert!(st.peers.is_empty() && st.sensor_clock_offset_s.is_none());
    }
}
