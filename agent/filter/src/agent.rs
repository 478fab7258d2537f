//! The per-user agent: PDR or random-walk prediction, anchor RSS updates, map matching, resampling,
//! recovery, the clustered estimate and, when cooperating, peer RSS fused against the peers'
//! belief summaries, behind one pure `step` function.

use crate::belief::summarize;
use crate::config::{AgentConfig, ConfigError, DoubleCounting, heard_within, validate_filter, validate_models};
use crate::events::{Event, merge, usable_rss_dbm};
use crate::hearing::Hearing;
use crate::joint::JointFilter;
use crate::known::KnownReading;
use crate::likelihood::{PeerSigmaPoints, PeerSpread, RangeLikelihood, RssLikelihood};
use crate::link_memory::LinkMemory;
use crate::motion::MotionFrontEnd;
use crate::output::{AgentOutput, Recovery, RecoveryKind};
#[cfg(test)]
use crate::particles::ParticleSet;
use crate::rng::stream;
use coloc_types::{BeliefSummary, P2, RangeReading, RfidReading, SensorBatch, TagId};
use std::sync::Arc;

/// One user's filter. See the crate docs for what a step does.
#[derive(Debug)]
pub struct Agent {
    cfg: AgentConfig,
    motion: MotionFrontEnd,
    filter: JointFilter,
    /// The anchor-only filter: with [`DoubleCounting::PublishIndividual`] the belief published,
    /// with `fused_fallback_ln_bf` the belief the fused one falls back to.
    own: Option<JointFilter>,
    anchor_rss: RssLikelihood,
    peer_rss: Option<RssLikelihood>,
    range: Option<RangeLikelihood>,
    last_tick_ns: Option<u64>,
    /// The time the RSS-only variant's velocity motion last moved the belief to.
    last_motion_ns: Option<u64>,
    seq: u64,
    /// When each peer's tag was last fused.
    heard: std::collections::BTreeMap<coloc_types::UserId, u64>,
    /// When each tag was last heard, for the readings' shadowing correlation.
    links: LinkMemory,
    /// When each anchor was last ranged, for the ranges' error correlation.
    range_links: LinkMemory,
    /// The compass heading of the last step (dead-reckoning variants).
    heading_rad: Option<f64>,
    /// Scratch for the peer likelihood's per-particle sums.
    peer_sums: Vec<f64>,
    /// The peers heard lately, for local cooperation.
    hearing: Hearing,
    /// Scratch: the summaries a local step fuses.
    local_peers: Vec<BeliefSummary>,
}

impl Agent {
    /// Checks the configuration and builds the filter (its particles are drawn at the first step).
    pub fn new(cfg: AgentConfig) -> Result<Self, ConfigError> {
        validate_filter(&cfg.filter)?;
        if let Some(r) = cfg.ranging {
            for (key, value, ok) in [
                ("ranging.sigma_m", r.sigma_m, r.sigma_m.is_finite() && r.sigma_m > 0.0),
                ("ranging.bias_m", r.bias_m, r.bias_m.is_finite()),
                (
                    "ranging.nlos_mean_m",
                    r.nlos_mean_m,
                    r.nlos_mean_m.is_finite() && r.nlos_mean_m >= 0.0,
                ),
            ] {
                if !ok {
                    return Err(ConfigError::Model {
                        key,
                        expected: "a positive σ, a finite bias and a non-negative NLOS mean",
                        value,
                    });
                }
            }
        }
        let peer = cfg
            .cooperation
            .as_ref()
            .map(|c| ("peer_path_loss.sigma_db", &c.path_loss));
        validate_models(std::iter::once(("path_loss.sigma_db", &cfg.path_loss)).chain(peer))?;
        let f = &cfg.filter;
        let floor = cfg.rss_floor_dbm.filter(|_| f.rss_censoring);
        let filter_rng = || stream(cfg.seed, "filter", u64::from(cfg.user.0) << 8 | cfg.variant as u64);
        Ok(Agent {
            motion: MotionFrontEnd::new(cfg.variant, f, cfg.magnetic_north_map_rad),
            filter: JointFilter::new(1, f.clone(), Arc::clone(&cfg.map), cfg.variant.uses_map(), filter_rng()),
            // The main filter's stream: the published belief is then exactly what this user's
            // individual filter would hold.
            own: (cfg.cooperation.is_some()
                && (f.double_counting == DoubleCounting::PublishIndividual || f.fused_fallback_ln_bf > 0.0))
                .then(|| JointFilter::new(1, f.clone(), Arc::clone(&cfg.map), cfg.variant.uses_map(), filter_rng())),
            anchor_rss: RssLikelihood::new(cfg.path_loss, f.rss_outlier_prob).truncated(floor),
            range: cfg.ranging.map(|m| RangeLikelihood::new(m, f.rss_outlier_prob)),
            peer_rss: cfg
                .cooperation
                .as_ref()
                .map(|c| RssLikelihood::new(c.path_loss, f.rss_outlier_prob).truncated(floor)),
            cfg,
            last_tick_ns: None,
            last_motion_ns: None,
            seq: 0,
            heard: std::collections::BTreeMap::new(),
            links: LinkMemory::default(),
            range_links: LinkMemory::default(),
            heading_rad: None,
            peer_sums: Vec::new(),
            hearing: Hearing::default(),
            local_peers: Vec::new(),
        })
    }

