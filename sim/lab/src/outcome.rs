//! What a run measured: every scored estimate, and the counters of each (seed, mode, variant).

use crate::mode::Mode;
use coloc_filter::{Variant, dist_m};
use coloc_proto::EstimateReport;
use coloc_types::{P2, UserId};
use coloc_world::UserRecording;
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorRow {
    pub run: u32,
    pub mode: Mode,
    pub user: UserId,
    pub variant: Variant,
    pub t_s: f64,
    pub true_m: P2,
    pub estimate_m: P2,
    pub error_m: f64,
    /// The filter's own 90 % credible radius around its estimate.
    pub credible90_m: f64,
    /// The posterior Cramér–Rao bound at this tick (root of the trace).
    pub crlb_m: f64,
}

/// One seed's outcome for one (mode, variant).
#[derive(Debug, Clone)]
pub struct ModeOutcome {
    pub mode: Mode,
    pub variant: Variant,
    pub rows: Vec<ErrorRow>,
    pub recoveries: usize,
    pub steps_detected: usize,
    pub rejected_samples: usize,
    /// Sum of the posterior CRB over the scored rows.
    pub crlb_sum_m: f64,
    /// Seconds spent inside the filters (agents' `step` or the centralized filter), and the ticks.
    pub filter_s: f64,
    pub ticks: usize,
    /// Particles in all the filters together.
    pub particles_total: usize,
    /// Belief summaries published and their size in bytes (decentralized only).
    pub summaries_sent: usize,
    pub summary_bytes: usize,
    pub peer_updates: usize,
    /// Readings of worn tags no filter could use (individual mode: all of them).
    pub unused_readings: usize,
    /// Peer summaries dropped on delivery by `--loss` (summed over the receivers).
    pub summaries_lost: u64,
    /// What the transport carried and what went wrong (agents over a transport only).
    pub transport: Option<TransportOutcome>,
}

impl ModeOutcome {
    pub(crate) fn new(mode: Mode, variant: Variant) -> Self {
        ModeOutcome {
            mode,
            variant,
            rows: Vec::new(),
            recoveries: 0,
            steps_detected: 0,
            rejected_samples: 0,
            crlb_sum_m: 0.0,
            filter_s: 0.0,
            ticks: 0,
            particles_total: 0,
            summaries_sent: 0,
            summary_bytes: 0,
            peer_updates: 0,
            unused_readings: 0,
            summaries_lost: 0,
            transport: None,
        }
    }

    /// Adds one agent's report of a tick ending at `t_s`: its counters, and its estimate
    /// scored against the truth and the bound. The same for agents in this process and agent
    /// processes, so both runs count alike.
    pub(crate) fn add_report(&mut self, e: &EstimateReport, run: u32, rec: &UserRecording, t_s: f64, bound_m: f64) {
        self.recoveries += e.recoveries as usize;
        self.steps_detected += e.steps as usize;
        self.rejected_samples += e.rejected_samples as usize;
        self.peer_updates += e.peer_updates as usize;
        self.unused_readings += e.unused_readings as usize;
        self.filter_s += e.filter_ns as f64 * 1e-9;
        if self.mode == Mode::Decentralized && e.summary_bytes > 0 {
            self.summaries_sent += 1;
            self.summary_bytes += e.summary_bytes as usize;
        }
        self.score(run, rec, t_s, e.estimate.position_m, e.estimate.credible90_m, bound_m);
    }

    pub(crate) fn score(
        &mut self,
        run: u32,
        rec: &UserRecording,
        t_s: f64,
        estimate_m: P2,
        credible90_m: f64,
        crlb_m: f64,
    ) {
        let true_m = rec.walk.position_m(t_s);
        self.crlb_sum_m += crlb_m;
        self.rows.push(ErrorRow {
            run,
            mode: self.mode,
            user: rec.user,
            variant: self.variant,
            t_s,
            true_m,
            estimate_m,
            error_m: dist_m(true_m, estimate_m),
            credible90_m,
            crlb_m,
        });
    }
}

#[derive(Debug, Clone)]
pub struct SeedOutcome {
    pub run: u32,
    pub seed: u64,
    pub outcomes: Vec<ModeOutcome>,
    pub steps_true: usize,
    /// Wall seconds simulating the world, computing the bounds and running the modes.
    pub world_s: f64,
    pub bound_s: f64,
    pub modes_s: f64,
}

