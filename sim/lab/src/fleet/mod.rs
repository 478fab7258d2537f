//! The agents as a fleet: the world in this process drives one agent per user over a
//! transport, in lockstep (or free-running with `--realtime`).
//!
//! - `--transport iceoryx2` (the default of `coloc-sim run`) or `zenoh`: one `coloc-agent`
//!   process per user ([`crate::AgentProgram`]); `mem`: the same agent loop
//!   ([`coloc_agent::run_node`]) on one thread per user, over the in-process bus;
//!   `in-process`: no transport at all (a [`coloc_filter::Group`]). The centralized filter
//!   always runs in this process.
//! - **Protocol** (see the `coloc_agent` runtime for the agent's side): the world creates
//!   its ports, starts the agents, waits for every agent's `Hello` (sent once the agent has
//!   heard every peer; [`startup`]), then per tick k sends every live agent its batch (`active:
//!   false` before the user's start), and waits until each has sent `Done{k}` and, if active,
//!   its estimate for k ([`lockstep`]). The agents' own barrier (each waits for its peers'
//!   summaries of tick k − 1) makes the results byte-identical to the in-process runner for
//!   every transport.
//! - **Faults**: `--kill AGENT@T` SIGKILLs the agent's process before the first tick starting
//!   at or after T s; the world notices at that tick's barrier (the process exited, or
//!   `barrier_timeout` passed) and marks the agent lost: it gets no more batches and its
//!   outage is recorded ([`crate::Outage`]). Its peers notice at their own barrier (publisher gone,
//!   or `peer_timeout`) and stop waiting for it; their filters drop its last summary once it
//!   is older than `filter.peer_max_age_s`. `--restart-after S` starts a new process S
//!   simulated seconds after the kill, with `--rejoin`: it says `Hello` once it hears its live
//!   peers, gets batches from the next tick on, and starts a fresh filter.
//! - **Perturbations** (`--loss P`, `--delay-ms D`): applied on delivery by the receiving
//!   agent's [`coloc_filter::Inbox`], identically in-process. In lockstep a delay becomes
//!   whole ticks: `ceil(D / tick)` extra ticks (the summary of tick k − 1 − that many is fused
//!   at tick k).
//! - **No agent outlives the world**: the agents are held by a guard that SIGKILLs and reaps
//!   them when dropped (normal end, error, panic). On Ctrl-C the terminal signals the whole
//!   process group, agents included. If the world is killed alone (SIGKILL), every agent
//!   leaves within about a second: a lockstep agent process checks that its parent (the world)
//!   lives, a free-running one or a thread that the world's control topic still has a
//!   publisher (and every agent gives up after 60 s of silence in any case). iceoryx2
//!   resources of dead processes are removed when a transport starts and again when a run
//!   ends ([`shutdown`]).
//! - **Pauses** (a process stopped and continued): the barrier does not count time the world
//!   itself did not run; an agent late for its next batch says `Hello` again, and the world
//!   sends the batch it waits for again and gives that agent its barrier timeout afresh, once
//!   a tick ([`lockstep`]). A world paused past zenoh's link lease so changes nothing but the
//!   wall time; an agent paused for less than the barrier timeout stays in the run (its peers
//!   may step without its summaries meanwhile).
//! - **Free-running** (`--realtime SPEEDUP`, [`free_run`]): agents without `--lockstep`; the
//!   world sends each tick's batches at its wall-clock time and records every estimate as it
//!   arrives (and each agent's summaries, through one more subscription, for their latency); a
//!   tick's estimate that never comes back is counted missing. Latencies use the envelope
//!   stamps, which every process of a run takes from the same host clock.
//! - **Time**: every wait and timeout of the world reads [`crate::Exec::clock`], so the logic runs in
//!   unit tests on a manual clock.
//! - **Run ids**: `c<pid>-<n>-r<run>-<mode>-<variant>` (`n` counts the runs of this process),
//!   so concurrent seeds (`--jobs`), concurrent library callers and concurrent simulators never
//!   share a topic or a spec directory.

mod free_run;
mod lockstep;
mod shutdown;
mod slot;
mod spawn;
mod startup;
#[cfg(test)]
mod tests;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use coloc_agent::{AgentSpec, Clock};
use coloc_filter::Agent;
use coloc_proto::{MessageKey, MessagePublisher, MessageSubscriber, NodeStats, Origin, Stream};
use coloc_transport::MAX_DEPTH;

