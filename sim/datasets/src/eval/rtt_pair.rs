//! Both phones of an rtt_two_phones walk in lockstep, alone or cooperating over the
//! phone-to-phone RSS, and the phone-to-phone path loss those runs use.

use super::rtt::{RttTuning, rtt_filter_config, scan_ranges, scan_readings};
use super::{EvalError, agent_config, median};
use crate::rtt_two_phones::{PhoneLog, Walk};
use coloc_filter::{Cooperation, Delivery, FloorMap, Group, PathLossModel, RangeModel, Variant, dist_m, fit_path_loss};
use coloc_types::{P2, RfidReading, SensorBatch, TagId, UserId};
use serde::Serialize;
use std::sync::Arc;

/// The tag M1 wears on rtt_two_phones (what M2 hears in the phone-to-phone log) …
pub const M1_TAG: TagId = TagId(101);
/// … and the one M2 wears (what M1 hears).
pub const M2_TAG: TagId = TagId(102);

/// One row of the phone-to-phone log on the phone files' clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PeerReading {
    pub stamp_ns: u64,
    pub rss_dbm: f64,
    /// |gt1 − gt2| at the reading's time, from the aligned ground truths.
    pub true_dist_m: f64,
}

/// The phone-to-phone log of a walk on the phone files' clock, by the walk's alignment (phone
/// t = log t − `offset_ms`, both phones assumed to have started together); rows before either
/// phone's first scan or after its last are dropped, as are rows without an RSS (≥ 0 dBm).
/// Empty without an alignment (no `real_distance` column, e.g. Canteen).
pub fn peer_readings(w: &Walk) -> Vec<PeerReading> {
    let (Some(peer), Some(al)) = (&w.peer, w.alignment) else {
        return Vec::new();
    };
    let span = |l: &PhoneLog| {
        (
            l.scans.first().map_or(f64::INFINITY, |s| s.t_ms),
            l.scans.last().map_or(f64::NEG_INFINITY, |s| s.t_ms),
        )
    };
    let (a1, b1) = span(&w.m1);
    let (a2, b2) = span(&w.m2);
    let (first, last) = (a1.max(a2), b1.min(b2));
    peer.rows
        .iter()
        .filter_map(|r| {
            let t = r.t_ms - al.offset_ms;
            if !(first..=last).contains(&t) || r.rss_dbm >= 0.0 {
                return None;
            }
            let (a, b) = (w.m1.truth_at(t)?, w.m2.truth_at(t)?);
            Some(PeerReading {
                stamp_ns: (t * 1e6).round() as u64,
                rss_dbm: r.rss_dbm,
                true_dist_m: dist_m(a, b),
            })
        })
        .collect()
}

/// The fewest aligned phone-to-phone readings a circle needs for the phone-to-phone fit (on the
/// calibration circle) and for cooperative rows (on a scored circle).
pub const MIN_PEER_READINGS: usize = 3;

/// The phone-to-phone path loss fitted on one walk's readings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PeerCalibration {
    /// P0 and σ fitted, the exponent held (see [`calibrate_peer`]).
    pub model: PathLossModel,
    pub pairs: usize,
    pub dist_min_m: f64,
    pub dist_max_m: f64,
    pub residual_mean_db: f64,
    pub residual_max_abs_db: f64,
    /// The unconstrained least-squares fit, for the record only: it is not identified over these
    /// distances.
    pub free_fit: Option<PathLossModel>,
}

