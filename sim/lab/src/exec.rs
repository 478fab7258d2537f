//! How the agents of a run are executed: where, by which program, with which faults and
//! perturbations, on which clock.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use coloc_agent::{AgentSpec, Clock, NodeError, NodeOptions, NodeReport, SystemClock};
use coloc_transport::mem::MemTransport;
use coloc_types::UserId;
use serde::Serialize;

/// Where the agents run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TransportChoice {
    /// In this process, no transport (a [`coloc_filter::Group`]).
    InProcess,
    /// One thread per agent over the in-process bus.
    Mem,
    /// One process per agent over iceoryx2 shared memory.
    Iceoryx2,
    /// One process per agent over zenoh (TCP loopback).
    Zenoh,
}

impl TransportChoice {
    /// Every choice.
    pub const ALL: [TransportChoice; 4] = [Self::InProcess, Self::Mem, Self::Iceoryx2, Self::Zenoh];

    /// `in-process`, `mem`, `iceoryx2` or `zenoh`.
    pub fn name(self) -> &'static str {
        match self {
            Self::InProcess => "in-process",
            Self::Mem => "mem",
            Self::Iceoryx2 => "iceoryx2",
            Self::Zenoh => "zenoh",
        }
    }

    /// No transport at all.
    pub fn is_in_process(self) -> bool {
        self == Self::InProcess
    }

    /// Agents are processes.
    pub fn uses_processes(self) -> bool {
        matches!(self, Self::Iceoryx2 | Self::Zenoh)
    }
}

impl std::fmt::Display for TransportChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TransportChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown transport `{s}` (expected in-process, mem, iceoryx2 or zenoh)"))
    }
}

/// How zenoh agent processes link (`--zenoh-agents`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohAgents {
    /// Clients from [`ZENOH_CLIENTS_FROM`] agents on, peers below.
    #[default]
    Auto,
    /// Every agent a peer: zenoh's gossip links each to every other (and to the world).
    Peers,
    /// Every agent a client of the world's session, which routes: one link per agent.
    Clients,
}

/// Where `auto` makes the agents clients. Measured free-running at 1× on the mall (`coloc-sim
/// scale scenarios/mall.toml --users 16,64 --transports zenoh --modes decentralized --realtime
/// --duration-s 60 --zenoh-agents peers`, then `clients`): p99 estimate latency 1.6 / 11.6 ms as
/// peers against 0.7 / 1.4 ms as clients, 20.1 / 28.5 MB resident per agent against 17.5 / 17.5.
pub const ZENOH_CLIENTS_FROM: usize = 16;

impl ZenohAgents {
    /// Whether a run of `agents` agents has them be clients.
    pub fn clients(self, agents: usize) -> bool {
        match self {
            Self::Auto => agents >= ZENOH_CLIENTS_FROM,
            Self::Peers => false,
            Self::Clients => true,
        }
    }
}

impl FromStr for ZenohAgents {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Self::Auto),
            "peers" => Ok(Self::Peers),
            "clients" => Ok(Self::Clients),
            _ => Err(format!(
                "unknown --zenoh-agents `{s}` (expected auto, peers or clients)"
            )),
        }
    }
}

/// Perturbations of summary delivery.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Perturb {
    /// Probability that a peer summary is dropped, in [0, 1).
    pub loss: f64,
    /// Delivery delay, ms (lockstep: rounded up to whole ticks).
    pub delay_ms: f64,
}

impl Perturb {
    /// The lockstep delay in ticks: `ceil(delay_ms / tick)`, 0 without a delay.
    pub fn delay_ticks(&self, tick_s: f64) -> u32 {
        if self.delay_ms <= 0.0 {
            return 0;
        }
        ((self.delay_ms * 1e-3 / tick_s) - 1e-9).ceil().max(1.0) as u32
    }
}

impl Perturb {
    /// Why these settings leave the agents (almost) nothing to fuse from their peers, if they
    /// do: a delay past the age at which a summary is still fused, or a loss that leaves less
    /// than one summary a minute per peer.
    pub fn cooperation_warnings(&self, tick_s: f64, peer_max_age_s: f64) -> Vec<String> {
        let mut out = Vec::new();
        let delay_s = f64::from(self.delay_ticks(tick_s)) * tick_s;
        if delay_s > peer_max_age_s {
            out.push(format!(
                "--delay-ms {}: every summary arrives {delay_s} s old, past the {peer_max_age_s} s after which the filter \
                 no longer fuses it (peer_max_age_s): cooperation is off",
                self.delay_ms
            ));
        }
        let per_minute = (1.0 - self.loss) * 60.0 / tick_s;
        if per_minute < 1.0 {
            out.push(format!(
                "--loss {}: {per_minute:.2e} summaries a minute reach each peer: cooperation is all but off",
                self.loss
            ));
        }
        out
    }
}

