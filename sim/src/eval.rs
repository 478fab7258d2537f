//! `coloc-sim eval DATASET PATH`: coloc's filters on real recordings, beside plain baselines.
//!
//! - **xyz10** (`PATH` = the `xyz10_site1_F1` folder): for each of the traces, the raw
//!   step-counting dead reckoning ([`baselines::xyz10_dead_reckoning`]), the agent's `pdr`
//!   variant (PDR alone) and its `pdr-map` variant (PDR + map matching on the GeoJSON walls), all
//!   started at the first waypoint and scored at every later waypoint by interpolating the
//!   estimate in time. The agent has no input for an initial position (it starts uniform over the
//!   map), so the start is given to it as a pseudo-anchor at the first waypoint heard
//!   [`START_READINGS`] times at the first tick (see [`start_fix`]); no beacon or AP is used,
//!   their positions being unknown. Heading: the agent takes it from a magnetometer. Two sources
//!   are run: `rv`, magnetometer samples synthesized from the Android rotation vector (a unit
//!   field pointing to magnetic north, rotated into the phone frame: the agent's tilt-compensated
//!   heading is then the rotation-vector yaw, the same heading the baseline uses), and `mag`, the
//!   raw magnetometer. The agent's online ellipse correction is off on xyz10 ([`xyz10_filter`]
//!   says why), and the `pdr` rows run on a wall-free map wider than the floor ([`open_map`]):
//!   the agent clamps a variant without the map to the map's bounds, which would act as the
//!   building's outline.
//! - **rtt_two_phones** (`PATH` = the `Laboratory` folder, or any scenario folder with circles
//!   1..5): path loss and RTT bias fitted on circle 1 per phone, evaluated on circles 2–5 for
//!   both phones: RSS weighted centroid, RSS least-squares multilateration, RTT multilateration
//!   with the constant bias removed, the same smoothed by a constant-velocity Kalman filter, and
//!   the agent's `rss` variant (AP RSS only, random-walk motion). Scans that repeat the previous
//!   scan's AP values are dropped; every remaining scan is scored once, against the ground truth
//!   of that row. The random-walk σ of the filter and the Kalman's process noise are chosen on
//!   circle 1 (the calibration circle) from a fixed candidate list, never on circles 2–5.
//!
//! Filter figures are the median over `runs` seeds of each seed's p50 / p90.

use crate::datasets::baselines::{
    self, Track, calibrate_phone, cv_kalman, rss_multilateration, rtt_multilateration, track_at, weighted_centroid,
};
use crate::datasets::rtt_two_phones::{self, PhoneLog, Walk};
use crate::datasets::xyz10::{self, FloorPlan, Xyz10Trace};
use crate::metrics::quantile;
use crate::plots::{ErrorSeries, MapPlot, Track as PlotTrack, write_error_cdf_svg, write_map_svg};
use anyhow::{Context, Result, bail};
use coloc_agent::agent::{AccelSample, AgentInput, MagSample, RfidReading};
use coloc_agent::floor_map::FloorMap;
use coloc_agent::geometry::{P2, dist_m};
use coloc_agent::{Agent, AgentConfig, FilterConfig, PathLossModel, TagId, UserId, Variant};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Dataset {
    Xyz10,
    RttTwoPhones,
}

impl Dataset {
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Xyz10 => "xyz10",
            Dataset::RttTwoPhones => "rtt-two-phones",
        }
    }
}

#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub dataset: Dataset,
    pub path: PathBuf,
    pub seed: u64,
    pub runs: u32,
}

/// One table row: a method on one walk (or `all`, the walks pooled).
#[derive(Debug, Clone, Serialize)]
pub struct EvalRow {
    pub walk: String,
    pub method: String,
    /// `baseline` (deterministic, one run) or `filter` (median over seeds).
    pub kind: &'static str,
    pub p50_m: f64,
    pub p90_m: f64,
    /// Scored points per run.
    pub samples: usize,
    pub p50_m_per_run: Vec<f64>,
    pub p90_m_per_run: Vec<f64>,
}

/// One scored point.
#[derive(Debug, Clone, Serialize)]
pub struct ErrorPoint {
    pub walk: String,
    pub method: String,
    pub run: u32,
    pub t_s: f64,
    pub true_m: P2,
    pub estimate_m: P2,
    pub error_m: f64,
}

