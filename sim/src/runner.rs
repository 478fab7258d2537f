//! The in-process runner: the world and every user's agent in one process, lockstep by tick.

use crate::crlb::{PosteriorCrb, reading_information, rss_information_scale, step_noise};
use crate::scenario::Scenario;
use crate::world::{World, simulate, stamp_ns};
use coloc_agent::agent::{AgentInput, ConfigError};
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
    let anchors: Vec<(TagId, P2)> = anchors(sc);
    let mut pairs = Vec::new();
    for rec in &world.users {
        for r in &rec.rfid {
            let (Some(rss), Some((_, a))) = (r.mean_rss_dbm(), anchors.iter().find(|(t, _)| *t == r.tag)) else {
                continue;
            };
            pairs.push((dist_m(rec.walk.position_m(r.stamp_ns as f64 * 1e-9), *a), rss));
        }
    }
    fit_path_loss(&pairs)
}

pub fn anchors(sc: &Scenario) -> Vec<(TagId, P2)> {
    sc.anchors.iter().map(|a| (TagId(a.tag), a.position_m)).collect()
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
                anchors: anchors(sc),
                map: Arc::clone(map),
                magnetic_north_map_rad: sc.floor.magnetic_north_rad,
                seed,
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
    let tick_s = sc.run.tick_s;
    let slice = |prev_ns: u64, now_ns: u64| {
        move |stamps: &[u64]| stamps.partition_point(|&s| s <= prev_ns)..stamps.partition_point(|&s| s <= now_ns)
    };
    let accel_ns: Vec<u64> = rec.accel.iter().map(|s| s.stamp_ns).collect();
    let mag_ns: Vec<u64> = rec.mag.iter().map(|s| s.stamp_ns).collect();
    let rfid_ns: Vec<u64> = rec.rfid.iter().map(|s| s.stamp_ns).collect();
    let start_s = rec.walk.start_s;
    let mut prev_ns = stamp_ns(start_s);
    let f = &sc.filter;
    let anchors = anchors(sc);
    let b = rss_information_scale(agent.config().path_loss.exponent, agent.config().path_loss.sigma_db);
    let mut crb = PosteriorCrb::uniform_prior(sc.floor.bounds_m);
    let walk = &rec.walk;
    let mut k = 1u64;
    loop {
        let t_s = start_s + k as f64 * tick_s;
        if t_s > sc.run.duration_s + 1e-9 {
            break;
        }
        let now_ns = stamp_ns(t_s);
        let range = slice(prev_ns, now_ns);
        let input = AgentInput {
            stamp_ns: now_ns,
            accel: rec.accel[range(&accel_ns)].to_vec(),
            mag: rec.mag[range(&mag_ns)].to_vec(),
            rfid: rec.rfid[range(&rfid_ns)].to_vec(),
        };
        let o = agent.step(&input);
        // The bound along the true trajectory, with the filter's own motion noise.
        let q = if out.variant.uses_pdr() {
            let (t0, t1) = (prev_ns as f64 * 1e-9, t_s);
            let first = walk.step_t_s.partition_point(|&t| t <= t0).max(1);
            let last = walk.step_t_s.partition_point(|&t| t <= t1);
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
        } else {
            Matrix2::identity() * f.random_walk_sigma_m_per_sqrt_s.powi(2) * tick_s
        };
        crb.predict(&q);
        for r in &input.rfid {
            if let (Some(_), Some((_, a))) = (r.mean_rss_dbm(), anchors.iter().find(|(t, _)| *t == r.tag)) {
                crb.update(&reading_information(b, walk.position_m(r.stamp_ns as f64 * 1e-9), *a));
            }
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