/// `--kill AGENT@T`: SIGKILL user `user`'s agent at `at_s` simulated seconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Kill {
    /// The user (agent) id.
    pub user: UserId,
    /// When, simulated seconds.
    pub at_s: f64,
}

impl FromStr for Kill {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("expected AGENT@SECONDS (e.g. 2@60), got `{s}`");
        let (user, at) = s.split_once('@').ok_or_else(bad)?;
        let user = UserId(user.trim().parse().map_err(|_| bad())?);
        let at_s: f64 = at.trim().parse().map_err(|_| bad())?;
        if !(at_s.is_finite() && at_s >= 0.0) {
            return Err(bad());
        }
        Ok(Kill { user, at_s })
    }
}

/// The program started for each agent: `path [args…] --spec … --transport … --run … --lockstep`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AgentProgram {
    /// The executable.
    pub path: PathBuf,
    /// Arguments before the agent's own (e.g. `agent` for `coloc-sim agent`).
    pub args: Vec<String>,
    /// `argv[0]` to show (e.g. `coloc-agent`), when it differs from the path.
    pub arg0: Option<String>,
}

impl AgentProgram {
    /// The `coloc-agent` binary at `path`.
    pub fn binary(path: PathBuf) -> Self {
        AgentProgram {
            path,
            args: Vec::new(),
            arg0: None,
        }
    }

    /// `coloc-agent` in the current executable's directory, or its parent when that is a
    /// `deps` directory (test binaries): where cargo puts the binaries of one build.
    pub fn next_to_current_exe() -> Result<Self, ExecError> {
        let exe = std::env::current_exe().map_err(|e| ExecError::CurrentExe(e.kind()))?;
        let dir = exe.parent().ok_or(ExecError::NoAgentProgram {
            exe: exe.clone(),
            looked_for: Vec::new(),
        })?;
        let name = format!("coloc-agent{}", std::env::consts::EXE_SUFFIX);
        let mut candidates = vec![dir.join(&name)];
        if dir.file_name().is_some_and(|n| n == "deps")
            && let Some(parent) = dir.parent()
        {
            candidates.push(parent.join(&name));
        }
        candidates
            .iter()
            .find(|p| p.is_file())
            .map(|p| Self::binary(p.clone()))
            .ok_or_else(|| ExecError::NoAgentProgram {
                exe: exe.clone(),
                looked_for: candidates.clone(),
            })
    }

    /// What `coloc-sim run` starts: the standalone `coloc-agent` next to the running
    /// executable when it is at least as new as it (built by the same `cargo build`), else
    /// the running executable's own copy of the program (`coloc-sim agent`, shown as
    /// `coloc-agent`). `cargo run -p coloc-sim` builds only coloc-sim, so this way the
    /// simulator never starts a stale agent and never needs a second build.
    pub fn for_simulator() -> Result<Self, ExecError> {
        let exe = std::env::current_exe().map_err(|e| ExecError::CurrentExe(e.kind()))?;
        let sibling = exe.with_file_name(format!("coloc-agent{}", std::env::consts::EXE_SUFFIX));
        let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
        if let (Some(agent), Some(sim)) = (modified(&sibling), modified(&exe))
            && agent >= sim
        {
            return Ok(Self::binary(sibling));
        }
        Ok(AgentProgram {
            path: exe,
            args: vec!["agent".to_string()],
            arg0: Some("coloc-agent".to_string()),
        })
    }

    pub(crate) fn command(&self) -> Command {
        let mut c = Command::new(&self.path);
        #[cfg(unix)]
        if let Some(a) = &self.arg0 {
            use std::os::unix::process::CommandExt;
            c.arg0(a);
        }
        c.args(&self.args);
        c
    }

    /// How it shows in `summary.json`.
    pub fn describe(&self) -> String {
        let mut s = self.path.display().to_string();
        for a in &self.args {
            s.push(' ');
            s.push_str(a);
        }
        s
    }
}

