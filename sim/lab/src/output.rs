//! What a run leaves in `--out DIR`: `summary.json`, `errors.csv`, `cdf-<variant>.svg`, `map.svg`.

use crate::exec::{Exec, Kill};
use crate::lost::{LostFigures, pinning_episodes};
use crate::metrics::{ErrorStats, error_stats};
use crate::mode::Mode;
use crate::outcome::{ErrorRow, ModeOutcome, SeedOutcome};
use crate::outcome::{FreeRunOutcome, Outage};
use crate::plots::{ErrorSeries, MapPlot, Track, write_error_cdf_svg, write_map_svg};
use crate::setup::{COMPASS_VARIANTS, RadioFits};
use coloc_filter::{PathLossFit, Variant};
use coloc_world::Scenario;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

#[derive(Debug, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub seed: u64,
    pub runs: u32,
    /// Where the individual and decentralized agents ran: `in-process`, `mem` (threads),
    /// `iceoryx2` or `zenoh` (processes). The centralized filter always runs in-process.
    pub transport: &'static str,
    /// The agent program, perturbations and faults.
    pub exec: ExecSummary,
    pub calibration: CalibrationSummary,
    /// The user→user model, fitted apart from the anchors' (bodies on both ends of the link).
    pub peer_calibration: CalibrationSummary,
    pub results: Vec<ResultEntry>,
    /// The (seed, mode, variant) runs that lost more estimates than `--max-missing` allows.
    pub incomplete: Vec<Incomplete>,
    pub pdr: PdrSummary,
    pub timing: Timing,
}

/// A (seed, mode, variant) run that lost too much to be read as a result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Incomplete {
    pub run: u32,
    pub mode: &'static str,
    pub variant: &'static str,
    /// Ticks of the users' walks without an estimate, and the estimates scored.
    pub estimates_missing: usize,
    pub estimates_scored: usize,
    /// Agents that were lost and never restarted.
    pub agents_lost: usize,
}

impl std::fmt::Display for Incomplete {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let total = self.estimates_missing + self.estimates_scored;
        write!(
            f,
            "run {} {} {}: {} of {} estimates missing ({:.1} %), {} agents lost for good",
            self.run,
            self.mode,
            self.variant,
            self.estimates_missing,
            total,
            100.0 * self.estimates_missing as f64 / total.max(1) as f64,
            self.agents_lost
        )
    }
}

/// The runs of `outcomes` missing more than `max_fraction` of their estimates.
pub fn incomplete(outcomes: &[SeedOutcome], max_fraction: f64) -> Vec<Incomplete> {
    outcomes
        .iter()
        .flat_map(|s| s.outcomes.iter().map(move |o| (s.run, o)))
        .filter_map(|(run, o)| {
            let outages = o.transport.as_ref().map_or(&[][..], |t| &t.outages[..]);
            // Free-running, the world also counts the estimates it asked for that never came.
            let late = o
                .transport
                .as_ref()
                .and_then(|t| t.free_running.as_ref())
                .map_or(0, |f| f.estimates_missing);
            let missing: usize = outages.iter().map(|x| x.ticks_without_estimate).sum::<usize>() + late;
            let scored = o.rows.len();
            let fraction = missing as f64 / (missing + scored).max(1) as f64;
            (fraction > max_fraction).then(|| Incomplete {
                run,
                mode: o.mode.name(),
                variant: o.variant.name(),
                estimates_missing: missing,
                estimates_scored: scored,
                agents_lost: outages.iter().filter(|x| x.restarted_at_s.is_none()).count(),
            })
        })
        .collect()
}