#[derive(Debug, Serialize)]
pub struct EvalSummary {
    pub dataset: &'static str,
    pub path: String,
    pub seed: u64,
    pub runs: u32,
    pub rows: Vec<EvalRow>,
    /// Dataset-specific facts: what was read, calibrations, alignments, choices made on circle 1.
    pub notes: serde_json::Value,
    pub wall_s: f64,
}

#[derive(Debug)]
pub struct EvalReport {
    pub summary: EvalSummary,
    pub points: Vec<ErrorPoint>,
    /// For the map plot: walls, anchors, true and estimated tracks.
    pub walls_m: Vec<[P2; 2]>,
    pub anchors_m: Vec<(String, P2)>,
    pub true_tracks: Vec<(String, Vec<P2>)>,
    pub est_tracks: Vec<(String, Vec<P2>)>,
}

/// The tag of the xyz10 start pseudo-anchor.
pub const START_TAG: TagId = TagId(1_000_000);
/// How many pseudo-readings of the start tag the first tick carries.
pub const START_READINGS: usize = 10;
/// The start fix's path-loss model: the pseudo-readings say "within 0.5 m"; with σ = 6 dB a
/// particle 1 m away is 1σ off per reading, 2 m away 2σ.
pub const START_MODEL: PathLossModel = PathLossModel {
    p0_dbm: -40.0,
    exponent: 2.0,
    sigma_db: 6.0,
};

/// The pseudo-readings that give the agent its start position.
pub fn start_fix(stamp_ns: u64) -> Vec<RfidReading> {
    let rss = START_MODEL.expected_rss_dbm(0.0);
    (0..START_READINGS)
        .map(|_| RfidReading {
            stamp_ns,
            tag: START_TAG,
            rss_dbm: [Some(rss), None],
        })
        .collect()
}

/// Stats of one run's errors: (p50, p90).
fn p50_p90(errors: &[f64]) -> (f64, f64) {
    let mut s: Vec<f64> = errors.iter().copied().filter(|e| e.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    (quantile(&s, 0.5), quantile(&s, 0.9))
}

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|e| e.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    quantile(&s, 0.5)
}

/// A row from per-run error lists.
fn row(walk: &str, method: &str, kind: &'static str, runs: &[Vec<f64>]) -> EvalRow {
    let stats: Vec<(f64, f64)> = runs.iter().map(|e| p50_p90(e)).collect();
    let p50s: Vec<f64> = stats.iter().map(|s| s.0).collect();
    let p90s: Vec<f64> = stats.iter().map(|s| s.1).collect();
    EvalRow {
        walk: walk.to_string(),
        method: method.to_string(),
        kind,
        p50_m: median(&p50s),
        p90_m: median(&p90s),
        samples: runs.first().map_or(0, Vec::len),
        p50_m_per_run: p50s,
        p90_m_per_run: p90s,
    }
}

pub fn run(opts: &EvalOptions) -> Result<EvalReport> {
    let t0 = std::time::Instant::now();
    let mut report = match opts.dataset {
        Dataset::Xyz10 => eval_xyz10(opts)?,
        Dataset::RttTwoPhones => eval_rtt(opts)?,
    };
    report.summary.wall_s = t0.elapsed().as_secs_f64();
    Ok(report)
}

// ---------------------------------------------------------------------------------------------
// xyz10