/// How the agents of a run are executed.
#[derive(Debug, Clone)]
pub struct Exec {
    /// Where the agents run.
    pub transport: TransportChoice,
    /// The agent program (process transports); `None`: [`AgentProgram::next_to_current_exe`].
    pub program: Option<AgentProgram>,
    /// Perturbations of summary delivery.
    pub perturb: Perturb,
    /// Agents to kill.
    pub kills: Vec<Kill>,
    /// Restart a killed agent this many simulated seconds after its kill.
    pub restart_after_s: Option<f64>,
    /// Agent side: wait this long for a peer's summary before marking the peer lost.
    pub peer_timeout: Duration,
    /// World side: wait this long for an agent's `Done` before marking it lost (a killed
    /// process is noticed at once).
    pub barrier_timeout: Duration,
    /// How long agents may take to start and say `Hello`.
    pub startup_timeout: Duration,
    /// First chunk of every run id (default `c<pid>`).
    pub run_prefix: String,
    /// Free-running at this many times real time instead of lockstep (`--realtime`).
    pub realtime: Option<f64>,
    /// zenoh: whether the agents are peers or clients of the world's router.
    pub zenoh_agents: ZenohAgents,
    /// A (seed, mode, variant) run missing more than this fraction of its estimates (agents
    /// killed, lost, late) is reported incomplete.
    pub max_missing_fraction: f64,
    /// The world's clock (start-up, barrier and shutdown timeouts, free-running pace); agent
    /// threads (`mem`) get it too.
    pub clock: Arc<dyn Clock>,
    /// `mem` only: the body of every agent thread (default [`coloc_agent::run_node`]). Tests
    /// plant misbehaving agents with it.
    pub agent_thread: AgentThread,
}

/// The body of an agent thread over `mem`.
pub type AgentThread = fn(&AgentSpec, &MemTransport, &NodeOptions, &dyn Clock) -> Result<NodeReport, NodeError>;

/// Options out of range, or a combination that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExecError {
    /// `--loss` outside [0, 1).
    #[error("--loss must be in [0, 1), got {0}")]
    Loss(f64),
    /// A negative `--delay-ms`.
    #[error("--delay-ms must be ≥ 0, got {0}")]
    DelayMs(f64),
    /// `--kill`/`--restart-after` without processes.
    #[error("--kill and --restart-after need agent processes: use --transport iceoryx2 or zenoh")]
    KillNeedsProcesses,
    /// A non-positive `--realtime`.
    #[error("--realtime SPEEDUP must be positive, got {0}")]
    Speedup(f64),
    /// `--realtime` in process.
    #[error("--realtime needs agents over a transport: use --transport iceoryx2, zenoh or mem")]
    RealtimeNeedsTransport,
    /// `--zenoh-agents peers|clients` over another transport.
    #[error("--zenoh-agents peers|clients needs --transport zenoh, not {0}")]
    ZenohAgentsNeedZenoh(TransportChoice),
    /// A non-positive `--restart-after`.
    #[error("--restart-after must be positive, got {0}")]
    RestartAfter(f64),
    /// `--restart-after` alone.
    #[error("--restart-after needs --kill")]
    RestartNeedsKill,
    /// `--kill` of a user the scenario does not have.
    #[error("--kill {}@{at_s}: the scenario has no user {} (users: {})", .user.0, .user.0, list(.users))]
    NoSuchUser {
        /// The user named.
        user: UserId,
        /// When.
        at_s: f64,
        /// The scenario's users.
        users: Vec<UserId>,
    },
    /// Too few file descriptors for the iceoryx2 services of `users` agents.
    #[error(
        "iceoryx2 with {users} agents needs about {needed} open files per process (measured: 60 + 46 per agent), \
         but `ulimit -n` is {limit}: raise it (`ulimit -n {needed}`) or use --transport zenoh"
    )]
    TooFewFiles {
        /// Agents of the run.
        users: usize,
        /// Descriptors one process needs.
        needed: u64,
        /// The soft limit.
        limit: u64,
    },
    /// Too little free shared memory for the iceoryx2 services of `users` agents.
    #[error(
        "iceoryx2 with {users} agents needs about {needed_mb} MB of shared memory (5 publishers per agent, each \
         with a queue for every subscriber; measured: 10 MB at 3 agents, 119 MB at 12), but {free_mb} MB is \
         free in /dev/shm: free or enlarge it (`mount -o remount,size=… /dev/shm`) or use --transport zenoh"
    )]
    TooLittleSharedMemory {
        /// Agents of the run.
        users: usize,
        /// What the run's services take, MB.
        needed_mb: u64,
        /// Free in /dev/shm, MB.
        free_mb: u64,
    },
    /// The running executable could not be located (the OS error's kind).
    #[error("locating the current executable: {0}")]
    CurrentExe(std::io::ErrorKind),
    /// No agent program to start.
    #[error(
        "the coloc-agent program was not found next to {} (looked for {}); build it with `cargo build -p coloc-agent` (add --release for a release build), or use --transport in-process",
        .exe.display(),
        .looked_for.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NoAgentProgram {
        /// The running executable.
        exe: PathBuf,
        /// Where the program was looked for.
        looked_for: Vec<PathBuf>,
    },
}