#[derive(Debug, Serialize)]
pub struct ExecSummary {
    /// The program started per agent (process transports).
    pub agent_program: Option<String>,
    /// `--loss`: probability that a peer summary is dropped.
    pub loss: f64,
    /// `--delay-ms`, and what it is in lockstep: whole ticks of extra delay.
    pub delay_ms: f64,
    pub delay_ticks: u32,
    /// `--kill`, `--restart-after`.
    pub kills: Vec<Kill>,
    pub restart_after_s: Option<f64>,
    /// `--realtime`: free-running at this speedup (`null`: lockstep).
    pub realtime_speedup: Option<f64>,
    /// `--zenoh-agents` (what `auto` chooses depends on the agents: see `ZENOH_CLIENTS_FROM`).
    pub zenoh_agents: crate::ZenohAgents,
}

impl ExecSummary {
    pub fn new(exec: &Exec, tick_s: f64) -> Self {
        ExecSummary {
            agent_program: exec
                .transport
                .uses_processes()
                .then(|| exec.program.as_ref().map(|p| p.describe()))
                .flatten(),
            loss: exec.perturb.loss,
            delay_ms: exec.perturb.delay_ms,
            delay_ticks: exec.perturb.delay_ticks(tick_s),
            kills: exec.kills.clone(),
            restart_after_s: exec.restart_after_s,
            realtime_speedup: exec.realtime,
            zenoh_agents: exec.zenoh_agents,
        }
    }
}

/// Bytes per agent per second of simulated time, by message kind (envelopes included).
#[derive(Debug, Serialize, Default, Clone, Copy)]
pub struct KindBytes {
    /// World → agent sensor batches.
    pub sensors: f64,
    /// Agent → peers belief summaries (and start-up pings).
    pub belief: f64,
    /// Agent → world estimates.
    pub estimate: f64,
    /// Agent → world control (Hello, Done per tick, Bye).
    pub control: f64,
}

/// What the transport did, over all runs of one (mode, variant).
#[derive(Debug, Serialize)]
pub struct TransportEntry {
    /// Wall time of these runs (start-up to shutdown), summed.
    pub wall_s: f64,
    /// Mean over the agents whose counts are complete (not killed).
    pub bytes_per_agent_per_s: KindBytes,
    /// Peer summaries an agent took per second, and the bytes of its belief topics (summaries
    /// and start-up pings), means over the complete agents.
    pub summaries_received_per_agent_per_s: f64,
    pub belief_bytes_received_per_agent_per_s: f64,
    /// Mean peak resident memory of an agent process (its own `VmHWM`), MB, over the agents
    /// that reported one (`null`: none did; agents sharing one process, as over `mem`, report
    /// that process's).
    pub peak_resident_mb_per_agent: Option<f64>,
    /// Agents the world marked lost at a barrier timeout (0 in a healthy run).
    pub barrier_timeouts: usize,
    /// Batches sent again after a pause (an agent's or the world's; 0 in a healthy run).
    pub batches_resent: u64,
    /// Times an agent marked a peer lost.
    pub peers_marked_lost: u64,
    /// Messages the transport reported lost; messages rejected (bad bytes, wrong kind).
    pub transport_dropped: u64,
    pub rejected_messages: u64,
    /// What the world itself and the agents refused, by reason (together: `rejected_messages`).
    pub world_rejected_by_reason: std::collections::BTreeMap<String, u64>,
    pub agents_rejected_by_reason: std::collections::BTreeMap<String, u64>,
    /// Every outage (killed or failed agent), with the run it happened in.
    pub outages: Vec<OutageEntry>,
    /// Free-running runs (`--realtime`) only.
    pub free_running: Option<FreeRunEntry>,
}

/// Pacing and message latency of free-running runs, pooled over the runs of one entry.
#[derive(Debug, Serialize)]
pub struct FreeRunEntry {
    /// Simulated seconds per wall second.
    pub speedup: f64,
    pub estimates_expected: usize,
    /// Active batches whose estimate never came back.
    pub estimates_missing: usize,
    /// Ticks with a batch sent more than a tick period after its time.
    pub ticks_behind: usize,
    /// Agent → subscriber, one hop, on the host clock: summaries (as a peer gets them) and
    /// estimates (`null` without summaries, in `individual`).
    pub summary_latency_ms: Option<Percentiles>,
    pub estimate_latency_ms: Option<Percentiles>,
    /// World sends a batch → its estimate back: two hops and one filter step.
    pub sensor_to_estimate_ms: Option<Percentiles>,
}