/// An agent's outage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outage {
    /// The user.
    pub user: UserId,
    /// When the world killed it (`--kill`), simulated s; `null`: it failed by itself.
    pub killed_at_s: Option<f64>,
    /// End of the tick at whose barrier the world marked it lost, simulated s.
    pub lost_at_s: f64,
    /// `process exited` or `barrier timeout`.
    pub detected_by: &'static str,
    /// When a new process was started, simulated s.
    pub restarted_at_s: Option<f64>,
    /// End of the first tick the new process stepped, simulated s.
    pub rejoined_at_s: Option<f64>,
    /// Ticks of the user's walk without an estimate.
    pub ticks_without_estimate: usize,
}

/// Bytes one agent's traffic took, by message kind (envelopes included).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgentBytes {
    /// The user.
    pub user: UserId,
    /// Sensor batches the world sent it.
    pub sensors: u64,
    /// Belief summaries (and start-up pings) it sent.
    pub belief: u64,
    /// Estimates it sent.
    pub estimate: u64,
    /// Control messages it sent.
    pub control: u64,
    /// Peer summaries it took, and their bytes.
    pub summaries_received: u64,
    pub belief_bytes_received: u64,
    /// Its process's peak resident memory, kB, by the process's own account (0: unknown, or
    /// no process of its own).
    pub peak_resident_kb: u64,
    /// False when a process of this agent was killed: its counts are lost with it, so
    /// belief/estimate/control cover only the processes that said `Bye`.
    pub complete: bool,
}

/// What the transport of one (seed, mode, variant) run carried and what went wrong.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransportOutcome {
    /// The transport.
    pub transport: &'static str,
    /// The run id (topic namespace).
    pub run_id: String,
    /// Wall time of the run: start-up, ticks and shutdown, s.
    pub wall_s: f64,
    /// Per agent.
    pub bytes: Vec<AgentBytes>,
    /// Agents the world marked lost because their `Done` did not come in time.
    pub barrier_timeouts: usize,
    /// Batches sent again to an agent that asked for its batch after a pause (its or the
    /// world's).
    pub batches_resent: u64,
    /// Times an agent marked a peer lost (from the agents' `Bye`).
    pub peers_marked_lost: u64,
    /// Peer summaries dropped by `--loss` (from the agents' `Bye`).
    pub summaries_lost: u64,
    /// Messages the transport reported lost (agents' and world's subscriptions).
    pub transport_dropped: u64,
    /// Messages that did not decode or were unexpected.
    pub rejected_messages: u64,
    /// What the world itself refused, by reason (`unauthenticated`, `wrong-agent`, `replayed`,
    /// …, `unexpected`: decoded but not the agent's or not due).
    pub world_rejected_by_reason: std::collections::BTreeMap<String, u64>,
    /// What the agents refused, by reason (from their `Bye`s; `unknown-peer`: a summary from
    /// no peer of theirs).
    pub agents_rejected_by_reason: std::collections::BTreeMap<String, u64>,
    /// Agents that were killed or failed.
    pub outages: Vec<Outage>,
    /// Free-running runs (`--realtime`): pacing, missing estimates, latencies (raw samples,
    /// summarized in `summary.json`).
    #[serde(skip)]
    pub free_running: Option<FreeRunOutcome>,
}

/// What the world measured in a free-running (`--realtime`) run. Latencies are in ms on the
/// host's wall clock (every process of a run shares it): envelope stamp at the sender →
/// receipt at the world.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FreeRunOutcome {
    /// Simulated seconds per wall second.
    pub speedup: f64,
    /// Estimates the world asked for (active batches sent) and those that never came back.
    pub estimates_expected: usize,
    pub estimates_missing: usize,
    /// Ticks the world sent more than one tick period late (the machine could not keep pace).
    pub ticks_behind: usize,
    /// Agent → world, one hop: estimates, and summaries (the world subscribes to each agent's
    /// summaries like one more peer).
    pub estimate_ms: Vec<f64>,
    pub summary_ms: Vec<f64>,
    /// World sends a batch → its estimate is back: two hops and one filter step.
    pub sensor_to_estimate_ms: Vec<f64>,
}