/// P0 and σ of the phone-to-phone link with the exponent held at `exponent`: on Laboratory the
/// two phones keep a nearly constant distance on circle 1 (walking parallel lines), far too
/// narrow a range of distances for a free fit of the exponent to mean anything. σ is the residual
/// standard deviation with one degree of freedom removed. `None` with fewer than
/// [`MIN_PEER_READINGS`] readings.
pub fn calibrate_peer(readings: &[PeerReading], exponent: f64) -> Option<PeerCalibration> {
    let m = readings.len();
    if m < MIN_PEER_READINGS {
        return None;
    }
    let unit = PathLossModel {
        p0_dbm: 0.0,
        exponent,
        sigma_db: 1.0,
    };
    let p0_dbm = readings
        .iter()
        .map(|r| r.rss_dbm - unit.expected_rss_dbm(r.true_dist_m))
        .sum::<f64>()
        / m as f64;
    let model = PathLossModel { p0_dbm, ..unit };
    let res: Vec<f64> = readings
        .iter()
        .map(|r| r.rss_dbm - model.expected_rss_dbm(r.true_dist_m))
        .collect();
    let ss: f64 = res.iter().map(|r| r * r).sum();
    let pairs: Vec<(f64, f64)> = readings.iter().map(|r| (r.true_dist_m, r.rss_dbm)).collect();
    let dists = readings.iter().map(|r| r.true_dist_m);
    Some(PeerCalibration {
        model: PathLossModel {
            sigma_db: (ss / (m as f64 - 1.0)).sqrt(),
            ..model
        },
        pairs: m,
        dist_min_m: dists.clone().fold(f64::INFINITY, f64::min),
        dist_max_m: dists.fold(f64::NEG_INFINITY, f64::max),
        residual_mean_db: res.iter().sum::<f64>() / m as f64,
        residual_max_abs_db: res.iter().fold(0.0, |a, r| a.max(r.abs())),
        free_fit: fit_path_loss(&pairs).ok().map(|f| f.model),
    })
}

/// One phone's side of a lockstep run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PhoneTrack {
    /// (stamp, truth, estimate) at each of the phone's fresh scans.
    pub points: Vec<(u64, P2, P2)>,
    /// Peer readings fused against the other phone's summary.
    pub peer_updates: u32,
    /// Peer readings not fused (no summary of the other phone yet).
    pub unused_readings: u32,
}

/// Both phones' sides of a lockstep run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PairRun {
    /// M1, M2.
    pub phones: [PhoneTrack; 2],
    /// (estimated, true) M1–M2 distance at every tick.
    pub separation_m: Vec<(f64, f64)>,
}

impl PairRun {
    /// Medians of the estimated and the true M1–M2 distance over the ticks.
    pub fn median_separation_m(&self) -> (f64, f64) {
        let est: Vec<f64> = self.separation_m.iter().map(|s| s.0).collect();
        let truth: Vec<f64> = self.separation_m.iter().map(|s| s.1).collect();
        (median(&est), median(&truth))
    }
}

/// What the two phones' agents share in a lockstep run.
#[derive(Debug, Clone, Copy)]
pub struct PairSetup<'a> {
    pub aps: &'a [(u32, P2)],
    /// The anchor path loss of M1 and M2 (calibration circle).
    pub models: [PathLossModel; 2],
    /// The motion of M1 and M2 (calibration circle); each agent also takes its peer's as the drift
    /// of that peer since its summary.
    pub motion: [RttTuning; 2],
    pub map: &'a Arc<FloorMap>,
    /// The RTT model of M1 and M2 (calibration circle); `None`: RSS only.
    pub ranging: Option<[RangeModel; 2]>,
    /// `None`: each phone's individual filter (no peer readings given). Otherwise the user→user
    /// model and the phone-to-phone readings, each given to both agents (one RSS per row: the
    /// link is read once and both ends use it).
    pub peer: Option<(PathLossModel, &'a [PeerReading])>,
}