#[derive(Debug, Serialize, Clone, Copy)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub samples: usize,
}

impl Percentiles {
    /// `None` for no samples.
    pub fn of(v: &[f64]) -> Option<Self> {
        let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
        Some(Percentiles {
            p50: q(0.5),
            p99: q(0.99),
            max: v[v.len() - 1],
            samples: v.len(),
        })
    }
}

fn free_run_entry(runs: &[&FreeRunOutcome]) -> Option<FreeRunEntry> {
    let first = runs.first()?;
    let pool =
        |f: fn(&FreeRunOutcome) -> &Vec<f64>| -> Vec<f64> { runs.iter().flat_map(|r| f(r).iter().copied()).collect() };
    Some(FreeRunEntry {
        speedup: first.speedup,
        estimates_expected: runs.iter().map(|r| r.estimates_expected).sum(),
        estimates_missing: runs.iter().map(|r| r.estimates_missing).sum(),
        ticks_behind: runs.iter().map(|r| r.ticks_behind).sum(),
        summary_latency_ms: Percentiles::of(&pool(|r| &r.summary_ms)),
        estimate_latency_ms: Percentiles::of(&pool(|r| &r.estimate_ms)),
        sensor_to_estimate_ms: Percentiles::of(&pool(|r| &r.sensor_to_estimate_ms)),
    })
}

#[derive(Debug, Serialize)]
pub struct OutageEntry {
    pub run: u32,
    #[serde(flatten)]
    pub outage: Outage,
}

#[derive(Debug, Serialize)]
pub struct CalibrationSummary {
    pub p0_dbm: f64,
    pub exponent: f64,
    pub sigma_db: f64,
    pub pairs: usize,
    /// Anchor links, with the filter's RSS coherence on: the share of the shadowing that
    /// persists as that coherence says, measured on the walk (`setup::Persistence`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub persistent_share: Option<f64>,
    /// With `filter.heading_bias_calibrated`: the compass-bias σ (rad) each PDR variant's
    /// front-end showed on the walk, the prior its filter then takes (`setup::RadioFits`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub compass_bias_sigma_rad: Option<std::collections::BTreeMap<&'static str, f64>>,
}

#[derive(Debug, Serialize)]
pub struct ResultEntry {
    pub mode: &'static str,
    pub variant: &'static str,
    pub p50_m: f64,
    pub p90_m: f64,
    pub rmse_m: f64,
    pub samples: usize,
    /// Posterior Cramér–Rao bound (root of the trace) averaged over the scored ticks; it ignores
    /// walls, so `pdr-map` can beat it.
    pub crlb_m: f64,
    /// `rmse_m / crlb_m`.
    pub crlb_ratio: f64,
    /// Fraction of estimates whose true position lies inside the filter's own 90 % credible
    /// disk (around the estimate, from the particles): about 0.9 for a consistent filter.
    pub coverage90: f64,
    /// Time inside the filters per tick, all users together (milliseconds, wall clock on the
    /// worker thread), and the particles they hold together.
    pub cpu_ms_per_tick: f64,
    pub particles_total: usize,
    /// Decentralized only: summary bytes each agent sends per second, and per summary.
    pub summary_bytes_per_agent_per_s: Option<f64>,
    pub summary_bytes_mean: Option<f64>,
    /// Peer readings fused (against a summary, or inside the joint particle).
    pub peer_updates: usize,
    /// Readings of worn tags that were not used (every one of them in `individual`).
    pub unused_readings: usize,
    /// Peer summaries dropped by `--loss` on delivery (over all receivers).
    pub summaries_lost: u64,
    /// Agents over a transport: traffic, timeouts, outages (`null` in-process).
    pub transport: Option<TransportEntry>,
    /// Each seed's own median and 90th percentile: the spread across seeds, and what paired
    /// comparisons are made of.
    pub p50_m_per_run: Vec<f64>,
    pub p90_m_per_run: Vec<f64>,
    pub recoveries: usize,
    pub rejected_samples: usize,
    /// Estimates that were NaN or infinite (left out of the statistics; should be 0).
    pub non_finite_estimates: usize,
    /// How lost the filter got (see `lost.rs`).
    pub lost: LostFigures,
    /// Decentralized only: episodes of ≥ 30 s more than 10 m off while the individual filter of
    /// the same user, seed and variant was within 5 m (`null` without an individual run).
    pub pinning_episodes: Option<usize>,
}

