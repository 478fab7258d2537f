//! The rtt_two_phones pipeline: the calibration per phone on one circle, the per-scan baselines
//! and the lockstep filters on every other circle (the venue's circles: [`super::rtt_circles`]).

use super::rtt_circles::{Venue, circle_label, circle_list, load_venue, peer_shortfall};
use super::rtt_pair::{
    MIN_PEER_READINGS, PairRun, PairSetup, PeerCalibration, PeerReading, calibrate_peer, peer_readings,
    rtt_pair_filters,
};
use super::{
    ErrorPoint, EvalError, EvalOptions, EvalReport, EvalRow, Plot, agent_config, median, p50_p90, row, to_json,
};
use crate::baselines::{
    PhoneCalibration, calibrate_phone, cv_kalman, rss_multilateration, rtt_multilateration, weighted_centroid,
};
use crate::rtt_two_phones::{ApObs, PhoneLog, PhoneScan, Walk};
use coloc_filter::{Agent, FilterConfig, FloorMap, PathLossModel, RangeModel, Variant, dist_m};
use coloc_types::{P2, RangeReading, RfidReading, SensorBatch, TagId};
use std::sync::Arc;

/// Candidates for the `rss` filter's random-walk σ (m/√s), chosen on the calibration circle.
pub const RANDOM_WALK_CANDIDATES: [f64; 5] = [0.05, 0.1, 0.2, 0.4, 1.0];
/// Candidates for its velocity state, (stationary σ m/s, correlation time s), each with the
/// random walks of [`VELOCITY_RANDOM_WALKS`]: a slow walk's pace to a brisk one's, a direction
/// held for a couple of seconds to a whole corridor.
pub const VELOCITY_CANDIDATES: [(f64, f64); 6] = [
    (0.3, 2.0),
    (0.3, 10.0),
    (0.6, 2.0),
    (0.6, 10.0),
    (1.0, 2.0),
    (1.0, 10.0),
];
/// The random walks tried beside a velocity state (m/√s).
pub const VELOCITY_RANDOM_WALKS: [f64; 2] = [0.05, 0.2];

/// Candidates for the coherence time of the AP links' shadowing (s), chosen on the calibration
/// circle once the motion is: 0 counts every scan's RSS as independent, which a phone walking a
/// metre a second past the same furniture is not.
pub const RSS_COHERENCE_CANDIDATES: [f64; 2] = [5.0, 30.0];

/// Candidates for the coherence time of the AP links' RTT error (s), chosen on the calibration
/// circle last, for the filters that take ranges: a reflected first arrival lasts while the
/// phone is within a metre or so of where it was, one to a few seconds of walking, longer
/// where it lingers; 0 (every range in full) stays a candidate.
pub const RANGE_COHERENCE_CANDIDATES: [f64; 3] = [2.0, 5.0, 15.0];

/// What the `rss` filter chooses on the calibration circle for scan-rate data: its motion (a
/// random walk, and a velocity state or none) and how much consecutive RSS, and ranges, of one
/// AP count.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RttTuning {
    pub random_walk_sigma_m_per_sqrt_s: f64,
    /// 0: no velocity state.
    pub velocity_sigma_mps: f64,
    pub velocity_time_s: f64,
    /// 0: every reading counts in full.
    pub rss_coherence_s: f64,
    /// The same for the RTT ranges.
    pub range_coherence_s: f64,
}

impl RttTuning {
    /// The random walk alone.
    pub fn random_walk(sigma_m_per_sqrt_s: f64) -> Self {
        RttTuning {
            random_walk_sigma_m_per_sqrt_s: sigma_m_per_sqrt_s,
            velocity_sigma_mps: 0.0,
            velocity_time_s: FilterConfig::default().velocity_time_s,
            rss_coherence_s: 0.0,
            range_coherence_s: 0.0,
        }
    }

    /// The motions chosen among first (every reading counting in full): the random walks
    /// alone, then with each velocity state.
    pub fn motion_candidates() -> Vec<RttTuning> {
        let walks = RANDOM_WALK_CANDIDATES.iter().map(|&s| Self::random_walk(s));
        let with_velocity = VELOCITY_CANDIDATES.iter().flat_map(|&(v, tau)| {
            VELOCITY_RANDOM_WALKS.iter().map(move |&s| RttTuning {
                velocity_sigma_mps: v,
                velocity_time_s: tau,
                ..Self::random_walk(s)
            })
        });
        walks.chain(with_velocity).collect()
    }