    /// Starts the belief around a known position (`sigma_m` per axis) instead of uniform over
    /// the map: for a walk that begins at a surveyed point. Refused (`false`) once the agent has
    /// stepped, or for a position that is not finite or a `sigma_m` that is not positive.
    pub fn start_at(&mut self, position_m: P2, sigma_m: f64) -> bool {
        let valid = position_m.iter().all(|v| v.is_finite()) && sigma_m.is_finite() && sigma_m > 0.0;
        if !valid || self.filter.particles().is_some() {
            return false;
        }
        self.filter.init_around(&[Some(position_m)], sigma_m);
        if let Some(own) = self.own.as_mut() {
            own.init_around(&[Some(position_m)], sigma_m);
        }
        true
    }

    /// Whether the belief is moved to each reading's time before the reading is weighed: with
    /// the RSS-only variant's velocity state, where the walker was at the previous tick is not
    /// where a reading was taken. The random walk alone moves once per tick, after the readings
    /// (as every figure of it was measured; for a random walk only the total time matters).
    fn timed_motion(&self) -> bool {
        !self.cfg.variant.uses_pdr() && self.cfg.filter.velocity_sigma_mps > 0.0
    }

    /// With [timed motion](Agent::timed_motion), moves the belief forward to `stamp_ns` (never
    /// back: a reading older than the last move is weighed where the belief is).
    fn move_to(&mut self, stamp_ns: u64) {
        if !self.timed_motion() {
            return;
        }
        if let Some(last) = self.last_motion_ns
            && stamp_ns > last
        {
            self.diffuse(stamp_ns - last);
        }
        self.last_motion_ns = Some(self.last_motion_ns.map_or(stamp_ns, |l| l.max(stamp_ns)));
    }

    fn diffuse(&mut self, dt_ns: u64) {
        let dt_s = dt_ns as f64 * 1e-9;
        self.filter.diffuse(dt_s);
        if let Some(own) = self.own.as_mut() {
            own.diffuse(dt_s);
        }
    }

    #[cfg(test)]
    pub(crate) fn particles(&self) -> Option<&ParticleSet> {
        self.filter.particles()
    }

    /// With local cooperation (`filter.peer_max_fused` > 0), the tags of the peers whose
    /// summaries the step over `batch` fuses (`hearing`: heard lately, the strongest first);
    /// `None`: every peer's. [`Agent::step`] ignores the summaries of any other peer, so a
    /// transport may deliver just these (the in-process `Group` does) or every peer's.
    pub fn wanted_peer_tags(&mut self, batch: &SensorBatch) -> Option<&[TagId]> {
        let c = self.cfg.cooperation.as_ref()?;
        let f = &self.cfg.filter;
        if f.peer_max_fused == 0 {
            return None;
        }
        let anchors = &self.cfg.anchors;
        let known = |t: TagId| c.tags.contains(&t) || anchors.iter().any(|a| a.0 == t);
        let max_age_ns = (f.peer_max_age_s * 1e9) as u64;
        Some(self.hearing.wanted(batch, known, max_age_ns, f.peer_max_fused))
    }

    /// One step over `batch` (everything the phone delivered since the previous step), fusing
    /// readings of the peers' tags against `peers`, the latest summary received from each peer
    /// (stale ones are ignored, and with local cooperation those of peers not wanted).
    pub fn step(&mut self, batch: &SensorBatch, peers: &[BeliefSummary]) -> AgentOutput {
        let mut local = std::mem::take(&mut self.local_peers);
        let peers = match self.wanted_peer_tags(batch) {
            Some(wanted) => {
                let is_wanted = |s: &BeliefSummary| s.tags.iter().any(|t| wanted.contains(t));
                // A transport that delivered only the wanted peers (the in-process group) needs
                // no copy.
                if peers.iter().all(is_wanted) {
                    peers
                } else {
                    local.clear();
                    local.extend(peers.iter().filter(|s| is_wanted(s)).cloned());
                    &local[..]
                }
            }
            None => peers,
        };
        let out = self.step_with(batch, peers);
        self.local_peers = local;
        out
    }