#[derive(Debug, Serialize)]
pub struct PdrSummary {
    /// Steps walked by all users over all runs, and steps the detector found (per variant run).
    pub steps_true: usize,
    pub steps_detected: usize,
}

#[derive(Debug, Serialize)]
pub struct Timing {
    pub wall_s: f64,
    pub simulated_s: f64,
    pub realtime_factor: f64,
    pub threads: usize,
    /// Of `wall_s`, summed over the seeds: simulating the worlds, computing the bounds, and
    /// running the modes (the rest: calibration and writing the outputs).
    pub world_s: f64,
    pub bound_s: f64,
    pub modes_s: f64,
}

pub fn results(outcomes: &[SeedOutcome], modes: &[Mode], variants: &[Variant], sc: &Scenario) -> Vec<ResultEntry> {
    let mut entries = Vec::new();
    for &v in variants {
        for &m in modes {
            let per_run: Vec<&ModeOutcome> = outcomes
                .iter()
                .filter_map(|o| o.outcomes.iter().find(|x| x.variant == v && x.mode == m))
                .collect();
            let runs: Vec<u32> = outcomes
                .iter()
                .filter(|o| o.outcomes.iter().any(|x| x.variant == v && x.mode == m))
                .map(|o| o.run)
                .collect();
            entries.push(entry(m, v, &per_run, &runs, sc));
        }
        // Pinning compares the decentralized agents with the individual ones of the same seeds.
        let rows = |m: Mode| -> Vec<&ErrorRow> {
            outcomes
                .iter()
                .flat_map(|o| o.outcomes.iter().filter(|x| x.variant == v && x.mode == m))
                .flat_map(|x| x.rows.iter())
                .collect()
        };
        if modes.contains(&Mode::Individual)
            && let Some(e) = entries
                .iter_mut()
                .find(|e| e.variant == v.name() && e.mode == Mode::Decentralized.name())
        {
            e.pinning_episodes = Some(pinning_episodes(
                &rows(Mode::Decentralized),
                &rows(Mode::Individual),
                sc.run.tick_s,
            ));
        }
    }
    entries
}