    /// How far a peer may have moved since its summary, as the agents' drift σ (m/√s): the
    /// random walk plus the velocity's spread over a second.
    pub fn peer_drift_sigma_m_per_sqrt_s(&self) -> f64 {
        self.random_walk_sigma_m_per_sqrt_s + self.velocity_sigma_mps
    }
}
/// Candidates for the Kalman's white-acceleration σ (m/s²), chosen on the calibration circle.
pub const KALMAN_ACCEL_CANDIDATES: [f64; 5] = [0.005, 0.01, 0.02, 0.05, 0.1];
/// Particles of the `rss` filter on the Laboratory floor (about 27 m × 11 m).
pub const RTT_PARTICLES: usize = 2000;

/// The wall-free map the rtt_two_phones filters run on: the APs and the walks' ground truth,
/// plus 2 m.
pub fn rtt_map(aps: &[(u32, P2)], walks: &[&Walk]) -> Result<Arc<FloorMap>, EvalError> {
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
        FloorMap::new(Vec::new(), bounds, 2.0).map_err(EvalError::map("bounds of the AP area"))?,
    ))
}

/// Per-scan fixes, clamped to the map's bounds (the APs' hull + 2 m): a least-squares fix from
/// three ranges can run off to hundreds of metres, which no user would accept either.
fn scan_fixes(log: &PhoneLog, bounds: [f64; 4], fix: impl Fn(&PhoneScan) -> Option<P2>) -> Vec<(u64, Option<P2>, P2)> {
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

/// One value per AP heard in a scan, from (scan stamp, the AP's tag: AP n is tag n, the AP's
/// observation).
fn per_ap<T>(s: &PhoneScan, f: impl Fn(u64, TagId, &ApObs) -> T) -> Vec<T> {
    let t = s.stamp_ns();
    s.aps.iter().map(|(n, o)| f(t, TagId(*n), o)).collect()
}

/// The AP RSS readings of one scan.
pub(super) fn scan_readings(s: &PhoneScan) -> Vec<RfidReading> {
    per_ap(s, |stamp_ns, tag, o| RfidReading {
        stamp_ns,
        tag,
        rss_dbm: [Some(o.rss_dbm), None],
    })
}

/// The RTT ranges of one scan.
pub(super) fn scan_ranges(s: &PhoneScan) -> Vec<RangeReading> {
    per_ap(s, |stamp_ns, tag, o| RangeReading {
        stamp_ns,
        tag,
        range_m: o.rtt_dist_m,
    })
}

pub(super) fn rtt_filter_config(motion: RttTuning) -> FilterConfig {
    FilterConfig {
        particles: RTT_PARTICLES,
        random_walk_sigma_m_per_sqrt_s: motion.random_walk_sigma_m_per_sqrt_s,
        velocity_sigma_mps: motion.velocity_sigma_mps,
        velocity_time_s: motion.velocity_time_s,
        rss_coherence_s: motion.rss_coherence_s,
        range_coherence_s: motion.range_coherence_s,
        ..FilterConfig::default()
    }
}

/// The `rss` filter over one phone's fresh scans (and their RTT ranges, given a `ranging`
/// model); (stamp, truth, estimate) per scan.
pub fn rtt_rss_filter(
    log: &PhoneLog,
    aps: &[(u32, P2)],
    model: PathLossModel,
    ranging: Option<RangeModel>,
    map: &Arc<FloorMap>,
    motion: RttTuning,
    seed: u64,
) -> Result<Vec<(u64, P2, P2)>, EvalError> {
    let anchors = aps.iter().map(|&(n, p)| (TagId(n), p)).collect();
    let mut cfg = agent_config(Variant::Rss, rtt_filter_config(motion), model, anchors, map, seed);
    cfg.ranging = ranging;
    let mut agent = Agent::new(cfg).map_err(EvalError::Agent)?;
    let mut out = Vec::new();
    for s in log.fresh_scans() {
        let t = s.stamp_ns();
        let batch = SensorBatch {
            stamp_ns: t,
            rfid: scan_readings(s),
            ranges: if ranging.is_some() { scan_ranges(s) } else { Vec::new() },
            ..SensorBatch::default()
        };
        let o = agent.step(&batch, &[]);
        out.push((t, s.truth_m, o.estimate_m));
    }
    Ok(out)
}

/// A phone's calibration and the choices made on the calibration circle.
struct PhoneSetup {
    cal: PhoneCalibration,
    /// The filter's motion and its median on the calibration circle, RSS only and with RTT.
    motion: RttTuning,
    motion_cal_p50_m: f64,
    rtt_motion: RttTuning,
    rtt_motion_cal_p50_m: f64,
    kalman_accel_sigma: f64,
}

impl PhoneSetup {
    /// The filter's RTT model: the calibration circle's bias and spread (at least 0.3 m, the same
    /// floor as the Kalman baseline's).
    fn ranging(&self) -> RangeModel {
        self.cal.rtt_model
    }
}

/// Fits a phone's path loss and RTT bias on its calibration-circle log and chooses, on that log,
/// the filters' random-walk σ and the Kalman's process noise.
fn phone_setup(
    calib_log: &PhoneLog,
    aps: &[(u32, P2)],
    map: &Arc<FloorMap>,
    seed: u64,
) -> Result<PhoneSetup, EvalError> {
    let cal = calibrate_phone(calib_log)?;
    let ranging = cal.rtt_model;
    let p50_of = |m: RttTuning, ranging: Option<RangeModel>| -> Result<f64, EvalError> {
        let pts = rtt_rss_filter(calib_log, aps, cal.rss.model, ranging, map, m, seed)?;
        Ok(p50_p90(&pts.iter().map(|p| dist_m(p.1, p.2)).collect::<Vec<_>>()).0)
    };
    // Coordinate-wise: the motion with every reading in full, then the RSS coherence with that
    // motion, then (with ranges) the range coherence (the joint grid would take 3–12× as long).
    let best_motion = |ranging: Option<RangeModel>| -> Result<(f64, RttTuning), EvalError> {
        let keep_best = |best: &mut (f64, RttTuning), candidates: &mut dyn Iterator<Item = RttTuning>| {
            for m in candidates {
                let p50 = p50_of(m, ranging)?;
                if p50 < best.0 {
                    *best = (p50, m);
                }
            }
            Ok::<_, EvalError>(())
        };
        let mut best = (f64::INFINITY, RttTuning::random_walk(RANDOM_WALK_CANDIDATES[0]));
        keep_best(&mut best, &mut RttTuning::motion_candidates().into_iter())?;
        let base = best.1;
        let mut rss = RSS_COHERENCE_CANDIDATES.iter().map(|&c| RttTuning {
            rss_coherence_s: c,
            ..base
        });
        keep_best(&mut best, &mut rss)?;
        if ranging.is_some() {
            let base = best.1;
            let mut range = RANGE_COHERENCE_CANDIDATES.iter().map(|&c| RttTuning {
                range_coherence_s: c,
                ..base
            });
            keep_best(&mut best, &mut range)?;
        }
        Ok(best)
    };
    let best_rw = best_motion(None)?;
    let best_rtt_rw = best_motion(Some(ranging))?;
    let rtt_fixes_cal = scan_fixes(calib_log, map.bounds_m(), |s| {
        rtt_multilateration(s, aps, cal.rtt_bias_m)
    });
    let mut best_q = (f64::INFINITY, KALMAN_ACCEL_CANDIDATES[0]);
    for &q in &KALMAN_ACCEL_CANDIDATES {
        let e = kalman_errors(&rtt_fixes_cal, q, cal.rtt_sigma_m.max(0.3)).0;
        let (p50, _) = p50_p90(&e);
        if p50 < best_q.0 {
            best_q = (p50, q);
        }
    }
    Ok(PhoneSetup {
        cal,
        motion: best_rw.1,
        motion_cal_p50_m: best_rw.0,
        rtt_motion: best_rtt_rw.1,
        rtt_motion_cal_p50_m: best_rtt_rw.0,
        kalman_accel_sigma: best_q.1,
    })
}

/// Accumulates table rows, error points and pooled errors (by group: `all`, and per phone).
#[derive(Default)]
struct Rows {
    rows: Vec<EvalRow>,
    points: Vec<ErrorPoint>,
    /// (group, method, kind, errors per run).
    pooled: Vec<(String, String, &'static str, Vec<Vec<f64>>)>,
}

impl Rows {
    fn add(&mut self, walk: &str, groups: &[String], label: &str, kind: &'static str, runs: &[ScoredRun]) {
        let errs: Vec<Vec<f64>> = runs.iter().map(|r| r.0.clone()).collect();
        for (r, (_, pts)) in runs.iter().enumerate() {
            for &(t, truth, est) in pts {
                self.points.push(ErrorPoint {
                    walk: walk.to_string(),
                    method: label.to_string(),
                    run: r as u32,
                    t_s: t as f64 * 1e-9,
                    true_m: truth,
                    estimate_m: est,
                    error_m: dist_m(truth, est),
                });
            }
        }
        self.rows.push(row(walk, label, kind, &errs));
        for g in groups {
            match self.pooled.iter_mut().find(|p| p.0 == *g && p.1 == label) {
                Some(p) => {
                    for (acc, e) in p.3.iter_mut().zip(&errs) {
                        acc.extend(e);
                    }
                }
                None => self.pooled.push((g.clone(), label.to_string(), kind, errs.clone())),
            }
        }
    }

    /// The rows, then the pooled rows: per-phone groups first, `all` last (methods in order).
    fn finish(mut self) -> (Vec<EvalRow>, Vec<ErrorPoint>) {
        self.pooled
            .sort_by_key(|p| (p.0 == "all" || p.0.starts_with("all "), p.0.clone()));
        for (group, label, kind, errs) in &self.pooled {
            self.rows.push(row(group, label, kind, errs));
        }
        (self.rows, self.points)
    }
}

/// The label of the individual filter rows on rtt_two_phones.
pub const RSS_INDIVIDUAL: &str = "rss filter (individual)";
/// The label of the cooperative filter rows.
pub const RSS_COOPERATIVE: &str = "rss filter (cooperative)";
/// The labels of the filter rows that also fuse the RTT ranges.
pub const RTT_INDIVIDUAL: &str = "rss + rtt filter (individual)";
pub const RTT_COOPERATIVE: &str = "rss + rtt filter (cooperative)";
/// The label of the diagnostic rows (in `summary.json` notes only).
pub const RSS_COOPERATIVE_REFIT: &str = "rss filter (cooperative, peer refit on this circle)";

/// The phones, M1 and M2 (index 0 and 1 wherever a pair is held).
const PHONES: [&str; 2] = ["M1", "M2"];

/// The log of phone `i` (0 = M1, 1 = M2) on a walk.
fn phone_log(w: &Walk, i: usize) -> &PhoneLog {
    if i == 0 { &w.m1 } else { &w.m2 }
}

/// Both phones' setups on the calibration circle (M1, M2), each noted in `notes`.
fn phone_setups(
    cal: &Walk,
    aps: &[(u32, P2)],
    map: &Arc<FloorMap>,
    seed: u64,
    notes: &mut serde_json::Map<String, serde_json::Value>,
) -> Result<Vec<PhoneSetup>, EvalError> {
    let mut setups = Vec::new();
    for (i, &phone) in PHONES.iter().enumerate() {
        let s = phone_setup(phone_log(cal, i), aps, map, seed).map_err(|e| EvalError::PhoneSetup {
            phone,
            circle: cal.circle,
            source: Box::new(e),
        })?;
        notes.insert(
            format!("{phone}_calibration"),
            serde_json::json!({
                "circle": cal.circle,
                "path_loss": s.cal.rss.model,
                "pairs": s.cal.rss.pairs,
                "rtt_bias_m": s.cal.rtt_bias_m,
                "rtt_sigma_m": s.cal.rtt_sigma_m,
                "rtt_filter_model": s.cal.rtt_model,
                "motion": s.motion,
                "motion_calibration_p50_m": s.motion_cal_p50_m,
                "rtt_filter_motion": s.rtt_motion,
                "rtt_filter_motion_calibration_p50_m": s.rtt_motion_cal_p50_m,
                "kalman_accel_sigma_mps2": s.kalman_accel_sigma,
            }),
        );
        setups.push(s);
    }
    Ok(setups)
}

/// What the runs of every scored circle share: the APs, the map and the choices made on the
/// calibration circle.
struct Calibration<'a> {
    aps: &'a [(u32, P2)],
    map: &'a Arc<FloorMap>,
    /// M1, M2.
    setups: &'a [PhoneSetup],
    /// `None`: too few phone-to-phone readings on the calibration circle, so no cooperative rows.
    peer_cal: Option<PeerCalibration>,
    /// The exponent held in the phone-to-phone fits.
    exponent: f64,
}

impl Calibration<'_> {
    /// The phone-to-phone model a circle with `readings` cooperates with, if it cooperates.
    fn peer_model(&self, readings: &[PeerReading]) -> Option<PathLossModel> {
        self.peer_cal
            .filter(|_| readings.len() >= MIN_PEER_READINGS)
            .map(|c| c.model)
    }
}

