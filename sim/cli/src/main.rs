//! `coloc-sim`: run a scenario and read the paper-style table; calibrate its radio model.

mod certs;
mod demo;
mod feed;
mod monitor;
mod replay;
mod router;
mod scale;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use coloc_filter::Variant;
use coloc_lab::{AgentProgram, Exec, Kill, Perturb, TransportChoice, ZenohAgents};
use coloc_lab::{Mode, calibrate};
use coloc_lab::{RunOptions, work_units};
use coloc_types::UserId;
use coloc_world::{Scenario, ScenarioError};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(name = "coloc-sim", version, about = "Cooperative indoor localization simulator")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run every variant for every user over R seeds; print the table and write DIR.
    Run(RunArgs),
    /// Run one scenario's crowd at several sizes (--users 4,16,64) for the chosen modes and
    /// transports; write scale.csv and SVG curves of cost and accuracy against the users.
    Scale(scale::ScaleArgs),
    /// The coloc-agent program (what `run` starts per user when no newer standalone
    /// coloc-agent binary sits next to this executable); same options as coloc-agent.
    #[command(hide = true)]
    Agent(coloc_agent::AgentArgs),
    /// Play GetSensorData logfiles as live phones over zenoh to field agents
    /// (`coloc-agent --site SITE --id U`), then score the estimates they sent back.
    Feed(feed::FeedArgs),
    /// Watch a site's agents over zenoh: record every message (MCAP), score the estimates
    /// against a feeder's truth, serve a live page on 127.0.0.1.
    Monitor(monitor::MonitorArgs),
    /// The field chain on loopback in one command: a scenario's logs played by one feeder per
    /// user to field agents over zenoh, with the monitor recording and serving its live page.
    Demo(demo::DemoArgs),
    /// Make a site's certificate authority, a certificate per user, one for the monitor (and
    /// for the router of a site in client mode), and a zenoh config per identity for TLS with
    /// client certificates, the site's access control and, with --passwords, user/password.
    Certs(certs::CertsArgs),
    /// A site's zenoh router, for sites whose agents are clients (`[zenoh] mode = "client"`).
    Router(router::RouterArgs),
    /// Make a message key (32 bytes from the OS, as 64 hex digits, in a new file of mode 0600)
    /// for `--key-file` of a site's agents, feeders and monitor.
    Key {
        /// The new file (an existing one is never overwritten).
        file: PathBuf,
    },
    /// Step the filters of a recorded field run (`monitor --record`) again, in lockstep, and
    /// check that they reproduce the recorded estimates exactly.
    Replay(replay::ReplayArgs),
    /// Fit the path-loss model on the scenario's calibration walk and compare with the truth.
    Calibrate { scenario: PathBuf },
    /// Fit the path-loss model on a real static recording (uji-ble: the uji_ble_db folder;
    /// ble-p2p: the ble_phone_to_phone_static folder); print the fits and write calibration.json.
    CalibrateData {
        kind: coloc_datasets::CalibrationData,
        path: PathBuf,
        /// Output directory (default: out/calibrate-<kind>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run the filters and plain baselines on a real recording (xyz10 or rtt-two-phones folder),
    /// or the filters on GetSensorData logfiles: `eval getsensordata SITE.toml LOG…` (each LOG
    /// `PATH` or `USER=PATH`; `run --export-logs DIR` writes such logs and DIR/site.toml).
    Eval {
        dataset: coloc_datasets::Dataset,
        /// The data set's folder, or for getsensordata the site file.
        path: PathBuf,
        /// getsensordata: the logfiles of users recorded together, `PATH` or `USER=PATH`.
        #[arg(value_name = "LOG")]
        logs: Vec<String>,
        /// Output directory (default: out/eval-<dataset>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// First seed of the filter runs; run r uses seed + r.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Number of seeds for the filter figures (the median over seeds is reported).
        #[arg(long, default_value_t = 5)]
        runs: u32,
        /// rtt-two-phones: the circle to calibrate on (default: the lowest circle found); every
        /// other circle is scored, a single circle in-sample.
        #[arg(long, value_name = "CIRCLE")]
        calibrate_on: Option<u32>,
    },
}