fn transport_entry(per_run: &[&ModeOutcome], runs: &[u32], duration_s: f64) -> Option<TransportEntry> {
    let mut any = false;
    let mut e = TransportEntry {
        wall_s: 0.0,
        bytes_per_agent_per_s: KindBytes::default(),
        peak_resident_mb_per_agent: None,
        summaries_received_per_agent_per_s: 0.0,
        belief_bytes_received_per_agent_per_s: 0.0,
        barrier_timeouts: 0,
        batches_resent: 0,
        peers_marked_lost: 0,
        transport_dropped: 0,
        rejected_messages: 0,
        world_rejected_by_reason: std::collections::BTreeMap::new(),
        agents_rejected_by_reason: std::collections::BTreeMap::new(),
        outages: Vec::new(),
        free_running: None,
    };
    let mut agents = 0usize;
    let mut resident_kb = Vec::new();
    let free: Vec<&FreeRunOutcome> = per_run
        .iter()
        .filter_map(|o| o.transport.as_ref()?.free_running.as_ref())
        .collect();
    e.free_running = free_run_entry(&free);
    for (o, &run) in per_run.iter().zip(runs) {
        let Some(t) = &o.transport else { continue };
        any = true;
        e.wall_s += t.wall_s;
        e.barrier_timeouts += t.barrier_timeouts;
        e.batches_resent += t.batches_resent;
        e.peers_marked_lost += t.peers_marked_lost;
        e.transport_dropped += t.transport_dropped;
        e.rejected_messages += t.rejected_messages;
        let sum = |into: &mut std::collections::BTreeMap<String, u64>,
                   from: &std::collections::BTreeMap<String, u64>| {
            coloc_proto::add_counts(into, from.iter().map(|(r, &n)| (r, n)));
        };
        sum(&mut e.world_rejected_by_reason, &t.world_rejected_by_reason);
        sum(&mut e.agents_rejected_by_reason, &t.agents_rejected_by_reason);
        for b in t.bytes.iter().filter(|b| b.complete) {
            agents += 1;
            let k = &mut e.bytes_per_agent_per_s;
            k.sensors += b.sensors as f64;
            k.belief += b.belief as f64;
            k.estimate += b.estimate as f64;
            k.control += b.control as f64;
            e.summaries_received_per_agent_per_s += b.summaries_received as f64;
            e.belief_bytes_received_per_agent_per_s += b.belief_bytes_received as f64;
            if b.peak_resident_kb > 0 {
                resident_kb.push(b.peak_resident_kb as f64);
            }
        }
        e.outages.extend(t.outages.iter().map(|outage| OutageEntry {
            run,
            outage: outage.clone(),
        }));
    }
    e.peak_resident_mb_per_agent =
        (!resident_kb.is_empty()).then(|| resident_kb.iter().sum::<f64>() / resident_kb.len() as f64 / 1024.0);
    let scale = 1.0 / (agents.max(1) as f64 * duration_s);
    let k = &mut e.bytes_per_agent_per_s;
    k.sensors *= scale;
    k.belief *= scale;
    k.estimate *= scale;
    k.control *= scale;
    e.summaries_received_per_agent_per_s *= scale;
    e.belief_bytes_received_per_agent_per_s *= scale;
    any.then_some(e)
}

fn entry(mode: Mode, variant: Variant, per_run: &[&ModeOutcome], runs: &[u32], sc: &Scenario) -> ResultEntry {
    let tick_s = sc.run.tick_s;
    let rows = || per_run.iter().flat_map(|o| o.rows.iter());
    let all: Vec<f64> = rows().map(|r| r.error_m).collect();
    let stats = error_stats(&all);
    let crlb_m = per_run.iter().map(|o| o.crlb_sum_m).sum::<f64>() / all.len() as f64;
    let covered = rows().filter(|r| r.error_m <= r.credible90_m).count();
    let run_stats: Vec<ErrorStats> = per_run
        .iter()
        .map(|o| error_stats(&o.rows.iter().map(|r| r.error_m).collect::<Vec<_>>()))
        .collect();
    let sum = |f: fn(&ModeOutcome) -> usize| per_run.iter().map(|o| f(o)).sum::<usize>();
    let ticks = sum(|o| o.ticks);
    let sent = sum(|o| o.summaries_sent);
    let bytes = sum(|o| o.summary_bytes) as f64;
    ResultEntry {
        mode: mode.name(),
        variant: variant.name(),
        p50_m: stats.p50_m,
        p90_m: stats.p90_m,
        rmse_m: stats.rmse_m,
        samples: stats.samples,
        crlb_m,
        crlb_ratio: stats.rmse_m / crlb_m,
        coverage90: covered as f64 / all.len() as f64,
        cpu_ms_per_tick: 1e3 * per_run.iter().map(|o| o.filter_s).sum::<f64>() / ticks as f64,
        particles_total: per_run.first().map_or(0, |o| o.particles_total),
        // One summary per agent per tick it is present.
        summary_bytes_per_agent_per_s: (mode == Mode::Decentralized).then(|| bytes / (sent as f64 * tick_s)),
        summary_bytes_mean: (mode == Mode::Decentralized).then(|| bytes / sent as f64),
        p50_m_per_run: run_stats.iter().map(|r| r.p50_m).collect(),
        p90_m_per_run: run_stats.iter().map(|r| r.p90_m).collect(),
        recoveries: sum(|o| o.recoveries),
        rejected_samples: sum(|o| o.rejected_samples),
        peer_updates: sum(|o| o.peer_updates),
        unused_readings: sum(|o| o.unused_readings),
        summaries_lost: per_run.iter().map(|o| o.summaries_lost).sum(),
        transport: transport_entry(per_run, runs, sc.run.duration_s),
        non_finite_estimates: all.len() - stats.samples,
        lost: LostFigures::of(&rows().collect::<Vec<_>>()),
        pinning_episodes: None,
    }
}