/// The lockstep runs of one scored circle, one per seed each; the cooperative ones (and the
/// diagnostic) are empty when the circle does not cooperate ([`Calibration::peer_model`]).
struct CircleRuns {
    individual: Vec<PairRun>,
    cooperative: Vec<PairRun>,
    rtt_individual: Vec<PairRun>,
    rtt_cooperative: Vec<PairRun>,
    /// The diagnostic runs (empty when the circle's own readings do not fit) and their peer model.
    refitted: Vec<PairRun>,
    refit: Option<PathLossModel>,
}

fn circle_runs(
    w: &Walk,
    readings: &[PeerReading],
    cal: &Calibration<'_>,
    opts: &EvalOptions,
) -> Result<CircleRuns, EvalError> {
    let base = PairSetup {
        aps: cal.aps,
        models: [cal.setups[0].cal.rss.model, cal.setups[1].cal.rss.model],
        motion: [cal.setups[0].motion, cal.setups[1].motion],
        map: cal.map,
        ranging: None,
        peer: None,
    };
    let rtt_base = PairSetup {
        motion: [cal.setups[0].rtt_motion, cal.setups[1].rtt_motion],
        ranging: Some([cal.setups[0].ranging(), cal.setups[1].ranging()]),
        ..base
    };
    let peer = cal.peer_model(readings);
    let coop = peer.map(|m| {
        [base, rtt_base].map(|s| PairSetup {
            peer: Some((m, readings)),
            ..s
        })
    });
    // Diagnostic only (it fits on the evaluated circle): the peer P0 and σ refitted on this
    // circle's own readings, to tell a gain from the readings' information from one that comes
    // from the calibration circle's offset.
    let refit = peer
        .and_then(|_| calibrate_peer(readings, cal.exponent))
        .map(|c| c.model);
    let refit_setup = refit.map(|m| PairSetup {
        peer: Some((m, readings)),
        ..base
    });
    let mut runs = CircleRuns {
        individual: Vec::new(),
        cooperative: Vec::new(),
        rtt_individual: Vec::new(),
        rtt_cooperative: Vec::new(),
        refitted: Vec::new(),
        refit,
    };
    for r in 0..opts.runs {
        let seed = opts.seed + u64::from(r);
        runs.individual.push(rtt_pair_filters(w, &base, seed)?);
        runs.rtt_individual.push(rtt_pair_filters(w, &rtt_base, seed)?);
        if let Some([c, rc]) = &coop {
            runs.cooperative.push(rtt_pair_filters(w, c, seed)?);
            runs.rtt_cooperative.push(rtt_pair_filters(w, rc, seed)?);
        }
        if let Some(s) = &refit_setup {
            runs.refitted.push(rtt_pair_filters(w, s, seed)?);
        }
    }
    Ok(runs)
}

