//! Free-running (`--realtime`): each tick's batches leave at their wall-clock time (tick length
//! / speedup; agent i of n's at i / n of a tick after the tick's) with no barrier; estimates are recorded as they arrive. `--kill` kills a process
//! before the first tick starting at or after its time; an agent whose process ended is marked
//! lost; `--restart-after` starts a new process, which gets batches again once it subscribes to
//! them and publishes estimates (a free-running agent needs no rejoin protocol: it starts a
//! fresh filter on its first batch).

use std::time::Duration;

use coloc_proto::Message;

use super::FleetRun;
use super::slot::{State, sensors_for, wait_slots};
use crate::error::LabError;
use crate::grid::Tick;
use crate::outcome::{FreeRunOutcome, Outage};

impl FleetRun<'_> {
    /// Every tick at its time; returns what the world measured.
    pub(super) fn free_run(&mut self, speedup: f64) -> Result<FreeRunOutcome, LabError> {
        let ticks_behind = self.free_ticks(speedup)?;
        let mut f = FreeRunOutcome {
            speedup,
            ticks_behind,
            ..FreeRunOutcome::default()
        };
        self.score_free(&mut f);
        for log in self.slots.iter_mut().filter_map(|s| s.free.as_mut()) {
            f.estimate_ms.append(&mut log.estimate_ms);
            f.summary_ms.append(&mut log.summary_ms);
            f.sensor_to_estimate_ms.append(&mut log.sensor_to_estimate_ms);
        }
        if f.estimates_missing > 0 {
            eprintln!(
                "warning: run {}: {} of {} estimates never came back (agents behind the pace? try a smaller --realtime speedup)",
                self.run_id, f.estimates_missing, f.estimates_expected
            );
        }
        Ok(f)
    }

    /// Sends the ticks; returns the ticks sent more than a period late.
    fn free_ticks(&mut self, speedup: f64) -> Result<usize, LabError> {
        let grid = self.job.grid;
        let period = Duration::from_secs_f64(grid.tick_s / speedup);
        let t0 = self.clock.now();
        let mut behind = 0;
        let n = self.slots.len();
        for (k, tick) in grid.ticks.iter().enumerate() {
            let due = t0 + period.mul_f64(k as f64);
            let mut late = false;
            for i in 0..n {
                // Agent i's batches leave at its own phase, i / n of a period in: phones are not
                // phase-locked, and a crowd's batches sent at one instant would make every
                // agent on this machine step at once and queue behind each other.
                let due_i = due + period.mul_f64(i as f64 / n as f64);
                loop {
                    self.pump_all(0)?;
                    let now = self.clock.now();
                    if now >= due_i {
                        late |= now > due_i + period;
                        break;
                    }
                    wait_slots(&self.slots, due_i - now, self.clock)?;
                }
                self.free_tick(i, k, tick)?;
            }
            behind += usize::from(late);
        }
        // The last answers: until every active batch has its estimate, at most 2 s and two ticks.
        let deadline = self.clock.now() + Duration::from_secs(2) + period * 2;
        loop {
            self.pump_all(0)?;
            let outstanding = self
                .slots
                .iter()
                .any(|s| s.state == State::Active && s.free.as_ref().is_some_and(|f| f.outstanding()));
            let now = self.clock.now();
            if !outstanding || now >= deadline {
                break;
            }
            wait_slots(&self.slots, deadline - now, self.clock)?;
        }
        Ok(behind)
    }

    /// Agent `i`'s part of tick `k`: faults, rejoining, a lost process, its batch.
    fn free_tick(&mut self, i: usize, k: usize, tick: &Tick) -> Result<(), LabError> {
        let start_s = tick.t_s - self.job.grid.tick_s;
        self.faults_due(i, start_s, false)?;
        let s = &mut self.slots[i];
        if s.state == State::Rejoining
            && s.sensors.inner().has_subscribers()?
            && s.estimates.inner_mut().publishers()? > 0
        {
            s.state = State::Active;
            if let Some(o) = s.outage {
                self.outages[o].rejoined_at_s = Some(tick.t_s);
            }
        }
        if s.state != State::Active {
            return Ok(());
        }
        if let Some(h) = self.fleet.handles[i].as_mut()
            && !h.alive()
        {
            if s.killed_at_s.is_none() {
                eprintln!(
                    "warning: run {}: agent {} ended ({}): marked lost",
                    self.run_id,
                    s.user.0,
                    h.status()
                );
            }
            self.mark_lost(i, tick.t_s, "process exited");
            return Ok(());
        }
        let batch = sensors_for(self.job.world, i, k as u64, tick);
        s.sensors.send(&Message::Sensors(batch), tick.now_ns())?;
        if let (Some(f), Some(_)) = (&mut s.free, tick.starts_ns[i]) {
            f.sent[k] = Some(self.clock.now());
        }
        Ok(())
    }

    /// Scores what came back, tick by tick in user order; counts what did not.
    fn score_free(&mut self, f: &mut FreeRunOutcome) {
        let job = self.job;
        for (k, tick) in job.grid.ticks.iter().enumerate() {
            for (i, s) in self.slots.iter_mut().enumerate() {
                let Some(log) = s.free.as_mut() else { continue };
                if tick.starts_ns[i].is_none() {
                    continue;
                }
                if log.sent[k].is_none() {
                    // No batch went out: the agent was lost (or not back yet) at this tick.
                    let down = |o: &Outage| o.lost_at_s <= tick.t_s && o.rejoined_at_s.is_none_or(|r| tick.t_s < r);
                    if let Some(o) = self.outages.iter_mut().filter(|o| o.user == s.user).find(|o| down(o)) {
                        o.ticks_without_estimate += 1;
                    }
                    continue;
                }
                f.estimates_expected += 1;
                match log.got[k].take() {
                    Some(e) => self
                        .out
                        .add_report(&e, job.run, &job.world.users[i], tick.t_s, job.bound[i][k]),
                    None => f.estimates_missing += 1,
                }
            }
            self.out.ticks += 1;
        }
    }
}
