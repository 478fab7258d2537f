//! `coloc-sim`: run a scenario and read the paper-style table; calibrate its radio model.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use coloc_agent::Variant;
use coloc_sim::output::{self, Summary, Timing};
use coloc_sim::runner::{calibrate, run_seed};
use coloc_sim::scenario::{Scenario, ScenarioError};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(name = "coloc-sim", version, about = "Cooperative indoor localization simulator")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run every variant for every user over R seeds; print the table and write DIR.
    Run {
        scenario: PathBuf,
        /// Number of seeds (default: the scenario's run.runs).
        #[arg(long)]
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
    },
    /// Fit the path-loss model on the scenario's calibration walk and compare with the truth.
    Calibrate { scenario: PathBuf },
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

fn real_main() -> Result<()> {
    match Cli::parse().command {
        Command::Run {
            scenario,
            runs,
            seed,
            out,
            jobs,
            variants,
        } => run(scenario, runs, seed, out, jobs, variants),
        Command::Calibrate { scenario } => {
            let sc = Scenario::load(&scenario)?;
            let map = sc.floor_map().context("building the floor map")?;
            let fit = calibrate(&sc, &map).context("fitting the path-loss model")?;
            let r = &sc.radio;
            println!(
                "calibration walk: {} s, seed {}, {} anchor readings",
                sc.calibration.duration_s, sc.calibration.seed, fit.pairs
            );
            println!(
                "fitted  P0 = {:.2} dBm at 1 m, exponent = {:.3}, sigma = {:.2} dB",
                fit.model.p0_dbm, fit.model.exponent, fit.model.sigma_db
            );
            println!(
                "residuals: mean {:.3} dB, max |r| {:.2} dB",
                fit.residual_mean_db, fit.residual_max_abs_db
            );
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
            Ok(())
        }
    }
}

fn run(
    path: PathBuf,
    runs: Option<u32>,
    seed: Option<u64>,
    out: Option<PathBuf>,
    jobs: Option<usize>,
    variants: Option<Vec<Variant>>,
) -> Result<()> {
    let started = Instant::now();
    let sc = Scenario::load(&path)?;
    let runs = runs.unwrap_or(sc.run.runs).max(1);
    let seed = seed.unwrap_or(sc.run.seed);
    let variants = variants.unwrap_or_else(|| Variant::ALL.to_vec());
    let out = out.unwrap_or_else(|| PathBuf::from("out").join(&sc.name));
    let map = Arc::new(sc.floor_map().context("building the floor map")?);
    let fit = calibrate(&sc, &map).context("calibrating the path-loss model on the calibration walk")?;
    let model = fit.model;
    println!(
        "{}: {} users, {} anchors, {} s, {} runs from seed {}; calibrated P0 {:.1} dBm, n {:.2}, sigma {:.1} dB",
        sc.name,
        sc.users.len(),
        sc.anchors.len(),
        sc.run.duration_s,
        runs,
        seed,
        model.p0_dbm,
        model.exponent,
        model.sigma_db
    );

    let total = u64::from(runs) * (variants.len() * sc.users.len()) as u64;
    let bar = ProgressBar::with_draw_target(
        Some(total),
        if std::io::stdout().is_terminal() {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        },
    );
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} user-runs  {elapsed} (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let jobs = jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .clamp(1, runs as usize);
    let tick = || bar.inc(1);
    let mut outcomes: Vec<_> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..jobs)
            .map(|w| {
                let (sc, map, variants, tick) = (&sc, &map, &variants, &tick);
                s.spawn(move || {
                    (0..runs)
                        .filter(|r| *r as usize % jobs == w)
                        .map(|r| run_seed(sc, map, model, variants, r, seed + u64::from(r), tick))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect::<Result<Vec<_>, _>>()
    })
    .context("configuring the agents")?;
    bar.finish_and_clear();
    outcomes.sort_by_key(|o| o.run);

    let entries: Vec<_> = output::results(&outcomes, &variants)
        .into_iter()
        .map(|(e, _)| e)
        .collect();
    print!("{}", output::table(&entries));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let rows = outcomes
        .iter()
        .flat_map(|o| o.variants.iter().flat_map(|v| v.rows.iter().copied()));
    let csv = out.join("errors.csv");
    std::fs::write(&csv, output::errors_csv(rows)).with_context(|| format!("writing {}", csv.display()))?;
    output::write_plots(&out, &sc, &outcomes, &variants)?;
    let wall_s = started.elapsed().as_secs_f64();
    let simulated_s = f64::from(runs) * sc.run.duration_s;
    let summary = Summary {
        scenario: sc.name.clone(),
        seed,
        runs,
        calibration: output::calibration_summary(&fit),
        results: entries,
        pdr: output::PdrSummary {
            steps_true: outcomes.iter().map(|o| o.steps_true).sum(),
            steps_detected: outcomes
                .iter()
                .filter_map(|o| o.variants.first())
                .map(|v| v.steps_detected)
                .sum(),
        },
        timing: Timing {
            wall_s,
            simulated_s,
            realtime_factor: simulated_s / wall_s,
        },
    };
    let json = out.join("summary.json");
    std::fs::write(&json, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    println!(
        "{} simulated s in {:.1} s wall ({:.0}x real time, {} threads); wrote {}",
        simulated_s,
        wall_s,
        simulated_s / wall_s,
        jobs,
        out.display()
    );
    Ok(())
}
