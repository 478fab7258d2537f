//! The honest posterior Cramér–Rao bound of every user along the true trajectories: the world's
//! own radio (its exponent, the σ of its readings, its sensitivity floor, its beacon rate, the
//! beacons never heard) and the dead reckoning's errors as measured against the truth
//! ([`crate::step_errors`]), never the filter's tuned noise.

use crate::crlb::{Pcrb, StepErrors, beacon_information, censored_information_factor, random_walk, then};
use crate::grid::TickGrid;
use crate::setup::RunSetup;
use crate::shares::in_shares;
use crate::step_errors::{MeasuredSteps, measure};
use coloc_filter::{StepEvent, Variant};
use coloc_types::P2;
use coloc_world::{NEAR_FIELD_M, UserRecording, World, link_mean_dbm, reading_sigma_db};
use nalgebra::{Matrix2, Matrix3};

/// How a user's state moves between ticks in the bound.
enum Motion {
    /// The measured steps, with their measured errors.
    Steps(MeasuredSteps),
    /// No dead reckoning: the position diffuses at the walk's own mean square speed, m²/s per
    /// axis.
    Diffusion(f64),
}

impl Motion {
    fn of(rec: &UserRecording, grid: &TickGrid, u: usize, variant: Variant, setup: &RunSetup<'_>) -> Self {
        if variant.uses_pdr() {
            return Motion::Steps(measure(
                rec,
                variant,
                &setup.sc.filter,
                setup.sc.floor.magnetic_north_rad,
            ));
        }
        let (mut sq_m2, mut dt_s) = (0.0, 0.0);
        for tick in &grid.ticks {
            if let Some(prev_ns) = tick.starts_ns[u] {
                let prev_s = prev_ns as f64 * 1e-9;
                let (a, b) = (rec.walk.position_m(prev_s), rec.walk.position_m(tick.t_s));
                sq_m2 += 0.5 * ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2));
                dt_s += tick.t_s - prev_s;
            }
        }
        Motion::Diffusion(if dt_s > 0.0 { sq_m2 / dt_s } else { 0.0 })
    }

    fn bias_var_rad2(&self) -> f64 {
        match self {
            Motion::Steps(m) => m.errors.bias_sigma_rad.powi(2),
            Motion::Diffusion(_) => 0.0,
        }
    }

    /// `(F, Q)` over `(prev_ns, now_ns]`: every step detected then, along the true direction.
    fn transition(&self, rec: &UserRecording, prev_ns: u64, now_ns: u64) -> (Matrix3<f64>, Matrix3<f64>) {
        match self {
            Motion::Diffusion(q) => random_walk(q * (now_ns - prev_ns) as f64 * 1e-9),
            Motion::Steps(m) => steps_in(&m.steps, prev_ns, now_ns)
                .iter()
                .fold(random_walk(0.0), |acc, s| then(acc, step_transition(&m.errors, rec, s))),
        }
    }
}

fn steps_in(steps: &[StepEvent], prev_ns: u64, now_ns: u64) -> &[StepEvent] {
    &steps[steps.partition_point(|s| s.stamp_ns <= prev_ns)..steps.partition_point(|s| s.stamp_ns <= now_ns)]
}

fn step_transition(e: &StepErrors, rec: &UserRecording, s: &StepEvent) -> (Matrix3<f64>, Matrix3<f64>) {
    e.transition(s.length_m, rec.walk.direction_rad(s.stamp_ns as f64 * 1e-9))
}

/// The information, about the reader's position, of the beacons a tag sends over `dt_s`
/// (`beacons`), whether heard or not.
struct Link<'a> {
    setup: &'a RunSetup<'a>,
    sigma_db: f64,
}

impl Link<'_> {
    fn information(
        &self,
        reader: (P2, f64),
        tag: (P2, f64),
        wearer_facing_rad: Option<f64>,
        beacons: f64,
    ) -> Matrix2<f64> {
        let r = &self.setup.sc.radio;
        let mean_dbm = link_mean_dbm(r, &self.setup.map, reader, tag, wearer_facing_rad);
        let factor = censored_information_factor(mean_dbm, self.sigma_db, r.sensitivity_dbm);
        beacon_information(r.exponent, self.sigma_db, factor, reader.0, tag.0, NEAR_FIELD_M) * beacons
    }
}

/// Up to this many users the cooperative bound is the joint recursion over all of them (its
/// inverse is cubic in the users); above, each user's bound is taken from its neighbourhood.
pub(crate) const JOINT_BOUND_MAX_USERS: usize = 64;

/// The neighbourhood of a user in the neighbourhood bound: its nearest peers.
const NEIGHBOURS: usize = 16;

/// The bound of every user at every tick (`bound[user][tick]`, infinite while absent): one
/// recursion per user with anchors only, or one over all users with the peer readings too (over
/// more than [`JOINT_BOUND_MAX_USERS`] users, [`neighbourhood`] instead).
pub(crate) fn bound_per_tick(
    setup: &RunSetup<'_>,
    world: &World,
    grid: &TickGrid,
    variant: Variant,
    cooperative: bool,
) -> Vec<Vec<f64>> {
    let joint = world.users.len() <= JOINT_BOUND_MAX_USERS;
    bound_with(setup, world, grid, variant, cooperative.then_some(joint))
}

