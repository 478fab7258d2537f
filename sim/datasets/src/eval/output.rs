//! What `coloc-sim eval` prints and writes: the table, `errors.csv`, `summary.json` and the
//! plots.

use super::{ErrorPoint, EvalError, EvalReport, EvalRow};
use coloc_lab::plots::{ErrorSeries, MapPlot, Track as PlotTrack, write_error_cdf_svg, write_map_svg};
use coloc_types::P2;
use std::fmt::Write as _;
use std::path::Path;

/// The printed table, one line per row; rows scored where they were calibrated say
/// `(in-sample)` after their walk, and a last line explains it.
pub fn table(rows: &[EvalRow]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<28} {:<34} {:<8} {:>8} {:>8} {:>8}",
        "walk", "method", "kind", "p50 [m]", "p90 [m]", "samples"
    );
    for r in rows {
        let walk = if r.in_sample {
            format!("{} (in-sample)", r.walk)
        } else {
            r.walk.clone()
        };
        let _ = writeln!(
            s,
            "{:<28} {:<34} {:<8} {:>8.2} {:>8.2} {:>8}",
            walk, r.method, r.kind, r.p50_m, r.p90_m, r.samples
        );
    }
    if rows.iter().any(|r| r.in_sample) {
        s.push_str("(in-sample: calibrated and scored on the same circle, an optimistic figure)\n");
    }
    s
}

pub fn errors_csv(points: &[ErrorPoint]) -> String {
    let mut s = String::from("walk,method,run,t_s,true_x_m,true_y_m,est_x_m,est_y_m,error_m\n");
    for p in points {
        let _ = writeln!(
            s,
            "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
            csv_field(&p.walk),
            csv_field(&p.method),
            p.run,
            p.t_s,
            p.true_m[0],
            p.true_m[1],
            p.estimate_m[0],
            p.estimate_m[1],
            p.error_m
        );
    }
    s
}

/// A text field as CSV (RFC 4180): quoted when it holds a comma, a quote or a line break
/// (method names such as "pdr-map (rv), motion chosen leave-one-walk-out" do).
fn csv_field(text: &str) -> std::borrow::Cow<'_, str> {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\"")).into()
    } else {
        text.into()
    }
}

/// Writes `summary.json`, `errors.csv`, `cdf.svg` (pooled errors per method, run 0 of filters)
/// and `map.svg` into `dir`.
pub fn write_outputs(dir: &Path, report: &EvalReport) -> Result<(), EvalError> {
    std::fs::create_dir_all(dir).map_err(|source| EvalError::CreateDir {
        path: dir.to_path_buf(),
        source,
    })?;
    let json = serde_json::to_string_pretty(&report.summary).map_err(EvalError::json("summary.json"))?;
    write(&dir.join("summary.json"), json)?;
    write(&dir.join("errors.csv"), errors_csv(&report.points))?;
    let mut methods: Vec<&str> = Vec::new();
    for p in &report.points {
        if !methods.contains(&p.method.as_str()) {
            methods.push(&p.method);
        }
    }
    let errors: Vec<Vec<f64>> = methods
        .iter()
        .map(|m| {
            report
                .points
                .iter()
                .filter(|p| p.method == *m && p.run == 0)
                .map(|p| p.error_m)
                .collect()
        })
        .collect();
    let series: Vec<ErrorSeries<'_>> = methods
        .iter()
        .zip(&errors)
        .map(|(l, e)| ErrorSeries { label: l, errors_m: e })
        .collect();
    let title = format!("{}: error CDF (run 0)", report.summary.dataset);
    write_error_cdf_svg(&dir.join("cdf.svg"), &title, &series)?;
    let anchors: Vec<(&str, P2)> = report.anchors_m.iter().map(|(l, p)| (l.as_str(), *p)).collect();
    let t: Vec<PlotTrack<'_>> = report
        .true_tracks
        .iter()
        .map(|(l, p)| PlotTrack { label: l, points_m: p })
        .collect();
    let e: Vec<PlotTrack<'_>> = report
        .est_tracks
        .iter()
        .map(|(l, p)| PlotTrack { label: l, points_m: p })
        .collect();
    let title = format!("{}: true (solid) and estimated (dashed), run 0", report.summary.dataset);
    write_map_svg(
        &dir.join("map.svg"),
        &MapPlot {
            title: &title,
            walls_m: &report.walls_m,
            anchors_m: &anchors,
            true_tracks: &t,
            estimated_tracks: &e,
        },
    )?;
    Ok(())
}

fn write(path: &Path, contents: String) -> Result<(), EvalError> {
    std::fs::write(path, contents).map_err(|source| EvalError::Write {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_method_name_with_a_comma_stays_one_csv_field() {
        assert_eq!(csv_field("pdr (rv)"), "pdr (rv)");
        assert_eq!(
            csv_field("pdr-map (rv), motion chosen"),
            "\"pdr-map (rv), motion chosen\""
        );
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
    }

    #[test]
    fn in_sample_rows_say_so() {
        let mut r = EvalRow {
            walk: "c1 M1".into(),
            method: "rss weighted centroid".into(),
            kind: "baseline",
            p50_m: 1.0,
            p90_m: 2.0,
            samples: 3,
            p50_m_per_run: vec![1.0],
            p90_m_per_run: vec![2.0],
            in_sample: false,
        };
        let t = table(std::slice::from_ref(&r));
        assert!(!t.contains("in-sample"), "{t}");
        assert!(!serde_json::to_string(&r).expect("json").contains("in_sample"));
        r.in_sample = true;
        let t = table(std::slice::from_ref(&r));
        assert!(t.lines().nth(1).expect("row").starts_with("c1 M1 (in-sample) "), "{t}");
        assert!(t.lines().last().expect("note").starts_with("(in-sample: "), "{t}");
        assert!(serde_json::to_string(&r).expect("json").contains("\"in_sample\":true"));
    }
}
