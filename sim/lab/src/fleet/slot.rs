//! The world's side of one agent: its ports, what it said, what state the world holds it in.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use coloc_agent::Clock;
use coloc_proto::{Control, EstimateReport, Message, MessagePublisher, MessageSubscriber, NodeStats, Sensors};
use coloc_transport::{Subscriber, wait_any};
use coloc_types::{SensorBatch, UserId};

use crate::error::LabError;
use crate::grid::{Tick, batch_for};
use coloc_world::World;

/// Where the world holds an agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum State {
    /// Started, not yet said `Hello`.
    Starting,
    /// Gets batches.
    Active,
    /// Killed or failed; gets nothing.
    Lost,
    /// A new process after a loss, not yet back.
    Rejoining,
}

/// The world's record of one free-running agent, by tick.
pub(super) struct FreeLog {
    stamps_ns: Arc<[u64]>,
    /// When the batch of each tick went out (clock time).
    pub(super) sent: Vec<Option<Duration>>,
    pub(super) got: Vec<Option<EstimateReport>>,
    pub(super) estimate_ms: Vec<f64>,
    pub(super) summary_ms: Vec<f64>,
    pub(super) sensor_to_estimate_ms: Vec<f64>,
}

impl FreeLog {
    pub(super) fn new(stamps_ns: Arc<[u64]>) -> Self {
        let n = stamps_ns.len();
        FreeLog {
            stamps_ns,
            sent: vec![None; n],
            got: vec![None; n],
            estimate_ms: Vec::new(),
            summary_ms: Vec::new(),
            sensor_to_estimate_ms: Vec::new(),
        }
    }

    /// Keeps the first estimate of each tick; a repeat or an unknown stamp is not kept.
    fn record(&mut self, sent_wall_ns: u64, e: EstimateReport, clock: &dyn Clock) -> bool {
        let Ok(k) = self.stamps_ns.binary_search(&e.estimate.stamp_ns) else {
            return false;
        };
        if self.got[k].is_some() {
            return false;
        }
        self.estimate_ms.push(ms_since_wall(sent_wall_ns, clock));
        if let Some(t) = self.sent[k] {
            self.sensor_to_estimate_ms
                .push(clock.now().saturating_sub(t).as_secs_f64() * 1e3);
        }
        self.got[k] = Some(e);
        true
    }

    /// Whether a batch went out whose estimate has not come back.
    pub(super) fn outstanding(&self) -> bool {
        self.sent.iter().zip(&self.got).any(|(a, b)| a.is_some() && b.is_none())
    }
}

/// Milliseconds from a sender's wall-clock stamp to now (every process of a host shares the
/// clock).
fn ms_since_wall(stamp_ns: u64, clock: &dyn Clock) -> f64 {
    (clock.wall_ns() as f64 - stamp_ns as f64) * 1e-6
}

/// One agent, as the world sees it.
pub(super) struct Slot {
    pub(super) user: UserId,
    pub(super) spec_path: Option<PathBuf>,
    pub(super) state: State,
    pub(super) sensors: MessagePublisher,
    pub(super) estimates: MessageSubscriber,
    pub(super) control: MessageSubscriber,
    pub(super) hello: bool,
    /// A `Hello` after the first: the agent was paused or lost the world for a while and asks
    /// for the batch it waits for again.
    pub(super) recalled: bool,
    /// Batches sent to it again.
    pub(super) resent: u64,
    pub(super) done: Option<u64>,
    /// The last tick whose batch went out: a `Done` past it is not the agent's.
    pub(super) sent_tick: Option<u64>,
    pub(super) estimate: Option<EstimateReport>,
    /// What its processes reported in their `Bye`s, summed.
    pub(super) stats: NodeStats,
    pub(super) byes: usize,
    pub(super) killed_at_s: Option<f64>,
    pub(super) restarted: bool,
    pub(super) outage: Option<usize>,
    /// Free-running runs: every estimate by tick, and the agent's summaries (for latency).
    pub(super) free: Option<FreeLog>,
    pub(super) beliefs: Option<MessageSubscriber>,
    /// Messages that decoded but were not expected (wrong agent, repeated or unknown tick, a
    /// `Done` for a tick not yet sent).
    pub(super) unexpected: u64,
}