/// What the phone-to-phone readings of one circle were, and what the runs made of them.
fn peer_note(w: &Walk, readings: &[PeerReading], cal: &Calibration<'_>, runs: &CircleRuns) -> serde_json::Value {
    let under_cal: Option<f64> = cal.peer_cal.filter(|_| !readings.is_empty()).map(|c| {
        readings
            .iter()
            .map(|p| p.rss_dbm - c.model.expected_rss_dbm(p.true_dist_m))
            .sum::<f64>()
            / readings.len() as f64
    });
    let span_s = |f: fn(&[PeerReading]) -> Option<&PeerReading>| f(readings).map_or(0.0, |p| p.stamp_ns as f64 * 1e-9);
    let (individual, cooperative) = (&runs.individual, &runs.cooperative);
    serde_json::json!({
        "circle": w.circle,
        "readings": readings.len(),
        "cooperative": !cooperative.is_empty(),
        "first_s": span_s(<[PeerReading]>::first),
        "last_s": span_s(<[PeerReading]>::last),
        "walk_s": ([&w.m1, &w.m2].iter().map(|l| l.scans.last().map_or(0.0, |s| s.t_ms * 1e-3)).collect::<Vec<_>>()),
        "true_dist_m": [
            readings.iter().map(|p| p.true_dist_m).fold(f64::INFINITY, f64::min),
            readings.iter().map(|p| p.true_dist_m).fold(f64::NEG_INFINITY, f64::max),
        ],
        "mean_residual_under_calibration_model_db": under_cal,
        "peer_updates_run0": cooperative.first().map(|c| [c.phones[0].peer_updates, c.phones[1].peer_updates]),
        "unused_readings_run0": cooperative.first().map(|c| [c.phones[0].unused_readings, c.phones[1].unused_readings]),
        "refit_peer_model_diagnostic": runs.refit,
        "median_separation_m_run0": {
            "individual": individual.first().map(PairRun::median_separation_m),
            "cooperative": cooperative.first().map(PairRun::median_separation_m),
            "cooperative_refit_diagnostic": runs.refitted.first().map(PairRun::median_separation_m),
        },
    })
}