/// Magnetometer samples synthesized from the rotation vector: a 40 µT field pointing to magnetic
/// north and 45° down, rotated into the phone frame.
pub fn synthetic_mag(trace: &Xyz10Trace) -> Vec<MagSample> {
    let field_enu = [0.0, 28.0, -28.0];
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

/// Filter settings for xyz10: the defaults with more particles, since the start fix keeps only
/// the particles near the first waypoint of a uniform draw over a 240 m × 176 m floor, and the
/// online compass correction switched off (`compass_min_samples` above the agent's 2400-sample
/// buffer, so it never fits): these 42–79 s walks never turn a full circle, and the ellipse fit
/// on partial arcs passes the agent's coverage check yet bends the heading (measured with it on,
/// 3 seeds: `pdr (rv)` 5.0 / 16.9 m and `pdr-map (mag)` 2.4 / 9.0 m pooled, against 4.6 / 9.5 m
/// for the raw heading without the map).
pub fn xyz10_filter() -> FilterConfig {
    FilterConfig {
        particles: 20_000,
        compass_min_samples: 1_000_000,
        ..FilterConfig::default()
    }
}

fn agent_config(
    variant: Variant,
    filter: FilterConfig,
    path_loss: PathLossModel,
    anchors: Vec<(TagId, P2)>,
    map: &Arc<FloorMap>,
    seed: u64,
) -> AgentConfig {
    AgentConfig {
        user: UserId(1),
        variant,
        filter,
        path_loss,
        anchors,
        map: Arc::clone(map),
        magnetic_north_map_rad: std::f64::consts::FRAC_PI_2,
        seed,
        cooperation: None,
    }
}

/// Runs the agent over one xyz10 trace from its first waypoint; returns the estimate track.
pub fn xyz10_filter_track(
    trace: &Xyz10Trace,
    map: &Arc<FloorMap>,
    variant: Variant,
    heading: HeadingSource,
    seed: u64,
) -> Result<Track> {
    let start = trace.waypoints.first().context("the trace has no waypoint")?;
    let mag = match heading {
        HeadingSource::RotationVector => synthetic_mag(trace),
        HeadingSource::Magnetometer => trace.mag.clone(),
    };
    let cfg = agent_config(
        variant,
        xyz10_filter(),
        START_MODEL,
        vec![(START_TAG, start.pos_m)],
        map,
        seed,
    );
    let mut agent = Agent::new(cfg).context("agent configuration")?;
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
    // Samples before the start warm up gravity and the compass; the particles are placed by the
    // start fix at the first tick, and they only move with steps after it.
    let first_ns = trace
        .accel
        .first()
        .map_or(start.stamp_ns, |a| a.stamp_ns)
        .min(start.stamp_ns);
    let mut track = Vec::new();
    let mut prev = first_ns.saturating_sub(1);
    let mut now = start.stamp_ns;
    let mut first = true;
    loop {
        let (accel, mag) = window(prev, now);
        let input = AgentInput {
            stamp_ns: now,
            accel,
            mag,
            rfid: if first { start_fix(start.stamp_ns) } else { Vec::new() },
            ..AgentInput::default()
        };
        first = false;
        let out = agent.step(&input);
        track.push((now, out.estimate_m));
        if now >= end_ns {
            break;
        }
        prev = now;
        now = (now + XYZ10_TICK_NS).min(end_ns);
    }
    Ok(track)
}

/// Margin of the wall-free map the variants without map matching run on.
pub const OPEN_MAP_MARGIN_M: f64 = 100.0;

/// No walls, the floor's bounds widened by [`OPEN_MAP_MARGIN_M`].
pub fn open_map(bounds_m: &[f64; 4]) -> Result<FloorMap, coloc_agent::floor_map::MapError> {
    let m = OPEN_MAP_MARGIN_M;
    FloorMap::new(
        Vec::new(),
        [bounds_m[0] - m, bounds_m[1] - m, bounds_m[2] + m, bounds_m[3] + m],
        10.0,
    )
}

fn trace_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let data = dir.join("path_data_files");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&data)
        .with_context(|| format!("listing {}", data.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "txt"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no trace (*.txt) in {}", data.display());
    }
    Ok(files)
}

pub fn load_xyz10(dir: &Path) -> Result<(FloorPlan, Vec<(String, Xyz10Trace)>)> {
    let plan = xyz10::read_floor_plan(&dir.join("geojson_map.json"))?;
    let mut traces = Vec::new();
    for f in trace_files(dir)? {
        let name = f
            .file_stem()
            .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
        traces.push((name, xyz10::read_trace(&f)?));
    }
    Ok((plan, traces))
}