fn main() -> ExitCode {
    match real_main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // A bad scenario is the user's input: one line and exit code 2, like a usage error.
            if let Some(se) = e.downcast_ref::<ScenarioError>() {
                eprintln!("error: {se}");
                return ExitCode::from(2);
            }
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A flag raised on SIGINT or SIGTERM (the long-running field tools stop on it).
pub(crate) fn stop_on_signals() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, std::sync::Arc::clone(&stop)).context("installing the signal handler")?;
    }
    Ok(stop)
}

fn real_main() -> Result<()> {
    match Cli::parse().command {
        Command::Run(args) => run(args),
        Command::Scale(args) => scale::scale(args),
        Command::Agent(args) => std::process::exit(i32::from(coloc_agent::status(&args))),
        Command::Eval {
            dataset,
            path,
            logs,
            out,
            seed,
            runs,
            calibrate_on,
        } => {
            let opts = coloc_datasets::EvalOptions {
                dataset,
                path,
                seed,
                runs: runs.max(1),
                calibrate_on,
                logs,
            };
            let report = coloc_datasets::eval::run(&opts)
                .with_context(|| format!("evaluating {} on {}", dataset.name(), opts.path.display()))?;
            for m in &report.summary.messages {
                eprintln!("note: {m}");
            }
            let out = out.unwrap_or_else(|| PathBuf::from("out").join(format!("eval-{}", dataset.name())));
            print!("{}", coloc_datasets::eval::table(&report.summary.rows));
            coloc_datasets::eval::write_outputs(&out, &report)?;
            println!("{:.1} s wall; wrote {}", report.summary.wall_s, out.display());
            Ok(())
        }
        Command::Feed(args) => feed::feed(args),
        Command::Monitor(args) => monitor::monitor(args),
        Command::Demo(args) => demo::demo(args),
        Command::Replay(args) => replay::replay(args),
        Command::Certs(args) => certs::certs(args),
        Command::Router(args) => router::router(args),
        Command::Key { file } => {
            let key = coloc_proto::MessageKey::generate()?;
            key.write(&file)?;
            println!("wrote a new message key to {} (mode 0600)", file.display());
            Ok(())
        }
        Command::CalibrateData { kind, path, out } => {
            use coloc_datasets::calibration;
            let report =
                calibration::run(kind, &path).with_context(|| format!("calibrating from {}", path.display()))?;
            print!("{}", calibration::table(&report));
            let out = out.unwrap_or_else(|| PathBuf::from("out").join(format!("calibrate-{}", kind.name())));
            let file =
                calibration::write_report(&out, &report).with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {}", file.display());
            Ok(())
        }
        Command::Calibrate { scenario } => {
            let sc = Scenario::load(&scenario)?;
            let map = sc.floor_map().context("building the floor map")?;
            let fits = calibrate(&sc, &map).context("fitting the path-loss models")?;
            let r = &sc.radio;
            println!(
                "calibration walk: {} s, seed {}, {} anchor readings, {} user-to-user readings",
                sc.calibration.duration_s, sc.calibration.seed, fits.anchor.pairs, fits.peer.pairs
            );
            for (link, fit) in [("anchor→user", &fits.anchor), ("user→user  ", &fits.peer)] {
                println!(
                    "{link} fitted P0 = {:.2} dBm at 1 m, exponent = {:.3}, sigma = {:.2} dB; residuals: mean {:.3} dB, max |r| {:.2} dB",
                    fit.model.p0_dbm,
                    fit.model.exponent,
                    fit.model.sigma_db,
                    fit.residual_mean_db,
                    fit.residual_max_abs_db
                );
            }
            let tx: Vec<f64> = sc.anchors.iter().map(|a| a.tx_dbm).collect();
            let mean_tx = tx.iter().sum::<f64>() / tx.len().max(1) as f64;
            println!(
                "world   P0 = {:.2} dBm (mean anchor tx − loss at 1 m), exponent = {:.3}, shadowing {:.2} dB, plus walls {:.1} dB each, body {:.1} dB, floor {:.0} dBm",
                mean_tx - r.loss_at_1m_db,
                r.exponent,
                r.shadowing_sigma_db,
                r.wall_attenuation_db,
                r.body_attenuation_db,
                r.sensitivity_dbm
            );
            if let Some(p) = fits.persistence {
                println!(
                    "anchor shadowing: {:.2} of it persists as the filter's rss coherence assumes ({} pairs of consecutive readings)",
                    p.share, p.pairs
                );
            }
            Ok(())
        }
    }
}