/// The pooled groups a circle's rows go to: the baselines' and the individual filters' over
/// every scored circle, the cooperative filters' over the circles that cooperate (named by those
/// circles when they are fewer, so that no pooled cooperative row stands beside an individual
/// one over other circles).
struct Groups {
    scored: Vec<u32>,
    cooperative: Vec<u32>,
}

impl Groups {
    /// (`all` group, per-phone group).
    fn of(&self, phone: &str, cooperative: bool) -> [String; 2] {
        let circles = if cooperative { &self.cooperative } else { &self.scored };
        let label = circle_label(circles);
        let all = if circles == &self.scored {
            "all".to_string()
        } else {
            format!("all {label}")
        };
        [all, format!("{phone} {label}")]
    }
}

/// The table rows and the diagnostic rows being accumulated, and the tracks of the map plot.
struct Scoring {
    acc: Rows,
    diagnostic: Rows,
    plot: Plot,
    groups: Groups,
    /// The circle whose tracks are plotted (the first scored).
    plot_circle: u32,
}

/// Scores phone `i` on one evaluated circle: the per-scan baselines, then the filter runs.
fn score_phone(i: usize, w: &Walk, cal: &Calibration<'_>, runs: &CircleRuns, out: &mut Scoring) {
    let phone = PHONES[i];
    let setup = &cal.setups[i];
    let log = phone_log(w, i);
    let walk = format!("c{} {phone}", w.circle);
    let groups = out.groups.of(phone, false);
    let coop_groups = out.groups.of(phone, true);
    let model = setup.cal.rss.model;
    let bias = setup.cal.rtt_bias_m;
    let aps = cal.aps;
    let b = cal.map.bounds_m();
    let acc = &mut out.acc;
    let wc = fix_errors(&scan_fixes(log, b, |s| weighted_centroid(s, aps, &model)));
    acc.add(&walk, &groups, "rss weighted centroid", "baseline", &[wc]);
    let ml = fix_errors(&scan_fixes(log, b, |s| rss_multilateration(s, aps, &model)));
    acc.add(&walk, &groups, "rss multilateration", "baseline", &[ml]);
    let rtt = scan_fixes(log, b, |s| rtt_multilateration(s, aps, bias));
    acc.add(&walk, &groups, "rtt multilateration", "baseline", &[fix_errors(&rtt)]);
    let kf = kalman_errors(&rtt, setup.kalman_accel_sigma, setup.cal.rtt_sigma_m.max(0.3));
    acc.add(&walk, &groups, "rtt multilateration + cv kalman", "baseline", &[kf]);
    let scored = |runs: &[PairRun]| -> Vec<ScoredRun> {
        runs.iter()
            .map(|r| {
                let pts = r.phones[i].points.clone();
                (pts.iter().map(|p| dist_m(p.1, p.2)).collect(), pts)
            })
            .collect()
    };
    let ind = scored(&runs.individual);
    let coop = scored(&runs.cooperative);
    if let Some(first_ind) = ind.first().filter(|_| w.circle == out.plot_circle) {
        let c = w.circle;
        let plot = &mut out.plot;
        let track = |r: &ScoredRun, truth: bool| r.1.iter().map(|p| if truth { p.1 } else { p.2 }).collect();
        plot.true_tracks
            .push((format!("{phone} c{c} true"), track(first_ind, true)));
        plot.est_tracks
            .push((format!("{phone} c{c} rss individual"), track(first_ind, false)));
        if let Some(first) = coop.first() {
            plot.est_tracks
                .push((format!("{phone} c{c} rss cooperative"), track(first, false)));
        }
    }
    acc.add(&walk, &groups, RSS_INDIVIDUAL, "filter", &ind);
    if !coop.is_empty() {
        acc.add(&walk, &coop_groups, RSS_COOPERATIVE, "filter", &coop);
    }
    acc.add(&walk, &groups, RTT_INDIVIDUAL, "filter", &scored(&runs.rtt_individual));
    let rtt_coop = scored(&runs.rtt_cooperative);
    if !rtt_coop.is_empty() {
        acc.add(&walk, &coop_groups, RTT_COOPERATIVE, "filter", &rtt_coop);
    }
    let diag = scored(&runs.refitted);
    if !diag.is_empty() {
        out.diagnostic
            .add(&walk, &coop_groups, RSS_COOPERATIVE_REFIT, "filter", &diag);
    }
}

