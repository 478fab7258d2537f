//! `coloc-sim eval DATASET PATH`: coloc's filters on real recordings, beside plain baselines.
//!
//! - **xyz10** (`PATH` = the `xyz10_site1_F1` folder): for each of the traces, the raw
//!   step-counting dead reckoning ([`baselines::xyz10_dead_reckoning`][dr]), the agent's `pdr`
//!   variant (PDR alone) and its `pdr-map` variant (PDR + map matching on the GeoJSON walls), all
//!   started at the first waypoint and scored at every later waypoint by interpolating the
//!   estimate in time. The agents' particles start around the first waypoint
//!   ([`coloc_filter::Agent::start_at`], σ [`START_SIGMA_M`]), the start the baselines are given;
//!   no beacon or AP is used, their positions being unknown. Heading: the agent takes it from a magnetometer. Two sources
//!   are run: `rv`, magnetometer samples synthesized from the Android rotation vector (a unit
//!   field pointing to magnetic north, rotated into the phone frame: the agent's tilt-compensated
//!   heading is then the rotation-vector yaw, the same heading the baseline uses), and `mag`, the
//!   raw magnetometer. The agent's online ellipse correction is off on xyz10 ([`xyz10_filter`]
//!   says why), and the `pdr` rows run on a wall-free map wider than the floor ([`open_map`]):
//!   the agent clamps a variant without the map to the map's bounds, which would act as the
//!   building's outline.
//! - **rtt_two_phones** (`PATH` = a venue folder such as `Laboratory` or `Canteen`): the circles
//!   are the numeric subfolders found, whatever their numbers ([`discover_circles`][dc];
//!   a folder missing a phone file is skipped, saying so). One circle calibrates
//!   ([`EvalOptions::calibrate_on`], default the lowest) and every other one is scored; a venue
//!   with a single circle is calibrated and scored on it, and those rows say `in_sample`. The APs
//!   are those the venue's AP table lists, every phone file has columns for and some scan hears
//!   ([`select_aps`][sa]); the others are named in [`EvalSummary::messages`]. Path
//!   loss and RTT bias are fitted on the calibration circle per phone, then evaluated on every
//!   scored circle for both phones: RSS weighted centroid, RSS least-squares multilateration, RTT
//!   multilateration with the constant bias removed, the same smoothed by a constant-velocity
//!   Kalman filter, and the agent's `rss` variant (AP RSS only, random-walk motion: the phones'
//!   IMU is logged at 2–5 Hz, too slow to see a step's bounce), and the same filter also fusing
//!   the RTT ranges (bias and σ from the calibration circle, its own random-walk σ chosen there).
//!   Scans that repeat the previous scan's AP values are dropped; every remaining scan is scored
//!   once, against the ground truth of that row. The random-walk σ of the filter and the
//!   Kalman's process noise are chosen on the calibration circle from a fixed candidate list,
//!   never on a scored circle (unless it is the only one). The filters run both phones' agents in
//!   lockstep ([`rtt_pair_filters`]): `individual` (AP RSS only) and `cooperative` (AP RSS + the
//!   phone-to-phone RSS fused against the other phone's belief summary of the previous tick),
//!   same seeds, so the difference is paired. The phone-to-phone path loss is fitted on the
//!   calibration circle at the aligned true distances ([`calibrate_peer`]; the exponent is held,
//!   the phones keeping a nearly constant distance there). Cooperative rows need
//!   [`MIN_PEER_READINGS`] aligned phone-to-phone readings, on the calibration circle (else on no
//!   circle) and on the scored circle; without them (no log, a log without `real_distance` to
//!   align it by, as in the Canteen, or too short a log) the individual rows are still reported
//!   and a message says why the cooperative ones are missing. Read the cooperative gain with
//!   care: on Laboratory the phone-to-phone RSS of circles 2–5 is stronger than on circle 1, so
//!   the circle-1 model reads the peer as closer than it is; the individual estimates sit too far
//!   apart, and that miscalibration is what pulls them together. With the peer P0 refitted on
//!   each evaluated circle (a diagnostic in `summary.json`, not a result) most of the gain
//!   disappears.
//!
//! - **getsensordata** (`PATH` = a site file, then one GetSensorData logfile per user): the
//!   agent's four variants, individual and (when the site lists the users and a peer radio)
//!   decentralized, scored at the logs' `POSI` points ([`getsensordata`] module).
//!
//! Filter figures are the median over `runs` seeds of each seed's p50 / p90.
//!
//! [dr]: crate::baselines::xyz10_dead_reckoning
//! [dc]: crate::rtt_two_phones::discover_circles
//! [sa]: crate::rtt_two_phones::select_aps

