//! The xyz10 pipeline: issue 13's plain step-and-heading dead reckoning
//! ([`baselines::plain_dead_reckoning`]), coloc's own dead reckoning, `pdr` and `pdr-map` from
//! the first waypoint, scored at the later waypoints. Each trace's notes in `summary.json` put
//! the two dead reckonings' step counts and path lengths beside the waypoints' polyline, and how
//! far the agent's front-end heading on the `rv` stream strays from the rotation-vector yaw.

use super::{
    ErrorPoint, EvalError, EvalOptions, EvalReport, EvalRow, Plot, agent_config, median, p50_p90, row, to_json,
};
use crate::baselines::{self, Track, track_at};
use crate::xyz10::{self, FloorPlan, Xyz10Trace};
use coloc_filter::{Agent, FilterConfig, FloorMap, MapError, PathLossModel, Variant, dist_m, replay_steps};
use coloc_lab::metrics::quantile;
use coloc_types::{AccelSample, MagSample, P2, SensorBatch};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How well the filters know where a walk starts, m per axis: the first waypoint, as the dead
/// reckoning baselines are given it (the waypoints are placed by hand on the floor plan).
pub const START_SIGMA_M: f64 = 0.5;

/// The path-loss model of the xyz10 agents: unused, as they hear no anchor (the beacons'
/// positions are not published), but an agent needs a valid one.
const UNUSED_PATH_LOSS: PathLossModel = PathLossModel {
    p0_dbm: -40.0,
    exponent: 2.0,
    sigma_db: 6.0,
};

/// Magnetometer samples synthesized from the rotation vector: a horizontal 40 µT field pointing
/// to magnetic north, rotated into the phone frame.
///
/// Horizontal, so that the agent's tilt compensation (which levels the field with its own
/// low-passed gravity, not with the rotation vector's) does not leak a vertical component into
/// the heading: with a field dipping 45° (as it did first, like the Earth's at this site), a
/// gravity estimate tilted by δ turns the heading by about δ, and on these walks the front-end's
/// heading then strayed from the rotation-vector yaw by 1.1–2.6° at the median step and 2.9–7.0°
/// at the 90th percentile (up to 17°); with a horizontal field the error is of second order in
/// δ (0.4–0.5° and 1.0–2.1°).
pub fn synthetic_mag(trace: &Xyz10Trace) -> Vec<MagSample> {
    let field_enu = [0.0, SYNTHETIC_FIELD_UT, 0.0];
    trace
        .rotation
        .iter()
        .map(|r| {
            let [x, y, z, w] = r.quat_xyzw;
            // R (phone → ENU) from the unit quaternion; the phone-frame field is Rᵀ·b.
            let m = [
                [
                    1.0 - 2.0 * (y * y + z * z),
                    2.0 * (x * y - w * z),
                    2.0 * (x * z + w * y),
                ],
                [
                    2.0 * (x * y + w * z),
                    1.0 - 2.0 * (x * x + z * z),
                    2.0 * (y * z - w * x),
                ],
                [
                    2.0 * (x * z - w * y),
                    2.0 * (y * z + w * x),
                    1.0 - 2.0 * (x * x + y * y),
                ],
            ];
            let b = field_enu;
            let phone = std::array::from_fn(|j| (0..3).map(|i| m[i][j] * b[i]).sum());
            MagSample {
                stamp_ns: r.stamp_ns,
                mag_ut: phone,
            }
        })
        .collect()
}

/// Strength of the field [`synthetic_mag`] synthesizes.
pub const SYNTHETIC_FIELD_UT: f64 = 40.0;

/// Which magnetometer stream the agent gets on xyz10.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadingSource {
    /// Synthesized from the rotation vector.
    RotationVector,
    /// The raw magnetometer.
    Magnetometer,
}

/// The tick of the xyz10 runs.
const XYZ10_TICK_NS: u64 = 250_000_000;