    fn step_with(&mut self, batch: &SensorBatch, peers: &[BeliefSummary]) -> AgentOutput {
        let mut out = AgentOutput::empty(self.cfg.user, self.seq, batch.stamp_ns);
        self.filter.init();
        if let Some(own) = self.own.as_mut() {
            own.init();
        }
        for (_, ev) in merge([(0, batch)]) {
            // A sample from before the previous batch's end comes too late: the belief has moved
            // past it (a phone clock that stepped back, a batch sent twice).
            if self.last_tick_ns.is_some_and(|last| ev.stamp_ns() < last) {
                out.rejected_samples += 1;
                continue;
            }
            match ev {
                Event::Accel(_) | Event::Mag(_) => {
                    let Some(step) = self.motion.feed(ev, &mut out.steps, &mut out.rejected_samples) else {
                        continue;
                    };
                    self.filter.step_user(0, &step, &mut out.recoveries);
                    if self.cfg.variant.uses_pdr() {
                        self.heading_rad = Some(step.heading_rad);
                    }
                    if let Some(own) = self.own.as_mut() {
                        own.step_user(0, &step, &mut out.recoveries);
                    }
                }
                Event::Rfid(r) => {
                    self.move_to(r.stamp_ns);
                    self.on_rfid(r, peers, &mut out);
                }
                Event::Range(r) => {
                    self.move_to(r.stamp_ns);
                    self.on_range(r, &mut out);
                }
            }
        }
        if self.timed_motion() {
            self.move_to(batch.stamp_ns);
        } else if !self.cfg.variant.uses_pdr()
            && let Some(last) = self.last_tick_ns
        {
            self.diffuse(batch.stamp_ns.saturating_sub(last));
        }
        self.last_tick_ns = Some(batch.stamp_ns);
        let ln_bf = self.cfg.filter.fused_fallback_ln_bf;
        if let Some(own) = &self.own
            && ln_bf > 0.0
            && own.anchor_evidence_ln() - self.filter.anchor_evidence_ln() > ln_bf
        {
            self.filter.adopt(own);
            out.recoveries.push(Recovery {
                stamp_ns: batch.stamp_ns,
                kind: RecoveryKind::AdoptIndividual,
            });
        }
        let (beliefs, resampled) = self.filter.estimate();
        let own_beliefs = self.own.as_mut().map(|own| own.estimate().0);
        let published = own_beliefs.filter(|_| self.cfg.filter.double_counting == DoubleCounting::PublishIndividual);
        if let Some(b) = beliefs.into_iter().next() {
            if let Some(best) = b.clusters.first() {
                out.estimate_m = best.mean_m;
            }
            out.credible90_m = b.credible90_m;
            let summarized = match published.as_ref().and_then(|p| p.first()) {
                Some(own) => own,
                None => &b,
            };
            out.summary = summarize(
                self.cfg.user,
                self.seq,
                batch.stamp_ns,
                &summarized.clusters,
                (summarized.mean_m, summarized.cov_m2),
                self.cfg.filter.summary_max_clusters,
            );
            if let Some(c) = &self.cfg.cooperation {
                out.summary.tags.clone_from(&c.tags);
            }
            out.clusters = b.clusters;
        }
        self.seq += 1;
        out.resampled = resampled;
        out.ess_fraction = self.filter.ess_fraction();
        out.heading_rad = self.heading_rad;
        out.compass_calibrated = self.motion.compass_calibrated();
        out
    }

    /// A reading of something at a known place (anchor RSS, a range): both filters take it.
    fn weight_known(&mut self, reading: &KnownReading, stamp_ns: u64, out: &mut AgentOutput) {
        self.filter.weight_known(0, reading, stamp_ns, &mut out.recoveries);
        if let Some(own) = self.own.as_mut() {
            own.weight_known(0, reading, stamp_ns, &mut out.recoveries);
        }
    }

    fn on_range(&mut self, r: &RangeReading, out: &mut AgentOutput) {
        if !r.range_m.is_finite() {
            out.rejected_samples += 1;
            return;
        }
        let anchor = self.cfg.anchors.iter().find(|(t, _)| *t == r.tag).map(|a| a.1);
        let (Some(l), Some(anchor)) = (self.range, anchor) else {
            out.unused_readings += 1;
            return;
        };
        let link = self
            .range_links
            .weight(0, r.tag, r.stamp_ns, 0.0, self.cfg.filter.range_coherence());
        let reading = KnownReading::Range {
            model: l,
            range_m: r.range_m,
            anchor_m: anchor,
            scale: link,
        };
        self.weight_known(&reading, r.stamp_ns, out);
        out.range_updates += 1;
    }