pub mod getsensordata;
mod output;
mod rtt;
mod rtt_circles;
mod rtt_pair;
mod xyz10;

pub use output::{errors_csv, table, write_outputs};
pub use rtt::{
    KALMAN_ACCEL_CANDIDATES, RANDOM_WALK_CANDIDATES, RSS_COOPERATIVE, RSS_COOPERATIVE_REFIT, RSS_INDIVIDUAL,
    RTT_COOPERATIVE, RTT_INDIVIDUAL, RTT_PARTICLES, RttTuning, VELOCITY_CANDIDATES, VELOCITY_RANDOM_WALKS,
    paired_differences, rtt_map, rtt_rss_filter,
};
pub use rtt_pair::{
    M1_TAG, M2_TAG, MIN_PEER_READINGS, PairRun, PairSetup, PeerCalibration, PeerReading, PhoneTrack, calibrate_peer,
    peer_readings, rtt_pair_filters,
};
pub use xyz10::{HeadingSource, START_SIGMA_M, load_xyz10, open_map, synthetic_mag, xyz10_filter, xyz10_filter_track};

use crate::ReadError;
use coloc_filter::{AgentConfig, ConfigError, FilterConfig, FitError, FloorMap, MapError, PathLossModel, Variant};
use coloc_lab::metrics::quantile;
use coloc_lab::plots::PlotError;
use coloc_types::{P2, TagId, UserId};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Dataset {
    Xyz10,
    RttTwoPhones,
    /// GetSensorData logfiles (`PATH` = a site file, then the logs).
    Getsensordata,
}

impl Dataset {
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Xyz10 => "xyz10",
            Dataset::RttTwoPhones => "rtt-two-phones",
            Dataset::Getsensordata => "getsensordata",
        }
    }
}

#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub dataset: Dataset,
    pub path: PathBuf,
    pub seed: u64,
    pub runs: u32,
    /// rtt-two-phones: the circle to calibrate on (`--calibrate-on`; default: the lowest circle
    /// found). Refused for xyz10.
    pub calibrate_on: Option<u32>,
    /// getsensordata: the logfiles, `PATH` or `USER=PATH` (`path` is then the site file).
    /// Refused for the other data sets.
    pub logs: Vec<String>,
}