/// Filter settings for one xyz10 trace: the defaults with more particles (sized when the start
/// was a pseudo-anchor that kept only the particles of a uniform draw near the first waypoint;
/// kept since, so the start prior is the only change it measured), and the online
/// compass correction switched off (`compass_min_samples` above the agent's sample buffer, so it
/// never fits): these walks of about a minute never turn a full circle, and the ellipse fit on
/// partial arcs passes the agent's coverage check yet bends the heading.
///
/// The motion noise is the one the agent had when this evaluation was built. The agent's defaults
/// were widened later for the simulated world, whose phone sways and whose yaw lags the walk; a
/// real rotation-vector yaw is steadier, and with the wider defaults the map matching loses one of
/// the walks. So xyz10 keeps the values it was first measured with, and goes without the
/// compass-bias state added later for the simulated world (on top of these values it helps PDR
/// alone but hurts the map-matched rows).
///
/// The step detector smooths over 0.25 s at the trace's rate ([`baselines::xyz10_step_detector`]),
/// not over the default 5 samples: see there why.
pub fn xyz10_filter(trace: &Xyz10Trace) -> FilterConfig {
    FilterConfig {
        particles: 20_000,
        step_detector: baselines::xyz10_step_detector(trace),
        compass_min_samples: 1_000_000,
        step_length_sigma_m: 0.1,
        heading_sigma_rad: 0.15,
        heading_bias_sigma_rad: 0.0,
        step_jitter_sigma_m: 0.05,
        // The step-length factor state was chosen on the simulated world after this evaluation's
        // motion noise was fixed; these walks keep that noise (README: with the state, `pdr-map`
        // scores worse here).
        step_scale_sigma: 0.0,
        ..FilterConfig::default()
    }
}

/// The motion noise settings the leave-one-walk-out row chooses among: `(name, step length σ m,
/// heading σ rad, jitter σ m, compass-bias prior σ rad)`. The first is [`xyz10_filter`]'s; the
/// third the agent's defaults (chosen for the simulated world).
pub const XYZ10_MOTION_CANDIDATES: [(&str, f64, f64, f64, f64); 4] = [
    ("narrow", 0.1, 0.15, 0.05, 0.0),
    ("narrow + compass bias", 0.1, 0.15, 0.05, 0.4),
    ("defaults", 0.2, 0.3, 0.15, 0.4),
    ("defaults without compass bias", 0.2, 0.3, 0.15, 0.0),
];

/// [`xyz10_filter`] with the motion noise of candidate `c` of [`XYZ10_MOTION_CANDIDATES`].
fn xyz10_filter_candidate(trace: &Xyz10Trace, c: usize) -> FilterConfig {
    let (_, length, heading, jitter, bias) = XYZ10_MOTION_CANDIDATES[c];
    FilterConfig {
        step_length_sigma_m: length,
        heading_sigma_rad: heading,
        step_jitter_sigma_m: jitter,
        heading_bias_sigma_rad: bias,
        ..xyz10_filter(trace)
    }
}

/// Runs the agent over one xyz10 trace from its first waypoint; returns the estimate track.
pub fn xyz10_filter_track(
    trace: &Xyz10Trace,
    map: &Arc<FloorMap>,
    variant: Variant,
    heading: HeadingSource,
    seed: u64,
) -> Result<Track, EvalError> {
    track_with(trace, map, variant, heading, xyz10_filter(trace), seed)
}

fn track_with(
    trace: &Xyz10Trace,
    map: &Arc<FloorMap>,
    variant: Variant,
    heading: HeadingSource,
    filter: FilterConfig,
    seed: u64,
) -> Result<Track, EvalError> {
    let start = trace.waypoints.first().ok_or(EvalError::NoWaypoint)?;
    let mag = match heading {
        HeadingSource::RotationVector => synthetic_mag(trace),
        HeadingSource::Magnetometer => trace.mag.clone(),
    };
    let cfg = agent_config(variant, filter, UNUSED_PATH_LOSS, Vec::new(), map, seed);
    let mut agent = Agent::new(cfg).map_err(EvalError::Agent)?;
    agent.start_at(start.pos_m, START_SIGMA_M);
    let end_ns = trace
        .waypoints
        .last()
        .map_or(start.stamp_ns, |w| w.stamp_ns)
        .max(trace.accel.last().map_or(0, |a| a.stamp_ns));
    let window = |prev: u64, now: u64| -> (Vec<AccelSample>, Vec<MagSample>) {
        let a0 = trace.accel.partition_point(|s| s.stamp_ns <= prev);
        let a1 = trace.accel.partition_point(|s| s.stamp_ns <= now);
        let m0 = mag.partition_point(|s| s.stamp_ns <= prev);
        let m1 = mag.partition_point(|s| s.stamp_ns <= now);
        (trace.accel[a0..a1].to_vec(), mag[m0..m1].to_vec())
    };
    // Samples before the start warm up gravity and the compass; the particles start around the
    // first waypoint and only move with steps after it.
    let first_ns = trace
        .accel
        .first()
        .map_or(start.stamp_ns, |a| a.stamp_ns)
        .min(start.stamp_ns);
    let mut track = Vec::new();
    let mut prev = first_ns.saturating_sub(1);
    let mut now = start.stamp_ns;
    loop {
        let (accel, mag) = window(prev, now);
        let input = SensorBatch {
            stamp_ns: now,
            accel,
            mag,
            ..SensorBatch::default()
        };
        let out = agent.step(&input, &[]);
        track.push((now, out.estimate_m));
        if now >= end_ns {
            break;
        }
        prev = now;
        now = (now + XYZ10_TICK_NS).min(end_ns);
    }
    Ok(track)
}

