//! The runs in this process: the individual or decentralized agents as one [`Group`], and the
//! centralized filter.

use crate::job::Job;
use crate::mode::Mode;
use crate::outcome::ModeOutcome;
use crate::setup::{agent_configs, delivery};
use crate::shares::in_shares;
use coloc_agent::estimate_report;
use coloc_filter::{
    AgentOutput, AgentStep, CentralConfig, CentralFilter, CentralResampling, ConfigError, FilterConfig, Group, stream,
};
use coloc_proto::{Message, encoded_len};
use coloc_types::{BeliefSummary, SensorBatch};
use std::sync::Arc;
use std::time::Instant;

/// Bytes of a summary as one envelope on the wire.
fn summary_wire_bytes(s: &BeliefSummary) -> usize {
    // Encoding a well-formed summary cannot fail; 0 would show up at once in the byte figures.
    encoded_len(&Message::Belief(s.clone())).unwrap_or(0)
}

/// The individual agents, or the decentralized ones, in this process: a [`Group`] stepped
/// tick by tick, each agent fusing its peers' summaries of the previous tick through the same
/// inbox rule as the agent processes.
pub(crate) fn run_agents(job: &Job<'_>) -> Result<ModeOutcome, ConfigError> {
    let (setup, world, mode) = (job.setup, job.world, job.mode);
    let configs = agent_configs(setup, world, mode, job.variant, job.seed);
    let mut out = ModeOutcome::new(mode, job.variant);
    out.particles_total = setup.sc.filter.particles * configs.len();
    let mut group = Group::new(configs, delivery(setup, job.seed))?;
    for (k, tick) in job.grid.ticks.iter().enumerate() {
        let now_ns = tick.now_ns();
        let batches = job.grid.batches(world, tick);
        let refs: Vec<Option<&SensorBatch>> = batches.iter().map(Option::as_ref).collect();
        let mut busy_s = 0.0;
        let outputs = group.step_with(now_ns, &refs, |steps| {
            on_threads(steps, job.setup.agent_threads, &mut busy_s)
        });
        out.filter_s += busy_s;
        for (i, o) in outputs.iter().enumerate() {
            let Some(o) = o else { continue };
            let rec = &world.users[i];
            let summary_bytes = if mode == Mode::Decentralized {
                summary_wire_bytes(&o.summary)
            } else {
                0
            };
            // The group's time is counted once above, not per agent; what it delivered to each
            // agent stays inside it (nothing replays an in-process run).
            let report = estimate_report(rec.user, o, &[], summary_bytes, 0);
            out.add_report(&report, job.run, rec, tick.t_s, job.bound[i][k]);
        }
        out.ticks += 1;
    }
    out.summaries_lost = group.summaries_lost();
    Ok(out)
}

/// Runs the agents' `steps` on up to `threads` threads, the outputs in order; `busy_s` gets the
/// seconds each thread spent, summed (the CPU the filters took).
fn on_threads(steps: Vec<AgentStep<'_>>, threads: usize, busy_s: &mut f64) -> Vec<AgentOutput> {
    let timed = in_shares(steps, threads, |steps| {
        let started = Instant::now();
        let outs: Vec<AgentOutput> = steps.into_iter().map(AgentStep::run).collect();
        (outs, started.elapsed().as_secs_f64())
    });
    let mut outs = Vec::new();
    for (o, secs) in timed {
        outs.extend(o);
        *busy_s += secs;
    }
    outs
}

/// The paper's centralized filter over every user, in this process.
pub(crate) fn run_centralized(job: &Job<'_>) -> Result<ModeOutcome, ConfigError> {
    let (setup, world, variant) = (job.setup, job.world, job.variant);
    let sc = setup.sc;
    let (particles, resampling) = match job.mode {
        Mode::Reference => (sc.reference_particles(), CentralResampling::Joint),
        _ => (
            sc.run.centralized_particles.unwrap_or(sc.filter.particles),
            sc.run.centralized_resampling,
        ),
    };
    let cfg = CentralConfig {
        variant,
        filter: FilterConfig {
            particles,
            ..setup.filter(variant)
        },
        anchor_path_loss: setup.radio.anchor.model,
        peer_path_loss: setup.radio.peer.model,
        anchors: sc.anchor_positions(),
        user_tags: world.users.iter().map(|u| u.tag).collect(),
        map: Arc::clone(&setup.map),
        magnetic_north_map_rad: sc.floor.magnetic_north_rad,
        resampling,
        rss_floor_dbm: setup.radio.floor_dbm,
    };
    let mut filter = CentralFilter::new(cfg, stream(job.seed, "central", variant as u64))?;
    let mut out = ModeOutcome::new(job.mode, variant);
    out.particles_total = match resampling {
        CentralResampling::Joint => particles,
        CentralResampling::PerUser => particles * world.users.len(),
    };
    for (k, tick) in job.grid.ticks.iter().enumerate() {
        let now_ns = tick.now_ns();
        let inputs = job.grid.batches(world, tick);
        let refs: Vec<Option<&SensorBatch>> = inputs.iter().map(Option::as_ref).collect();
        let started = Instant::now();
        let outs = filter.step(now_ns, &refs);
        out.filter_s += started.elapsed().as_secs_f64();
        out.ticks += 1;
        for (i, o) in outs.iter().enumerate() {
            let Some(o) = o else { continue };
            out.steps_detected += o.steps as usize;
            out.rejected_samples += o.rejected_samples as usize;
            out.peer_updates += o.peer_updates as usize;
            let estimate_m = o.belief.clusters.first().map_or([0.0, 0.0], |c| c.mean_m);
            out.score(
                job.run,
                &world.users[i],
                tick.t_s,
                estimate_m,
                o.belief.credible90_m,
                job.bound[i][k],
            );
        }
    }
    out.recoveries = filter.reseeds();
    Ok(out)
}