/// The facts about the venue read: its circles, the alignments, the repeated scans, the APs.
fn venue_notes(venue: &Venue, notes: &mut serde_json::Map<String, serde_json::Value>) -> Result<(), EvalError> {
    let plan = &venue.plan;
    notes.insert(
        "circles".into(),
        serde_json::json!({
            "used": venue.walks.iter().map(|w| w.circle).collect::<Vec<_>>(),
            "calibration": plan.calibration,
            "scored": plan.scored,
            "in_sample": plan.in_sample,
        }),
    );
    let walks = &venue.walks;
    notes.insert(
        "alignment".into(),
        to_json(
            "the alignments",
            &walks.iter().map(|w| (w.circle, w.alignment)).collect::<Vec<_>>(),
        )?,
    );
    notes.insert(
        "repeated_scans".into(),
        to_json(
            "the repeated scans",
            &walks
                .iter()
                .map(|w| (w.circle, w.m1.repeated_scans, w.m2.repeated_scans))
                .collect::<Vec<_>>(),
        )?,
    );
    notes.insert("aps".into(), to_json("the AP table", &venue.aps)?);
    notes.insert("ap_table".into(), serde_json::json!(venue.table.display().to_string()));
    notes.insert(
        "ap_position_check_m".into(),
        to_json("the AP position check", &venue.position_check)?,
    );
    Ok(())
}