/// The map of the variants without map matching: no walls, but the floor plan's bounds (a
/// phone in the building is inside its outline, so no estimate leaves it).
pub fn open_map(bounds_m: &[f64; 4]) -> Result<FloorMap, MapError> {
    FloorMap::new(Vec::new(), *bounds_m, 10.0)
}

fn trace_files(dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
    let data = dir.join("path_data_files");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&data)
        .map_err(|source| EvalError::ListTraces {
            dir: data.clone(),
            source,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "txt"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(EvalError::NoTraces { dir: data });
    }
    Ok(files)
}

/// The floor plan and the traces (named by file stem, sorted) of an `xyz10_site1_F1` folder.
pub fn load_xyz10(dir: &Path) -> Result<(FloorPlan, Vec<(String, Xyz10Trace)>), EvalError> {
    let plan = xyz10::read_floor_plan(&dir.join("geojson_map.json"))?;
    let mut traces = Vec::new();
    for f in trace_files(dir)? {
        let name = f
            .file_stem()
            .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
        let trace = xyz10::read_trace(&f)?;
        // The waypoints are the ground truth: one off the plan is a broken file, not an error
        // of the filters to score.
        let [x0, y0, x1, y1] = plan.bounds_m;
        if let Some(w) = trace
            .waypoints
            .iter()
            .find(|w| !(x0..=x1).contains(&w.pos_m[0]) || !(y0..=y1).contains(&w.pos_m[1]))
        {
            return Err(crate::ReadError::malformed(
                &f,
                w.line,
                format!(
                    // Debug: 1e300 stays short.
                    "waypoint ({:?}, {:?}) m is off the floor plan [{x0:.1}, {y0:.1}] – [{x1:.1}, {y1:.1}] m",
                    w.pos_m[0], w.pos_m[1]
                ),
            )
            .into());
        }
        traces.push((name, trace));
    }
    Ok((plan, traces))
}

/// A row of the xyz10 table.
#[derive(Debug, Clone, Copy)]
enum Method {
    /// Issue 13's plain step-and-heading dead reckoning ([`baselines::plain_dead_reckoning`]).
    Plain,
    /// coloc's own dead reckoning: the agent's step detector, rotation-vector yaw
    /// ([`baselines::xyz10_dead_reckoning`]).
    DeadReckoning,
    /// The agent's variant with a heading source.
    Filter(Variant, HeadingSource),
}

const METHODS: [(&str, Method); 6] = [
    ("plain PDR (issue 13's statement)", Method::Plain),
    ("dead-reckoning (rv)", Method::DeadReckoning),
    ("pdr (rv)", Method::Filter(Variant::Pdr, HeadingSource::RotationVector)),
    (
        "pdr-map (rv)",
        Method::Filter(Variant::PdrMap, HeadingSource::RotationVector),
    ),
    ("pdr (mag)", Method::Filter(Variant::Pdr, HeadingSource::Magnetometer)),
    (
        "pdr-map (mag)",
        Method::Filter(Variant::PdrMap, HeadingSource::Magnetometer),
    ),
];

/// The method whose run-0 track the map plot shows.
const PLOTTED_METHOD: &str = "pdr-map (rv)";

/// The Weinberg constant of both dead-reckoning baselines (and the agent's default).
const WEINBERG_K: f64 = 0.45;