fn eval_xyz10(opts: &EvalOptions) -> Result<EvalReport> {
    let (plan, traces) = load_xyz10(&opts.path)?;
    let map = Arc::new(plan.floor_map(2.0).context("building the floor map")?);
    // PDR alone must not know the building either: the agent clamps particles of a variant
    // without the map to the map's bounds, which on a walk along the outline would act as a wall.
    let open = Arc::new(open_map(&plan.bounds_m).context("building the open map")?);
    let mut points = Vec::new();
    let mut rows = Vec::new();
    let mut pooled: Vec<(String, &'static str, Vec<Vec<f64>>)> = Vec::new();
    let mut notes = serde_json::Map::new();
    let mut true_tracks = Vec::new();
    let mut est_tracks = Vec::new();
    let methods: [(&str, Option<(Variant, HeadingSource)>); 5] = [
        ("dead-reckoning (rv)", None),
        ("pdr (rv)", Some((Variant::Pdr, HeadingSource::RotationVector))),
        ("pdr-map (rv)", Some((Variant::PdrMap, HeadingSource::RotationVector))),
        ("pdr (mag)", Some((Variant::Pdr, HeadingSource::Magnetometer))),
        ("pdr-map (mag)", Some((Variant::PdrMap, HeadingSource::Magnetometer))),
    ];
    for (name, trace) in &traces {
        let walkable = trace.waypoints.iter().filter(|w| plan.walkable(w.pos_m)).count();
        let (dr, dr_steps) = baselines::xyz10_dead_reckoning(trace, 0.45).context("the trace has no waypoint")?;
        let path_len = |p: &mut dyn Iterator<Item = P2>| {
            let v: Vec<P2> = p.collect();
            v.windows(2).map(|w| dist_m(w[0], w[1])).sum::<f64>()
        };
        let waypoint_path_m = path_len(&mut trace.waypoints.iter().map(|w| w.pos_m));
        let dr_path_m = path_len(&mut dr.iter().map(|p| p.1));
        notes.insert(
            name.clone(),
            serde_json::json!({
                "waypoints": trace.waypoints.len(),
                "waypoints_walkable": walkable,
                "accel": trace.accel.len(),
                "mag": trace.mag.len(),
                "rotation": trace.rotation.len(),
                "dead_reckoning_steps": dr_steps,
                "dead_reckoning_path_m": dr_path_m,
                "waypoint_polyline_m": waypoint_path_m,
                "duration_s": trace.waypoints.last().map_or(0, |w| w.stamp_ns - trace.waypoints[0].stamp_ns) as f64 * 1e-9,
                "skipped": trace.skipped,
            }),
        );
        true_tracks.push((
            format!("{name} waypoints"),
            trace.waypoints.iter().map(|w| w.pos_m).collect(),
        ));
        for (label, method) in methods {
            let (kind, runs): (&'static str, Vec<(u32, Track)>) = match method {
                None => {
                    let (track, _) =
                        baselines::xyz10_dead_reckoning(trace, 0.45).context("the trace has no waypoint")?;
                    ("baseline", vec![(0, track)])
                }
                Some((variant, heading)) => {
                    let mut v = Vec::new();
                    for r in 0..opts.runs {
                        let m = if variant.uses_map() { &map } else { &open };
                        v.push((
                            r,
                            xyz10_filter_track(trace, m, variant, heading, opts.seed + u64::from(r))?,
                        ));
                    }
                    ("filter", v)
                }
            };
            let mut errs_per_run = Vec::new();
            for (r, track) in &runs {
                let mut errs = Vec::new();
                for w in trace.waypoints.iter().skip(1) {
                    let Some(est) = track_at(track, w.stamp_ns) else {
                        continue;
                    };
                    let e = dist_m(est, w.pos_m);
                    errs.push(e);
                    points.push(ErrorPoint {
                        walk: name.clone(),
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
            if label == "pdr-map (rv)"
                && let Some((_, t)) = runs.first()
            {
                est_tracks.push((format!("{name} {label}"), t.iter().map(|p| p.1).collect()));
            }
            rows.push(row(name, label, kind, &errs_per_run));
            match pooled.iter_mut().find(|p| p.0 == label) {
                Some(p) => {
                    for (acc, e) in p.2.iter_mut().zip(errs_per_run) {
                        acc.extend(e);
                    }
                }
                None => pooled.push((label.to_string(), kind, errs_per_run)),
            }
        }
    }
    for (label, kind, errs) in &pooled {
        rows.push(row("all", label, kind, errs));
    }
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
            "pseudo-anchor at the first waypoint, {START_READINGS} readings at the first tick, sigma {} dB",
            START_MODEL.sigma_db
        )),
    );
    Ok(EvalReport {
        summary: EvalSummary {
            dataset: opts.dataset.name(),
            path: opts.path.display().to_string(),
            seed: opts.seed,
            runs: opts.runs,
            rows,
            notes: serde_json::Value::Object(notes),
            wall_s: 0.0,
        },
        points,
        walls_m: plan.walls_m.clone(),
        anchors_m: Vec::new(),
        true_tracks,
        est_tracks,
    })
}

// ---------------------------------------------------------------------------------------------
// rtt_two_phones

/// Candidates for the `rss` filter's random-walk σ (m/√s), chosen on circle 1.
pub const RANDOM_WALK_CANDIDATES: [f64; 5] = [0.05, 0.1, 0.2, 0.4, 1.0];
/// Candidates for the Kalman's white-acceleration σ (m/s²), chosen on circle 1.
pub const KALMAN_ACCEL_CANDIDATES: [f64; 5] = [0.005, 0.01, 0.02, 0.05, 0.1];
/// Particles of the `rss` filter on the Laboratory floor (about 27 m × 11 m).
pub const RTT_PARTICLES: usize = 2000;

pub fn rtt_map(aps: &[(u32, P2)], walks: &[&Walk]) -> Result<Arc<FloorMap>> {
    let pts = aps.iter().map(|a| a.1).chain(
        walks
            .iter()
            .flat_map(|w| [&w.m1, &w.m2])
            .flat_map(|l| l.scans.iter().map(|s| s.truth_m)),
    );
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    // The bounds only hold the particles: the APs' hull plus 2 m. The ground truth is included so
    // a route outside the APs' hull stays reachable; it adds nothing on Laboratory (the routes
    // lie inside).
    for p in pts {
        b = [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])];
    }
    let bounds = [b[0] - 2.0, b[1] - 2.0, b[2] + 2.0, b[3] + 2.0];
    Ok(Arc::new(
        FloorMap::new(Vec::new(), bounds, 2.0).context("bounds of the AP area")?,
    ))
}

