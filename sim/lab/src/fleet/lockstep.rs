//! Lockstep: per tick, the faults due, every live agent's batch, and the world's barrier
//! (every live agent's `Done` and estimate), then scoring in user order, as the in-process
//! runner scores.

use std::time::Duration;

use coloc_proto::Message;

use super::FleetRun;
use super::slot::{State, sensors_for, wait_slots};
use crate::error::LabError;
use crate::grid::Tick;

/// How often the barrier checks for exited agents and its timeout.
const BARRIER_CHECK: Duration = Duration::from_millis(20);
/// A barrier wait that overran by this much means the world's process was not running
/// (stopped, or starved): that time is not held against the agents.
const PAUSE_GAP: Duration = Duration::from_secs(2);

impl FleetRun<'_> {
    /// Every tick of the run, in lockstep.
    pub(super) fn lockstep(&mut self) -> Result<(), LabError> {
        let grid = self.job.grid;
        for (k, tick) in grid.ticks.iter().enumerate() {
            let start_s = tick.t_s - grid.tick_s;
            for i in 0..self.slots.len() {
                if self.faults_due(i, start_s, true)? {
                    self.await_rejoin(i, tick.now_ns())?;
                }
                self.slots[i].pump(tick.now_ns(), self.clock)?;
                let s = &mut self.slots[i];
                if s.state == State::Rejoining && s.hello {
                    s.state = State::Active;
                    if let Some(o) = s.outage {
                        self.outages[o].rejoined_at_s = Some(tick.t_s);
                    }
                }
            }
            self.send_batches(k, tick)?;
            self.barrier(k as u64, tick)?;
            self.score_tick(k, tick);
        }
        Ok(())
    }

    /// Simulated time stands still until a restarted agent says `Hello`, so it joins at this very
    /// tick whatever the machine's speed.
    fn await_rejoin(&mut self, i: usize, now_ns: u64) -> Result<(), LabError> {
        let deadline = self.clock.now() + self.exec.startup_timeout;
        while !self.slots[i].hello
            && self.clock.now() < deadline
            && self.fleet.handles[i].as_mut().is_some_and(|h| h.alive())
        {
            self.slots[i].pump(now_ns, self.clock)?;
            wait_slots(&self.slots[i..=i], Duration::from_millis(20), self.clock)?;
        }
        if !self.slots[i].hello {
            eprintln!(
                "warning: run {}: the restarted agent {} did not say Hello",
                self.run_id, self.slots[i].user.0
            );
        }
        Ok(())
    }

    fn send_batches(&mut self, k: usize, tick: &Tick) -> Result<(), LabError> {
        for (i, s) in self.slots.iter_mut().enumerate() {
            if s.state != State::Active {
                continue;
            }
            s.estimate = None;
            s.sent_tick = Some(k as u64);
            let batch = sensors_for(self.job.world, i, k as u64, tick);
            s.sensors.send(&Message::Sensors(batch), tick.now_ns())?;
        }
        Ok(())
    }

    /// Waits for `Done` (and the estimate) from every live agent; an agent whose process exited,
    /// or that sent nothing within `barrier_timeout`, is marked lost.
    pub(super) fn barrier(&mut self, tick: u64, t: &Tick) -> Result<(), LabError> {
        let mut started = self.clock.now();
        let mut next_check = started;
        let mut last_pass = started;
        // A `Hello` heard before this tick's batch asked for an earlier one.
        for s in &mut self.slots {
            s.recalled = false;
        }
        let mut resent = vec![false; self.slots.len()];
        loop {
            for s in self.slots.iter_mut().filter(|s| s.state == State::Active) {
                s.pump(t.now_ns(), self.clock)?;
            }
            let waiting = |r: &Self, i: usize| {
                r.slots[i].state == State::Active && !r.slots[i].finished(tick, t.starts_ns[i].is_some())
            };
            if !(0..self.slots.len()).any(|i| waiting(self, i)) {
                return Ok(());
            }
            let now = self.clock.now();
            let gap = now.saturating_sub(last_pass);
            last_pass = now;
            if gap > BARRIER_CHECK + PAUSE_GAP {
                started += gap;
                eprintln!(
                    "note: run {}: the world did not run for {:.1} s at tick {tick}; its barrier waits that much longer",
                    self.run_id,
                    gap.as_secs_f64()
                );
                continue;
            }
            for (i, was_resent) in resent.iter_mut().enumerate() {
                if waiting(self, i) && std::mem::take(&mut self.slots[i].recalled) {
                    // It asks for a batch it answered, or never got: one of the two was lost
                    // (a process paused past zenoh's link lease loses what was in flight).
                    let batch = sensors_for(self.job.world, i, tick, t);
                    self.slots[i].sensors.send(&Message::Sensors(batch), t.now_ns())?;
                    self.slots[i].resent += 1;
                    if !std::mem::replace(was_resent, true) {
                        // It is alive: its wait starts again, once a tick (its own barrier may
                        // still wait out peer summaries lost meanwhile).
                        started = now;
                        eprintln!(
                            "note: run {}: agent {} asked for tick {tick} again (its answer or the batch was lost); sent again",
                            self.run_id, self.slots[i].user.0
                        );
                    }
                }
            }
            let timed_out = now.saturating_sub(started) >= self.exec.barrier_timeout;
            if now < next_check && !timed_out {
                wait_slots(
                    &self.slots,
                    next_check.saturating_sub(now).max(Duration::from_millis(1)),
                    self.clock,
                )?;
                continue;
            }
            next_check = now + BARRIER_CHECK;
            for i in 0..self.slots.len() {
                if !waiting(self, i) {
                    continue;
                }
                let exited = self.fleet.handles[i].as_mut().is_none_or(|h| !h.alive());
                if exited || timed_out {
                    self.lose_at_barrier(i, tick, t.t_s, exited);
                }
            }
        }
    }

    fn lose_at_barrier(&mut self, i: usize, tick: u64, t_s: f64, exited: bool) {
        let user = self.slots[i].user.0;
        if !exited {
            self.barrier_timeouts += 1;
            eprintln!(
                "warning: run {}: agent {user} sent nothing for tick {tick} within {:.1} s: marked lost",
                self.run_id,
                self.exec.barrier_timeout.as_secs_f64()
            );
        } else if self.slots[i].killed_at_s.is_none() {
            let status = self.fleet.handles[i].as_mut().map_or("gone".into(), |h| h.status());
            eprintln!(
                "warning: run {}: agent {user} ended ({status}): marked lost",
                self.run_id
            );
        }
        if let Some(h) = self.fleet.handles[i].as_mut() {
            h.kill();
        }
        let detected_by = if exited { "process exited" } else { "barrier timeout" };
        self.mark_lost(i, t_s, detected_by);
    }

    /// Scores the tick's estimates in user order, like the in-process runner.
    fn score_tick(&mut self, k: usize, tick: &Tick) {
        let job = self.job;
        for (i, s) in self.slots.iter_mut().enumerate() {
            if tick.starts_ns[i].is_none() {
                continue;
            }
            let Some(e) = s.estimate.take() else {
                if let Some(o) = s.outage {
                    self.outages[o].ticks_without_estimate += 1;
                }
                continue;
            };
            self.out
                .add_report(&e, job.run, &job.world.users[i], tick.t_s, job.bound[i][k]);
        }
        self.out.ticks += 1;
    }

    /// Applies the faults due before a tick starting at `start_s` to agent `i`: kills its
    /// process when its `--kill` time has come, and starts a new one (`rejoin`: with `--rejoin`,
    /// for lockstep) once `--restart-after` has passed since. Returns whether it restarted it.
    pub(super) fn faults_due(&mut self, i: usize, start_s: f64, rejoin: bool) -> Result<bool, LabError> {
        let exec = self.exec;
        let s = &mut self.slots[i];
        let due_kill = exec
            .kills
            .iter()
            .any(|kl| kl.user == s.user && s.killed_at_s.is_none() && start_s + 1e-9 >= kl.at_s);
        if due_kill && let Some(h) = self.fleet.handles[i].as_mut() {
            h.kill();
            s.killed_at_s = Some(start_s);
        }
        let (Some(after), Some(killed), State::Lost) = (exec.restart_after_s, s.killed_at_s, s.state) else {
            return Ok(false);
        };
        if s.restarted || start_s + 1e-9 < killed + after {
            return Ok(false);
        }
        s.hello = false;
        s.restarted = true;
        s.state = State::Rejoining;
        self.fleet.handles[i] = Some(self.spawner.spawn(&self.specs[i], s.spec_path.as_deref(), rejoin)?);
        if let Some(o) = s.outage {
            self.outages[o].restarted_at_s = Some(start_s);
        }
        Ok(true)
    }
}