use crate::error::LabError;
use crate::exec::Exec;
use crate::job::Job;
use crate::mode::Mode;
use crate::outcome::{ModeOutcome, Outage};
use crate::setup::{agent_configs, delivery};
use slot::{FreeLog, Slot, State};
use spawn::{Fleet, Spawner, WorldTransport};

/// The wall grid cell of the agents' floor map (the same as the scenario's).
const MAP_CELL_M: f64 = 2.0;

/// Everything one run over a transport holds while it goes through its phases.
struct FleetRun<'a> {
    job: &'a Job<'a>,
    exec: &'a Exec,
    clock: &'a dyn Clock,
    run_id: &'a str,
    specs: Vec<AgentSpec>,
    spawner: Spawner<'a>,
    fleet: Fleet,
    slots: Vec<Slot>,
    world_control: Option<MessagePublisher>,
    outages: Vec<Outage>,
    out: ModeOutcome,
    barrier_timeouts: usize,
    started: Duration,
}

impl FleetRun<'_> {
    /// `COLOC_TRACE=1` prints each phase's time.
    fn phase(&self, what: &str) {
        if std::env::var_os("COLOC_TRACE").is_some() {
            let s = self.clock.now().saturating_sub(self.started).as_secs_f64();
            eprintln!("[{s:8.3} s] {}: {what}", self.run_id);
        }
    }

    /// Records that slot `i` is lost (at the tick ending `t_s`), detected by `detected_by`.
    fn mark_lost(&mut self, i: usize, t_s: f64, detected_by: &'static str) {
        let s = &mut self.slots[i];
        s.state = State::Lost;
        s.estimate = None;
        s.outage = Some(self.outages.len());
        self.outages.push(Outage {
            user: s.user,
            killed_at_s: s.killed_at_s,
            lost_at_s: t_s,
            detected_by,
            restarted_at_s: None,
            rejoined_at_s: None,
            ticks_without_estimate: 0,
        });
    }

    /// Drains every slot's subscriptions.
    fn pump_all(&mut self, now_ns: u64) -> Result<(), LabError> {
        for s in &mut self.slots {
            s.pump(now_ns, self.clock)?;
        }
        Ok(())
    }
}

/// A unique run id within this process too (concurrent seeds, concurrent callers).
fn run_id(exec: &Exec, job: &Job<'_>) -> Result<String, LabError> {
    static RUNS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n_run = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let id = format!(
        "{}-{n_run}-r{}-{}-{}",
        exec.run_prefix,
        job.run,
        job.mode.name(),
        job.variant.name()
    );
    coloc_proto::check_run(&id).map_err(|source| LabError::RunId { id: id.clone(), source })?;
    Ok(id)
}

/// A new folder for the run's agent specs, `$TMPDIR/coloc-<run id>-<random>`: a name nobody
/// can guess ahead, made exclusively (an existing folder or a link in its place is refused, as
/// `mkdtemp` does) and 0700.
fn private_dir(run_id: &str) -> Result<PathBuf, LabError> {
    let random = coloc_proto::random_bytes::<8>().map_err(coloc_proto::ProtoError::Key)?;
    let dir = std::env::temp_dir().join(format!("coloc-{run_id}-{}", coloc_proto::hex(&random)));
    let io = |source| LabError::Io {
        what: "creating (new, private)",
        path: dir.clone(),
        source,
    };
    let mut builder = std::fs::DirBuilder::new();
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
    builder.create(&dir).map_err(io)?;
    Ok(dir)
}

/// The world's ports for the agent of `spec` (and its spec file, for processes).
fn slot_for(
    spec: &AgentSpec,
    wt: &WorldTransport,
    run_id: &str,
    job: &Job<'_>,
    fleet: &Fleet,
    key: &MessageKey,
) -> Result<Slot, LabError> {
    let (t, exec) = (wt.as_dyn(), job.setup.exec);
    let u = spec.user;
    let spec_path = match &fleet.spec_dir {
        Some(d) => {
            let p = d.join(format!("agent-{}.json", u.0));
            spec.write(&p)?;
            Some(p)
        }
        None => None,
    };
    let agent = Origin::Agent(u);
    let stamps_ns: Arc<[u64]> = job.grid.ticks.iter().map(|t| t.now_ns()).collect();
    Ok(Slot {
        user: u,
        spec_path,
        state: State::Starting,
        sensors: MessagePublisher::open(t, run_id, agent, Stream::Sensors, Origin::World, key)?,
        estimates: MessageSubscriber::open(t, run_id, agent, Stream::Estimate, MAX_DEPTH, key)?,
        control: MessageSubscriber::open(t, run_id, agent, Stream::Control, MAX_DEPTH, key)?,
        hello: false,
        recalled: false,
        resent: 0,
        done: None,
        sent_tick: None,
        estimate: None,
        stats: NodeStats::default(),
        byes: 0,
        killed_at_s: None,
        restarted: false,
        outage: None,
        free: exec.realtime.map(|_| FreeLog::new(stamps_ns)),
        beliefs: match (exec.realtime, job.mode) {
            (Some(_), Mode::Decentralized) => Some(MessageSubscriber::open(
                t,
                run_id,
                agent,
                Stream::Belief,
                MAX_DEPTH,
                key,
            )?),
            _ => None,
        },
        unexpected: 0,
    })
}