/// The phone-to-phone model of the calibration circle, saying so when there is none.
fn peer_calibration(cal: &Walk, exponent: f64, messages: &mut Vec<String>) -> Option<PeerCalibration> {
    let readings = peer_readings(cal);
    let fit = calibrate_peer(&readings, exponent);
    if fit.is_none() {
        messages.push(format!(
            "circle {} (calibration): {}: no phone-to-phone path loss, cooperative rows skipped on every circle",
            cal.circle,
            peer_shortfall(cal, readings.len())
        ));
    }
    fit
}

pub(super) fn eval_rtt(opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    let venue = load_venue(&opts.path, opts.calibrate_on)?;
    let plan = &venue.plan;
    let walk = |c: u32| {
        venue.walk(c).ok_or_else(|| EvalError::NoSuchCircle {
            circle: c,
            dir: opts.path.clone(),
            found: circle_list(&venue.walks.iter().map(|w| w.circle).collect::<Vec<_>>()),
        })
    };
    let cal_walk = walk(plan.calibration)?;
    let scored: Vec<&Walk> = plan.scored.iter().map(|&c| walk(c)).collect::<Result<_, _>>()?;
    let map = rtt_map(&venue.aps, &venue.walks.iter().collect::<Vec<_>>())?;
    let mut messages = venue.messages.clone();
    let mut notes = serde_json::Map::new();
    venue_notes(&venue, &mut notes)?;
    let setups = phone_setups(cal_walk, &venue.aps, &map, opts.seed, &mut notes)?;
    // The phone-to-phone link on the calibration circle, the exponent held at the mean of the
    // two phones' anchor exponents (same radios, same room).
    let exponent = (setups[0].cal.rss.model.exponent + setups[1].cal.rss.model.exponent) / 2.0;
    let peer_cal = peer_calibration(cal_walk, exponent, &mut messages);
    notes.insert("peer_calibration".into(), to_json("the peer calibration", &peer_cal)?);
    let cal = Calibration {
        aps: &venue.aps,
        map: &map,
        setups: &setups,
        peer_cal,
        exponent,
    };
    let readings: Vec<Vec<PeerReading>> = scored.iter().map(|w| peer_readings(w)).collect();
    let mut cooperative = Vec::new();
    for (w, r) in scored.iter().zip(&readings) {
        if cal.peer_model(r).is_some() {
            cooperative.push(w.circle);
        } else if peer_cal.is_some() {
            messages.push(format!(
                "circle {}: {}: cooperative rows skipped",
                w.circle,
                peer_shortfall(w, r.len())
            ));
        }
    }
    let mut out = Scoring {
        acc: Rows::default(),
        diagnostic: Rows::default(),
        plot: Plot::default(),
        groups: Groups {
            scored: plan.scored.clone(),
            cooperative,
        },
        plot_circle: plan.scored.first().copied().unwrap_or(plan.calibration),
    };
    let mut peer_notes = Vec::new();
    for (w, r) in scored.iter().zip(&readings) {
        let runs = circle_runs(w, r, &cal, opts)?;
        peer_notes.push(peer_note(w, r, &cal, &runs));
        for i in 0..PHONES.len() {
            score_phone(i, w, &cal, &runs, &mut out);
        }
    }
    let (mut rows, points) = out.acc.finish();
    let (mut diagnostic, _) = out.diagnostic.finish();
    for r in rows.iter_mut().chain(diagnostic.iter_mut()) {
        r.in_sample = plan.in_sample;
    }
    notes.insert("peer_readings".into(), serde_json::Value::Array(peer_notes));
    notes.insert(
        "cooperative_refit_diagnostic".into(),
        serde_json::json!({
            "what": "cooperative with the peer P0/sigma refitted on the evaluated circle itself (not a result: it fits on the test data); shows how much of the cooperative gain the calibration circle's peer offset carries",
            "rows": diagnostic,
        }),
    );
    notes.insert("cooperative_minus_individual".into(), paired_differences(&rows));
    let in_sample = if plan.in_sample {
        " (in-sample: the only circle)"
    } else {
        ""
    };
    notes.insert(
        "scoring".into(),
        serde_json::json!(format!(
            "calibrated on circle {}, scored on circles {}{in_sample}: every scan that does not repeat the previous one, against that row's ground truth; a per-scan method without a fix (fewer than 3 APs) holds its previous fix; the filters run both phones in lockstep (ticks = the union of both phones' fresh scans) and score each phone at its own scans",
            plan.calibration,
            circle_list(&plan.scored)
        )),
    );
    let mut plot = out.plot;
    plot.anchors_m = venue.aps.iter().map(|(n, p)| (format!("AP{n}"), *p)).collect();
    let mut report = EvalReport::new(opts, rows, points, notes, plot);
    report.summary.messages = messages;
    Ok(report)
}