/// As [`bound_per_tick`]; `cooperative`: `None` anchors only, `Some(true)` the joint recursion,
/// `Some(false)` the neighbourhood one.
fn bound_with(
    setup: &RunSetup<'_>,
    world: &World,
    grid: &TickGrid,
    variant: Variant,
    cooperative: Option<bool>,
) -> Vec<Vec<f64>> {
    let users = world.users.len();
    let groups: Vec<Vec<usize>> = if cooperative == Some(true) {
        vec![(0..users).collect()]
    } else {
        (0..users).map(|u| vec![u]).collect()
    };
    let peers = if cooperative == Some(false) {
        Peers::Neighbourhood
    } else {
        Peers::InGroup
    };
    Recursion::new(setup, world, grid, variant, groups).run(peers)
}

/// How the peer readings enter the bound.
#[derive(Clone, Copy, PartialEq)]
enum Peers {
    /// Every pair within a group, jointly (no group of more than one user: none).
    InGroup,
    /// Each user alone, its [`NEIGHBOURS`] nearest peers' readings taken against their own
    /// current bound as a prior (the pair's information on the difference of the positions,
    /// Schur-complemented over the peer's position). It leaves out the correlation between a
    /// user's and its peers' errors (what a peer knows partly came from the user), so it can be
    /// lower than the joint bound.
    Neighbourhood,
}

/// The bound's recursions over groups of users along the true trajectories.
struct Recursion<'a> {
    setup: &'a RunSetup<'a>,
    world: &'a World,
    grid: &'a TickGrid,
    motion: Vec<Motion>,
    groups: Vec<Vec<usize>>,
    pcrbs: Vec<Pcrb>,
    link: Link<'a>,
    threads: usize,
}

impl<'a> Recursion<'a> {
    fn new(
        setup: &'a RunSetup<'a>,
        world: &'a World,
        grid: &'a TickGrid,
        variant: Variant,
        groups: Vec<Vec<usize>>,
    ) -> Self {
        let sc = setup.sc;
        let motion: Vec<Motion> = world
            .users
            .iter()
            .enumerate()
            .map(|(u, rec)| Motion::of(rec, grid, u, variant, setup))
            .collect();
        let pcrbs = groups
            .iter()
            .map(|g| {
                let bias: Vec<f64> = g.iter().map(|&u| motion[u].bias_var_rad2()).collect();
                Pcrb::uniform_prior(sc.floor.bounds_m, &bias)
            })
            .collect();
        let link = Link {
            setup,
            sigma_db: reading_sigma_db(&sc.radio),
        };
        Recursion {
            setup,
            world,
            grid,
            motion,
            groups,
            pcrbs,
            link,
            threads: setup.agent_threads.max(1),
        }
    }

    fn run(mut self, peers: Peers) -> Vec<Vec<f64>> {
        let (sc, world, link) = (self.setup.sc, self.world, &self.link);
        let mut bound = vec![Vec::with_capacity(self.grid.ticks.len()); world.users.len()];
        let beacons = self.grid.tick_s / sc.radio.beacon_period_s;
        let tag_dbm = sc.radio.user_tag_tx_dbm;
        for tick in &self.grid.ticks {
            let now_ns = tick.now_ns();
            let state: Vec<Option<(P2, f64)>> = world
                .users
                .iter()
                .zip(&tick.starts_ns)
                .map(|(rec, w)| w.map(|_| rec.walk.pose(tick.t_s)))
                .collect();
            for (g, pcrb) in self.groups.iter().zip(&mut self.pcrbs) {
                let transitions: Vec<_> = g
                    .iter()
                    .map(|&u| match tick.starts_ns[u] {
                        Some(prev_ns) => self.motion[u].transition(&world.users[u], prev_ns, now_ns),
                        None => random_walk(0.0),
                    })
                    .collect();
                pcrb.predict(&transitions);
            }
            // Every user's predicted position information, the prior of its peers' readings.
            let prior: Vec<Matrix2<f64>> = match peers {
                Peers::Neighbourhood => self.pcrbs.iter().map(position_information).collect(),
                Peers::InGroup => Vec::new(),
            };
            let update = |g: &[usize], pcrb: &mut Pcrb| {
                let mut anchor: Vec<Matrix2<f64>> = g
                    .iter()
                    .map(|&u| {
                        state[u].map_or(Matrix2::zeros(), |reader| {
                            sc.anchors
                                .iter()
                                .map(|a| link.information(reader, (a.position_m, a.tx_dbm), None, beacons))
                                .sum()
                        })
                    })
                    .collect();
                let mut pairs = Vec::new();
                for (k, &reader_u) in g.iter().enumerate() {
                    for (l, &wearer_u) in g.iter().enumerate() {
                        if let (true, Some(reader), Some(wearer)) = (k != l, state[reader_u], state[wearer_u]) {
                            let tag = (wearer.0, tag_dbm);
                            pairs.push((k, l, link.information(reader, tag, Some(wearer.1), beacons)));
                        }
                    }
                }
                if let (Peers::Neighbourhood, &[u]) = (peers, g)
                    && let Some(me) = state[u]
                {
                    for v in nearest(&state, u, NEIGHBOURS) {
                        let Some(peer) = state[v] else { continue };
                        // Both directions inform the difference of the two positions.
                        let j = link.information(me, (peer.0, tag_dbm), Some(peer.1), beacons)
                            + link.information(peer, (me.0, tag_dbm), Some(me.1), beacons);
                        anchor[0] += schur_over_peer(j, prior[v]);
                    }
                }
                pcrb.update(&anchor, &pairs);
            };
            // The groups are independent within a tick: shared among the threads.
            let work: Vec<(&Vec<usize>, &mut Pcrb)> = self.groups.iter().zip(&mut self.pcrbs).collect();
            in_shares(work, self.threads, |share| {
                share.into_iter().for_each(|(g, p)| update(g, p))
            });
            for (g, pcrb) in self.groups.iter().zip(&self.pcrbs) {
                for (&u, b) in g.iter().zip(pcrb.bounds_m()) {
                    bound[u].push(if state[u].is_some() { b } else { f64::INFINITY });
                }
            }
        }
        bound
    }
}

