//! Scalability sweeps: one scenario at several numbers of users, a row per (users, transport,
//! mode, variant), written as `scale.csv` and as SVG curves against the number of users.

use std::path::{Path, PathBuf};

use crate::experiment::RunReport;
use crate::plots::{Curve, PlotError, write_curves_svg};

/// What one (users, transport, mode, variant) run cost and how well it did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ScaleRow {
    pub users: usize,
    pub transport: String,
    pub mode: String,
    pub variant: String,
    /// Wall seconds per simulated second, over the runs of this (users, transport, mode): the
    /// world, every filter, the transport, scoring and output together.
    pub wall_s_per_sim_s: f64,
    /// Time inside one agent's filter per tick, ms.
    pub cpu_ms_per_agent_per_tick: f64,
    /// Peak resident memory per agent, MB: each agent process's own (processes), or the lab
    /// process's peak over the run divided by the users (in-process).
    pub resident_mb_per_agent: Option<f64>,
    /// Bytes an agent sent per second (summaries, estimates, control; over a transport), or
    /// its summaries' bytes (in-process, decentralized).
    pub sent_bytes_per_agent_per_s: Option<f64>,
    /// Peer summaries an agent took per second, and the bytes of its belief topics (summaries
    /// and start-up pings; over a transport).
    pub summaries_received_per_agent_per_s: Option<f64>,
    pub summary_bytes_received_per_agent_per_s: Option<f64>,
    pub p50_m: f64,
    pub p90_m: f64,
    pub coverage90: f64,
    /// Of `wall_s_per_sim_s`: simulating the world, computing the bounds, running the mode.
    pub phases_s_per_sim_s: [f64; 3],
    /// Free-running runs (`--realtime`) only.
    pub free_running: Option<FreeRunFigures>,
}

/// What a free-running point measured, pooled over its runs.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FreeRunFigures {
    /// Active batches whose estimate never came back, of how many.
    pub estimates_missing: usize,
    pub estimates_expected: usize,
    /// Ticks with a batch sent more than a tick period after its time.
    pub ticks_behind: usize,
    /// 99th percentiles, ms: agent → world (the estimate's one hop), world → agent → world
    /// (a batch to its estimate: two hops and a filter step), agent → peer (summaries).
    pub estimate_p99_ms: Option<f64>,
    pub sensor_to_estimate_p99_ms: Option<f64>,
    pub summary_p99_ms: Option<f64>,
}

/// The rows of one run over `users` users: one per (mode, variant) result. `process_peak_kb` is
/// the lab process's peak resident memory over the run, for the agents that ran in it.
pub fn rows(users: usize, transport: &str, report: &RunReport, process_peak_kb: Option<u64>) -> Vec<ScaleRow> {
    let s = &report.summary;
    let t = &s.timing;
    let wall_s_per_sim_s = t.wall_s / t.simulated_s;
    let phases_s_per_sim_s = [t.world_s, t.bound_s, t.modes_s].map(|v| v / t.simulated_s);
    let n = users.max(1) as f64;
    s.results
        .iter()
        .map(|r| {
            let over_transport = r.transport.as_ref();
            let in_process_mb = process_peak_kb.map(|kb| kb as f64 / 1024.0 / n);
            ScaleRow {
                users,
                transport: if over_transport.is_some() {
                    transport
                } else {
                    "in-process"
                }
                .to_string(),
                mode: r.mode.to_string(),
                variant: r.variant.to_string(),
                wall_s_per_sim_s,
                cpu_ms_per_agent_per_tick: r.cpu_ms_per_tick / n,
                resident_mb_per_agent: over_transport.map_or(in_process_mb, |t| t.peak_resident_mb_per_agent),
                sent_bytes_per_agent_per_s: over_transport
                    .map(|t| {
                        let k = &t.bytes_per_agent_per_s;
                        k.belief + k.estimate + k.control
                    })
                    .or(r.summary_bytes_per_agent_per_s),
                summaries_received_per_agent_per_s: over_transport.map(|t| t.summaries_received_per_agent_per_s),
                summary_bytes_received_per_agent_per_s: over_transport.map(|t| t.belief_bytes_received_per_agent_per_s),
                p50_m: r.p50_m,
                p90_m: r.p90_m,
                coverage90: r.coverage90,
                phases_s_per_sim_s,
                free_running: over_transport
                    .and_then(|t| t.free_running.as_ref())
                    .map(|f| FreeRunFigures {
                        estimates_missing: f.estimates_missing,
                        estimates_expected: f.estimates_expected,
                        ticks_behind: f.ticks_behind,
                        estimate_p99_ms: f.estimate_latency_ms.map(|p| p.p99),
                        sensor_to_estimate_p99_ms: f.sensor_to_estimate_ms.map(|p| p.p99),
                        summary_p99_ms: f.summary_latency_ms.map(|p| p.p99),
                    }),
            }
        })
        .collect()
}