/// (the same seed drives both runs, so the difference is paired).
pub fn paired_differences(rows: &[EvalRow]) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    for ind in rows.iter().filter(|r| r.method == RSS_INDIVIDUAL) {
        let Some(coop) = rows.iter().find(|r| r.method == RSS_COOPERATIVE && r.walk == ind.walk) else {
            continue;
        };
        let diff = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(c, i)| c - i).collect::<Vec<f64>>();
        let d50 = diff(&coop.p50_m_per_run, &ind.p50_m_per_run);
        let d90 = diff(&coop.p90_m_per_run, &ind.p90_m_per_run);
        out.insert(
            ind.walk.clone(),
            serde_json::json!({
                "p50_m_per_run": d50,
                "p90_m_per_run": d90,
                "p50_m_median": median(&d50),
                "p90_m_median": median(&d90),
                "runs_better_p50": d50.iter().filter(|d| **d < 0.0).count(),
            }),
        );
    }
    serde_json::Value::Object(out)
}

/// One run's errors and its (stamp, truth, estimate) points.
type ScoredRun = (Vec<f64>, Vec<(u64, P2, P2)>);

fn kalman_errors(fixes: &[(u64, Option<P2>, P2)], accel_sigma: f64, fix_sigma: f64) -> ScoredRun {
    let input: Vec<(u64, Option<P2>)> = fixes.iter().map(|f| (f.0, f.1)).collect();
    let smoothed = cv_kalman(&input, accel_sigma, fix_sigma);
    let joined: Vec<(u64, Option<P2>, P2)> = smoothed.iter().zip(fixes).map(|(s, f)| (f.0, s.1, f.2)).collect();
    fix_errors(&joined)
}