pub fn calibration_summaries(fits: &RadioFits) -> (CalibrationSummary, CalibrationSummary) {
    (
        CalibrationSummary {
            persistent_share: fits.persistence.map(|p| p.share),
            compass_bias_sigma_rad: fits
                .compass_bias_sigma_rad
                .map(|b| COMPASS_VARIANTS.iter().map(|v| v.name()).zip(b).collect()),
            ..calibration_summary(&fits.anchor)
        },
        calibration_summary(&fits.peer),
    )
}

fn calibration_summary(fit: &PathLossFit) -> CalibrationSummary {
    CalibrationSummary {
        p0_dbm: fit.model.p0_dbm,
        exponent: fit.model.exponent,
        sigma_db: fit.model.sigma_db,
        pairs: fit.pairs,
        persistent_share: None,
        compass_bias_sigma_rad: None,
    }
}

/// The paper-style table (median / 90th percentile per mode), then the details of every entry.
pub fn table(entries: &[ResultEntry]) -> String {
    let mut s = String::new();
    let mut modes: Vec<&str> = Vec::new();
    let mut variants: Vec<&str> = Vec::new();
    for e in entries {
        if !modes.contains(&e.mode) {
            modes.push(e.mode);
        }
        if !variants.contains(&e.variant) {
            variants.push(e.variant);
        }
    }
    let _ = write!(s, "{:<13}", "p50 / p90 [m]");
    for m in &modes {
        let _ = write!(s, " {m:>15}");
    }
    s.push('\n');
    for v in &variants {
        let _ = write!(s, "{v:<13}");
        for m in &modes {
            match entries.iter().find(|e| e.mode == *m && e.variant == *v) {
                Some(e) => {
                    let _ = write!(s, " {:>15}", format!("{:.2} / {:.2}", e.p50_m, e.p90_m));
                }
                None => {
                    let _ = write!(s, " {:>15}", "-");
                }
            }
        }
        s.push('\n');
    }
    s.push('\n');
    let _ = writeln!(
        s,
        "{:<13} {:<9} {:>8} {:>8} {:>8} {:>8} {:>6} {:>6} {:>8} {:>9} {:>8}",
        "mode",
        "variant",
        "p50 [m]",
        "p90 [m]",
        "rmse [m]",
        "crlb [m]",
        "ratio",
        "cov90",
        "ms/tick",
        "particles",
        "B/agent/s"
    );
    for e in entries {
        let bytes = e
            .summary_bytes_per_agent_per_s
            .map_or("-".to_string(), |b| format!("{b:.0}"));
        let _ = writeln!(
            s,
            "{:<13} {:<9} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>6.2} {:>6.3} {:>8.2} {:>9} {:>8}",
            e.mode,
            e.variant,
            e.p50_m,
            e.p90_m,
            e.rmse_m,
            e.crlb_m,
            e.crlb_ratio,
            e.coverage90,
            e.cpu_ms_per_tick,
            e.particles_total,
            bytes
        );
    }
    s.push_str(&lost_table(entries));
    s
}