fn list(users: &[UserId]) -> String {
    users.iter().map(|u| u.0.to_string()).collect::<Vec<_>>().join(", ")
}

fn check(ok: bool, e: ExecError) -> Result<(), ExecError> {
    if ok { Ok(()) } else { Err(e) }
}

impl Default for Exec {
    fn default() -> Self {
        Exec {
            transport: TransportChoice::InProcess,
            program: None,
            perturb: Perturb::default(),
            kills: Vec::new(),
            restart_after_s: None,
            peer_timeout: Duration::from_secs(5),
            barrier_timeout: Duration::from_secs(15),
            startup_timeout: Duration::from_secs(60),
            run_prefix: format!("c{}", std::process::id()),
            realtime: None,
            zenoh_agents: ZenohAgents::Auto,
            max_missing_fraction: 0.05,
            clock: Arc::new(SystemClock::new()),
            agent_thread: |spec, bus, opts, clock| coloc_agent::run_node(spec, bus, opts, clock),
        }
    }
}

impl Exec {
    /// Agents over `transport`, everything else default.
    pub fn with_transport(transport: TransportChoice) -> Self {
        Exec {
            transport,
            ..Exec::default()
        }
    }

    /// Checks the options against the scenario's users; resolves the agent program.
    pub fn prepare(&mut self, users: &[UserId]) -> Result<(), ExecError> {
        let p = &self.perturb;
        check(
            p.loss.is_finite() && (0.0..1.0).contains(&p.loss),
            ExecError::Loss(p.loss),
        )?;
        check(
            p.delay_ms.is_finite() && p.delay_ms >= 0.0,
            ExecError::DelayMs(p.delay_ms),
        )?;
        if !self.kills.is_empty() || self.restart_after_s.is_some() {
            check(self.transport.uses_processes(), ExecError::KillNeedsProcesses)?;
        }
        if let Some(x) = self.realtime {
            check(x.is_finite() && x > 0.0, ExecError::Speedup(x))?;
            check(!self.transport.is_in_process(), ExecError::RealtimeNeedsTransport)?;
        }
        check(
            self.zenoh_agents == ZenohAgents::Auto || self.transport == TransportChoice::Zenoh,
            ExecError::ZenohAgentsNeedZenoh(self.transport),
        )?;
        if let Some(s) = self.restart_after_s {
            check(s.is_finite() && s > 0.0, ExecError::RestartAfter(s))?;
            check(!self.kills.is_empty(), ExecError::RestartNeedsKill)?;
        }
        for k in &self.kills {
            check(
                users.contains(&k.user),
                ExecError::NoSuchUser {
                    user: k.user,
                    at_s: k.at_s,
                    users: users.to_vec(),
                },
            )?;
        }
        if self.transport.uses_processes() {
            if self.program.is_none() {
                self.program = Some(AgentProgram::next_to_current_exe()?);
            }
            remove_stale_spec_dirs();
        }
        if self.transport == TransportChoice::Iceoryx2 {
            check_iceoryx2_resources(users.len())?;
        }
        Ok(())
    }
}

/// The file descriptors and shared memory `users` agents over iceoryx2 need, against what this
/// process may open and what /dev/shm has free (each skipped when it cannot be read).
fn check_iceoryx2_resources(users: usize) -> Result<(), ExecError> {
    if let Some(limit) = open_files_limit() {
        let needed = iceoryx2_files_needed(users);
        check(limit >= needed, ExecError::TooFewFiles { users, needed, limit })?;
    }
    if let Some(free) = shared_memory_free_bytes() {
        let needed = iceoryx2_shared_memory_needed(users);
        let (needed_mb, free_mb) = (needed.div_ceil(1 << 20), free >> 20);
        check(
            free >= needed,
            ExecError::TooLittleSharedMemory {
                users,
                needed_mb,
                free_mb,
            },
        )?;
    }
    Ok(())
}