/// `scale.csv`: a header and a line per row; an unknown figure is an empty field.
pub fn csv(rows: &[ScaleRow]) -> String {
    let mut out = String::from(
        "users,transport,mode,variant,wall_s_per_sim_s,cpu_ms_per_agent_per_tick,resident_mb_per_agent,\
         sent_bytes_per_agent_per_s,summaries_received_per_agent_per_s,summary_bytes_received_per_agent_per_s,\
         p50_m,p90_m,coverage90,world_s_per_sim_s,bound_s_per_sim_s,modes_s_per_sim_s,\
         estimates_missing,estimates_expected,ticks_behind,estimate_p99_ms,sensor_to_estimate_p99_ms,summary_p99_ms\n",
    );
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.6}"));
    for r in rows {
        let free = r.free_running.as_ref().map_or_else(
            || ",,,,,".to_string(),
            |f| {
                format!(
                    "{},{},{},{},{},{}",
                    f.estimates_missing,
                    f.estimates_expected,
                    f.ticks_behind,
                    opt(f.estimate_p99_ms),
                    opt(f.sensor_to_estimate_p99_ms),
                    opt(f.summary_p99_ms)
                )
            },
        );
        out += &format!(
            "{},{},{},{},{:.6},{:.6},{},{},{},{},{:.4},{:.4},{:.4},{:.6},{:.6},{:.6},{free}\n",
            r.users,
            r.transport,
            r.mode,
            r.variant,
            r.wall_s_per_sim_s,
            r.cpu_ms_per_agent_per_tick,
            opt(r.resident_mb_per_agent),
            opt(r.sent_bytes_per_agent_per_s),
            opt(r.summaries_received_per_agent_per_s),
            opt(r.summary_bytes_received_per_agent_per_s),
            r.p50_m,
            r.p90_m,
            r.coverage90,
            r.phases_s_per_sim_s[0],
            r.phases_s_per_sim_s[1],
            r.phases_s_per_sim_s[2]
        );
    }
    out
}

