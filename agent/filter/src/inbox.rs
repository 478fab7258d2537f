//! Which peer summaries an agent's filter fuses at a step.
//!
//! One rule for the in-process runner and for the agent process, so both fuse exactly the same
//! summaries for the same seed:
//!
//! - Every summary received from a peer waits in that peer's queue (in stamp order) until it is
//!   **deliverable** at the step stamped `now_ns`: its stamp `t` must satisfy `t < now_ns` and
//!   `t + delay_ticks·tick_ns + tick_ns/2 ≤ now_ns`. In lockstep (ticks `tick_ns` apart) that is
//!   "published at tick k − 1 − delay_ticks or earlier" for the step of tick k.
//! - At delivery a summary is **lost** with probability `loss`: a pure function of (seed,
//!   receiver, sender, stamp), so it does not depend on the order or number of messages.
//! - The filter gets, per peer, the newest delivered and not lost summary (a lost one leaves the
//!   older one in place; the filter widens an old summary by its age and ignores it past
//!   `filter.peer_max_age_s`). Summaries with no clusters (a peer not walking yet, or a
//!   degenerate filter) replace the older one but are not handed to the filter.

use std::collections::VecDeque;

use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rng::stream;
use coloc_types::{BeliefSummary, UserId};

/// How peer summaries are delivered: the simulation's perturbations. All zero = as received.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Delivery {
    /// Probability that a peer summary is dropped on delivery, in [0, 1).
    pub loss: f64,
    /// Seed of the loss draws (the simulator uses the run's seed).
    pub loss_seed: u64,
    /// Lockstep: summaries are fused this many ticks later than normal (normal: the summary of
    /// tick k − 1 at tick k).
    pub delay_ticks: u32,
    /// Lockstep: the tick length, ns (needed when `delay_ticks` > 0).
    pub tick_ns: u64,
    /// Free-running: a received summary is held this long (wall clock) before delivery, ms.
    pub delay_ms: f64,
}

/// A [`Delivery`] out of range.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum DeliveryError {
    /// `loss` outside [0, 1).
    #[error("delivery.loss must be in [0, 1), got {0}")]
    Loss(f64),
    /// A negative or non-finite `delay_ms`.
    #[error("delivery.delay_ms must be ≥ 0, got {0}")]
    DelayMs(f64),
    /// `delay_ticks` without `tick_ns`.
    #[error("delivery.delay_ticks needs delivery.tick_ns")]
    NoTickLength,
}

impl Delivery {
    /// Checks the ranges.
    pub fn check(&self) -> Result<(), DeliveryError> {
        if !(self.loss.is_finite() && (0.0..1.0).contains(&self.loss)) {
            return Err(DeliveryError::Loss(self.loss));
        }
        if !(self.delay_ms.is_finite() && self.delay_ms >= 0.0) {
            return Err(DeliveryError::DelayMs(self.delay_ms));
        }
        if self.delay_ticks > 0 && self.tick_ns == 0 {
            return Err(DeliveryError::NoTickLength);
        }
        Ok(())
    }

    /// Whether the summary `sender` stamped `stamp_ns` is lost on its way to `receiver`.
    pub fn is_lost(&self, receiver: UserId, sender: UserId, stamp_ns: u64) -> bool {
        if self.loss <= 0.0 {
            return false;
        }
        let pair = (u64::from(receiver.0) << 32) | u64::from(sender.0);
        let index = pair ^ stamp_ns.wrapping_mul(0x9e37_79b9_7f4a_7c15).rotate_left(17);
        stream(self.loss_seed, "summary-loss", index).random::<f64>() < self.loss
    }

    fn deliverable(&self, stamp_ns: u64, now_ns: u64) -> bool {
        let wait = u64::from(self.delay_ticks)
            .saturating_mul(self.tick_ns)
            .saturating_add(self.tick_ns / 2);
        stamp_ns < now_ns && stamp_ns.saturating_add(wait) <= now_ns
    }
}

#[derive(Debug, Clone)]
struct Slot {
    user: UserId,
    pending: VecDeque<BeliefSummary>,
    latest: Option<BeliefSummary>,
    newest_stamp_ns: Option<u64>,
}

/// One receiver's view of its peers' summaries.
#[derive(Debug, Clone)]
pub struct Inbox {
    me: UserId,
    delivery: Delivery,
    slots: Vec<Slot>,
    lost: u64,
    unknown: u64,
}

