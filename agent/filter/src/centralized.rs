//! The paper's centralized cooperative filter (§2.1–2.2): one particle filter on a server whose
//! particles are tuples of every user's position. It sees every user's steps and readings; a
//! reading of a worn tag weights each tuple by the distance between the two users *within* it.
//! This is the reference the decentralized agents are measured against.
//!
//! Two ways to resample the tuples ([`CentralResampling`]): the paper's, whole tuples by the
//! product of every user's weights; and per user (the default), each user's positions by that
//! user's own weights, which keeps the filter usable when several users share one tuple.

use crate::config::{
    ConfigError, DoubleCounting, FilterConfig, Variant, heard_within, validate_filter, validate_models,
};
use crate::events::{Event, merge, usable_rss_dbm};
use crate::floor_map::FloorMap;
use crate::geometry::dist_m;
use crate::joint::{JointFilter, UserBelief};
use crate::known::KnownReading;
use crate::likelihood::RssLikelihood;
use crate::link_memory::LinkMemory;
use crate::motion::{MotionFrontEnd, StepEvent};
use crate::particles::ParticleSet;
use crate::path_loss::PathLossModel;
use crate::rng::Stream;
use coloc_types::{P2, SensorBatch, TagId};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How the centralized filter resamples its tuples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CentralResampling {
    /// Each user's positions by that user's own weights: one filter per user, and tuple p is
    /// every user's particle p, re-paired at random (from the wearer's weights) for every reading
    /// between two users, which weights the reader's particles against their partners in it.
    /// This is a block particle filter (Rebeschini & van Handel, Ann. Appl. Probab. 2015) with
    /// one block per user. A wall crossed by one user kills that user's hypothesis, not its
    /// partners'. It forgets the correlation between users that readings build, and in exchange
    /// its weights do not degenerate with the number of users: with the paper's whole tuples,
    /// one wall crossing by any of four users kills the tuple, and the product of four users'
    /// weights leaves few tuples alive.
    #[default]
    PerUser,
    /// The paper's (§2.2): whole tuples, by the product of every user's weights, so a tuple dies
    /// when any of its users crosses a wall.
    Joint,
}

/// What the centralized filter needs: the variant, its tuning and every user's radio and tags.
#[derive(Debug, Clone)]
pub struct CentralConfig {
    /// Which of the paper's variants.
    pub variant: Variant,
    /// `particles` is the number of joint particles.
    pub filter: FilterConfig,
    /// The calibrated anchor→user path-loss model.
    pub anchor_path_loss: PathLossModel,
    /// The calibrated user→user path-loss model.
    pub peer_path_loss: PathLossModel,
    /// The anchors' tags and positions, m.
    pub anchors: Vec<(TagId, [f64; 2])>,
    /// The tag each user wears, in user order.
    pub user_tags: Vec<TagId>,
    /// The floor map.
    pub map: Arc<FloorMap>,
    /// Where magnetic north points in the map frame (radians, counter-clockwise from +x).
    pub magnetic_north_map_rad: f64,
    /// How the tuples are resampled.
    pub resampling: CentralResampling,
    /// The readers' reporting floor (see `AgentConfig::rss_floor_dbm`).
    pub rss_floor_dbm: Option<f64>,
}

/// One user's share of a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralOutput {
    /// The user's marginal belief after the tick.
    pub belief: UserBelief,
    /// Steps detected.
    pub steps: u32,
    /// Anchor readings fused.
    pub rss_updates: u32,
    /// Readings of other users' tags fused.
    pub peer_updates: u32,
    /// Samples ignored because they held NaN or infinite values.
    pub rejected_samples: u32,
}

/// The paper's centralized filter over every user (see the module docs).
#[derive(Debug)]
pub struct CentralFilter {
    cfg: CentralConfig,
    motion: Vec<MotionFrontEnd>,
    filter: Engine,
    anchor_rss: RssLikelihood,
    peer_rss: RssLikelihood,
    last_tick_ns: Option<u64>,
    reseeds: usize,
    links: LinkMemory,
    /// Per user, when each other user's tag was last heard (for [`DoubleCounting::SplitAmongHeard`]).
    heard: Vec<std::collections::BTreeMap<usize, u64>>,
}

/// The particle engine behind either resampling scheme.
#[derive(Debug)]
#[allow(clippy::large_enum_variant, reason = "one per filter, built once")]
enum Engine {
    Joint(JointFilter),
    PerUser { filters: Vec<JointFilter>, pairing: Stream },
}

