//! The `coloc-agent` command line, shared by the `coloc-agent` binary and `coloc-sim agent`
//! (the simulator's own copy of the same program).
//!
//! ```text
//! coloc-agent --spec FILE --transport iceoryx2|zenoh --run RUN [--lockstep] [--rejoin]
//!             [--zenoh-connect tcp/127.0.0.1:P]... [--zenoh-listen EP]... [--zenoh-config FILE]
//!             [--zenoh-mode peer|client]
//!             [--max-agents N] [--peer-timeout-s S] [--world-timeout-s S] [--startup-timeout-s S]
//!             [--key-file FILE]
//! coloc-agent --site SITE.toml --id ID --transport zenoh|iceoryx2 [--run RUN] [--variant V]
//!             [--seed S] [--key-file FILE] [zenoh / iceoryx2 options as above]
//! ```
//!
//! With `--spec` the agent is one of a simulation's (its spec written by `coloc-sim`). With
//! `--site` it is a **field agent**: user `ID` of the site file's `[[users]]` (when the site has
//! a peer radio model, cooperating with every agent it discovers under `coloc/RUN/*/belief`),
//! topics under `coloc/RUN/…` (`RUN` defaults to the site's name), no world: it steps on every
//! sensor batch and runs until SIGINT or SIGTERM, then publishes its `Bye` with its statistics
//! and exits 0.
//!
//! Exit status: 0 after the world's `Shutdown` or a field agent's signal; 3 when the world
//! vanished (a lockstep process: its parent, the world, ended) or went silent (nothing from it
//! for `--world-timeout-s`, 60 s: a paused world is waited for that long); 1 on an error (bad
//! spec or site, transport failure, start-up timeout), with the reason on stderr.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use coloc_proto::{KeyError, MessageKey, check_run};
use coloc_transport::{
    BackendConfig, BackendKind, IceoryxOptions, TopicError, TransportError, ZenohMode, ZenohOptions, open,
};
use thiserror::Error;

use crate::clock::SystemClock;
use crate::runtime::{ExitReason, NodeError, NodeOptions, NodeReport, run_node};
use crate::site::{Site, SiteError};
use crate::spec::{AgentSpec, SpecError};
use coloc_filter::{Delivery, FLOOR_CELL_M, Variant};
use coloc_types::UserId;

/// The agent's options.
#[derive(Debug, Clone, clap::Args)]
pub struct AgentArgs {
    /// The agent's spec (JSON; see `coloc_agent::AgentSpec`): an agent of a simulation.
    #[arg(long, required_unless_present = "site", conflicts_with = "site")]
    pub spec: Option<PathBuf>,
    /// A site file (TOML; see `coloc_agent::Site`): a field agent, user `--id` of the site.
    #[arg(long, requires = "id", conflicts_with_all = ["lockstep", "rejoin"])]
    pub site: Option<PathBuf>,
    /// Field agent: its user id in the site's `[[users]]`.
    #[arg(long)]
    pub id: Option<u32>,
    /// Field agent: the filter variant (rss, pdr-raw, pdr, pdr-map).
    #[arg(long, default_value = "pdr-map", requires = "site")]
    pub variant: Variant,
    /// Field agent: the seed of its filter's random streams.
    #[arg(long, default_value_t = 1, requires = "site")]
    pub seed: u64,
    /// iceoryx2 (processes on one host) or zenoh (TCP peers). `mem` exists only inside one
    /// process (`coloc-sim run --transport mem`).
    #[arg(long)]
    pub transport: BackendKind,
    /// Run token: the topic namespace shared with the world and the peers (a field agent's
    /// default: the site's name).
    #[arg(long, required_unless_present = "site")]
    pub run: Option<String>,
    /// Lockstep with a simulator (barrier per tick); without it the agent is free-running.
    #[arg(long)]
    pub lockstep: bool,
    /// Lockstep: rejoin a running world (a restarted agent).
    #[arg(long)]
    pub rejoin: bool,
    /// zenoh: endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    pub zenoh_connect: Vec<String>,
    /// zenoh: endpoint to listen on (repeatable); default tcp/127.0.0.1:0.
    #[arg(long)]
    pub zenoh_listen: Vec<String>,
    /// zenoh: a JSON5 config file (field use); keys it sets win over the defaults.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// zenoh: the session's mode, peer or client (a client reaches everything through the
    /// routers it connects to); default: the site's `[zenoh] mode`, else peer.
    #[arg(long)]
    pub zenoh_mode: Option<ZenohMode>,
    /// iceoryx2: the run's agent count, sizing the services every agent reads (beliefs, the
    /// world's control); every process of a run must pass the same value (default: this agent
    /// and its peers).
    #[arg(long)]
    pub max_agents: Option<usize>,
    /// Lockstep: mark a peer lost after waiting this long for its summary.
    #[arg(long, default_value_t = 5.0)]
    pub peer_timeout_s: f64,
    /// Leave when nothing came from the world for this long (0: never): a paused world is
    /// waited for this long.
    #[arg(long, default_value_t = 60.0)]
    pub world_timeout_s: f64,
    /// Lockstep: give up start-up after this long.
    #[arg(long, default_value_t = 60.0)]
    pub startup_timeout_s: f64,
    /// The run's message key: a file of 64 hex digits, mode 0600 (`coloc-sim run` writes one
    /// per run; `coloc-sim key FILE` makes one). The agent tags what it sends with it and takes
    /// only envelopes tagged with it (no JSON). Without it: the public key, which catches
    /// corruption but not forgery, and JSON is taken.
    #[arg(long)]
    pub key_file: Option<PathBuf>,
}

