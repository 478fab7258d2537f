//! What a run leaves in `--out DIR`: `summary.json`, `errors.csv`, `cdf.svg`, `map.svg`.

use crate::metrics::error_stats;
use crate::plots::{ErrorSeries, MapPlot, Track, write_error_cdf_svg, write_map_svg};
use crate::runner::{ErrorRow, SeedOutcome};
use crate::scenario::Scenario;
use coloc_agent::Variant;
use coloc_agent::path_loss::PathLossFit;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

#[derive(Debug, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub seed: u64,
    pub runs: u32,
    pub calibration: CalibrationSummary,
    pub results: Vec<ResultEntry>,
    pub pdr: PdrSummary,
    pub timing: Timing,
}

#[derive(Debug, Serialize)]
pub struct CalibrationSummary {
    pub p0_dbm: f64,
    pub exponent: f64,
    pub sigma_db: f64,
    pub pairs: usize,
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
    /// Each seed's own median: the spread across seeds.
    pub p50_m_per_run: Vec<f64>,
    pub recoveries: usize,
    pub rejected_samples: usize,
    /// Estimates that were NaN or infinite (left out of the statistics; should be 0).
    pub non_finite_estimates: usize,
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
}

pub fn results(outcomes: &[SeedOutcome], variants: &[Variant]) -> Vec<ResultEntry> {
    variants
        .iter()
        .map(|&v| {
            let per_run: Vec<&crate::runner::VariantOutcome> = outcomes
                .iter()
                .filter_map(|o| o.variants.iter().find(|x| x.variant == v))
                .collect();
            let all: Vec<f64> = per_run.iter().flat_map(|o| o.rows.iter().map(|r| r.error_m)).collect();
            let stats = error_stats(&all);
            let ticks: usize = per_run.iter().map(|o| o.crlb_ticks).sum();
            let crlb_m = per_run.iter().map(|o| o.crlb_sum_m).sum::<f64>() / ticks as f64;
            let p50_m_per_run = per_run
                .iter()
                .map(|o| error_stats(&o.rows.iter().map(|r| r.error_m).collect::<Vec<_>>()).p50_m)
                .collect();
            ResultEntry {
                mode: "individual",
                variant: v.name(),
                p50_m: stats.p50_m,
                p90_m: stats.p90_m,
                rmse_m: stats.rmse_m,
                samples: stats.samples,
                crlb_m,
                crlb_ratio: stats.rmse_m / crlb_m,
                p50_m_per_run,
                recoveries: per_run.iter().map(|o| o.recoveries).sum(),
                rejected_samples: per_run.iter().map(|o| o.rejected_samples).sum(),
                non_finite_estimates: all.len() - stats.samples,
            }
        })
        .collect()
}

pub fn calibration_summary(fit: &PathLossFit) -> CalibrationSummary {
    CalibrationSummary {
        p0_dbm: fit.model.p0_dbm,
        exponent: fit.model.exponent,
        sigma_db: fit.model.sigma_db,
        pairs: fit.pairs,
    }
}

/// The paper-style table.
pub fn table(entries: &[ResultEntry]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<12} {:<9} {:>8} {:>8} {:>8} {:>8} {:>9}",
        "mode", "variant", "p50 [m]", "p90 [m]", "rmse [m]", "crlb [m]", "samples"
    );
    for e in entries {
        let _ = writeln!(
            s,
            "{:<12} {:<9} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>9}",
            e.mode, e.variant, e.p50_m, e.p90_m, e.rmse_m, e.crlb_m, e.samples
        );
    }
    s
}

pub fn errors_csv(rows: impl Iterator<Item = ErrorRow>) -> String {
    let mut s = String::from("run,user,variant,t_s,true_x_m,true_y_m,est_x_m,est_y_m,error_m\n");
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
            r.run,
            r.user.0,
            r.variant.name(),
            r.t_s,
            r.true_m[0],
            r.true_m[1],
            r.estimate_m[0],
            r.estimate_m[1],
            r.error_m
        );
    }
    s
}

/// The error CDF of every variant, and on the map the first run's tracks in the last variant run
/// (`pdr-map` unless `--variants` says otherwise).
pub fn write_plots(
    dir: &Path,
    sc: &Scenario,
    outcomes: &[SeedOutcome],
    variants: &[Variant],
) -> Result<(), crate::plots::PlotError> {
    let errors: Vec<(String, Vec<f64>)> = variants
        .iter()
        .map(|&v| {
            let e = outcomes
                .iter()
                .flat_map(|o| o.variants.iter().filter(|x| x.variant == v))
                .flat_map(|o| o.rows.iter().map(|r| r.error_m))
                .collect();
            (v.name().to_string(), e)
        })
        .collect();
    let series: Vec<ErrorSeries<'_>> = errors
        .iter()
        .map(|(l, e)| ErrorSeries { label: l, errors_m: e })
        .collect();
    write_error_cdf_svg(
        &dir.join("cdf.svg"),
        &format!("{}: individual error CDF", sc.name),
        &series,
    )?;

    let walls = sc.walls_m();
    let anchor_labels: Vec<String> = sc.anchors.iter().map(|a| format!("A{}", a.tag)).collect();
    let anchors: Vec<(&str, [f64; 2])> = sc
        .anchors
        .iter()
        .zip(&anchor_labels)
        .map(|(a, l)| (l.as_str(), a.position_m))
        .collect();
    let Some(first) = outcomes.first() else { return Ok(()) };
    let Some(shown) = first.variants.last() else {
        return Ok(());
    };
    let mut truth: Vec<(String, Vec<[f64; 2]>)> = Vec::new();
    let mut est: Vec<(String, Vec<[f64; 2]>)> = Vec::new();
    for u in &sc.users {
        let rows = shown.rows.iter().filter(|r| r.user.0 == u.id);
        truth.push((format!("user {} true", u.id), rows.clone().map(|r| r.true_m).collect()));
        est.push((
            format!("user {} {}", u.id, shown.variant.name()),
            rows.map(|r| r.estimate_m).collect(),
        ));
    }
    let t: Vec<Track<'_>> = truth.iter().map(|(l, p)| Track { label: l, points_m: p }).collect();
    let e: Vec<Track<'_>> = est.iter().map(|(l, p)| Track { label: l, points_m: p }).collect();
    let title = format!(
        "{}: run 0, true (solid) and {} estimate (dashed)",
        sc.name,
        shown.variant.name()
    );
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