impl Engine {
    fn new(cfg: &CentralConfig, rng: Stream) -> Self {
        let users = cfg.user_tags.len();
        let filter = |users, rng| {
            JointFilter::new(
                users,
                cfg.filter.clone(),
                Arc::clone(&cfg.map),
                cfg.variant.uses_map(),
                rng,
            )
        };
        match cfg.resampling {
            CentralResampling::Joint => Engine::Joint(filter(users, rng)),
            CentralResampling::PerUser => {
                // ChaCha's independent streams under one key: user 0 keeps the given stream, so
                // one user is the individual filter under either scheme.
                let on_stream = |k: u64| {
                    let mut r = rng.clone();
                    r.set_stream(rng.get_stream().wrapping_add(k));
                    r
                };
                Engine::PerUser {
                    filters: (0..users as u64).map(|u| filter(1, on_stream(u))).collect(),
                    pairing: on_stream(users as u64),
                }
            }
        }
    }

    fn init(&mut self) {
        match self {
            Engine::Joint(f) => f.init(),
            Engine::PerUser { filters, .. } => filters.iter_mut().for_each(JointFilter::init),
        }
    }

    /// The filter holding user `u`, and `u`'s place in its particles.
    fn holding(&mut self, u: usize) -> (&mut JointFilter, usize) {
        match self {
            Engine::Joint(f) => (f, u),
            Engine::PerUser { filters, .. } => (&mut filters[u], 0),
        }
    }

    /// Each operation returns the re-seeds it caused.
    fn step_user(&mut self, u: usize, step: &StepEvent) -> usize {
        let mut r = Vec::new();
        let (f, k) = self.holding(u);
        f.step_user(k, step, &mut r);
        r.len()
    }

    /// A reading of something at a known place (lost-track detection sees it).
    fn weight(&mut self, u: usize, reading: &KnownReading, stamp_ns: u64) -> usize {
        let mut r = Vec::new();
        let (f, k) = self.holding(u);
        f.weight_known(k, reading, stamp_ns, &mut r);
        r.len()
    }

    /// A reading at user `u` of user `v`'s tag, as `ln_likelihood(their distance)`. The per-user
    /// filters weigh it by `omega` (the agents' double-counting rule: they forget the correlation
    /// between users as the agents do); whole tuples keep that correlation and count it in full.
    fn weight_pair(
        &mut self,
        u: usize,
        v: usize,
        ln_likelihood: impl Fn(f64) -> f64,
        omega: f64,
        stamp_ns: u64,
    ) -> usize {
        let mut r = Vec::new();
        match self {
            Engine::Joint(f) => f.weight_pair(u, v, ln_likelihood, stamp_ns, &mut r),
            Engine::PerUser { filters, pairing } => {
                // The reader's filter only, as an agent fuses what its own reader hears: the
                // wearer's filter gets the reading its own reader makes of the reader's tag.
                let partners = partners(&filters[v], pairing);
                if partners.is_empty() {
                    return 0;
                }
                filters[u].weight_indexed(
                    0,
                    // KLD-sampling sizes each user's set on its own: pair cyclically.
                    |p, pos| omega * ln_likelihood(dist_m(pos, partners[p % partners.len()])),
                    stamp_ns,
                    &mut r,
                );
            }
        }
        r.len()
    }

    fn diffuse(&mut self, dt_s: f64) {
        match self {
            Engine::Joint(f) => f.diffuse(dt_s),
            Engine::PerUser { filters, .. } => filters.iter_mut().for_each(|f| f.diffuse(dt_s)),
        }
    }

    fn estimate(&mut self) -> Vec<UserBelief> {
        match self {
            Engine::Joint(f) => f.estimate().0,
            Engine::PerUser { filters, .. } => filters.iter_mut().flat_map(|f| f.estimate().0).collect(),
        }
    }
}

/// A sample of `filter`'s belief, one position per particle, in random order.
fn partners(filter: &JointFilter, rng: &mut Stream) -> Vec<P2> {
    let Some(set) = filter.particles() else {
        return Vec::new();
    };
    ParticleSet::sample_indices(&set.weights(), rng)
        .into_iter()
        .map(|i| set.pos_m[i])
        .collect()
}

