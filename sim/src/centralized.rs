//! The paper's centralized cooperative filter (§2.1–2.2): one particle filter on a server whose
//! particles are tuples of every user's position. It sees every user's steps and readings; a
//! reading of a worn tag weights each tuple by the distance between the two users *within* it.
//! This is the reference the decentralized agents are measured against.

use coloc_agent::agent::{AccelSample, ConfigError, MagSample, RfidReading, validate_filter};
use coloc_agent::geometry::dist_m;
use coloc_agent::joint::{JointFilter, UserBelief};
use coloc_agent::likelihood::RssLikelihood;
use coloc_agent::motion::{AccelOutcome, MotionFrontEnd};
use coloc_agent::rng::Stream;
use coloc_agent::{AgentInput, FilterConfig, FloorMap, PathLossModel, TagId, Variant};
use std::sync::Arc;

#[derive(Debug, Clone)]
pub struct CentralConfig {
    pub variant: Variant,
    /// `particles` is the number of joint particles.
    pub filter: FilterConfig,
    pub anchor_path_loss: PathLossModel,
    pub peer_path_loss: PathLossModel,
    pub anchors: Vec<(TagId, [f64; 2])>,
    /// The tag each user wears, in user order.
    pub user_tags: Vec<TagId>,
    pub map: Arc<FloorMap>,
    pub magnetic_north_map_rad: f64,
}

/// One user's share of a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralOutput {
    pub belief: UserBelief,
    pub steps: u32,
    pub rss_updates: u32,
    pub peer_updates: u32,
    pub rejected_samples: u32,
    pub recoveries: u32,
}

#[derive(Debug)]
pub struct CentralFilter {
    cfg: CentralConfig,
    motion: Vec<MotionFrontEnd>,
    filter: JointFilter,
    anchor_rss: RssLikelihood,
    peer_rss: RssLikelihood,
    last_tick_ns: Option<u64>,
}

enum Event<'a> {
    Accel(&'a AccelSample),
    Mag(&'a MagSample),
    Rfid(&'a RfidReading),
}

impl CentralFilter {
    pub fn new(cfg: CentralConfig, rng: Stream) -> Result<Self, ConfigError> {
        validate_filter(&cfg.filter)?;
        let f = &cfg.filter;
        let motion = cfg
            .user_tags
            .iter()
            .map(|_| {
                MotionFrontEnd::new(
                    cfg.variant,
                    f.weinberg_k,
                    f.step_detector,
                    f.compass_refit_interval_s,
                    f.compass_min_samples,
                    cfg.magnetic_north_map_rad,
                )
            })
            .collect();
        Ok(CentralFilter {
            filter: JointFilter::new(
                cfg.user_tags.len(),
                f.clone(),
                Arc::clone(&cfg.map),
                cfg.variant.uses_map(),
                rng,
            ),
            anchor_rss: RssLikelihood::new(cfg.anchor_path_loss, f.rss_outlier_prob),
            peer_rss: RssLikelihood::new(cfg.peer_path_loss, f.rss_outlier_prob),
            motion,
            cfg,
            last_tick_ns: None,
        })
    }

    /// One tick for everyone: `inputs[u]` is user u's batch, `None` while the user is not in the
    /// building. Returns one output per user present.
    pub fn step(&mut self, stamp_ns: u64, inputs: &[Option<&AgentInput>]) -> Vec<Option<CentralOutput>> {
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
                    recoveries: 0,
                })
            })
            .collect();
        self.filter.init();
        // Ties in time go accelerometer, magnetometer, radio (as in the agent), then by user.
        let mut events: Vec<(u64, u8, usize, Event<'_>)> = Vec::new();
        for (u, input) in inputs.iter().enumerate().take(users) {
            let Some(input) = input else { continue };
            events.extend(input.accel.iter().map(|s| (s.stamp_ns, 0, u, Event::Accel(s))));
            events.extend(input.mag.iter().map(|s| (s.stamp_ns, 1, u, Event::Mag(s))));
            events.extend(input.rfid.iter().map(|s| (s.stamp_ns, 2, u, Event::Rfid(s))));
        }
        events.sort_by_key(|e| (e.0, e.1, e.2));
        let mut recoveries = Vec::new();
        for (_, _, u, ev) in events {
            let Some(out) = outs[u].as_mut() else { continue };
            match ev {
                Event::Accel(s) => match self.motion[u].on_accel(s) {
                    AccelOutcome::Nothing => {}
                    AccelOutcome::Rejected => out.rejected_samples += 1,
                    AccelOutcome::StepOnly => out.steps += 1,
                    AccelOutcome::Step(step) => {
                        out.steps += 1;
                        self.filter.step_user(u, &step, &mut recoveries);
                    }
                },
                Event::Mag(s) => {
                    if !self.motion[u].on_mag(s) {
                        out.rejected_samples += 1;
                    }
                }
                Event::Rfid(r) => {
                    if r.rss_dbm.iter().flatten().any(|v| !v.is_finite()) {
                        out.rejected_samples += 1;
                        continue;
                    }
                    let Some(rss) = r.mean_rss_dbm() else { continue };
                    if let Some(&(_, anchor)) = self.cfg.anchors.iter().find(|(t, _)| *t == r.tag) {
                        let l = self.anchor_rss;
                        self.filter
                            .weight(u, |p| l.ln_known(rss, dist_m(p, anchor)), r.stamp_ns, &mut recoveries);
                        out.rss_updates += 1;
                    } else if let Some(v) = self.cfg.user_tags.iter().position(|t| *t == r.tag)
                        && v != u
                    {
                        let l = self.peer_rss;
                        self.filter
                            .weight_pair(u, v, |d| l.ln_known(rss, d), r.stamp_ns, &mut recoveries);
                        out.peer_updates += 1;
                    }
                }
            }
            // A collapse of the joint set is everyone's: count it for each user present.
            if !recoveries.is_empty() {
                for o in outs.iter_mut().flatten() {
                    o.recoveries += recoveries.len() as u32;
                }
                recoveries.clear();
            }
        }
        if !self.cfg.variant.uses_pdr()
            && let Some(last) = self.last_tick_ns
        {
            self.filter.diffuse(stamp_ns.saturating_sub(last) as f64 * 1e-9);
        }
        self.last_tick_ns = Some(stamp_ns);
        let (beliefs, _) = self.filter.estimate();
        for (out, belief) in outs.iter_mut().zip(beliefs) {
            if let Some(o) = out {
                o.belief = belief;
            }
        }
        outs
    }
}