/// `coloc-sim run`'s options.
#[derive(clap::Args, Debug)]
struct RunArgs {
    scenario: PathBuf,
    /// Number of seeds (default: the scenario's run.runs), at most 1000.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=i64::from(coloc_world::MAX_RUNS)))]
    runs: Option<u32>,
    /// First seed (default: the scenario's run.seed); run r uses seed + r.
    #[arg(long)]
    seed: Option<u64>,
    /// Output directory (default: out/<scenario name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads over seeds (default: all cores); results do not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    /// Comma-separated subset of rss,pdr-raw,pdr,pdr-map.
    #[arg(long, value_delimiter = ',')]
    variants: Option<Vec<Variant>>,
    /// Comma-separated subset of individual,centralized,decentralized,reference (default: the
    /// first three; the reference is the joint-tuple filter, see run.reference_particles).
    #[arg(long, value_delimiter = ',')]
    modes: Option<Vec<Mode>>,
    /// Whole tuples of the reference mode (overrides run.reference_particles).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    reference_particles: Option<u64>,
    /// Also write every simulated user's sensor streams, per run, as GetSensorData
    /// logfiles (`runR-seedS-userU.txt`) into DIR.
    #[arg(long, value_name = "DIR")]
    export_logs: Option<PathBuf>,
    #[command(flatten)]
    agents: AgentRunArgs,
}

/// Where and how `run` executes the agents of the individual and decentralized modes.
#[derive(clap::Args, Debug, Clone)]
struct AgentRunArgs {
    /// iceoryx2 or zenoh: one coloc-agent process per user; mem: the same agent loop on one
    /// thread per user; in-process: no transport. Results are identical for the same seed.
    #[arg(long, default_value = "iceoryx2")]
    transport: TransportChoice,
    /// The agent program (default: coloc-agent next to this executable if it is at least as
    /// new, else this executable's own copy, `coloc-sim agent`).
    #[arg(long)]
    agent_bin: Option<PathBuf>,
    /// Drop each peer summary with this probability (seeded, on delivery).
    #[arg(long, default_value_t = 0.0)]
    loss: f64,
    /// Delay summary delivery by this long; in lockstep, by ceil(D / tick) whole ticks.
    #[arg(long, default_value_t = 0.0)]
    delay_ms: f64,
    /// Kill agent AGENT's process at T simulated seconds (repeatable), e.g. 2@60.
    #[arg(long)]
    kill: Vec<Kill>,
    /// Restart a killed agent S simulated seconds after its kill.
    #[arg(long)]
    restart_after: Option<f64>,
    /// World: mark an agent lost when its tick is not done after this long (a killed process
    /// is noticed at once).
    #[arg(long, default_value_t = 15.0)]
    barrier_timeout_s: f64,
    /// Agents: mark a peer lost when its summary is this late.
    #[arg(long, default_value_t = 5.0)]
    peer_timeout_s: f64,
    /// Free-running instead of lockstep: the world sends each tick at its wall-clock time,
    /// SPEEDUP times faster than real time (default 1), with no barrier; agents fuse the latest
    /// summaries they hold, and message latencies are reported. Results vary from run to run.
    #[arg(long, value_name = "SPEEDUP", num_args = 0..=1, default_missing_value = "1")]
    realtime: Option<f64>,
    /// A (seed, mode, variant) run missing more than this fraction of its estimates (agents
    /// killed, lost, late) is incomplete: the run says so and exits 3.
    #[arg(long, default_value_t = 0.05)]
    max_missing: f64,
    /// zenoh: the agents as peers (zenoh's gossip links each to every other) or as clients of
    /// the world's session, which routes (one TCP link per agent); auto: clients from 16 agents
    /// on.
    #[arg(long, default_value = "auto")]
    zenoh_agents: ZenohAgents,
}

impl AgentRunArgs {
    fn exec(self) -> Result<Exec> {
        let secs = |name: &str, v: f64| {
            Duration::try_from_secs_f64(v).with_context(|| format!("--{name} must be a non-negative number, got {v}"))
        };
        let program = match self.agent_bin {
            Some(p) => Some(AgentProgram::binary(p)),
            None if self.transport.uses_processes() => Some(AgentProgram::for_simulator()?),
            None => None,
        };
        Ok(Exec {
            transport: self.transport,
            program,
            perturb: Perturb {
                loss: self.loss,
                delay_ms: self.delay_ms,
            },
            kills: self.kill,
            restart_after_s: self.restart_after,
            barrier_timeout: secs("barrier-timeout-s", self.barrier_timeout_s)?,
            peer_timeout: secs("peer-timeout-s", self.peer_timeout_s)?,
            realtime: self.realtime,
            zenoh_agents: self.zenoh_agents,
            max_missing_fraction: match self.max_missing {
                f if (0.0..=1.0).contains(&f) => f,
                f => anyhow::bail!("--max-missing must be a fraction in [0, 1], got {f}"),
            },
            ..Exec::default()
        })
    }
}

