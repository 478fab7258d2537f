//! `coloc-sim scale`: one scenario's crowd at several sizes, for the chosen modes and
//! transports; a row per (users, transport, mode, variant) in `scale.csv`, and SVG curves.

use crate::AgentRunArgs;
use anyhow::{Context, Result, bail};
use coloc_filter::Variant;
use coloc_lab::scale::{self, ScaleRow};
use coloc_lab::{Mode, RunOptions, TransportChoice, ZenohAgents};
use coloc_world::Scenario;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct ScaleArgs {
    /// A scenario with a `[crowd]` section: its crowd is sized to each number of --users.
    scenario: PathBuf,
    /// Comma-separated numbers of users in all (the listed users and the crowd), e.g. 4,16,64.
    #[arg(long, value_delimiter = ',', required = true)]
    users: Vec<usize>,
    /// Comma-separated transports of the agents (default: --transport).
    #[arg(long, value_delimiter = ',')]
    transports: Option<Vec<TransportChoice>>,
    /// Comma-separated modes (default: individual,decentralized).
    #[arg(long, value_delimiter = ',')]
    modes: Option<Vec<Mode>>,
    /// Comma-separated variants (default: pdr-map).
    #[arg(long, value_delimiter = ',')]
    variants: Option<Vec<Variant>>,
    /// Seeds per point (default 1), from --seed (default: the scenario's run.seed).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=1000))]
    runs: u32,
    #[arg(long)]
    seed: Option<u64>,
    /// Simulated seconds per run (default: the scenario's run.duration_s).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Output directory (default: out/<scenario name>-scale); each point's own run goes to a
    /// directory of its own inside it.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads over seeds (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    #[command(flatten)]
    agents: AgentRunArgs,
}

pub fn scale(args: ScaleArgs) -> Result<()> {
    let ScaleArgs {
        scenario,
        mut users,
        transports,
        modes,
        variants,
        runs,
        seed,
        duration_s,
        out,
        jobs,
        agents,
    } = args;
    users.sort_unstable();
    users.dedup();
    if let Some(d) = duration_s
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration-s must be a positive number of seconds, got {d}");
    }
    let transports = transports.unwrap_or_else(|| vec![agents.transport]);
    let modes = modes.unwrap_or_else(|| vec![Mode::Individual, Mode::Decentralized]);
    let variants = variants.unwrap_or_else(|| vec![Variant::PdrMap]);
    // Every size is loaded (and its crowd drawn) before the first run: a size the floor cannot
    // hold fails now, not after an hour of smaller ones.
    let sized: Vec<Scenario> = users
        .iter()
        .map(|&n| {
            let mut sc = Scenario::load_sized(&scenario, Some(n))?;
            if let Some(d) = duration_s {
                sc.run.duration_s = d;
            }
            Ok(sc)
        })
        .collect::<Result<_>>()?;
    let name = sized.first().map_or_else(|| "scale".to_string(), |s| s.name.clone());
    let out = out.unwrap_or_else(|| PathBuf::from("out").join(format!("{name}-scale")));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let points = transports.len() * sized.len() * modes.len();
    println!(
        "{name}: {} sizes ({}) × {} transports × {} modes × {} variants, {runs} runs each, {} simulated s per run",
        sized.len(),
        users.iter().map(usize::to_string).collect::<Vec<_>>().join(", "),
        transports.len(),
        modes.len(),
        variants.len(),
        sized.first().map_or(0.0, |s| s.run.duration_s)
    );
    let mut rows: Vec<ScaleRow> = Vec::new();
    let mut done = 0;
    let started = Instant::now();
    for &transport in &transports {
        let mut a = agents.clone();
        a.transport = transport;
        // --zenoh-agents is about the zenoh points of the sweep.
        if transport != TransportChoice::Zenoh {
            a.zenoh_agents = ZenohAgents::Auto;
        }
        let exec = a.exec()?;
        for sc in &sized {
            let n = sc.users.len();
            for &mode in &modes {
                done += 1;
                let opts = RunOptions {
                    runs,
                    seed: seed.unwrap_or(sc.run.seed),
                    out: out.join(format!("{n}-{transport}-{}", mode.name())),
                    jobs: jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
                    variants: variants.clone(),
                    modes: vec![mode],
                };
                let measured = coloc_agent::reset_peak_resident();
                let report = coloc_lab::run_with(sc, &opts, &exec, &|| {})
                    .with_context(|| format!("{n} users, {transport}, {}", mode.name()))?;
                let peak = measured.then(coloc_agent::peak_resident_kb).flatten();
                let clients = transport == TransportChoice::Zenoh && exec.zenoh_agents.clients(n);
                let label = if clients { "zenoh-clients" } else { transport.name() };
                let new = scale::rows(n, label, &report, peak);
                for r in &new {
                    print_row(done, points, n, r, started.elapsed().as_secs_f64());
                }
                if !report.summary.incomplete.is_empty() {
                    eprintln!(
                        "warning: {n} users, {transport}, {}: {} runs lost more than --max-missing of their estimates",
                        mode.name(),
                        report.summary.incomplete.len()
                    );
                }
                rows.extend(new);
                // Written after every point: an interrupted sweep keeps what it measured.
                let csv = out.join("scale.csv");
                std::fs::write(&csv, scale::csv(&rows)).with_context(|| format!("writing {}", csv.display()))?;
            }
        }
    }
    let plots = scale::write_plots(&out, &name, &rows).context("drawing the scale plots")?;
    println!(
        "wrote {} and {} plots to {} in {:.0} s",
        out.join("scale.csv").display(),
        plots.len(),
        out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// A point's progress line (and its free-running figures).
fn print_row(done: usize, points: usize, n: usize, r: &ScaleRow, elapsed_s: f64) {
    println!(
        "[{done}/{points}] {n} users, {}, {} {}: {:.3} wall s per simulated s, {:.3} ms per agent per tick, p50 {:.2} m, p90 {:.2} m, coverage90 {:.2} ({elapsed_s:.0} s so far)",
        r.transport, r.mode, r.variant, r.wall_s_per_sim_s, r.cpu_ms_per_agent_per_tick, r.p50_m, r.p90_m, r.coverage90,
    );
    if let Some(f) = &r.free_running {
        let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1} ms"));
        println!(
            "    free-running: {} of {} estimates missing, {} ticks behind; p99 estimate {}, batch to estimate {}, summary {}",
            f.estimates_missing,
            f.estimates_expected,
            f.ticks_behind,
            ms(f.estimate_p99_ms),
            ms(f.sensor_to_estimate_p99_ms),
            ms(f.summary_p99_ms)
        );
    }
}
