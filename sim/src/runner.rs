//! The in-process runner: the world and every user's agent in one process, lockstep by tick.

use crate::crlb::{PosteriorCrb, reading_information, rss_information_scale, step_noise};
use crate::scenario::Scenario;
use crate::world::{UserRecording, Walk, World, simulate, stamp_ns};
use coloc_agent::agent::{AgentInput, ConfigError, FilterConfig, RfidReading};
use coloc_agent::floor_map::FloorMap;
use coloc_agent::geometry::{P2, dist_m};
use coloc_agent::path_loss::{FitError, PathLossFit, fit_path_loss};
use coloc_agent::{Agent, AgentConfig, PathLossModel, TagId, UserId, Variant};
use nalgebra::Matrix2;
use std::sync::Arc;

/// Fits the anchor→user path-loss model on the scenario's calibration walk: the users walk their
/// routes with the calibration seed and every anchor reading is paired with the true distance.
pub fn calibrate(sc: &Scenario, map: &FloorMap) -> Result<PathLossFit, FitError> {
    let world = simulate(sc, map, sc.calibration.seed, sc.calibration.duration_s);
    let anchors = anchors(sc);
    let pairs: Vec<(f64, f64)> = world
        .users
        .iter()
        .flat_map(|rec| anchor_readings(rec, &anchors, &rec.rfid))
        .map(|(_, true_m, anchor_m, rss)| (dist_m(true_m, anchor_m), rss))
        .collect();
    fit_path_loss(&pairs)
}

pub fn anchors(sc: &Scenario) -> Vec<(TagId, P2)> {
    sc.anchors.iter().map(|a| (TagId(a.tag), a.position_m)).collect()
}

