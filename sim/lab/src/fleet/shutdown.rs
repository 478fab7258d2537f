//! Shutdown: every agent still running says `Bye` with its statistics and exits; the world adds
//! up what the transport carried and lost.

use std::time::Duration;

use coloc_proto::{Control, Message, NodeStats, add_counts};
use coloc_types::UserId;

use super::FleetRun;
use super::slot::{State, wait_slots};
use crate::error::LabError;
use crate::outcome::{AgentBytes, FreeRunOutcome, TransportOutcome};

/// How long the world waits for the agents' `Bye`s, and then for them to end.
const BYE_WAIT: Duration = Duration::from_secs(5);

impl FleetRun<'_> {
    /// Ends the run: `Shutdown`, the `Bye`s, the agents' end; returns the transport's account.
    pub(super) fn shutdown(&mut self, free_running: Option<FreeRunOutcome>) -> Result<TransportOutcome, LabError> {
        if let Some(c) = self.world_control.as_mut() {
            c.send(&Message::Control(Control::Shutdown), 0)?;
        }
        let expected: Vec<usize> = (0..self.slots.len())
            .filter(|&i| matches!(self.slots[i].state, State::Active | State::Rejoining))
            .collect();
        let byes_before: Vec<usize> = self.slots.iter().map(|s| s.byes).collect();
        let missing = |r: &Self| -> Vec<UserId> {
            expected
                .iter()
                .filter(|&&i| r.slots[i].byes == byes_before[i])
                .map(|&i| r.slots[i].user)
                .collect()
        };
        let deadline = self.clock.now() + BYE_WAIT;
        while self.clock.now() < deadline && !missing(self).is_empty() {
            self.pump_all(0)?;
            wait_slots(&self.slots, Duration::from_millis(20), self.clock)?;
        }
        self.phase("Byes received");
        // Closing the control topic tells the agents their Bye arrived: they leave at once.
        self.world_control = None;
        self.fleet.finish(BYE_WAIT, self.clock);
        self.phase("agents ended");
        self.pump_all(0)?;
        let missing_byes = missing(self);
        if !missing_byes.is_empty() {
            let ids: Vec<u32> = missing_byes.iter().map(|u| u.0).collect();
            eprintln!(
                "warning: run {}: no Bye from agents {ids:?} (their byte counts are missing)",
                self.run_id
            );
        }
        Ok(self.account(&missing_byes, free_running))
    }

    fn account(&mut self, missing_byes: &[UserId], free_running: Option<FreeRunOutcome>) -> TransportOutcome {
        let slots = &self.slots;
        let bytes = slots
            .iter()
            .map(|s| AgentBytes {
                user: s.user,
                sensors: s.sensors.bytes_sent(),
                belief: s.stats.belief_bytes,
                estimate: s.stats.estimate_bytes,
                control: s.stats.control_bytes,
                summaries_received: s.stats.summaries_received,
                belief_bytes_received: s.stats.belief_bytes_received,
                peak_resident_kb: s.stats.peak_resident_kb,
                complete: s.killed_at_s.is_none() && !missing_byes.contains(&s.user),
            })
            .collect();
        let stats = |f: fn(&NodeStats) -> u64| slots.iter().map(|s| f(&s.stats)).sum::<u64>();
        let world_dropped: u64 = slots
            .iter()
            .map(|s| {
                s.control.inner().dropped()
                    + s.estimates.inner().dropped()
                    + s.beliefs.as_ref().map_or(0, |b| b.inner().dropped())
            })
            .sum();
        let mut world_rejected_by_reason = std::collections::BTreeMap::new();
        let mut agents_rejected_by_reason = std::collections::BTreeMap::new();
        for s in slots.iter() {
            let subs = [Some(&s.control), Some(&s.estimates), s.beliefs.as_ref()];
            for sub in subs.into_iter().flatten() {
                add_counts(&mut world_rejected_by_reason, sub.rejected_by_reason());
            }
            add_counts(&mut world_rejected_by_reason, [("unexpected", s.unexpected)]);
            add_counts(
                &mut agents_rejected_by_reason,
                s.stats.rejected_by_reason.iter().map(|(r, &n)| (r, n)),
            );
        }
        let world_rejected: u64 = world_rejected_by_reason.values().sum();
        for (who, by_reason) in [
            ("world", &world_rejected_by_reason),
            ("agents", &agents_rejected_by_reason),
        ] {
            let total: u64 = by_reason.values().sum();
            if total > 0 {
                let reasons: Vec<String> = by_reason.iter().map(|(r, n)| format!("{r} {n}")).collect();
                eprintln!(
                    "note: run {}: the {who} refused {total} messages ({})",
                    self.run_id,
                    reasons.join(", ")
                );
            }
        }
        TransportOutcome {
            transport: self.exec.transport.name(),
            run_id: self.run_id.to_string(),
            wall_s: self.clock.now().saturating_sub(self.started).as_secs_f64(),
            bytes,
            barrier_timeouts: self.barrier_timeouts,
            batches_resent: self.slots.iter().map(|s| s.resent).sum(),
            peers_marked_lost: stats(|s| u64::from(s.peers_marked_lost)),
            summaries_lost: stats(|s| s.summaries_lost),
            transport_dropped: stats(|s| s.transport_dropped) + world_dropped,
            rejected_messages: stats(|s| s.rejected_messages) + world_rejected,
            world_rejected_by_reason,
            agents_rejected_by_reason,
            outages: std::mem::take(&mut self.outages),
            free_running,
        }
    }
}