fn run(args: RunArgs) -> Result<()> {
    let RunArgs {
        scenario,
        runs,
        seed,
        out,
        jobs,
        variants,
        modes,
        reference_particles,
        export_logs,
        agents,
    } = args;
    let mut sc = Scenario::load(&scenario)?;
    if let Some(n) = reference_particles {
        sc.run.reference_particles = Some(usize::try_from(n)?);
    }
    let mut exec = agents.exec()?;
    // Bad options fail before anything is printed or written (run_with checks them again).
    exec.prepare(&sc.users.iter().map(|u| UserId(u.id)).collect::<Vec<_>>())?;
    for w in exec
        .perturb
        .cooperation_warnings(sc.run.tick_s, sc.filter.peer_max_age_s)
    {
        eprintln!("warning: {w}");
    }
    let opts = RunOptions {
        runs: runs.unwrap_or(sc.run.runs).max(1),
        seed: seed.unwrap_or(sc.run.seed),
        out: out.unwrap_or_else(|| PathBuf::from("out").join(&sc.name)),
        jobs: jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        variants: variants.unwrap_or_else(|| Variant::ALL.to_vec()),
        modes: modes.unwrap_or_else(|| Mode::DEFAULT.to_vec()),
    };
    println!(
        "{}: {} users, {} anchors, {} s, {} runs from seed {}; agents: {}",
        sc.name,
        sc.users.len(),
        sc.anchors.len(),
        sc.run.duration_s,
        opts.runs,
        opts.seed,
        match &exec.program {
            Some(p) if exec.transport.uses_processes() => format!("{} processes ({})", exec.transport, p.describe()),
            _ if exec.transport == TransportChoice::Mem => "threads over mem".to_string(),
            _ => "in-process".to_string(),
        }
    );
    let target = if std::io::stdout().is_terminal() {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let bar = ProgressBar::with_draw_target(Some(work_units(&opts)), target);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} mode-variant runs  {elapsed} (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    if let Some(dir) = &export_logs {
        let files = coloc_datasets::export_logs(&sc, opts.seed, opts.runs, dir).context("exporting the logfiles")?;
        println!("wrote {} GetSensorData logfiles to {}", files.len(), dir.display());
    }
    let exec_max_missing = exec.max_missing_fraction;
    let report = coloc_lab::run_with(&sc, &opts, &exec, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let s = &report.summary;
    for (link, c) in [("anchor→user", &s.calibration), ("user→user", &s.peer_calibration)] {
        println!(
            "calibrated {link} path loss: P0 {:.1} dBm, exponent {:.2}, sigma {:.1} dB ({} pairs)",
            c.p0_dbm, c.exponent, c.sigma_db, c.pairs
        );
    }
    if let Some(share) = s.calibration.persistent_share {
        println!("calibrated anchor shadowing: {share:.2} of it persists as the filter's rss coherence assumes");
    }
    if let Some(bias) = &s.calibration.compass_bias_sigma_rad {
        let each: Vec<String> = bias.iter().map(|(v, s)| format!("{v} {s:.2}")).collect();
        println!(
            "calibrated compass bias (the filters' prior σ, rad): {}",
            each.join(", ")
        );
    }
    print!("{}", coloc_lab::table(&s.results));
    print!("{}", coloc_lab::latency_table(&s.results));
    let t = &s.timing;
    println!(
        "{} simulated s in {:.1} s wall ({:.0}x real time, {} threads); wrote {}",
        t.simulated_s,
        t.wall_s,
        t.realtime_factor,
        t.threads,
        opts.out.display()
    );
    if !s.incomplete.is_empty() {
        for i in &s.incomplete {
            println!("INCOMPLETE: {i}");
        }
        eprintln!(
            "error: {} of the runs lost more than {} of their estimates (--max-missing): the table is not a result",
            s.incomplete.len(),
            exec_max_missing
        );
        std::process::exit(3);
    }
    Ok(())
}