/// Why an evaluation, or the writing of its outputs, failed. The causes are kept as sources:
/// print the chain (`{:#}` through anyhow) to see them.
#[derive(Debug, Error)]
pub enum EvalError {
    /// A data file could not be read or is malformed (the error names it).
    #[error(transparent)]
    Read(#[from] ReadError),
    /// A circle of rtt_two_phones could not be read.
    #[error("circle {circle} of {}", .dir.display())]
    Circle {
        circle: u32,
        dir: PathBuf,
        #[source]
        source: ReadError,
    },
    /// The xyz10 trace folder could not be listed.
    #[error("listing {}", .dir.display())]
    ListTraces {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The xyz10 trace folder holds no trace.
    #[error("no trace (*.txt) in {}", .dir.display())]
    NoTraces { dir: PathBuf },
    /// An xyz10 trace without a waypoint: nowhere to start from.
    #[error("the trace has no waypoint")]
    NoWaypoint,
    /// The site file is unusable (the error names the file, the line and what was expected).
    #[error(transparent)]
    Site(coloc_agent::SiteError),
    /// A logfile argument of getsensordata that cannot be used.
    #[error("{arg}: {why}")]
    LogArg { arg: String, why: String },
    /// A map the agents run on could not be built.
    #[error("{what}")]
    Map {
        /// Which map: `building the floor map`, `building the open map`, `bounds of the AP area`.
        what: &'static str,
        #[source]
        source: MapError,
    },
    /// The agents' configuration was refused.
    #[error("agent configuration")]
    Agent(#[source] ConfigError),
    /// A path-loss fit failed.
    #[error(transparent)]
    Fit(#[from] FitError),
    /// A phone's calibration (or the choice of its filter settings) failed.
    #[error("calibrating {phone} on circle {circle}")]
    PhoneSetup {
        phone: &'static str,
        circle: u32,
        #[source]
        source: Box<EvalError>,
    },
    /// The calibration circle asked for is not among the circles of the venue.
    #[error("no circle {circle} to calibrate on in {} (circles with both phone files: {found})", .dir.display())]
    NoSuchCircle { circle: u32, dir: PathBuf, found: String },
    /// An option given to a data set it does not apply to.
    #[error("{option} applies to {applies_to} only, not to {dataset}")]
    NotApplicable {
        option: &'static str,
        applies_to: &'static str,
        dataset: &'static str,
    },
    /// A part of the summary could not be serialized.
    #[error("serializing {what}")]
    Json {
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
    /// The output directory could not be created.
    #[error("creating {}", .path.display())]
    CreateDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An output file could not be written.
    #[error("writing {}", .path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A plot could not be drawn or written (the error names it).
    #[error(transparent)]
    Plot(#[from] PlotError),
}

impl EvalError {
    fn map(what: &'static str) -> impl FnOnce(MapError) -> Self {
        move |source| EvalError::Map { what, source }
    }

    fn json(what: &'static str) -> impl FnOnce(serde_json::Error) -> Self {
        move |source| EvalError::Json { what, source }
    }
}

/// `serde_json::to_value`, its error saying what was serialized.
fn to_json<T: Serialize>(what: &'static str, value: &T) -> Result<serde_json::Value, EvalError> {
    serde_json::to_value(value).map_err(EvalError::json(what))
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
    /// Scored on the circle it was calibrated on (rtt-two-phones, a venue with one circle);
    /// written only when true.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub in_sample: bool,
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
    /// What was left out or done differently, one line each, also printed on stderr by
    /// `coloc-sim eval`: APs dropped, circles skipped, in-sample scoring, cooperative rows
    /// skipped (and why).
    pub messages: Vec<String>,
    /// Dataset-specific facts: what was read, calibrations, alignments, choices made on the
    /// calibration circle.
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

/// What a dataset pipeline produces besides its rows and points.
#[derive(Debug, Default)]
struct Plot {
    walls_m: Vec<[P2; 2]>,
    anchors_m: Vec<(String, P2)>,
    true_tracks: Vec<(String, Vec<P2>)>,
    est_tracks: Vec<(String, Vec<P2>)>,
}

impl EvalReport {
    /// The report of a pipeline; the wall time is filled in by [`run`].
    fn new(
        opts: &EvalOptions,
        rows: Vec<EvalRow>,
        points: Vec<ErrorPoint>,
        notes: serde_json::Map<String, serde_json::Value>,
        plot: Plot,
    ) -> Self {
        EvalReport {
            summary: EvalSummary {
                dataset: opts.dataset.name(),
                path: opts.path.display().to_string(),
                seed: opts.seed,
                runs: opts.runs,
                rows,
                messages: Vec::new(),
                notes: serde_json::Value::Object(notes),
                wall_s: 0.0,
            },
            points,
            walls_m: plot.walls_m,
            anchors_m: plot.anchors_m,
            true_tracks: plot.true_tracks,
            est_tracks: plot.est_tracks,
        }
    }
}

/// Stats of one run's errors: (p50, p90), non-finite errors left out.
pub fn p50_p90(errors: &[f64]) -> (f64, f64) {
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
        in_sample: false,
    }
}

/// The agent of user 1 with `variant` and `filter`, anchors at known positions, no cooperation
/// and no ranging (the rtt_two_phones pipelines add those).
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
        ranging: None,
        rss_floor_dbm: None,
    }
}

pub fn run(opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    let t0 = std::time::Instant::now();
    if opts.calibrate_on.is_some() && opts.dataset != Dataset::RttTwoPhones {
        return Err(EvalError::NotApplicable {
            option: "--calibrate-on",
            applies_to: "rtt-two-phones",
            dataset: opts.dataset.name(),
        });
    }
    if !opts.logs.is_empty() && opts.dataset != Dataset::Getsensordata {
        return Err(EvalError::NotApplicable {
            option: "logfiles after PATH",
            applies_to: "getsensordata",
            dataset: opts.dataset.name(),
        });
    }
    let mut report = match opts.dataset {
        Dataset::Xyz10 => xyz10::eval_xyz10(opts)?,
        Dataset::RttTwoPhones => rtt::eval_rtt(opts)?,
        Dataset::Getsensordata => getsensordata::eval_getsensordata(opts)?,
    };
    report.summary.wall_s = t0.elapsed().as_secs_f64();
    Ok(report)
}