/// The information of a one-user recursion on its position (the inverse of its position block).
fn position_information(p: &Pcrb) -> Matrix2<f64> {
    p.position_cov(0).try_inverse().unwrap_or_else(Matrix2::zeros)
}

/// What a reading with information `j` on `x_u − x_v` tells about `x_u` when `x_v` is known
/// with information `prior_v`: `j − j (j + prior_v)⁻¹ j`.
fn schur_over_peer(j: Matrix2<f64>, prior_v: Matrix2<f64>) -> Matrix2<f64> {
    match (j + prior_v).try_inverse() {
        Some(inv) => j - j * inv * j,
        None => Matrix2::zeros(),
    }
}

/// The `k` present users nearest to user `u` (not `u`), nearest first.
fn nearest(state: &[Option<(P2, f64)>], u: usize, k: usize) -> Vec<usize> {
    let Some((at, _)) = state[u] else { return Vec::new() };
    let mut by: Vec<(f64, usize)> = state
        .iter()
        .enumerate()
        .filter_map(|(v, s)| {
            s.filter(|_| v != u)
                .map(|(p, _)| ((p[0] - at[0]).powi(2) + (p[1] - at[1]).powi(2), v))
        })
        .collect();
    if by.len() > k {
        by.select_nth_unstable_by(k, |a, b| a.0.total_cmp(&b.0));
        by.truncate(k);
    }
    by.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    by.into_iter().map(|(_, v)| v).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exec::Exec;
    use crate::mode::Mode;
    use crate::setup::calibrate;
    use coloc_world::{Scenario, simulate};
    use std::sync::Arc;

    /// The mean over users and the ticks after the first minute of each user's bound.
    fn mean_after_start(bound: &[Vec<f64>], grid: &TickGrid) -> f64 {
        let (mut sum, mut n) = (0.0, 0);
        for b in bound {
            for (v, tick) in b.iter().zip(&grid.ticks) {
                if tick.t_s >= 60.0 && v.is_finite() {
                    sum += v;
                    n += 1;
                }
            }
        }
        sum / n as f64
    }

    #[test]
    fn the_neighbourhood_bound_is_near_the_joint_one_on_the_mall() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/mall.toml");
        let mut sc = Scenario::load_sized(&path, Some(32)).expect("mall");
        sc.run.duration_s = 120.0;
        sc.calibration.duration_s = 60.0;
        let map = Arc::new(sc.floor_map().expect("map"));
        let radio = calibrate(&sc, &map).expect("calibration");
        let exec = Exec::default();
        let setup = RunSetup {
            sc: &sc,
            map: Arc::clone(&map),
            radio,
            variants: &[Variant::Rss],
            modes: &[Mode::Decentralized],
            exec: &exec,
            agent_threads: 1,
        };
        let world = simulate(&sc, &map, 1, sc.run.duration_s);
        let grid = TickGrid::new(&sc, &world);
        let [alone, joint, local] = [None, Some(true), Some(false)]
            .map(|c| mean_after_start(&bound_with(&setup, &world, &grid, Variant::Rss, c), &grid));
        eprintln!(
            "mall, {} users, rss: anchors only {alone:.3} m, joint {joint:.3} m, neighbourhood {local:.3} m",
            sc.users.len()
        );
        // Peers help; the neighbourhood leaves out the errors' correlation, so it may be lower
        // than the joint bound, but not by much where most information comes from the anchors.
        assert!(joint < alone && local < alone, "{alone} {joint} {local}");
        assert!(
            (local / joint - 1.0).abs() < 0.1,
            "joint {joint} m, neighbourhood {local} m"
        );
    }
}