/// Why the agent program could not run.
#[derive(Debug, Error)]
pub enum CliError {
    /// The spec file.
    #[error("reading the agent spec")]
    Spec(#[source] SpecError),
    /// The site file.
    #[error(transparent)]
    Site(SiteError),
    /// `--key-file`.
    #[error("--key-file")]
    Key(#[source] KeyError),
    /// `--id` is not a user of the site.
    #[error("--id {id}: {site} lists no such user (its [[users]]: {users:?})")]
    NotASiteUser {
        /// The id asked for.
        id: u32,
        /// The site file.
        site: String,
        /// The ids it lists.
        users: Vec<u32>,
    },
    /// The signal handler could not be installed.
    #[error("installing the SIGINT/SIGTERM handler")]
    Signals(#[source] std::io::Error),
    /// A duration option that is not a number of seconds.
    #[error("--{option} must be a non-negative number of seconds, got {value}")]
    Seconds {
        /// The option.
        option: &'static str,
        /// Its value.
        value: f64,
    },
    /// `--transport mem`.
    #[error(
        "the mem transport only exists inside one process (coloc-sim run --transport mem runs the agents as threads); use iceoryx2 or zenoh"
    )]
    MemAcrossProcesses,
    /// A bad `--run` token.
    #[error("--run")]
    Run(#[source] TopicError),
    /// The transport did not open.
    #[error("opening the {backend} transport")]
    Open {
        /// Which.
        backend: BackendKind,
        /// Why.
        #[source]
        source: TransportError,
    },
    /// The agent failed.
    #[error("agent {agent} on run {run}")]
    Node {
        /// The agent.
        agent: u32,
        /// The run.
        run: String,
        /// Why.
        #[source]
        source: NodeError,
    },
}

fn seconds(option: &'static str, value: f64) -> Result<Duration, CliError> {
    Duration::try_from_secs_f64(value).map_err(|_| CliError::Seconds { option, value })
}

/// The field agent `id` of the site at `path`: its spec, and the site (its name, its zenoh).
/// What `coloc-agent --site` runs, and what a replay of its recording must rebuild.
pub fn field_spec(path: &Path, id: u32, variant: Variant, seed: u64) -> Result<(AgentSpec, Site), CliError> {
    let site = Site::load(path).map_err(CliError::Site)?;
    let user = UserId(id);
    if site.user(user).is_none() && !site.users.is_empty() {
        return Err(CliError::NotASiteUser {
            id,
            site: path.display().to_string(),
            users: site.users.iter().map(|u| u.id.0).collect(),
        });
    }
    let map = site.floor_map().map_err(|e| {
        CliError::Site(SiteError {
            file: path.display().to_string(),
            line: None,
            message: format!("[floor]: {e}"),
        })
    })?;
    let cfg = site.agent_config(&map, user, variant, site.can_cooperate(), seed);
    // No peer list: a field agent discovers its peers.
    Ok((
        AgentSpec::from_config(&cfg, FLOOR_CELL_M, Delivery::default(), &[]),
        site,
    ))
}

/// Raised on SIGINT or SIGTERM.
fn stop_on_signals() -> Result<Arc<AtomicBool>, CliError> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).map_err(CliError::Signals)?;
    }
    Ok(stop)
}