/// One SVG per figure against the number of users, a curve per (transport, mode, variant);
/// returns the files written.
pub fn write_plots(dir: &Path, scenario: &str, rows: &[ScaleRow]) -> Result<Vec<PathBuf>, PlotError> {
    type Figure = fn(&ScaleRow) -> Option<f64>;
    let figures: [(&str, &str, Figure); 9] = [
        ("wall", "wall s per simulated s", |r| Some(r.wall_s_per_sim_s)),
        ("cpu", "filter ms per agent per tick", |r| {
            Some(r.cpu_ms_per_agent_per_tick)
        }),
        ("memory", "peak resident MB per agent", |r| r.resident_mb_per_agent),
        ("sent", "bytes sent per agent per s", |r| r.sent_bytes_per_agent_per_s),
        ("received", "summaries taken per agent per s", |r| {
            r.summaries_received_per_agent_per_s
        }),
        ("p50", "median error, m", |r| Some(r.p50_m)),
        ("p90", "90th percentile error, m", |r| Some(r.p90_m)),
        ("coverage90", "coverage of the 90 % disk", |r| Some(r.coverage90)),
        (
            "latency",
            "batch to estimate, 99th percentile, ms (free-running)",
            |r| r.free_running.as_ref()?.sensor_to_estimate_p99_ms,
        ),
    ];
    let mut keys: Vec<(&str, &str, &str)> = Vec::new();
    for r in rows {
        let k = (r.transport.as_str(), r.mode.as_str(), r.variant.as_str());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let mut written = Vec::new();
    for (name, y_desc, figure) in figures {
        let curves: Vec<Curve> = keys
            .iter()
            .map(|&(t, m, v)| Curve {
                label: format!("{m} {v} ({t})"),
                points: rows
                    .iter()
                    .filter(|r| (r.transport.as_str(), r.mode.as_str(), r.variant.as_str()) == (t, m, v))
                    .filter_map(|r| figure(r).map(|y| (r.users as f64, y)))
                    .collect(),
            })
            .filter(|c| !c.points.is_empty())
            .collect();
        if curves.is_empty() {
            continue;
        }
        let path = dir.join(format!("scale-{name}.svg"));
        write_curves_svg(&path, &format!("{scenario}: {y_desc}"), ["users", y_desc], &curves)?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(users: usize, mode: &str, resident: Option<f64>) -> ScaleRow {
        ScaleRow {
            users,
            transport: "iceoryx2".into(),
            mode: mode.into(),
            variant: "pdr-map".into(),
            wall_s_per_sim_s: 0.5,
            cpu_ms_per_agent_per_tick: 1.25,
            resident_mb_per_agent: resident,
            sent_bytes_per_agent_per_s: Some(300.0),
            summaries_received_per_agent_per_s: Some(2.0 * (users - 1) as f64),
            summary_bytes_received_per_agent_per_s: None,
            p50_m: 1.5,
            p90_m: 3.25,
            coverage90: 0.9,
            phases_s_per_sim_s: [0.125, 0.0625, 0.25],
            free_running: (users == 16).then_some(FreeRunFigures {
                estimates_missing: 2,
                estimates_expected: 1000,
                ticks_behind: 0,
                estimate_p99_ms: Some(1.5),
                sensor_to_estimate_p99_ms: Some(4.0),
                summary_p99_ms: None,
            }),
        }
    }

    #[test]
    fn the_csv_has_a_line_per_row_and_leaves_unknown_figures_empty() {
        let text = csv(&[row(4, "decentralized", Some(12.5)), row(16, "individual", None)]);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        let columns = lines[0].split(',').count();
        assert!(lines.iter().all(|l| l.split(',').count() == columns), "{text}");
        assert!(
            lines[1].starts_with("4,iceoryx2,decentralized,pdr-map,0.500000,1.250000,12.500000,300.000000,6.000000,,")
        );
        assert!(lines[2].contains(",1.250000,,300.000000,30.000000,,"), "{}", lines[2]);
        assert!(
            lines[1].ends_with(",0.9000,0.125000,0.062500,0.250000,,,,,,"),
            "{}",
            lines[1]
        );
        assert!(
            lines[2].ends_with(",0.250000,2,1000,0,1.500000,4.000000,"),
            "{}",
            lines[2]
        );
    }

    #[test]
    fn a_plot_per_figure_that_has_points() {
        let dir = std::env::temp_dir().join(format!("coloc-scale-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let rows = [row(4, "decentralized", None), row(16, "decentralized", None)];
        let files = write_plots(&dir, "crowd", &rows).expect("plots");
        // No memory figure: no row has one; a latency figure from the free-running one.
        assert_eq!(files.len(), 8);
        assert!(files.iter().any(|f| f.ends_with("scale-latency.svg")));
        assert!(!files.iter().any(|f| f.ends_with("scale-memory.svg")));
        let svg = std::fs::read_to_string(dir.join("scale-p90.svg")).expect("written");
        assert!(
            svg.contains("decentralized pdr-map (iceoryx2)") && svg.contains("<circle"),
            "{svg}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