/// How lost each entry got: a second block of the table.
fn lost_table(entries: &[ResultEntry]) -> String {
    let mut s = String::new();
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "{:<13} {:<9} {:>8} {:>8} {:>10} {:>10} {:>9} {:>13} {:>13}",
        "mode", "variant", ">5 m off", "cov90>5m", "rms ratio", "after 60s", "pinnings", "Δp50 vs ind", "Δp90 vs ind"
    );
    for e in entries {
        let l = &e.lost;
        let pin = e.pinning_episodes.map_or("-".to_string(), |p| p.to_string());
        let individual = entries
            .iter()
            .find(|i| i.variant == e.variant && i.mode == Mode::Individual.name() && e.mode != i.mode);
        let vs = |per_run: fn(&ResultEntry) -> &[f64]| {
            individual
                .and_then(|i| paired_difference(per_run(i), per_run(e)))
                .map_or("-".to_string(), |(d, se)| format!("{d:+.2}±{:.2}", 2.0 * se))
        };
        let _ = writeln!(
            s,
            "{:<13} {:<9} {:>8.3} {:>8.3} {:>10.2} {:>10.2} {:>9} {:>13} {:>13}",
            e.mode,
            e.variant,
            l.off5_fraction,
            l.coverage90_off5,
            l.crlb_ratio_rms,
            l.crlb_ratio_rms_after_startup,
            pin,
            vs(|e| &e.p50_m_per_run),
            vs(|e| &e.p90_m_per_run)
        );
    }
    s
}

/// The mean of `b − a` over paired seeds and its standard error (`None` under two seeds): a
/// difference within two standard errors is a tie.
pub fn paired_difference(a: &[f64], b: &[f64]) -> Option<(f64, f64)> {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| y - x).collect();
    if d.len() < 2 || a.len() != b.len() {
        return None;
    }
    let n = d.len() as f64;
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    Some((mean, (var / n).sqrt()))
}

/// Free-running runs: message latency and pacing per entry (empty for lockstep runs).
pub fn latency_table(entries: &[ResultEntry]) -> String {
    let rows: Vec<(&ResultEntry, &FreeRunEntry)> = entries
        .iter()
        .filter_map(|e| Some((e, e.transport.as_ref()?.free_running.as_ref()?)))
        .collect();
    let mut s = String::new();
    let Some((_, first)) = rows.first() else {
        return s;
    };
    let _ = writeln!(
        s,
        "\nfree-running at {}x real time; latency p50 / p99 [ms]",
        first.speedup
    );
    let _ = writeln!(
        s,
        "{:<13} {:<9} {:>17} {:>17} {:>17} {:>9} {:>7}",
        "mode", "variant", "summary", "estimate", "sensor→estimate", "missing", "behind"
    );
    let pct = |p: Option<Percentiles>| p.map_or("-".to_string(), |p| format!("{:.3} / {:.3}", p.p50, p.p99));
    for (e, f) in rows {
        let _ = writeln!(
            s,
            "{:<13} {:<9} {:>17} {:>17} {:>17} {:>9} {:>7}",
            e.mode,
            e.variant,
            pct(f.summary_latency_ms),
            pct(f.estimate_latency_ms),
            pct(f.sensor_to_estimate_ms),
            format!("{}/{}", f.estimates_missing, f.estimates_expected),
            f.ticks_behind
        );
    }
    s
}