/// The anchor readings among `rfid` (heard by `rec`) as (reading, the reader's true position then,
/// the anchor's position, the antennas' mean RSS).
fn anchor_readings<'a>(
    rec: &'a UserRecording,
    anchors: &'a [(TagId, P2)],
    rfid: &'a [RfidReading],
) -> impl Iterator<Item = (&'a RfidReading, P2, P2, f64)> + 'a {
    rfid.iter().filter_map(move |r| {
        let rss = r.mean_rss_dbm()?;
        let &(_, anchor_m) = anchors.iter().find(|(t, _)| *t == r.tag)?;
        Some((r, rec.walk.position_m(r.stamp_ns as f64 * 1e-9), anchor_m, rss))
    })
}

/// The samples of a time-sorted slice stamped in `(prev_ns, now_ns]`.
fn window<T>(samples: &[T], stamp_ns: impl Fn(&T) -> u64, prev_ns: u64, now_ns: u64) -> &[T] {
    &samples[samples.partition_point(|s| stamp_ns(s) <= prev_ns)..samples.partition_point(|s| stamp_ns(s) <= now_ns)]
}

/// The filter's own motion noise over `(t0_s, t1_s]` along the true walk: one PDR step's noise per
/// true step, or the random walk of the `rss` variant.
fn motion_noise(walk: &Walk, variant: Variant, f: &FilterConfig, t0_s: f64, t1_s: f64) -> Matrix2<f64> {
    if !variant.uses_pdr() {
        return Matrix2::identity() * f.random_walk_sigma_m_per_sqrt_s.powi(2) * (t1_s - t0_s);
    }
    let first = walk.step_t_s.partition_point(|&t| t <= t0_s).max(1);
    let last = walk.step_t_s.partition_point(|&t| t <= t1_s);
    (first..last).fold(Matrix2::zeros(), |q, k| {
        let len = walk.step_s_m[k] - walk.step_s_m[k - 1];
        let dir = walk.direction_rad(0.5 * (walk.step_t_s[k - 1] + walk.step_t_s[k]));
        q + step_noise(
            len,
            dir,
            f.step_length_sigma_m,
            f.heading_sigma_rad,
            f.step_jitter_sigma_m,
        )
    })
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorRow {
    pub run: u32,
    pub user: UserId,
    pub variant: Variant,
    pub t_s: f64,
    pub true_m: P2,
    pub estimate_m: P2,
    pub error_m: f64,
}

/// One seed's outcome for one variant.
#[derive(Debug, Clone)]
pub struct VariantOutcome {
    pub variant: Variant,
    pub rows: Vec<ErrorRow>,
    pub recoveries: usize,
    pub steps_detected: usize,
    pub rejected_samples: usize,
    /// Sum and count of the posterior CRB over the scored ticks.
    pub crlb_sum_m: f64,
    pub crlb_ticks: usize,
}

#[derive(Debug, Clone)]
pub struct SeedOutcome {
    pub run: u32,
    pub seed: u64,
    pub variants: Vec<VariantOutcome>,
    pub steps_true: usize,
}

/// Runs every user's agent in every variant on one simulated world. `progress` is called once
/// per finished (variant, user).
pub fn run_seed(
    sc: &Scenario,
    map: &Arc<FloorMap>,
    model: PathLossModel,
    variants: &[Variant],
    run: u32,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<SeedOutcome, ConfigError> {
    let world = simulate(sc, map, seed, sc.run.duration_s);
    let anchors = anchors(sc);
    let mut outcomes = Vec::new();
    for &variant in variants {
        let mut out = VariantOutcome {
            variant,
            rows: Vec::new(),
            recoveries: 0,
            steps_detected: 0,
            rejected_samples: 0,
            crlb_sum_m: 0.0,
            crlb_ticks: 0,
        };
        for (i, u) in sc.users.iter().enumerate() {
            let cfg = AgentConfig {
                user: UserId(u.id),
                variant,
                filter: sc.filter.clone(),
                path_loss: model,
                anchors: anchors.clone(),
                map: Arc::clone(map),
                magnetic_north_map_rad: sc.floor.magnetic_north_rad,
                seed,
                cooperation: None,
            };
            run_user(&world, i, Agent::new(cfg)?, sc, run, &mut out);
            progress();
        }
        outcomes.push(out);
    }
    Ok(SeedOutcome {
        run,
        seed,
        variants: outcomes,
        steps_true: world.users.iter().map(|u| u.walk.steps()).sum(),
    })
}

fn run_user(world: &World, i: usize, mut agent: Agent, sc: &Scenario, run: u32, out: &mut VariantOutcome) {
    let rec = &world.users[i];
    let start_s = rec.walk.start_s;
    let model = agent.config().path_loss;
    let b = rss_information_scale(model.exponent, model.sigma_db);
    let mut crb = PosteriorCrb::uniform_prior(sc.floor.bounds_m);
    let mut prev_ns = stamp_ns(start_s);
    let mut k = 1u64;
    loop {
        let t_s = start_s + k as f64 * sc.run.tick_s;
        if t_s > sc.run.duration_s + 1e-9 {
            break;
        }
        let now_ns = stamp_ns(t_s);
        let input = AgentInput {
            stamp_ns: now_ns,
            accel: window(&rec.accel, |s| s.stamp_ns, prev_ns, now_ns).to_vec(),
            mag: window(&rec.mag, |s| s.stamp_ns, prev_ns, now_ns).to_vec(),
            rfid: window(&rec.rfid, |s| s.stamp_ns, prev_ns, now_ns).to_vec(),
            peers: Vec::new(),
        };
        let o = agent.step(&input);
        // The bound along the true trajectory, with the filter's own motion noise.
        crb.predict(&motion_noise(
            &rec.walk,
            out.variant,
            &sc.filter,
            prev_ns as f64 * 1e-9,
            t_s,
        ));
        for (_, true_m, anchor_m, _) in anchor_readings(rec, &agent.config().anchors, &input.rfid) {
            crb.update(&reading_information(b, true_m, anchor_m));
        }
        out.crlb_sum_m += crb.bound_m();
        out.crlb_ticks += 1;
        out.recoveries += o.recoveries.len();
        out.steps_detected += o.steps as usize;
        out.rejected_samples += o.rejected_samples as usize;
        let true_m = rec.walk.position_m(t_s);
        out.rows.push(ErrorRow {
            run,
            user: rec.user,
            variant: out.variant,
            t_s,
            true_m,
            estimate_m: o.estimate_m,
            error_m: dist_m(true_m, o.estimate_m),
        });
        prev_ns = now_ns;
        k += 1;
    }
}