/// One (seed, mode, variant) of the individual or decentralized agents over a transport:
/// lockstep, or free-running with `--realtime`.
pub(crate) fn run_over_transport(job: &Job<'_>) -> Result<ModeOutcome, LabError> {
    let exec = job.setup.exec;
    let clock = exec.clock.as_ref();
    let started = clock.now();
    let run_id = run_id(exec, job)?;
    let configs = agent_configs(job.setup, job.world, job.mode, job.variant, job.seed);
    for c in &configs {
        Agent::new(c.clone())?;
    }
    let delivery = delivery(job.setup, job.seed);
    let specs: Vec<AgentSpec> = configs
        .iter()
        .map(|c| {
            let peers: Vec<_> = match c.cooperation {
                Some(_) => configs
                    .iter()
                    .filter(|p| p.user != c.user)
                    .map(|p| {
                        (
                            p.user,
                            p.cooperation.as_ref().map(|co| co.tags.clone()).unwrap_or_default(),
                        )
                    })
                    .collect(),
                None => Vec::new(),
            };
            AgentSpec::from_config(c, MAP_CELL_M, delivery, &peers)
        })
        .collect();
    let n = specs.len();
    let wt = WorldTransport::open(exec.transport, n, exec.zenoh_agents.clients(n))?;
    let mut fleet = Fleet {
        handles: (0..n).map(|_| None).collect(),
        spec_dir: None,
    };
    // A key of the run's own, from the OS: only its world and agents can make a message it takes.
    let key = MessageKey::generate().map_err(coloc_proto::ProtoError::Key)?;
    let mut key_file = None;
    if exec.transport.uses_processes() {
        let dir = private_dir(&run_id)?;
        let path = dir.join("run.key");
        fleet.spec_dir = Some(dir);
        key.write(&path).map_err(coloc_proto::ProtoError::Key)?;
        key_file = Some(path);
    }
    let world_control = MessagePublisher::open(
        wt.as_dyn(),
        &run_id,
        Origin::World,
        Stream::Control,
        Origin::World,
        &key,
    )?;
    let slots = specs
        .iter()
        .map(|spec| slot_for(spec, &wt, &run_id, job, &fleet, &key))
        .collect::<Result<Vec<_>, _>>()?;
    let mut out = ModeOutcome::new(job.mode, job.variant);
    out.particles_total = job.setup.sc.filter.particles * n;
    let mut r = FleetRun {
        job,
        exec,
        clock,
        run_id: &run_id,
        specs,
        spawner: Spawner {
            exec,
            run_id: &run_id,
            wt: &wt,
            n,
            key: &key,
            key_file: key_file.as_deref(),
        },
        fleet,
        slots,
        world_control: Some(world_control),
        outages: Vec::new(),
        out,
        barrier_timeouts: 0,
        started,
    };
    r.phase("transport open");
    r.start()?;
    let free_running = match exec.realtime {
        Some(speedup) => Some(r.free_run(speedup)?),
        None => {
            r.lockstep()?;
            None
        }
    };
    r.phase("ticks done");
    let transport = r.shutdown(free_running)?;
    let mut out = r.out;
    out.summaries_lost = transport.summaries_lost;
    out.transport = Some(transport);
    drop(r.slots);
    if let WorldTransport::Iceoryx2(ice) = &wt {
        // Killed agents leave stale shared memory behind: remove it now rather than at the next
        // start.
        ice.cleanup_dead_nodes().map_err(LabError::Cleanup)?;
    }
    drop(r.fleet);
    Ok(out)
}