pub fn errors_csv(rows: impl Iterator<Item = ErrorRow>) -> String {
    let mut s = String::from("run,mode,user,variant,t_s,true_x_m,true_y_m,est_x_m,est_y_m,error_m,credible90_m\n");
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
            r.run,
            r.mode.name(),
            r.user.0,
            r.variant.name(),
            r.t_s,
            r.true_m[0],
            r.true_m[1],
            r.estimate_m[0],
            r.estimate_m[1],
            r.error_m,
            r.credible90_m
        );
    }
    s
}

/// Per variant, the error CDF of every mode (`cdf-<variant>.svg`), and on the map the first run's
/// tracks of the last (mode, variant) run.
pub fn write_plots(
    dir: &Path,
    sc: &Scenario,
    outcomes: &[SeedOutcome],
    modes: &[Mode],
    variants: &[Variant],
) -> Result<(), crate::plots::PlotError> {
    for &v in variants {
        let errors: Vec<(&str, Vec<f64>)> = modes
            .iter()
            .map(|&m| {
                let e = outcomes
                    .iter()
                    .flat_map(|o| o.outcomes.iter().filter(|x| x.variant == v && x.mode == m))
                    .flat_map(|o| o.rows.iter().map(|r| r.error_m))
                    .collect();
                (m.name(), e)
            })
            .collect();
        let series: Vec<ErrorSeries<'_>> = errors
            .iter()
            .map(|(l, e)| ErrorSeries { label: l, errors_m: e })
            .collect();
        write_error_cdf_svg(
            &dir.join(format!("cdf-{}.svg", v.name())),
            &format!("{}: error CDF, {}", sc.name, v.name()),
            &series,
        )?;
    }

    let walls = sc.walls_m();
    let anchor_labels: Vec<String> = sc.anchors.iter().map(|a| format!("A{}", a.tag)).collect();
    let anchors: Vec<(&str, [f64; 2])> = sc
        .anchors
        .iter()
        .zip(&anchor_labels)
        .map(|(a, l)| (l.as_str(), a.position_m))
        .collect();
    let Some(first) = outcomes.first() else { return Ok(()) };
    let Some(shown) = first.outcomes.last() else {
        return Ok(());
    };
    let label = format!("{} {}", shown.mode.name(), shown.variant.name());
    let mut truth: Vec<(String, Vec<[f64; 2]>)> = Vec::new();
    let mut est: Vec<(String, Vec<[f64; 2]>)> = Vec::new();
    for u in &sc.users {
        let rows = shown.rows.iter().filter(|r| r.user.0 == u.id);
        truth.push((format!("user {} true", u.id), rows.clone().map(|r| r.true_m).collect()));
        est.push((format!("user {} {label}", u.id), rows.map(|r| r.estimate_m).collect()));
    }
    let t: Vec<Track<'_>> = truth.iter().map(|(l, p)| Track { label: l, points_m: p }).collect();
    let e: Vec<Track<'_>> = est.iter().map(|(l, p)| Track { label: l, points_m: p }).collect();
    let title = format!("{}: run 0, true (solid) and {label} estimate (dashed)", sc.name);
    write_map_svg(
        &dir.join("map.svg"),
        &MapPlot {
            title: &title,
            walls_m: &walls,
            anchors_m: &anchors,
            true_tracks: &t,
            estimated_tracks: &e,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_paired_difference_is_the_mean_of_the_seed_differences_with_its_standard_error() {
        let (d, se) = paired_difference(&[2.0, 3.0, 4.0], &[1.5, 2.7, 3.3]).expect("three seeds");
        // Differences −0.5, −0.3, −0.7: mean −0.5, sd 0.2, SE 0.2/√3.
        assert!(
            (d + 0.5).abs() < 1e-12 && (se - 0.2 / 3f64.sqrt()).abs() < 1e-12,
            "{d} {se}"
        );
        assert_eq!(paired_difference(&[1.0], &[2.0]), None, "one seed has no spread");
        assert_eq!(paired_difference(&[1.0, 2.0], &[2.0]), None, "seeds must pair");
    }
}