    fn on_rfid(&mut self, r: &RfidReading, peers: &[BeliefSummary], out: &mut AgentOutput) {
        let Some(rss) = usable_rss_dbm(r, &mut out.rejected_samples) else {
            return;
        };
        let link = self.links.weight(
            0,
            r.tag,
            r.stamp_ns,
            self.motion.walked_m(),
            self.cfg.filter.rss_coherence(self.cfg.variant),
        );
        if let Some(&(_, anchor)) = self.cfg.anchors.iter().find(|(t, _)| *t == r.tag) {
            let reading = KnownReading::Rss {
                model: self.anchor_rss,
                rss_dbm: rss,
                tag_m: anchor,
                scale: link,
            };
            self.weight_known(&reading, r.stamp_ns, out);
            out.rss_updates += 1;
            return;
        }
        let f = &self.cfg.filter;
        let age_s = |s: &BeliefSummary| r.stamp_ns.saturating_sub(s.stamp_ns) as f64 * 1e-9;
        // A summary stamped after the reading by more than peer_max_age_s is no more fresh than
        // one that much older: a sender's clock or stamp gone wrong.
        let ahead_s = |s: &BeliefSummary| s.stamp_ns.saturating_sub(r.stamp_ns) as f64 * 1e-9;
        let fresh = |s: &&BeliefSummary| {
            !s.clusters.is_empty() && age_s(s) <= f.peer_max_age_s && ahead_s(s) <= f.peer_max_age_s
        };
        let summary = match self.cfg.cooperation {
            Some(_) => peers.iter().filter(fresh).find(|s| s.tags.contains(&r.tag)),
            None => None,
        };
        let (Some(summary), Some(l)) = (summary, self.peer_rss) else {
            // A worn tag whose wearer we know nothing recent about, or cooperation off.
            out.unused_readings += 1;
            return;
        };
        let heard = heard_within(&mut self.heard, summary.user, r.stamp_ns, f.peer_max_age_s);
        let (omega, share) = match f.double_counting {
            DoubleCounting::SplitPeerPosition => (1.0, heard as f64),
            DoubleCounting::SplitAmongHeard => (f.double_counting.peer_weight(heard), 1.0),
            rule => (rule.peer_weight(peers.iter().filter(fresh).count()), 1.0),
        };
        let omega = omega * f.peer_correlation_factor(&l.model, rss);
        let spread = PeerSpread {
            drift_sigma_m_per_sqrt_s: f.peer_drift_sigma_m_per_sqrt_s,
            age_s: age_s(summary),
            share,
        };
        let sums = &mut self.peer_sums;
        if f.peer_sigma_points {
            let points = PeerSigmaPoints::new(summary, spread);
            self.filter.weight_each(
                0,
                |ps, ln| l.ln_peer_sigma_points_each(rss, &points, (ps, link * omega), sums, ln),
                r.stamp_ns,
                &mut out.recoveries,
            );
        } else {
            self.filter.weight_each(
                0,
                |ps, ln| l.ln_peer_each(rss, summary, spread, (ps, link * omega), sums, ln),
                r.stamp_ns,
                &mut out.recoveries,
            );
        }
        out.peer_updates += 1;
        match out.peer_updates_by.iter_mut().find(|(u, _)| *u == summary.user) {
            Some((_, n)) => *n += 1,
            None => out.peer_updates_by.push((summary.user, 1)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Cooperation, FilterConfig, Variant};
    use crate::floor_map::FloorMap;
    use crate::geometry::dist_m;
    use crate::likelihood::RangeModel;
    use crate::path_loss::PathLossModel;
    use crate::pdr::GRAVITY_MPS2;
    use coloc_types::{AccelSample, MagSample, SummaryCluster, TagId, UserId};

    fn agent(variant: Variant, walls: Vec<[P2; 2]>, bounds: [f64; 4]) -> Agent {
        let map = Arc::new(FloorMap::new(walls, bounds, 2.0).expect("map"));
        let cfg = AgentConfig {
            user: UserId(1),
            variant,
            // Narrow motion noise: these tests are about the mechanics, not the tuning.
            filter: FilterConfig {
                particles: 300,
                step_length_sigma_m: 0.1,
                heading_sigma_rad: 0.15,
                step_jitter_sigma_m: 0.05,
                ..FilterConfig::default()
            },
            path_loss: PathLossModel {
                p0_dbm: -40.0,
                exponent: 2.0,
                sigma_db: 4.0,
            },
            anchors: vec![(TagId(1), [1.0, 1.0])],
            map,
            magnetic_north_map_rad: std::f64::consts::FRAC_PI_2,
            seed: 5,
            cooperation: None,
            ranging: None,
            rss_floor_dbm: None,
        };
        Agent::new(cfg).expect("valid config")
    }

    /// Half a second of a flat phone walking east (map +x, north is +y): one bounce, field ahead-left.
    fn tick(k: u64, bounce: bool) -> SensorBatch {
        let t0 = k * 500_000_000;
        let accel = (1..=25)
            .map(|i| {
                let ph = std::f64::consts::TAU * i as f64 / 25.0;
                let a = if bounce { 3.0 * ph.sin() } else { 0.0 };
                AccelSample {
                    stamp_ns: t0 + i * 20_000_000,
                    accel_mps2: [0.0, 0.0, GRAVITY_MPS2 + a],
                }
            })
            .collect();
        // Heading 0 with north at +90°: the field points to the walker's left.
        let mag = (1..=25)
            .map(|i| MagSample {
                stamp_ns: t0 + i * 20_000_000,
                mag_ut: [-22.0, 0.0, -40.0],
            })
            .collect();
        SensorBatch {
            stamp_ns: t0 + 500_000_000,
            accel,
            mag,
            rfid: Vec::new(),
            ranges: Vec::new(),
        }
    }

    #[test]
    fn a_known_start_places_the_particles_there_and_only_before_the_first_step() {
        let mut a = agent(Variant::Pdr, vec![], [0.0, 0.0, 100.0, 100.0]);
        assert!(!a.start_at([10.0, f64::NAN], 0.5), "a NaN start is refused");
        assert!(!a.start_at([10.0, 20.0], 0.0), "a zero spread is refused");
        assert!(a.start_at([10.0, 20.0], 0.5));
        let p = &a.particles().expect("drawn").pos_m;
        let mean = p
            .iter()
            .fold([0.0, 0.0], |m, q| [m[0] + q[0], m[1] + q[1]])
            .map(|v| v / p.len() as f64);
        let rms = (p.iter().map(|q| dist_m(*q, mean).powi(2)).sum::<f64>() / p.len() as f64).sqrt();
        assert!(dist_m(mean, [10.0, 20.0]) < 0.15, "{mean:?}");
        // Two axes of σ 0.5 m: an rms radius of about 0.71 m.
        assert!((rms - 0.5 * 2f64.sqrt()).abs() < 0.1, "{rms}");
        let out = a.step(&tick(1, false), &[]);
        assert!(dist_m(out.estimate_m, [10.0, 20.0]) < 0.5, "{:?}", out.estimate_m);
        assert!(!a.start_at([50.0, 50.0], 0.5), "refused once stepped");
    }

    #[test]
    fn nan_samples_are_rejected_and_counted() {
        let mut a = agent(Variant::PdrMap, vec![], [0.0, 0.0, 20.0, 20.0]);
        let mut input = tick(1, true);
        input.accel[3].accel_mps2[1] = f64::NAN;
        input.mag[2].mag_ut[0] = f64::INFINITY;
        input.rfid.push(RfidReading {
            stamp_ns: input.stamp_ns,
            tag: TagId(1),
            rss_dbm: [Some(f64::NAN), Some(-60.0)],
        });
        let out = a.step(&input, &[]);
        assert_eq!(out.rejected_samples, 3);
        assert_eq!(out.rss_updates, 0);
        assert!(out.estimate_m.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn samples_from_before_the_previous_batch_are_rejected_and_counted() {
        let mut a = agent(Variant::Rss, vec![], [0.0, 0.0, 20.0, 20.0]);
        let reading = |stamp_ns| RfidReading {
            stamp_ns,
            tag: TagId(1),
            rss_dbm: [Some(-60.0), None],
        };
        let mut first = tick(1, false);
        first.rfid.push(reading(first.stamp_ns));
        assert_eq!(a.step(&first, &[]).rss_updates, 1);
        // The next batch repeats the first one's reading, and holds one of its own.
        let mut next = tick(2, false);
        next.rfid = vec![reading(first.stamp_ns - 1), reading(next.stamp_ns)];
        let out = a.step(&next, &[]);
        assert_eq!((out.rejected_samples, out.rss_updates), (1, 1));
    }

    /// `a` cooperating, its peers' tags heard through `model`.
    fn cooperating(a: &mut Agent, model: PathLossModel) {
        a.cfg.cooperation = Some(Cooperation {
            path_loss: model,
            tags: vec![TagId(101)],
        });
        a.peer_rss = Some(RssLikelihood::new(model, a.cfg.filter.rss_outlier_prob));
    }

    /// User 2's summary number `seq`, stamped `stamp_ns`: one tight cluster at `mean_m`.
    fn peer_summary(seq: u64, stamp_ns: u64, mean_m: [f32; 2]) -> BeliefSummary {
        BeliefSummary {
            user: UserId(2),
            tags: vec![TagId(102)],
            seq,
            stamp_ns,
            clusters: vec![SummaryCluster {
                weight: 1.0,
                mean_m,
                cov_m2: [0.5, 0.0, 0.5],
            }],
        }
    }

    /// A batch holding one reading of user 2's tag, on both antennas.
    fn peer_reading(stamp_ns: u64, rss_dbm: f64) -> SensorBatch {
        SensorBatch {
            stamp_ns,
            rfid: vec![RfidReading {
                stamp_ns,
                tag: TagId(102),
                rss_dbm: [Some(rss_dbm); 2],
            }],
            ..SensorBatch::default()
        }
    }

    #[test]
    fn a_summary_stamped_far_after_the_reading_is_not_fused() {
        let mut a = agent(Variant::Rss, vec![], [0.0, 0.0, 40.0, 40.0]);
        let model = a.cfg.path_loss;
        cooperating(&mut a, model);
        let fused = |a: &mut Agent, k: u64, ahead_s: u64| {
            let stamp_ns = k * 500_000_000;
            let summary = peer_summary(k, stamp_ns + ahead_s * 1_000_000_000, [10.0, 10.0]);
            let o = a.step(&peer_reading(stamp_ns, -50.0), &[summary]);
            (o.peer_updates, o.unused_readings)
        };
        assert_eq!(fused(&mut a, 1, 60), (0, 1), "a summary from a minute ahead");
        assert_eq!(fused(&mut a, 2, 1), (1, 0), "a summary a second ahead (clocks differ)");
    }

    /// Dead reckoning that walks far past the floor's east edge: the estimate stays inside the
    /// bounds (particles are clamped into them), however far the steps would take it.
    #[test]
    fn an_estimate_never_leaves_the_floor_bounds() {
        let mut a = agent(Variant::Pdr, vec![], [0.0, 0.0, 20.0, 20.0]);
        for k in 0..200 {
            let e = a.step(&tick(k, true), &[]).estimate_m;
            assert!(
                (0.0..=20.0).contains(&e[0]) && (0.0..=20.0).contains(&e[1]),
                "tick {k}: {e:?}"
            );
        }
    }

    #[test]
    fn steps_move_the_particles_east_by_weinberg_lengths() {
        let mut a = agent(Variant::Pdr, vec![], [0.0, 0.0, 400.0, 20.0]);
        a.step(&tick(0, false), &[]);
        let mean = |a: &Agent| {
            let p = &a.particles().expect("initialized").pos_m;
            [
                p.iter().map(|p| p[0]).sum::<f64>() / p.len() as f64,
                p.iter().map(|p| p[1]).sum::<f64>() / p.len() as f64,
            ]
        };
        let start = mean(&a);
        let steps: u32 = (1..=20).map(|k| a.step(&tick(k, true), &[]).steps).sum();
        let end = mean(&a);
        assert!((19..=20).contains(&steps), "{steps} steps");
        // Each bounce swings about 6 m/s², so a step is about 0.45·6^¼ ≈ 0.70 m, heading east;
        // each particle's heading noise and compass bias (σ_h, σ_b) shorten the mean eastward
        // move by E[cos] = exp(−(σ_h² + σ_b²)/2).
        let f = &a.cfg.filter;
        let spread = (-(f.heading_sigma_rad.powi(2) + f.heading_bias_sigma_rad.powi(2)) / 2.0).exp();
        let expected = f64::from(steps) * 0.45 * 6f64.powf(0.25) * spread;
        assert!(
            (end[0] - start[0] - expected).abs() < 0.05 * expected,
            "moved {:.2} m, expected {expected:.2} m",
            end[0] - start[0]
        );
        assert!((end[1] - start[1]).abs() < 0.5, "{start:?} -> {end:?}");
    }

    #[test]
    fn walking_into_a_closed_box_recovers_instead_of_failing() {
        // A 3 m box: walking east kills every particle within a few steps.
        let walls = vec![
            [[0.0, 0.0], [3.0, 0.0]],
            [[3.0, 0.0], [3.0, 3.0]],
            [[3.0, 3.0], [0.0, 3.0]],
            [[0.0, 3.0], [0.0, 0.0]],
        ];
        let mut a = agent(Variant::PdrMap, walls, [0.0, 0.0, 3.0, 3.0]);
        let mut recoveries = Vec::new();
        for k in 0..30 {
            let o = a.step(&tick(k, k > 0), &[]);
            assert!(
                o.estimate_m.iter().all(|v| v.is_finite()),
                "tick {k}: {:?}",
                o.estimate_m
            );
            recoveries.extend(o.recoveries);
        }
        assert!(!recoveries.is_empty(), "walking through a wall must force a re-seed");
        assert!(recoveries.iter().any(|r| r.kind == RecoveryKind::ReseedLocal));
        assert!(
            recoveries.iter().any(|r| r.kind == RecoveryKind::ReseedGlobal),
            "repeated collapses escalate: {recoveries:?}"
        );
    }

    #[test]
    fn same_seed_same_output() {
        let run = || {
            let mut a = agent(
                Variant::PdrMap,
                vec![[[10.0, 0.0], [10.0, 8.0]]],
                [0.0, 0.0, 20.0, 20.0],
            );
            (0..10).map(|k| a.step(&tick(k, true), &[])).collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn readings_of_a_peer_pull_the_belief_towards_it_and_without_a_summary_are_counted() {
        let mut a = agent(Variant::Rss, vec![], [0.0, 0.0, 40.0, 40.0]);
        a.cfg.anchors.clear();
        let model = PathLossModel {
            p0_dbm: -50.0,
            exponent: 2.0,
            sigma_db: 3.0,
        };
        cooperating(&mut a, model);
        let peer_at = [30.0, 30.0];
        let mut total = (0, 0);
        for k in 1..=40u64 {
            let stamp_ns = k * 500_000_000;
            let summary = peer_summary(k - 1, stamp_ns - 500_000_000, [30.0, 30.0]);
            // The peer is heard as if 2 m away; the first ten ticks it has sent nothing yet.
            let batch = peer_reading(stamp_ns, model.expected_rss_dbm(2.0));
            let peers = if k > 10 { vec![summary] } else { Vec::new() };
            let o = a.step(&batch, &peers);
            total = (total.0 + o.peer_updates, total.1 + o.unused_readings);
            if k == 40 {
                assert!(dist_m(o.estimate_m, peer_at) < 6.0, "{:?}", o.estimate_m);
                assert!(o.credible90_m < 10.0, "{}", o.credible90_m);
            }
        }
        assert_eq!(total, (30, 10));
    }

    #[test]
    fn split_among_heard_counts_the_peers_heard_not_every_fresh_summary() {
        // One peer heard, three more with fresh summaries from across the floor and never heard:
        // split among the heard, the one reading counts in full; among the fresh, a quarter.
        let model = PathLossModel {
            p0_dbm: -50.0,
            exponent: 2.0,
            sigma_db: 3.0,
        };
        let run = |rule: DoubleCounting| {
            let mut a = agent(Variant::Rss, vec![], [0.0, 0.0, 40.0, 40.0]);
            a.cfg.anchors.clear();
            a.cfg.filter.double_counting = rule;
            cooperating(&mut a, model);
            let mut last = None;
            for k in 1..=6u64 {
                let stamp_ns = k * 500_000_000;
                let mut peers = vec![peer_summary(k - 1, stamp_ns - 500_000_000, [30.0, 30.0])];
                peers.extend((3..6).map(|u| BeliefSummary {
                    user: UserId(u),
                    tags: vec![TagId(100 + u)],
                    ..peer_summary(k - 1, stamp_ns - 500_000_000, [5.0, 5.0])
                }));
                last = Some(a.step(&peer_reading(stamp_ns, model.expected_rss_dbm(2.0)), &peers));
            }
            last.expect("stepped")
        };
        let (heard, fresh) = (
            run(DoubleCounting::SplitAmongHeard),
            run(DoubleCounting::SplitAmongPeers),
        );
        assert_eq!((heard.peer_updates, fresh.peer_updates), (1, 1));
        assert!(
            heard.credible90_m < 0.8 * fresh.credible90_m,
            "heard {} m, fresh {} m",
            heard.credible90_m,
            fresh.credible90_m
        );
        assert!(dist_m(heard.estimate_m, [30.0, 30.0]) < 6.0, "{:?}", heard.estimate_m);
    }

    #[test]
    fn publish_individual_sends_exactly_the_individual_belief_and_fuses_peers_into_the_estimate() {
        let model = PathLossModel {
            p0_dbm: -50.0,
            exponent: 2.0,
            sigma_db: 3.0,
        };
        let alone_cfg = agent(Variant::PdrMap, vec![], [0.0, 0.0, 40.0, 40.0]).cfg;
        let mut coop_cfg = alone_cfg.clone();
        coop_cfg.filter.double_counting = DoubleCounting::PublishIndividual;
        coop_cfg.cooperation = Some(Cooperation {
            path_loss: model,
            tags: vec![TagId(101)],
        });
        let mut alone = Agent::new(alone_cfg).expect("valid");
        let mut coop = Agent::new(coop_cfg).expect("valid");
        let mut estimates_differ = false;
        for k in 0..30u64 {
            let mut input = tick(k, true);
            input.rfid.push(RfidReading {
                stamp_ns: input.stamp_ns,
                tag: TagId(102),
                rss_dbm: [Some(model.expected_rss_dbm(3.0)), None],
            });
            let peers = vec![BeliefSummary {
                user: UserId(2),
                tags: vec![TagId(102)],
                seq: k,
                stamp_ns: input.stamp_ns,
                clusters: vec![SummaryCluster {
                    weight: 1.0,
                    mean_m: [30.0, 30.0],
                    cov_m2: [0.5, 0.0, 0.5],
                }],
            }];
            let (a, c) = (alone.step(&input, &peers), coop.step(&input, &peers));
            assert_eq!(a.unused_readings, 1);
            assert_eq!(c.peer_updates, 1);
            assert_eq!(c.summary.tags, vec![TagId(101)], "a cooperating agent names its tag");
            assert_eq!(
                a.summary.clusters, c.summary.clusters,
                "tick {k}: the published belief is the individual one"
            );
            estimates_differ |= a.estimate_m != c.estimate_m;
        }
        assert!(estimates_differ, "the peer readings reach the estimate");
    }

    #[test]
    fn ranges_pull_the_estimate_and_bad_or_unusable_ones_are_counted() {
        let mut cfg = agent(Variant::Rss, vec![], [0.0, 0.0, 30.0, 30.0]).cfg;
        cfg.anchors = vec![(TagId(1), [0.0, 0.0]), (TagId(2), [30.0, 0.0]), (TagId(3), [0.0, 30.0])];
        cfg.ranging = Some(RangeModel::gaussian(1.0, 0.5));
        let mut without_model = cfg.clone();
        without_model.ranging = None;
        let (mut a, mut plain) = (
            Agent::new(cfg).expect("valid"),
            Agent::new(without_model).expect("valid"),
        );
        let truth = [10.0, 12.0];
        let mut last = None;
        for k in 1..=20u64 {
            let stamp_ns = k * 500_000_000;
            let mut ranges: Vec<RangeReading> = [(1, [0.0, 0.0]), (2, [30.0, 0.0]), (3, [0.0, 30.0])]
                .iter()
                .map(|&(tag, at)| RangeReading {
                    stamp_ns,
                    tag: TagId(tag),
                    range_m: dist_m(truth, at) + 1.0,
                })
                .collect();
            ranges.push(RangeReading {
                stamp_ns,
                tag: TagId(1),
                range_m: f64::NAN,
            });
            ranges.push(RangeReading {
                stamp_ns,
                tag: TagId(99),
                range_m: 5.0,
            });
            let input = SensorBatch {
                stamp_ns,
                ranges,
                ..SensorBatch::default()
            };
            let o = a.step(&input, &[]);
            assert_eq!((o.range_updates, o.rejected_samples, o.unused_readings), (3, 1, 1));
            let p = plain.step(&input, &[]);
            assert_eq!((p.range_updates, p.rejected_samples, p.unused_readings), (0, 1, 4));
            last = Some(o);
        }
        let o = last.expect("stepped");
        assert!(dist_m(o.estimate_m, truth) < 1.0, "{:?}", o.estimate_m);
    }

    #[test]
    fn ranges_of_one_ap_close_in_time_count_for_less_under_a_range_coherence() {
        let mut cfg = agent(Variant::Rss, vec![], [0.0, 0.0, 30.0, 30.0]).cfg;
        cfg.anchors = vec![(TagId(1), [0.0, 0.0]), (TagId(2), [30.0, 0.0]), (TagId(3), [0.0, 30.0])];
        cfg.ranging = Some(RangeModel::gaussian(0.0, 1.0));
        let mut coherent = cfg.clone();
        coherent.filter.range_coherence_s = 30.0;
        let (mut full, mut coherent) = (Agent::new(cfg).expect("valid"), Agent::new(coherent).expect("valid"));
        let truth = [10.0, 12.0];
        let (mut a, mut b) = (None, None);
        for k in 1..=20u64 {
            let stamp_ns = k * 500_000_000;
            let input = SensorBatch {
                stamp_ns,
                ranges: [(1, [0.0, 0.0]), (2, [30.0, 0.0]), (3, [0.0, 30.0])]
                    .iter()
                    .map(|&(tag, at)| RangeReading {
                        stamp_ns,
                        tag: TagId(tag),
                        range_m: dist_m(truth, at),
                    })
                    .collect(),
                ..SensorBatch::default()
            };
            a = Some(full.step(&input, &[]));
            b = Some(coherent.step(&input, &[]));
        }
        let (a, b) = (a.expect("stepped"), b.expect("stepped"));
        // 0.5 s apart under a 30 s coherence, each repeat weighs (1 − ρ)/(1 + ρ) ≈ 0.008: the
        // twenty scans count as little more than the first, so the belief stays wider.
        assert!(
            b.credible90_m > 2.0 * a.credible90_m,
            "in full {} m, coherent {} m",
            a.credible90_m,
            b.credible90_m
        );
        assert!(dist_m(b.estimate_m, truth) < 3.0, "{:?}", b.estimate_m);
    }

    #[test]
    fn a_fused_belief_the_anchors_contradict_falls_back_to_the_anchor_only_one() {
        let model = PathLossModel {
            p0_dbm: -50.0,
            exponent: 2.0,
            sigma_db: 3.0,
        };
        let mut cfg = agent(Variant::Rss, vec![], [0.0, 0.0, 40.0, 40.0]).cfg;
        let anchors = [(TagId(1), [0.0, 0.0]), (TagId(2), [40.0, 0.0]), (TagId(3), [0.0, 40.0])];
        cfg.anchors = anchors.to_vec();
        cfg.cooperation = Some(Cooperation {
            path_loss: model,
            tags: vec![TagId(101)],
        });
        let mut with_fallback = cfg.clone();
        with_fallback.filter.fused_fallback_ln_bf = 3.0;
        let anchor_model = cfg.path_loss;
        let (mut plain, mut fallback) = (
            Agent::new(cfg).expect("valid"),
            Agent::new(with_fallback).expect("valid"),
        );
        let truth = [8.0, 8.0];
        let (mut adopted, mut last) = (0, None);
        for k in 1..=60u64 {
            let stamp_ns = k * 500_000_000;
            // A peer that says it stands at (30, 30) and is heard as if a metre away.
            let mut batch = peer_reading(stamp_ns, model.expected_rss_dbm(1.0));
            batch.rfid.extend(anchors.iter().map(|&(tag, at)| RfidReading {
                stamp_ns,
                tag,
                rss_dbm: [Some(anchor_model.expected_rss_dbm(dist_m(truth, at))), None],
            }));
            let peers = vec![peer_summary(k - 1, stamp_ns, [30.0, 30.0])];
            let (a, b) = (plain.step(&batch, &peers), fallback.step(&batch, &peers));
            assert!(a.recoveries.iter().all(|r| r.kind != RecoveryKind::AdoptIndividual));
            adopted += b
                .recoveries
                .iter()
                .filter(|r| r.kind == RecoveryKind::AdoptIndividual)
                .count();
            last = Some((a, b));
        }
        let (a, b) = last.expect("stepped");
        assert!(adopted > 0, "the anchors outvoted the peer");
        assert!(dist_m(b.estimate_m, truth) < 3.0, "{:?}", b.estimate_m);
        assert!(
            dist_m(a.estimate_m, truth) > 5.0,
            "without it the peer wins: {:?}",
            a.estimate_m
        );
    }

    #[test]
    fn bad_config_is_an_error() {
        let map = Arc::new(FloorMap::new(vec![], [0.0, 0.0, 1.0, 1.0], 1.0).expect("map"));
        let cfg = AgentConfig {
            user: UserId(1),
            variant: Variant::Rss,
            filter: FilterConfig {
                particles: 0,
                ..FilterConfig::default()
            },
            path_loss: PathLossModel {
                p0_dbm: -40.0,
                exponent: 2.0,
                sigma_db: 4.0,
            },
            anchors: vec![],
            map,
            magnetic_north_map_rad: 0.0,
            seed: 1,
            cooperation: None,
            ranging: None,
            rss_floor_dbm: None,
        };
        assert_eq!(
            Agent::new(cfg).err(),
            Some(ConfigError::Bad {
                key: "particles",
                expected: "between 1 and 10 000 000",
                value: 0.0
            })
        );
    }
}