/// Per-scan fixes, clamped to the map's bounds (the APs' hull + 2 m): a least-squares fix from
/// three ranges can run off to hundreds of metres, which no user would accept either.
fn scan_fixes(
    log: &PhoneLog,
    bounds: [f64; 4],
    fix: impl Fn(&rtt_two_phones::PhoneScan) -> Option<P2>,
) -> Vec<(u64, Option<P2>, P2)> {
    let clamp = |p: P2| [p[0].clamp(bounds[0], bounds[2]), p[1].clamp(bounds[1], bounds[3])];
    log.fresh_scans()
        .into_iter()
        .map(|s| (s.stamp_ns(), fix(s).map(clamp), s.truth_m))
        .collect()
}

/// Errors of a per-scan method; a scan without a fix holds the previous fix (none before the
/// first: not scored).
fn fix_errors(fixes: &[(u64, Option<P2>, P2)]) -> ScoredRun {
    let mut last = None;
    let mut errs = Vec::new();
    let mut pts = Vec::new();
    for &(t, f, truth) in fixes {
        if f.is_some() {
            last = f;
        }
        if let Some(p) = last {
            errs.push(dist_m(p, truth));
            pts.push((t, truth, p));
        }
    }
    (errs, pts)
}

/// The `rss` filter over one phone's fresh scans; (stamp, truth, estimate) per scan.
pub fn rtt_rss_filter(
    log: &PhoneLog,
    aps: &[(u32, P2)],
    model: PathLossModel,
    map: &Arc<FloorMap>,
    random_walk_sigma: f64,
    seed: u64,
) -> Result<Vec<(u64, P2, P2)>> {
    let filter = FilterConfig {
        particles: RTT_PARTICLES,
        random_walk_sigma_m_per_sqrt_s: random_walk_sigma,
        ..FilterConfig::default()
    };
    let anchors = aps.iter().map(|&(n, p)| (TagId(n), p)).collect();
    let mut agent =
        Agent::new(agent_config(Variant::Rss, filter, model, anchors, map, seed)).context("agent configuration")?;
    let mut out = Vec::new();
    for s in log.fresh_scans() {
        let t = s.stamp_ns();
        let rfid = s
            .aps
            .iter()
            .enumerate()
            .filter_map(|(k, o)| {
                o.map(|o| RfidReading {
                    stamp_ns: t,
                    tag: TagId(k as u32 + 1),
                    rss_dbm: [Some(o.rss_dbm), None],
                })
            })
            .collect();
        let o = agent.step(&AgentInput {
            stamp_ns: t,
            rfid,
            ..AgentInput::default()
        });
        out.push((t, s.truth_m, o.estimate_m));
    }
    Ok(out)
}