/// Adds one process's `Bye` counts into its slot's (a restarted agent has several). Written out
/// field by field so that a new field of `NodeStats` does not compile until it is added here.
fn add_stats(s: &mut NodeStats, more: &NodeStats) {
    let NodeStats {
        belief_bytes,
        estimate_bytes,
        control_bytes,
        steps,
        rejected_messages,
        transport_dropped,
        summaries_lost,
        peers_marked_lost,
        rejected_by_reason,
        summaries_received,
        belief_bytes_received,
        peak_resident_kb,
    } = more;
    s.belief_bytes += belief_bytes;
    s.estimate_bytes += estimate_bytes;
    s.control_bytes += control_bytes;
    s.steps += steps;
    s.rejected_messages += rejected_messages;
    s.transport_dropped += transport_dropped;
    s.summaries_lost += summaries_lost;
    s.peers_marked_lost += peers_marked_lost;
    coloc_proto::add_counts(
        &mut s.rejected_by_reason,
        rejected_by_reason.iter().map(|(r, &n)| (r, n)),
    );
    s.summaries_received += summaries_received;
    s.belief_bytes_received += belief_bytes_received;
    // Processes of one agent run one after another: the largest of their peaks.
    s.peak_resident_kb = s.peak_resident_kb.max(*peak_resident_kb);
}

impl Slot {
    /// Drains the agent's control and estimate topics (and, free-running, its summaries);
    /// `now_ns` is the tick whose estimate a lockstep world waits for.
    pub(super) fn pump(&mut self, now_ns: u64, clock: &dyn Clock) -> Result<(), LabError> {
        while let Some((_, m)) = self.control.try_recv()? {
            match m {
                Message::Control(Control::Hello { agent, .. }) if agent == self.user => {
                    self.recalled = self.hello;
                    self.hello = true;
                }
                Message::Control(Control::Done { agent, tick })
                    if agent == self.user && self.sent_tick.is_some_and(|sent| tick <= sent) =>
                {
                    self.done = Some(self.done.map_or(tick, |d| d.max(tick)));
                }
                Message::Control(Control::Bye { agent, stats }) if agent == self.user => {
                    add_stats(&mut self.stats, &stats);
                    self.byes += 1;
                }
                _ => self.unexpected += 1,
            }
        }
        while let Some((h, m)) = self.estimates.try_recv()? {
            let kept = match (m, &mut self.free) {
                (Message::Estimate(e), _) if e.estimate.user != self.user => false,
                (Message::Estimate(e), Some(free)) => free.record(h.stamp_ns, e, clock),
                (Message::Estimate(e), None) if e.estimate.stamp_ns == now_ns => {
                    self.estimate = Some(e);
                    true
                }
                // An answer sent again for a batch sent again, after the first one arrived.
                (Message::Estimate(e), None) if e.estimate.stamp_ns < now_ns && self.resent > 0 => true,
                _ => false,
            };
            self.unexpected += u64::from(!kept);
        }
        if let (Some(b), Some(free)) = (&mut self.beliefs, &mut self.free) {
            while let Some((h, m)) = b.try_recv()? {
                if matches!(m, Message::Belief(_)) {
                    free.summary_ms.push(ms_since_wall(h.stamp_ns, clock));
                }
            }
        }
        Ok(())
    }

    /// Whether the agent has finished `tick` (its `Done`, and its estimate when it was active).
    pub(super) fn finished(&self, tick: u64, active: bool) -> bool {
        self.done.is_some_and(|d| d >= tick) && (!active || self.estimate.is_some())
    }
}

/// Blocks until one of the slots' subscriptions has a message, or `timeout` (clock time).
pub(super) fn wait_slots(slots: &[Slot], timeout: Duration, clock: &dyn Clock) -> Result<(), LabError> {
    let subs: Vec<&dyn Subscriber> = slots
        .iter()
        .flat_map(|s| {
            [
                Some(s.control.inner()),
                Some(s.estimates.inner()),
                s.beliefs.as_ref().map(|b| b.inner()),
            ]
        })
        .flatten()
        .collect();
    wait_any(&subs, clock.real_wait(timeout))?;
    Ok(())
}

/// The batch of user `i` for `tick` (tick number `k`; inactive before the user starts).
pub(super) fn sensors_for(world: &World, i: usize, k: u64, tick: &Tick) -> Sensors {
    let now_ns = tick.now_ns();
    match tick.starts_ns[i] {
        Some(prev_ns) => Sensors {
            tick: k,
            active: true,
            batch: batch_for(&world.users[i], prev_ns, now_ns),
        },
        None => Sensors {
            tick: k,
            active: false,
            batch: SensorBatch {
                stamp_ns: now_ns,
                ..SensorBatch::default()
            },
        },
    }
}