/// Both phones' `rss` agents in lockstep over one walk. The ticks are the union of the two
/// phones' fresh scan times; at each tick both agents step (a phone without a scan at that tick
/// only diffuses), each with its own scans and the peer readings stamped since the previous tick
/// and, when cooperating, the summary the other agent published at the previous tick (a
/// [`Group`]: agent i at tick k fuses its peers' summaries of tick k − 1). A phone is scored at
/// its own scans, with its estimate of that tick.
pub fn rtt_pair_filters(walk: &Walk, setup: &PairSetup<'_>, seed: u64) -> Result<PairRun, EvalError> {
    let users = [UserId(1), UserId(2)];
    let tags = [M1_TAG, M2_TAG];
    let scans = [walk.m1.fresh_scans(), walk.m2.fresh_scans()];
    let anchors: Vec<(TagId, P2)> = setup.aps.iter().map(|&(n, p)| (TagId(n), p)).collect();
    let mut configs = Vec::with_capacity(2);
    for i in 0..2 {
        let mut filter = rtt_filter_config(setup.motion[i]);
        filter.peer_drift_sigma_m_per_sqrt_s = setup.motion[1 - i].peer_drift_sigma_m_per_sqrt_s();
        let mut cfg = agent_config(Variant::Rss, filter, setup.models[i], anchors.clone(), setup.map, seed);
        cfg.user = users[i];
        cfg.ranging = setup.ranging.map(|r| r[i]);
        cfg.cooperation = setup.peer.map(|(model, _)| Cooperation {
            path_loss: model,
            tags: vec![tags[i]],
        });
        configs.push(cfg);
    }
    let mut group = Group::new(configs, Delivery::default()).map_err(EvalError::Agent)?;
    let mut ticks: Vec<u64> = scans.iter().flatten().map(|s| s.stamp_ns()).collect();
    ticks.sort_unstable();
    ticks.dedup();
    let readings: &[PeerReading] = setup.peer.map_or(&[], |p| p.1);
    let mut next_scan = [0usize; 2];
    let mut next_peer = 0usize;
    let mut out = PairRun::default();
    for &t in &ticks {
        let k = next_peer + readings[next_peer..].partition_point(|p| p.stamp_ns <= t);
        let peer_now = &readings[next_peer..k];
        next_peer = k;
        let mut scored = [None, None];
        let batches: [SensorBatch; 2] = std::array::from_fn(|i| {
            let mut rfid = Vec::new();
            let mut ranges = Vec::new();
            while let Some(s) = scans[i].get(next_scan[i]).filter(|s| s.stamp_ns() <= t) {
                rfid.extend(scan_readings(s));
                if setup.ranging.is_some() {
                    ranges.extend(scan_ranges(s));
                }
                scored[i] = Some(s.truth_m);
                next_scan[i] += 1;
            }
            rfid.extend(peer_now.iter().map(|p| RfidReading {
                stamp_ns: p.stamp_ns,
                tag: tags[1 - i],
                rss_dbm: [Some(p.rss_dbm), None],
            }));
            SensorBatch {
                stamp_ns: t,
                rfid,
                ranges,
                ..SensorBatch::default()
            }
        });
        let outs = group.step(t, &[Some(&batches[0]), Some(&batches[1])]);
        let mut est = [[0.0; 2]; 2];
        for (i, o) in outs.iter().enumerate() {
            let Some(o) = o else { continue };
            let side = &mut out.phones[i];
            side.peer_updates += o.peer_updates;
            side.unused_readings += o.unused_readings;
            if let Some(truth) = scored[i] {
                side.points.push((t, truth, o.estimate_m));
            }
            est[i] = o.estimate_m;
        }
        let t_ms = t as f64 * 1e-6;
        if let (Some(a), Some(b)) = (walk.m1.truth_at(t_ms), walk.m2.truth_at(t_ms)) {
            out.separation_m.push((dist_m(est[0], est[1]), dist_m(a, b)));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Skipped;
    use crate::eval::{p50_p90, rtt_map};
    use crate::rtt_two_phones::{ApObs, PhoneScan};
    use std::path::PathBuf;

    const MODEL: PathLossModel = PathLossModel {
        p0_dbm: -40.0,
        exponent: 2.0,
        sigma_db: 4.0,
    };

    /// A phone walking along y = `y` at 0.1 m/s, scanning every `period_ms`, hearing every AP at
    /// the model's RSS ± 1 dB.
    fn phone(y: f64, aps: &[(u32, P2)], period_ms: f64, scans: usize) -> PhoneLog {
        PhoneLog {
            path: PathBuf::new(),
            user: None,
            circle: None,
            ap_columns: aps.iter().map(|a| a.0).collect(),
            scans: (0..scans)
                .map(|i| {
                    let t_ms = i as f64 * period_ms;
                    let truth_m = [2.0 + 1e-4 * t_ms, y];
                    let mut obs = Vec::new();
                    for &(n, p) in aps {
                        let d = dist_m(p, truth_m);
                        obs.push((
                            n,
                            ApObs {
                                true_dist_m: d,
                                rtt_dist_m: d,
                                rtt_std_m: 0.1,
                                rss_dbm: MODEL.expected_rss_dbm(d) + (i % 3) as f64 - 1.0,
                            },
                        ));
                    }
                    PhoneScan {
                        t_ms,
                        aps: obs,
                        accel_mps2: [0.0; 3],
                        gyro_radps: [0.0; 3],
                        mag_ut: [0.0; 3],
                        orientation_rad: [0.0; 3],
                        truth_m,
                    }
                })
                .collect(),
            repeated_scans: 0,
            skipped: Skipped::default(),
        }
    }

    #[test]
    fn lockstep_fuses_the_summary_of_the_previous_tick() {
        let aps = [(1, [0.0, 0.0]), (2, [10.0, 0.0]), (3, [0.0, 10.0]), (4, [10.0, 10.0])];
        let walk = Walk {
            circle: 2,
            m1: phone(2.0, &aps, 250.0, 40),
            m2: phone(7.0, &aps, 500.0, 20),
            peer: None,
            alignment: None,
        };
        let map = rtt_map(&aps, &[&walk]).expect("bounds");
        // A phone-to-phone reading every 500 ms from t = 0: the one at the first tick finds no
        // summary yet (nothing was published before it), every later one is fused by both.
        let readings: Vec<PeerReading> = (0..20)
            .map(|i| PeerReading {
                stamp_ns: i * 500_000_000,
                rss_dbm: MODEL.expected_rss_dbm(5.0),
                true_dist_m: 5.0,
            })
            .collect();
        let base = PairSetup {
            aps: &aps,
            models: [MODEL; 2],
            motion: [RttTuning::random_walk(0.1); 2],
            map: &map,
            ranging: None,
            peer: None,
        };
        let coop = PairSetup {
            peer: Some((MODEL, &readings)),
            ..base
        };
        let run = rtt_pair_filters(&walk, &coop, 3).expect("runs");
        for side in &run.phones {
            assert_eq!((side.peer_updates, side.unused_readings), (19, 1), "{side:?}");
        }
        assert_eq!(run.phones[0].points.len(), 40);
        assert_eq!(run.phones[1].points.len(), 20);
        assert_eq!(run.separation_m.len(), 40, "one per tick (the union of the scan times)");
        assert!((run.median_separation_m().1 - 5.0).abs() < 1e-9);
        assert_eq!(
            run,
            rtt_pair_filters(&walk, &coop, 3).expect("runs"),
            "same seed, same run"
        );
        let alone = rtt_pair_filters(&walk, &base, 3).expect("runs");
        assert!(
            alone
                .phones
                .iter()
                .all(|s| s.peer_updates == 0 && s.unused_readings == 0)
        );
        let err = |r: &PairRun| {
            let e: Vec<f64> = r
                .phones
                .iter()
                .flat_map(|s| s.points.iter().map(|p| dist_m(p.1, p.2)))
                .collect();
            p50_p90(&e).0
        };
        assert!(err(&alone) < 2.0 && err(&run) < 2.0, "{} {}", err(&alone), err(&run));
    }

    #[test]
    fn peer_fit_holds_the_exponent() {
        let readings: Vec<PeerReading> = (0..50)
            .map(|i| {
                let d = 4.8 + 0.004 * i as f64;
                PeerReading {
                    stamp_ns: i,
                    rss_dbm: -50.0 - 20.0 * d.log10() + if i % 2 == 0 { 1.0 } else { -1.0 },
                    true_dist_m: d,
                }
            })
            .collect();
        let c = calibrate_peer(&readings, 2.0).expect("fits");
        assert!((c.model.p0_dbm + 50.0).abs() < 0.05, "{c:?}");
        assert_eq!(c.model.exponent, 2.0);
        assert!((c.model.sigma_db - 1.0).abs() < 0.05, "{c:?}");
        assert!((c.dist_min_m - 4.8).abs() < 1e-12 && c.pairs == 50);
        assert!(c.residual_max_abs_db < 1.1 && c.residual_mean_db.abs() < 0.05);
        assert!(calibrate_peer(&readings[..2], 2.0).is_none());
    }
}