fn eval_rtt(opts: &EvalOptions) -> Result<EvalReport> {
    let dir = &opts.path;
    let aps = rtt_two_phones::load_aps(dir)?;
    let mut walks = Vec::new();
    for c in 1..=5 {
        let w = rtt_two_phones::load_walk(dir, c).with_context(|| format!("circle {c} of {}", dir.display()))?;
        walks.push(w);
    }
    let map = rtt_map(&aps, &walks.iter().collect::<Vec<_>>())?;
    let mut notes = serde_json::Map::new();
    let mut rows = Vec::new();
    let mut points = Vec::new();
    let mut true_tracks = Vec::new();
    let mut est_tracks = Vec::new();
    notes.insert(
        "alignment".into(),
        serde_json::to_value(walks.iter().map(|w| (w.circle, w.alignment)).collect::<Vec<_>>())?,
    );
    notes.insert(
        "repeated_scans".into(),
        serde_json::to_value(
            walks
                .iter()
                .map(|w| (w.circle, w.m1.repeated_scans, w.m2.repeated_scans))
                .collect::<Vec<_>>(),
        )?,
    );
    type Pick<'a> = &'a dyn Fn(&Walk) -> &PhoneLog;
    let phones: [(&str, Pick<'_>); 2] = [("M1", &|w: &Walk| &w.m1), ("M2", &|w: &Walk| &w.m2)];
    let mut pooled: Vec<(String, &'static str, Vec<Vec<f64>>)> = Vec::new();
    for (phone, pick) in phones {
        let calib_log = pick(&walks[0]);
        let cal = calibrate_phone(calib_log).with_context(|| format!("path loss of {phone} on circle 1"))?;
        // Choices on circle 1 only.
        let mut best_rw = (f64::INFINITY, RANDOM_WALK_CANDIDATES[0]);
        for &s in &RANDOM_WALK_CANDIDATES {
            let pts = rtt_rss_filter(calib_log, &aps, cal.rss.model, &map, s, opts.seed)?;
            let (p50, _) = p50_p90(&pts.iter().map(|p| dist_m(p.1, p.2)).collect::<Vec<_>>());
            if p50 < best_rw.0 {
                best_rw = (p50, s);
            }
        }
        let rtt_fixes_c1 = scan_fixes(calib_log, map.bounds_m(), |s| {
            rtt_multilateration(s, &aps, cal.rtt_bias_m)
        });
        let mut best_q = (f64::INFINITY, KALMAN_ACCEL_CANDIDATES[0]);
        for &q in &KALMAN_ACCEL_CANDIDATES {
            let e = kalman_errors(&rtt_fixes_c1, q, cal.rtt_sigma_m.max(0.3)).0;
            let (p50, _) = p50_p90(&e);
            if p50 < best_q.0 {
                best_q = (p50, q);
            }
        }
        notes.insert(
            format!("{phone}_calibration_circle1"),
            serde_json::json!({
                "path_loss": cal.rss.model,
                "pairs": cal.rss.pairs,
                "rtt_bias_m": cal.rtt_bias_m,
                "rtt_sigma_m": cal.rtt_sigma_m,
                "random_walk_sigma_m_per_sqrt_s": best_rw.1,
                "random_walk_circle1_p50_m": best_rw.0,
                "kalman_accel_sigma_mps2": best_q.1,
            }),
        );
        for w in &walks[1..] {
            let log = pick(w);
            let walk = format!("c{} {phone}", w.circle);
            let model = cal.rss.model;
            let mut add = |label: &str, kind: &'static str, runs: Vec<ScoredRun>| {
                let errs: Vec<Vec<f64>> = runs.iter().map(|r| r.0.clone()).collect();
                for (r, (_, pts)) in runs.iter().enumerate() {
                    for &(t, truth, est) in pts {
                        points.push(ErrorPoint {
                            walk: walk.clone(),
                            method: label.to_string(),
                            run: r as u32,
                            t_s: t as f64 * 1e-9,
                            true_m: truth,
                            estimate_m: est,
                            error_m: dist_m(truth, est),
                        });
                    }
                }
                rows.push(row(&walk, label, kind, &errs));
                match pooled.iter_mut().find(|p| p.0 == label) {
                    Some(p) => {
                        for (acc, e) in p.2.iter_mut().zip(errs) {
                            acc.extend(e);
                        }
                    }
                    None => pooled.push((label.to_string(), kind, errs)),
                }
            };
            add(
                "rss weighted centroid",
                "baseline",
                vec![fix_errors(&scan_fixes(log, map.bounds_m(), |s| {
                    weighted_centroid(s, &aps, &model)
                }))],
            );
            add(
                "rss multilateration",
                "baseline",
                vec![fix_errors(&scan_fixes(log, map.bounds_m(), |s| {
                    rss_multilateration(s, &aps, &model)
                }))],
            );
            let rtt = scan_fixes(log, map.bounds_m(), |s| rtt_multilateration(s, &aps, cal.rtt_bias_m));
            add("rtt multilateration", "baseline", vec![fix_errors(&rtt)]);
            add(
                "rtt multilateration + cv kalman",
                "baseline",
                vec![kalman_errors(&rtt, best_q.1, cal.rtt_sigma_m.max(0.3))],
            );
            let mut runs = Vec::new();
            for r in 0..opts.runs {
                let pts = rtt_rss_filter(log, &aps, model, &map, best_rw.1, opts.seed + u64::from(r))?;
                runs.push((pts.iter().map(|p| dist_m(p.1, p.2)).collect(), pts));
            }
            if w.circle == 2 {
                true_tracks.push((format!("{phone} c2 true"), runs[0].1.iter().map(|p| p.1).collect()));
                est_tracks.push((
                    format!("{phone} c2 rss filter"),
                    runs[0].1.iter().map(|p| p.2).collect(),
                ));
            }
            add("rss filter (individual)", "filter", runs);
        }
    }
    for (label, kind, errs) in &pooled {
        rows.push(row("all", label, kind, errs));
    }
    notes.insert("aps".into(), serde_json::to_value(&aps)?);
    notes.insert(
        "scoring".into(),
        serde_json::json!(
            "circles 2-5, every scan that does not repeat the previous one, against that row's ground truth; a per-scan method without a fix (fewer than 3 APs) holds its previous fix"
        ),
    );
    Ok(EvalReport {
        summary: EvalSummary {
            dataset: opts.dataset.name(),
            path: opts.path.display().to_string(),
            seed: opts.seed,
            runs: opts.runs,
            rows,
            notes: serde_json::Value::Object(notes),
            wall_s: 0.0,
        },
        points,
        walls_m: Vec::new(),
        anchors_m: aps.iter().map(|(n, p)| (format!("AP{n}"), *p)).collect(),
        true_tracks,
        est_tracks,
    })
}

/// One run's errors and its (stamp, truth, estimate) points.
type ScoredRun = (Vec<f64>, Vec<(u64, P2, P2)>);

fn kalman_errors(fixes: &[(u64, Option<P2>, P2)], accel_sigma: f64, fix_sigma: f64) -> ScoredRun {
    let input: Vec<(u64, Option<P2>)> = fixes.iter().map(|f| (f.0, f.1)).collect();
    let smoothed = cv_kalman(&input, accel_sigma, fix_sigma);
    let joined: Vec<(u64, Option<P2>, P2)> = smoothed.iter().zip(fixes).map(|(s, f)| (f.0, s.1, f.2)).collect();
    fix_errors(&joined)
}

// ---------------------------------------------------------------------------------------------
// output

pub fn table(rows: &[EvalRow]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<28} {:<34} {:<8} {:>8} {:>8} {:>8}",
        "walk", "method", "kind", "p50 [m]", "p90 [m]", "samples"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{:<28} {:<34} {:<8} {:>8.2} {:>8.2} {:>8}",
            r.walk, r.method, r.kind, r.p50_m, r.p90_m, r.samples
        );
    }
    s
}

pub fn errors_csv(points: &[ErrorPoint]) -> String {
    let mut s = String::from("walk,method,run,t_s,true_x_m,true_y_m,est_x_m,est_y_m,error_m\n");
    for p in points {
        let _ = writeln!(
            s,
            "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
            p.walk, p.method, p.run, p.t_s, p.true_m[0], p.true_m[1], p.estimate_m[0], p.estimate_m[1], p.error_m
        );
    }
    s
}

/// Writes `summary.json`, `errors.csv`, `cdf.svg` (pooled errors per method, run 0 of filters)
/// and `map.svg` into `dir`.
pub fn write_outputs(dir: &Path, report: &EvalReport) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let json = serde_json::to_string_pretty(&report.summary)?;
    std::fs::write(dir.join("summary.json"), json).context("writing summary.json")?;
    std::fs::write(dir.join("errors.csv"), errors_csv(&report.points)).context("writing errors.csv")?;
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