impl CentralFilter {
    /// Checks the tuning and builds the filter; `rng` is its random stream.
    pub fn new(cfg: CentralConfig, rng: Stream) -> Result<Self, ConfigError> {
        validate_filter(&cfg.filter)?;
        validate_models([
            ("path_loss.sigma_db", &cfg.anchor_path_loss),
            ("peer_path_loss.sigma_db", &cfg.peer_path_loss),
        ])?;
        let f = &cfg.filter;
        let floor = cfg.rss_floor_dbm.filter(|_| f.rss_censoring);
        let motion: Vec<MotionFrontEnd> = cfg
            .user_tags
            .iter()
            .map(|_| MotionFrontEnd::new(cfg.variant, f, cfg.magnetic_north_map_rad))
            .collect();
        Ok(CentralFilter {
            filter: Engine::new(&cfg, rng),
            anchor_rss: RssLikelihood::new(cfg.anchor_path_loss, f.rss_outlier_prob).truncated(floor),
            peer_rss: RssLikelihood::new(cfg.peer_path_loss, f.rss_outlier_prob).truncated(floor),
            heard: vec![std::collections::BTreeMap::new(); motion.len()],
            motion,
            cfg,
            last_tick_ns: None,
            reseeds: 0,
            links: LinkMemory::default(),
        })
    }

    /// Re-seeds so far: one per collapse of the joint set, or per user's collapse.
    pub fn reseeds(&self) -> usize {
        self.reseeds
    }