impl Inbox {
    /// The inbox of `me`, for summaries of `peers`.
    pub fn new(me: UserId, peers: &[UserId], delivery: Delivery) -> Self {
        Inbox {
            me,
            delivery,
            slots: peers
                .iter()
                .map(|&user| Slot {
                    user,
                    pending: VecDeque::new(),
                    latest: None,
                    newest_stamp_ns: None,
                })
                .collect(),
            lost: 0,
            unknown: 0,
        }
    }

    /// Takes summaries of `peer` from now on (a peer discovered in the field); no-op (false)
    /// for a known one or this inbox's own user.
    pub fn add_peer(&mut self, peer: UserId) -> bool {
        let new = peer != self.me && !self.takes(peer);
        if new {
            self.slots.push(Slot {
                user: peer,
                pending: VecDeque::new(),
                latest: None,
                newest_stamp_ns: None,
            });
        }
        new
    }

    /// Whether summaries of `peer` are taken.
    pub fn takes(&self, peer: UserId) -> bool {
        self.slots.iter().any(|s| s.user == peer)
    }

    /// The peers whose summaries are taken, in the order they were added.
    pub fn peers(&self) -> impl Iterator<Item = UserId> + '_ {
        self.slots.iter().map(|s| s.user)
    }

    /// Forgets `peer` and what it sent (a peer that left): its last summary is no longer
    /// delivered.
    pub fn remove_peer(&mut self, peer: UserId) {
        self.slots.retain(|s| s.user != peer);
    }

    /// Queues a received summary. Returns false (and counts it) when its sender is not a peer.
    pub fn receive(&mut self, s: BeliefSummary) -> bool {
        let Some(slot) = self.slots.iter_mut().find(|p| p.user == s.user) else {
            self.unknown += 1;
            return false;
        };
        slot.newest_stamp_ns = Some(slot.newest_stamp_ns.map_or(s.stamp_ns, |n| n.max(s.stamp_ns)));
        let at = slot.pending.partition_point(|p| p.stamp_ns <= s.stamp_ns);
        slot.pending.insert(at, s);
        true
    }

    /// The newest stamp received from `peer` (delivered or not, lost or not).
    pub fn newest_stamp_ns(&self, peer: UserId) -> Option<u64> {
        self.slots.iter().find(|p| p.user == peer)?.newest_stamp_ns
    }

    /// Delivers what is due at the step stamped `now_ns` and returns, per peer (in the order
    /// given to [`Inbox::new`]), its newest delivered summary, leaving out empty ones.
    pub fn deliver(&mut self, now_ns: u64) -> Vec<BeliefSummary> {
        self.deliver_where(|d, stamp| d.deliverable(stamp, now_ns))
    }

    /// Delivers everything received so far (free-running).
    pub fn deliver_all(&mut self) -> Vec<BeliefSummary> {
        self.deliver_where(|_, _| true)
    }

    fn deliver_where(&mut self, due: impl Fn(&Delivery, u64) -> bool) -> Vec<BeliefSummary> {
        let mut out = Vec::with_capacity(self.slots.len());
        for slot in &mut self.slots {
            while let Some(front) = slot.pending.front() {
                if !due(&self.delivery, front.stamp_ns) {
                    break;
                }
                let Some(s) = slot.pending.pop_front() else { break };
                if self.delivery.is_lost(self.me, s.user, s.stamp_ns) {
                    // Empty summaries (a peer not walking yet) carry nothing: not counted, so
                    // the count is the same whether or not absent peers publish them.
                    if !s.clusters.is_empty() {
                        self.lost += 1;
                    }
                } else {
                    slot.latest = Some(s);
                }
            }
            if let Some(s) = slot.latest.as_ref().filter(|s| !s.clusters.is_empty()) {
                out.push(s.clone());
            }
        }
        out
    }

    /// Summaries with clusters dropped by the loss draw so far.
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// Summaries from senders that are not peers.
    pub fn unknown(&self) -> u64 {
        self.unknown
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use coloc_types::SummaryCluster;

    fn summary(user: u32, stamp_ns: u64, empty: bool) -> BeliefSummary {
        BeliefSummary {
            user: UserId(user),
            tags: Vec::new(),
            seq: stamp_ns,
            stamp_ns,
            clusters: if empty {
                Vec::new()
            } else {
                vec![SummaryCluster {
                    weight: 1.0,
                    mean_m: [stamp_ns as f32, 0.0],
                    cov_m2: [1.0, 0.0, 1.0],
                }]
            },
        }
    }

    const TICK: u64 = 500_000_000;

    #[test]
    fn lockstep_delivers_the_previous_tick_and_never_the_current_one() {
        let mut inbox = Inbox::new(UserId(1), &[UserId(2), UserId(3)], Delivery::default());
        assert!(inbox.deliver(TICK).is_empty());
        inbox.receive(summary(2, TICK, false));
        inbox.receive(summary(3, TICK, true));
        inbox.receive(summary(2, 2 * TICK, false)); // early: peer 2 is ahead
        assert!(!inbox.receive(summary(9, TICK, false)));
        let got = inbox.deliver(2 * TICK);
        assert_eq!(got, vec![summary(2, TICK, false)], "empty summaries are not handed on");
        assert_eq!(inbox.deliver(3 * TICK), vec![summary(2, 2 * TICK, false)]);
        assert_eq!(inbox.newest_stamp_ns(UserId(2)), Some(2 * TICK));
        assert_eq!(inbox.unknown(), 1);
    }

    #[test]
    fn a_discovered_peer_is_taken_and_a_departed_one_forgotten() {
        let mut inbox = Inbox::new(UserId(1), &[], Delivery::default());
        assert!(!inbox.receive(summary(4, TICK, false)), "unknown until discovered");
        inbox.add_peer(UserId(4));
        inbox.add_peer(UserId(4));
        inbox.add_peer(UserId(1));
        assert!(inbox.receive(summary(4, 2 * TICK, false)));
        assert_eq!(inbox.deliver_all(), vec![summary(4, 2 * TICK, false)]);
        assert_eq!(
            inbox.deliver_all().len(),
            1,
            "the newest summary stays until it is replaced"
        );
        inbox.remove_peer(UserId(4));
        assert!(
            inbox.deliver_all().is_empty(),
            "a departed peer's last summary is not used"
        );
    }

    #[test]
    fn delay_in_ticks() {
        let d = Delivery {
            delay_ticks: 2,
            tick_ns: TICK,
            ..Delivery::default()
        };
        let mut inbox = Inbox::new(UserId(1), &[UserId(2)], d);
        for k in 1..=5 {
            inbox.receive(summary(2, k * TICK, false));
        }
        // At tick 5 the summary of tick 5 − 1 − 2 = 2.
        assert_eq!(inbox.deliver(5 * TICK + 1), vec![summary(2, 2 * TICK, false)]);
        assert_eq!(inbox.deliver(6 * TICK - 1), vec![summary(2, 3 * TICK, false)]);
    }

    #[test]
    fn loss_is_a_pure_function_and_keeps_the_older_summary() {
        let d = Delivery {
            loss: 0.3,
            loss_seed: 4,
            ..Delivery::default()
        };
        let draws: Vec<bool> = (1..=2000).map(|k| d.is_lost(UserId(1), UserId(2), k * TICK)).collect();
        let again: Vec<bool> = (1..=2000).map(|k| d.is_lost(UserId(1), UserId(2), k * TICK)).collect();
        assert_eq!(draws, again);
        let rate = draws.iter().filter(|l| **l).count() as f64 / draws.len() as f64;
        assert!((rate - 0.3).abs() < 0.04, "loss rate {rate}");
        let other: Vec<bool> = (1..=2000).map(|k| d.is_lost(UserId(2), UserId(1), k * TICK)).collect();
        assert_ne!(draws, other, "each direction has its own draws");
        let mut inbox = Inbox::new(UserId(1), &[UserId(2)], d);
        let mut expected = None;
        for k in 1..=50u64 {
            inbox.receive(summary(2, k * TICK, false));
            if !draws[k as usize - 1] {
                expected = Some(summary(2, k * TICK, false));
            }
            let got = inbox.deliver((k + 1) * TICK);
            assert_eq!(got.first(), expected.as_ref(), "tick {k}");
        }
        assert!(inbox.lost() > 0);
        assert!(Delivery { loss: 1.0, ..d }.check().is_err());
    }
}