/// Runs the agent the arguments describe.
pub fn run(args: &AgentArgs) -> Result<NodeReport, CliError> {
    let (spec, run, site) = match (&args.spec, &args.site, args.id) {
        (_, Some(site), Some(id)) => {
            let (spec, site) = field_spec(site, id, args.variant, args.seed)?;
            (spec, args.run.clone().unwrap_or(site.name.clone()), Some(site))
        }
        (Some(path), _, _) => (
            AgentSpec::load(path).map_err(CliError::Spec)?,
            args.run.clone().unwrap_or_default(),
            None,
        ),
        // clap requires --spec or --site with --id.
        _ => unreachable!("clap checks --spec / --site --id"),
    };
    let config = match args.transport {
        BackendKind::Mem => return Err(CliError::MemAcrossProcesses),
        BackendKind::Iceoryx2 => {
            let n = args.max_agents.unwrap_or(spec.peer_ids().len() + 1);
            BackendConfig::Iceoryx2(IceoryxOptions {
                max_agents: n,
                node_name: Some(format!("coloc-agent-{}-{}", spec.user.0, std::process::id())),
            })
        }
        BackendKind::Zenoh => {
            // The command line wins over the site's [zenoh], item by item.
            let z = site.as_ref().map(|s| s.zenoh.clone()).unwrap_or_default();
            let or = |cli: &Vec<String>, site: Vec<String>| if cli.is_empty() { site } else { cli.clone() };
            BackendConfig::Zenoh(ZenohOptions {
                mode: args.zenoh_mode.or(z.mode),
                multicast_scouting: z.multicast_scouting,
                listen: or(&args.zenoh_listen, z.listen),
                connect: or(&args.zenoh_connect, z.connect),
                config_file: args.zenoh_config.clone().or(z.config_file),
            })
        }
    };
    let field = site.is_some();
    let stop = if field { Some(stop_on_signals()?) } else { None };
    let opts = NodeOptions {
        run: run.clone(),
        lockstep: args.lockstep,
        peer_timeout: seconds("peer-timeout-s", args.peer_timeout_s)?,
        world_timeout: match args.world_timeout_s {
            0.0 => None,
            s => Some(seconds("world-timeout-s", s)?),
        },
        startup_timeout: seconds("startup-timeout-s", args.startup_timeout_s)?,
        rejoin: args.rejoin,
        incarnation: std::process::id(),
        field,
        frame: site.as_ref().map(Site::frame_id).unwrap_or_default(),
        stop,
        key: MessageKey::from_file(args.key_file.as_deref()).map_err(CliError::Key)?,
        // A lockstep agent process is started by its world.
        world_parent: args.lockstep.then(std::os::unix::process::parent_id),
    };
    check_run(&run).map_err(CliError::Run)?;
    let transport = open(&config).map_err(|source| CliError::Open {
        backend: args.transport,
        source,
    })?;
    let report = run_node(&spec, transport.as_ref(), &opts, &SystemClock::new()).map_err(|source| CliError::Node {
        agent: spec.user.0,
        run: run.clone(),
        source,
    })?;
    drop(transport);
    Ok(report)
}

/// An error and its causes, `: `-separated.
fn chain(e: &dyn std::error::Error) -> String {
    let mut msg = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        msg.push_str(": ");
        msg.push_str(&s.to_string());
        source = s.source();
    }
    msg
}

/// Runs, reports on stderr, returns the exit status (0, 1 or 3; see the module docs).
pub fn status(args: &AgentArgs) -> u8 {
    match run(args) {
        Ok(r) => match r.exit {
            ExitReason::Shutdown => 0,
            ExitReason::Stopped => {
                let s = r.stats;
                eprintln!(
                    "coloc-agent: stopped; {} steps, {} estimate bytes, {} belief bytes sent, {} messages rejected",
                    s.steps, s.estimate_bytes, s.belief_bytes, s.rejected_messages
                );
                0
            }
            ExitReason::WorldVanished => {
                eprintln!("coloc-agent: the world is gone (its process ended or its control topic closed); exiting");
                3
            }
            ExitReason::WorldSilent => {
                eprintln!(
                    "coloc-agent: nothing from the world for {} s; exiting",
                    args.world_timeout_s
                );
                3
            }
        },
        Err(e) => {
            eprintln!("coloc-agent: error: {}", chain(&e));
            1
        }
    }
}