    /// One tick for everyone: `inputs[u]` is user u's batch, `None` while the user is not in the
    /// building. Returns one output per user present.
    pub fn step(&mut self, stamp_ns: u64, inputs: &[Option<&SensorBatch>]) -> Vec<Option<CentralOutput>> {
        let users = self.cfg.user_tags.len();
        let mut outs: Vec<Option<CentralOutput>> = inputs
            .iter()
            .map(|i| {
                i.map(|_| CentralOutput {
                    belief: UserBelief {
                        clusters: Vec::new(),
                        credible90_m: f64::INFINITY,
                        mean_m: [0.0, 0.0],
                        cov_m2: [[0.0; 2]; 2],
                    },
                    steps: 0,
                    rss_updates: 0,
                    peer_updates: 0,
                    rejected_samples: 0,
                })
            })
            .collect();
        self.filter.init();
        let batches = inputs.iter().enumerate().take(users);
        let events = merge(batches.filter_map(|(u, b)| b.map(|b| (u, b))));
        let present = inputs.iter().take(users).flatten().count();
        // Every filter here is fused with peers: PublishIndividual's individual one does not exist.
        let omega = self.cfg.filter.double_counting.peer_weight(present.saturating_sub(1));
        for (u, ev) in events {
            let Some(out) = outs[u].as_mut() else { continue };
            match ev {
                Event::Accel(_) | Event::Mag(_) => {
                    if let Some(step) = self.motion[u].feed(ev, &mut out.steps, &mut out.rejected_samples) {
                        self.reseeds += self.filter.step_user(u, &step);
                    }
                }
                Event::Rfid(r) => {
                    let Some(rss) = usable_rss_dbm(r, &mut out.rejected_samples) else {
                        continue;
                    };
                    let walked_m = self.motion[u].walked_m();
                    let link = self.links.weight(
                        u,
                        r.tag,
                        r.stamp_ns,
                        walked_m,
                        self.cfg.filter.rss_coherence(self.cfg.variant),
                    );
                    if let Some(&(_, anchor)) = self.cfg.anchors.iter().find(|(t, _)| *t == r.tag) {
                        let reading = KnownReading::Rss {
                            model: self.anchor_rss,
                            rss_dbm: rss,
                            tag_m: anchor,
                            scale: link,
                        };
                        self.reseeds += self.filter.weight(u, &reading, r.stamp_ns);
                        out.rss_updates += 1;
                    } else if let Some(v) = self.cfg.user_tags.iter().position(|t| *t == r.tag)
                        && v != u
                    {
                        let l = self.peer_rss;
                        let f = &self.cfg.filter;
                        let omega = if f.double_counting == DoubleCounting::SplitAmongHeard {
                            f.double_counting.peer_weight(heard_within(
                                &mut self.heard[u],
                                v,
                                r.stamp_ns,
                                f.peer_max_age_s,
                            ))
                        } else {
                            omega
                        };
                        let w = link * omega * f.peer_correlation_factor(&l.model, rss);
                        self.reseeds += self.filter.weight_pair(u, v, |d| l.ln_known(rss, d), w, r.stamp_ns);
                        out.peer_updates += 1;
                    }
                }
                // The centralized reference takes no ranges (the simulated world makes none).
                Event::Range(_) => {}
            }
        }
        if !self.cfg.variant.uses_pdr()
            && let Some(last) = self.last_tick_ns
        {
            self.filter.diffuse(stamp_ns.saturating_sub(last) as f64 * 1e-9);
        }
        self.last_tick_ns = Some(stamp_ns);
        for (out, belief) in outs.iter_mut().zip(self.filter.estimate()) {
            if let Some(o) = out {
                o.belief = belief;
            }
        }
        outs
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;

    fn two_users(resampling: CentralResampling) -> Engine {
        let cfg = CentralConfig {
            variant: Variant::Rss,
            filter: FilterConfig {
                particles: 4000,
                ..FilterConfig::default()
            },
            anchor_path_loss: PathLossModel {
                p0_dbm: -40.0,
                exponent: 2.0,
                sigma_db: 4.0,
            },
            peer_path_loss: PathLossModel {
                p0_dbm: -40.0,
                exponent: 2.0,
                sigma_db: 4.0,
            },
            anchors: Vec::new(),
            user_tags: vec![TagId(101), TagId(102)],
            map: Arc::new(FloorMap::new(vec![], [0.0, 0.0, 20.0, 20.0], 1.0).expect("map")),
            magnetic_north_map_rad: 0.0,
            resampling,
            rss_floor_dbm: None,
        };
        let mut e = Engine::new(&cfg, stream(7, "test", 0));
        e.init();
        e
    }

    fn gaussian(mean: f64, sigma: f64) -> impl Fn(f64) -> f64 {
        move |x| -0.5 * ((x - mean) / sigma).powi(2)
    }

    /// User 1 is known to be at (15, 4), user 0 only to be on the line x = 5; a reading saying
    /// they are 10 m apart leaves one place for user 0: (5, 4), found against a sample of user
    /// 1's particles, and the wearer's belief stays where it was (the reading is the reader's).
    /// (Whole tuples cannot run this test: the first two likelihoods leave a few tuples alive.)
    #[test]
    fn a_reading_between_users_places_the_reader_against_the_wearers_belief() {
        let mut e = two_users(CentralResampling::PerUser);
        let at_wearer = KnownReading::Fn(|p| gaussian(0.0, 0.3)(dist_m(p, [15.0, 4.0])));
        let on_line = KnownReading::Fn(|p| gaussian(5.0, 0.3)(p[0]));
        let mut reseeds = e.weight(1, &at_wearer, 0);
        reseeds += e.weight(0, &on_line, 0);
        let before = e.estimate();
        assert!(
            (before[0].mean_m[1] - 10.0).abs() < 1.5,
            "before the reading, user 0 is anywhere on its line: {:?}",
            before[0].mean_m
        );
        for k in 1..=3 {
            reseeds += e.weight_pair(0, 1, gaussian(10.0, 0.5), 1.0, k);
        }
        let after = e.estimate();
        assert_eq!(reseeds, 0, "nothing collapsed");
        let [x, y] = after[0].mean_m;
        assert!(
            (x - 5.0).abs() < 0.5 && (y - 4.0).abs() < 1.0,
            "user 0 at ({x:.2}, {y:.2}), expected (5, 4)"
        );
        let moved = dist_m(after[1].mean_m, [15.0, 4.0]);
        assert!(moved < 0.3, "the wearer's belief moved {moved:.2} m");
    }

    /// With per-user resampling a wall crossed by one user kills that user's hypothesis only;
    /// whole tuples die for everyone. Checked through the weights: a user's likelihood that
    /// kills half of its particles leaves the other user's belief untouched only per user.
    #[test]
    fn one_users_dead_hypotheses_spare_the_partners_only_per_user() {
        for (resampling, spared) in [(CentralResampling::PerUser, true), (CentralResampling::Joint, false)] {
            let mut e = two_users(resampling);
            let before = e.estimate();
            let left = KnownReading::Fn(|p| if p[0] < 10.0 { 0.0 } else { f64::NEG_INFINITY });
            e.weight(0, &left, 0);
            let after = e.estimate();
            assert!(after[0].mean_m[0] < 10.0, "{resampling:?}: user 0 kept its left half");
            assert_eq!(
                after[1].mean_m == before[1].mean_m,
                spared,
                "{resampling:?}: user 1 {:?} → {:?}",
                before[1].mean_m,
                after[1].mean_m
            );
        }
    }
}