/// File descriptors one process of an iceoryx2 run of `agents` agents holds, with some room:
/// measured with `ls /proc/PID/fd` during `--realtime` runs, 157 per agent process and 150 for
/// the world at 3 agents (tests/scenarios/small.toml), 453 and 545 at 12
/// (scenarios/dense-group.toml): each agent's services open files for every peer's.
fn iceoryx2_files_needed(agents: usize) -> u64 {
    60 + 46 * agents as u64
}

/// Shared memory an iceoryx2 run of `agents` agents maps. It grows as the queues of the topics
/// every agent reads: each agent's belief, whose service has room for `agents + 2` subscribers
/// of `MAX_DEPTH + 1` slots of [`INITIAL_SLICE_BYTES`] (an agent's other topics have room for
/// [`FEW`]). Fitted to `du -sb /dev/shm` during `--realtime` runs of the decentralized mode:
/// 3.47 MB at 3 agents (the formula: 3.29), 34.9 MB at 12 (36.9), 200 MB at 32 (239): about
/// 6.5 such queues per pair of agents.
///
/// [`INITIAL_SLICE_BYTES`]: coloc_transport::iceoryx2::INITIAL_SLICE_BYTES
/// [`FEW`]: coloc_transport::iceoryx2::FEW
fn iceoryx2_shared_memory_needed(agents: usize) -> u64 {
    let per_queue = (coloc_transport::MAX_DEPTH as u64 + 1) * coloc_transport::iceoryx2::INITIAL_SLICE_BYTES as u64;
    let n = agents as u64;
    13 * n * (n + 2) * per_queue / 2
}

/// Free bytes in /dev/shm, where iceoryx2 keeps its segments (from `df`; `None` if unknown).
fn shared_memory_free_bytes() -> Option<u64> {
    let out = std::process::Command::new("df")
        .args(["-B1", "--output=avail", "/dev/shm"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    String::from_utf8_lossy(&out.stdout).lines().nth(1)?.trim().parse().ok()
}

/// This process's soft limit on open files (`ulimit -n`; Linux, from /proc), if known and
/// finite. Children inherit it.
fn open_files_limit() -> Option<u64> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = limits.lines().find(|l| l.starts_with("Max open files"))?;
    line.split_whitespace().nth(3)?.parse().ok()
}

/// Removes the spec directories (`$TMPDIR/coloc-c<pid>-…`) that simulators killed before
/// they could clean up left behind (Linux: their pid is gone from /proc).
fn remove_stale_spec_dirs() {
    let proc = Path::new("/proc");
    if !proc.is_dir() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(pid) = name
            .to_str()
            .and_then(|n| n.strip_prefix("coloc-c"))
            .and_then(|rest| rest.split('-').next())
            .filter(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()))
        else {
            continue;
        };
        if proc.join(pid).exists() {
            continue;
        }
        // Only directories holding nothing but agent specs.
        let ours = std::fs::read_dir(e.path()).is_ok_and(|files| {
            files.flatten().all(|f| {
                f.file_name()
                    .to_str()
                    .is_some_and(|n| n.starts_with("agent-") && n.ends_with(".json"))
            })
        });
        if ours {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_agents_other_than_auto_are_refused_over_another_transport() {
        let users = [UserId(1), UserId(2)];
        for t in [
            TransportChoice::InProcess,
            TransportChoice::Mem,
            TransportChoice::Iceoryx2,
        ] {
            for agents in [ZenohAgents::Peers, ZenohAgents::Clients] {
                let mut exec = Exec {
                    zenoh_agents: agents,
                    ..Exec::with_transport(t)
                };
                assert_eq!(exec.prepare(&users), Err(ExecError::ZenohAgentsNeedZenoh(t)));
            }
        }
        assert!(!ZenohAgents::Auto.clients(ZENOH_CLIENTS_FROM - 1) && ZenohAgents::Auto.clients(ZENOH_CLIENTS_FROM));
        assert_eq!("clients".parse(), Ok(ZenohAgents::Clients));
        assert!("router".parse::<ZenohAgents>().is_err());
    }

    #[test]
    fn the_shared_memory_estimate_is_within_ten_percent_of_what_runs_mapped() {
        let mb = |agents| iceoryx2_shared_memory_needed(agents) as f64 / 1e6;
        for (agents, measured_mb) in [(3, 3.47), (12, 34.9)] {
            let ratio = mb(agents) / measured_mb;
            assert!(
                (0.9..1.1).contains(&ratio),
                "{agents} agents: {} MB against {measured_mb}",
                mb(agents)
            );
        }
    }
}