/// What was read of one trace, and the dead reckoning's path beside the waypoints' polyline.
fn trace_notes(trace: &Xyz10Trace, plan: &FloorPlan) -> Result<serde_json::Value, EvalError> {
    let walkable = trace.waypoints.iter().filter(|w| plan.walkable(w.pos_m)).count();
    let (dr, dr_steps) = baselines::xyz10_dead_reckoning(trace, WEINBERG_K).ok_or(EvalError::NoWaypoint)?;
    let path_len = |p: &mut dyn Iterator<Item = P2>| {
        let v: Vec<P2> = p.collect();
        v.windows(2).map(|w| dist_m(w[0], w[1])).sum::<f64>()
    };
    let (plain, plain_steps) = baselines::plain_dead_reckoning(trace, WEINBERG_K).ok_or(EvalError::NoWaypoint)?;
    let waypoint_path_m = path_len(&mut trace.waypoints.iter().map(|w| w.pos_m));
    let dr_path_m = path_len(&mut dr.iter().map(|p| p.1));
    let (front_steps, heading_p50, heading_p90) = front_end_heading_error_deg(trace);
    Ok(serde_json::json!({
        "waypoints": trace.waypoints.len(),
        "waypoints_walkable": walkable,
        "accel": trace.accel.len(),
        "accel_rate_hz": trace.accel_rate_hz(),
        "mag": trace.mag.len(),
        "rotation": trace.rotation.len(),
        "plain_steps": plain_steps,
        "plain_path_m": path_len(&mut plain.iter().map(|p| p.1)),
        "step_smoothing_samples": baselines::xyz10_step_detector(trace).smoothing_samples,
        "dead_reckoning_steps": dr_steps,
        "dead_reckoning_path_m": dr_path_m,
        "front_end_rv": {
            "steps": front_steps,
            "heading_minus_rv_yaw_abs_deg_p50": heading_p50,
            "heading_minus_rv_yaw_abs_deg_p90": heading_p90,
        },
        "waypoint_polyline_m": waypoint_path_m,
        "duration_s": trace.waypoints.last().map_or(0, |w| w.stamp_ns - trace.waypoints[0].stamp_ns) as f64 * 1e-9,
        "skipped": trace.skipped,
    }))
}

/// The agent's motion front-end on the `rv` stream, replayed from the first waypoint: its steps,
/// and the median and 90th percentile of |its heading − the rotation-vector yaw| at each step, in
/// degrees (what tilt compensation with the front-end's own gravity adds to the yaw).
fn front_end_heading_error_deg(trace: &Xyz10Trace) -> (usize, f64, f64) {
    let start_ns = trace.waypoints.first().map_or(0, |w| w.stamp_ns);
    let steps = replay_steps(
        Variant::Pdr,
        &xyz10_filter(trace),
        std::f64::consts::FRAC_PI_2,
        &trace.accel,
        &synthetic_mag(trace),
    );
    let mut err: Vec<f64> = steps
        .iter()
        .filter(|s| s.stamp_ns >= start_ns)
        .filter_map(|s| {
            let k = trace.rotation.partition_point(|r| r.stamp_ns <= s.stamp_ns);
            let yaw = trace.rotation.get(k.checked_sub(1)?)?.yaw_rad();
            let d = (s.heading_rad - yaw).rem_euclid(std::f64::consts::TAU);
            Some(d.min(std::f64::consts::TAU - d).to_degrees())
        })
        .collect();
    err.sort_by(f64::total_cmp);
    (err.len(), quantile(&err, 0.5), quantile(&err, 0.9))
}

/// The floor map (for `pdr-map`) and the wall-free map (for `pdr`).
struct Maps {
    floor: Arc<FloorMap>,
    open: Arc<FloorMap>,
}

/// Tracks by run (seed offset).
type Runs = Vec<(u32, Track)>;

/// The tracks of one method on one trace: the baseline once, a filter once per seed.
fn method_runs(
    trace: &Xyz10Trace,
    method: Method,
    maps: &Maps,
    opts: &EvalOptions,
) -> Result<(&'static str, Runs), EvalError> {
    match method {
        Method::Plain => {
            let (track, _) = baselines::plain_dead_reckoning(trace, WEINBERG_K).ok_or(EvalError::NoWaypoint)?;
            Ok(("baseline", vec![(0, track)]))
        }
        Method::DeadReckoning => {
            let (track, _) = baselines::xyz10_dead_reckoning(trace, WEINBERG_K).ok_or(EvalError::NoWaypoint)?;
            Ok(("baseline", vec![(0, track)]))
        }
        Method::Filter(variant, heading) => {
            let mut v = Vec::new();
            for r in 0..opts.runs {
                let m = if variant.uses_map() { &maps.floor } else { &maps.open };
                v.push((
                    r,
                    xyz10_filter_track(trace, m, variant, heading, opts.seed + u64::from(r))?,
                ));
            }
            Ok(("filter", v))
        }
    }
}

/// Scores each run's track at the waypoints after the first; pushes the points, returns the
/// errors per run.
fn score_runs(
    walk: &str,
    label: &str,
    trace: &Xyz10Trace,
    runs: &[(u32, Track)],
    points: &mut Vec<ErrorPoint>,
) -> Vec<Vec<f64>> {
    let mut errs_per_run = Vec::new();
    for (r, track) in runs {
        let mut errs = Vec::new();
        for w in trace.waypoints.iter().skip(1) {
            let Some(est) = track_at(track, w.stamp_ns) else {
                continue;
            };
            let e = dist_m(est, w.pos_m);
            errs.push(e);
            points.push(ErrorPoint {
                walk: walk.to_string(),
                method: label.to_string(),
                run: *r,
                t_s: w.stamp_ns.saturating_sub(trace.waypoints[0].stamp_ns) as f64 * 1e-9,
                true_m: w.pos_m,
                estimate_m: est,
                error_m: e,
            });
        }
        errs_per_run.push(errs);
    }
    errs_per_run
}

/// The errors of every trace by method, in the order methods first appear.
#[derive(Default)]
struct Pooled(Vec<(String, &'static str, Vec<Vec<f64>>)>);

impl Pooled {
    fn add(&mut self, label: &str, kind: &'static str, errs_per_run: Vec<Vec<f64>>) {
        match self.0.iter_mut().find(|p| p.0 == label) {
            Some(p) => {
                for (acc, e) in p.2.iter_mut().zip(errs_per_run) {
                    acc.extend(e);
                }
            }
            None => self.0.push((label.to_string(), kind, errs_per_run)),
        }
    }

    fn rows(&self) -> impl Iterator<Item = EvalRow> + '_ {
        self.0.iter().map(|(label, kind, errs)| row("all", label, kind, errs))
    }
}

pub(super) fn eval_xyz10(opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    let (plan, traces) = load_xyz10(&opts.path)?;
    let maps = Maps {
        floor: Arc::new(plan.floor_map(2.0).map_err(EvalError::map("building the floor map"))?),
        // PDR alone must not know the building either: the agent clamps particles of a variant
        // without the map to the map's bounds, which on a walk along the outline would act as a
        // wall.
        open: Arc::new(open_map(&plan.bounds_m).map_err(EvalError::map("building the open map"))?),
    };
    let mut points = Vec::new();
    let mut rows = Vec::new();
    let mut pooled = Pooled::default();
    let mut notes = serde_json::Map::new();
    let mut plot = Plot::default();
    let mut worse = Vec::new();
    for (name, trace) in &traces {
        notes.insert(name.clone(), trace_notes(trace, &plan)?);
        plot.true_tracks.push((
            format!("{name} waypoints"),
            trace.waypoints.iter().map(|w| w.pos_m).collect(),
        ));
        for (label, method) in METHODS {
            let (kind, runs) = method_runs(trace, method, &maps, opts)?;
            let errs_per_run = score_runs(name, label, trace, &runs, &mut points);
            if label == PLOTTED_METHOD
                && let Some((_, t)) = runs.first()
            {
                plot.est_tracks
                    .push((format!("{name} {label}"), t.iter().map(|p| p.1).collect()));
            }
            rows.push(row(name, label, kind, &errs_per_run));
            pooled.add(label, kind, errs_per_run);
        }
        worse.extend(worse_than_dead_reckoning(name, &rows));
    }
    rows.extend(pooled.rows());
    let (lowo_rows, lowo_notes) = leave_one_walk_out(&traces, &maps.floor, opts, &mut points)?;
    rows.extend(lowo_rows);
    notes.insert("leave_one_walk_out".into(), lowo_notes);
    let messages = worse
        .iter()
        .map(|w| {
            format!(
                "walk {} run {}: {} p50 {:.2} m is more than {WORSE_FACTOR}x its dead reckoning's {:.2} m",
                w.walk, w.run, w.method, w.p50_m, w.dead_reckoning_p50_m
            )
        })
        .collect();
    notes.insert("worse_than_dead_reckoning".into(), to_json("divergences", &worse)?);
    notes.insert(
        "floor_plan".into(),
        serde_json::json!({
            "walls": plan.walls_m.len(),
            "shops": plan.shops_m.len(),
            "bounds_m": plan.bounds_m,
            "beacon_positions": "unknown: the data set does not give them; no beacon or WiFi RSS is used",
        }),
    );
    notes.insert(
        "start".into(),
        serde_json::json!(format!(
            "particles drawn around the first waypoint, sigma {START_SIGMA_M} m per axis"
        )),
    );
    plot.walls_m = plan.walls_m;
    let mut report = EvalReport::new(opts, rows, points, notes, plot);
    report.summary.messages = messages;
    Ok(report)
}

/// The label of the leave-one-walk-out row.
pub const LOWO_METHOD: &str = "pdr-map (rv), motion chosen leave-one-walk-out";

/// First seed of the runs that choose (never the reported seeds 1–10).
const CHOOSING_SEED: u64 = 101;

/// `pdr-map (rv)` with its motion noise chosen leave-one-walk-out: for each walk, the candidate
/// of [`XYZ10_MOTION_CANDIDATES`] whose median over seeds 101… of the other walks' pooled p50 is
/// lowest, then run on the held-out walk with the reported seeds. Rows per walk and pooled; the
/// choices in the notes.
fn leave_one_walk_out(
    traces: &[(String, Xyz10Trace)],
    map: &Arc<FloorMap>,
    opts: &EvalOptions,
    points: &mut Vec<ErrorPoint>,
) -> Result<(Vec<EvalRow>, serde_json::Value), EvalError> {
    let variant = Variant::PdrMap;
    let rv = HeadingSource::RotationVector;
    // errs[c][w][run]: candidate c on walk w, choosing seeds.
    let mut errs = vec![vec![Vec::new(); traces.len()]; XYZ10_MOTION_CANDIDATES.len()];
    for (c, per_walk) in errs.iter_mut().enumerate() {
        for ((name, trace), e) in traces.iter().zip(per_walk.iter_mut()) {
            let runs = (0..opts.runs)
                .map(|r| {
                    let seed = CHOOSING_SEED + u64::from(r);
                    Ok((
                        r,
                        track_with(trace, map, variant, rv, xyz10_filter_candidate(trace, c), seed)?,
                    ))
                })
                .collect::<Result<Vec<_>, EvalError>>()?;
            *e = score_runs(name, "", trace, &runs, &mut Vec::new());
        }
    }
    let mut rows = Vec::new();
    let mut pooled: Vec<Vec<f64>> = vec![Vec::new(); opts.runs as usize];
    let mut choices = serde_json::Map::new();
    for (w, (name, trace)) in traces.iter().enumerate() {
        let score = |c: usize| {
            let per_run: Vec<f64> = (0..opts.runs as usize)
                .map(|r| {
                    let other: Vec<f64> = (0..traces.len())
                        .filter(|&v| v != w)
                        .flat_map(|v| errs[c][v][r].iter().copied())
                        .collect();
                    p50_p90(&other).0
                })
                .collect();
            median(&per_run)
        };
        let chosen = (0..XYZ10_MOTION_CANDIDATES.len())
            .min_by(|&a, &b| score(a).total_cmp(&score(b)))
            .unwrap_or(0);
        choices.insert(
            name.clone(),
            serde_json::json!({
                "chosen": XYZ10_MOTION_CANDIDATES[chosen].0,
                "other_walks_p50_m": (0..XYZ10_MOTION_CANDIDATES.len())
                    .map(|c| (XYZ10_MOTION_CANDIDATES[c].0.to_string(), serde_json::json!(score(c))))
                    .collect::<serde_json::Map<_, _>>(),
            }),
        );
        let runs = (0..opts.runs)
            .map(|r| {
                let filter = xyz10_filter_candidate(trace, chosen);
                Ok((
                    r,
                    track_with(trace, map, variant, rv, filter, opts.seed + u64::from(r))?,
                ))
            })
            .collect::<Result<Vec<_>, EvalError>>()?;
        let e = score_runs(name, LOWO_METHOD, trace, &runs, points);
        for (acc, run) in pooled.iter_mut().zip(&e) {
            acc.extend_from_slice(run);
        }
        rows.push(row(name, LOWO_METHOD, "filter", &e));
    }
    rows.push(row("all", LOWO_METHOD, "filter", &pooled));
    Ok((rows, serde_json::Value::Object(choices)))
}

/// A filter run is flagged when its median error exceeds its dead reckoning's by this factor.
pub const WORSE_FACTOR: f64 = 2.0;

/// A filter run on one walk whose median error is more than [`WORSE_FACTOR`] times that of the
/// dead reckoning it is fed (the same steps and rotation-vector heading): a filter that loses
/// what its own input knows.
#[derive(Debug, Clone, Serialize)]
struct Divergence {
    walk: String,
    method: String,
    run: usize,
    p50_m: f64,
    dead_reckoning_p50_m: f64,
}

/// The `(rv)` filter runs of `walk` among `rows` that are [`WORSE_FACTOR`] × worse than the
/// walk's `dead-reckoning (rv)` row.
fn worse_than_dead_reckoning(walk: &str, rows: &[EvalRow]) -> Vec<Divergence> {
    let of_walk = || rows.iter().filter(move |r| r.walk == walk);
    let Some(dr) = of_walk().find(|r| r.method == "dead-reckoning (rv)") else {
        return Vec::new();
    };
    of_walk()
        .filter(|r| r.kind == "filter" && r.method.ends_with("(rv)"))
        .flat_map(|r| {
            r.p50_m_per_run
                .iter()
                .enumerate()
                .filter(|(_, p)| **p > WORSE_FACTOR * dr.p50_m)
                .map(|(run, p)| Divergence {
                    walk: walk.to_string(),
                    method: r.method.clone(),
                    run,
                    p50_m: *p,
                    dead_reckoning_p50_m: dr.p50_m,
                })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::xyz10::RotationSample;

    #[test]
    fn filter_runs_twice_as_bad_as_their_dead_reckoning_are_listed() {
        let mk = |method: &str, kind: &'static str, p50s: &[f64]| EvalRow {
            p50_m: p50s[0],
            p50_m_per_run: p50s.to_vec(),
            p90_m_per_run: p50s.to_vec(),
            ..row("w", method, kind, &[vec![1.0]])
        };
        let rows = [
            mk("dead-reckoning (rv)", "baseline", &[2.0]),
            mk("pdr (rv)", "filter", &[3.9, 4.1, 1.0]),
            mk("pdr (mag)", "filter", &[9.0]),
            mk("plain PDR (issue 13's statement)", "baseline", &[9.0]),
        ];
        let w = worse_than_dead_reckoning("w", &rows);
        assert_eq!(w.len(), 1, "{w:?}");
        assert_eq!((w[0].method.as_str(), w[0].run, w[0].p50_m), ("pdr (rv)", 1, 4.1));
        assert!(worse_than_dead_reckoning("other walk", &rows).is_empty());
    }

    #[test]
    fn synthetic_field_is_horizontal_north_in_any_orientation() {
        let quats = [
            [0.0, 0.0, 0.0, 1.0],
            [0.3, -0.2, 0.5, 0.0],
            [-0.6, 0.1, 0.2, 0.4],
            [0.05849466, 0.033627603, -0.7411096, 0.0],
        ];
        let trace = Xyz10Trace {
            rotation: quats
                .iter()
                .map(|q| {
                    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let mut q = q.map(|v| v / n);
                    if q[3] == 0.0 {
                        // Like the reader: w recovered from the unit norm.
                        q[3] = (1.0 - q[0] * q[0] - q[1] * q[1] - q[2] * q[2]).max(0.0).sqrt();
                    }
                    RotationSample {
                        stamp_ns: 0,
                        quat_xyzw: q,
                    }
                })
                .collect(),
            ..Xyz10Trace::default()
        };
        assert_eq!(synthetic_mag(&trace)[0].mag_ut, [0.0, SYNTHETIC_FIELD_UT, 0.0]);
        for (r, m) in trace.rotation.iter().zip(synthetic_mag(&trace)) {
            let [x, y, z, w] = r.quat_xyzw;
            // The phone-frame up and north axes: the third and second rows of R (phone → ENU).
            let up = [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ];
            let north = [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ];
            let dot = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| a[i] * b[i]).sum::<f64>();
            assert!(dot(m.mag_ut, up).abs() < 1e-9, "{m:?}");
            assert!((dot(m.mag_ut, north) - SYNTHETIC_FIELD_UT).abs() < 1e-9, "{m:?}");
        }
    }
}
