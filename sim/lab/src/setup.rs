//! What every run of a scenario shares: the map, the calibrated radio, which variants and
//! modes, where the agents run; and what each agent is built from.

use crate::exec::Exec;
use crate::mode::Mode;
use coloc_filter::{
    AgentConfig, Coherence, Cooperation, Delivery, FilterConfig, FitError, FloorMap, PathLossFit, PathLossModel,
    Variant, dist_m, fit_path_loss,
};
use coloc_types::{P2, RfidReading, TagId};
use coloc_world::{Scenario, UserRecording, World, simulate, stamp_ns};
use std::sync::Arc;

/// The calibrated radio (anchor→user and user→user links are fitted apart, because a worn tag
/// has a body on both ends of the link), and what else the calibration walk measured.
#[derive(Debug, Clone, Copy)]
pub struct RadioFits {
    pub anchor: PathLossFit,
    pub peer: PathLossFit,
    /// The weakest reading of the calibration walk: where the readers stop reporting.
    pub floor_dbm: Option<f64>,
    /// How much of the anchor links' shadowing persists as the filter's coherence assumes
    /// (`None`: the filter assumes none, or the walk read no link twice).
    pub persistence: Option<Persistence>,
    /// With `filter.heading_bias_calibrated`: the compass-bias σ (rad) that the front-end of
    /// each of [`COMPASS_VARIANTS`] showed on the walk.
    pub compass_bias_sigma_rad: Option<[f64; 3]>,
}

/// The variants whose filters carry a compass bias.
pub const COMPASS_VARIANTS: [Variant; 3] = [Variant::PdrRaw, Variant::Pdr, Variant::PdrMap];

impl RadioFits {
    /// The compass-bias σ measured for `variant`'s front-end, if it was.
    pub fn compass_bias_of(&self, variant: Variant) -> Option<f64> {
        let i = COMPASS_VARIANTS.iter().position(|&v| v == variant)?;
        Some(self.compass_bias_sigma_rad?[i])
    }
}

/// The share of the anchor readings' error (against the true distance) that repeats from one
/// reading of a link to the next as the filter's coherence model says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Persistence {
    /// The share, in [0, 1].
    pub share: f64,
    /// Pairs of consecutive readings of one link it was measured on.
    pub pairs: usize,
}

/// Readings of one link further apart than this are not paired.
const PERSISTENCE_MAX_GAP_S: f64 = 10.0;

/// `E[e₁e₂] = share · σ² · ρ(Δt, Δd)` over pairs of consecutive readings of one link, solved for
/// the share by least squares through the origin on the pairs' products, clamped to [0, 1].
fn measure_persistence(readings: &[(UserAndTag, f64, P2, f64)], coherence: Coherence) -> Option<Persistence> {
    let n = readings.len() as f64;
    let var = readings.iter().map(|r| r.3 * r.3).sum::<f64>() / n;
    let mut last: std::collections::HashMap<UserAndTag, (f64, P2, f64)> = std::collections::HashMap::new();
    let (mut products, mut model, mut pairs) = (0.0, 0.0, 0usize);
    for &(link, t_s, at_m, e) in readings {
        if let Some((t0, p0, e0)) = last.insert(link, (t_s, at_m, e))
            && t_s - t0 <= PERSISTENCE_MAX_GAP_S
        {
            let rho = coherence.rho(t_s - t0, dist_m(p0, at_m));
            products += rho * e0 * e;
            model += rho * rho * var;
            pairs += 1;
        }
    }
    (pairs > 0 && model > 0.0 && var > 0.0).then(|| Persistence {
        share: (products / model).clamp(0.0, 1.0),
        pairs,
    })
}

type UserAndTag = (u32, TagId);

/// Fits both path-loss models on the scenario's calibration walk: the users walk the calibration
/// routes (their own when the scenario gives none) with the calibration seed, and every reading
/// is paired with the true distance.
pub fn calibrate(sc: &Scenario, map: &FloorMap) -> Result<RadioFits, FitError> {
    let world = simulate(
        &sc.for_calibration(),
        map,
        sc.calibration.seed,
        sc.calibration.duration_s,
    );
    let anchors = sc.anchor_positions();
    let anchor_pairs: Vec<(f64, f64)> = world
        .users
        .iter()
        .flat_map(|rec| anchor_readings(rec, &anchors, &rec.rfid))
        .map(|(_, true_m, anchor_m, rss)| (dist_m(true_m, anchor_m), rss))
        .collect();
    let peer_pairs: Vec<(f64, f64)> = world
        .users
        .iter()
        .flat_map(|rec| peer_readings(&world, rec, &rec.rfid))
        .map(|(_, reader_m, _, wearer_m, rss)| (dist_m(reader_m, wearer_m), rss))
        .collect();
    let floor_dbm = anchor_pairs.iter().chain(&peer_pairs).map(|p| p.1).reduce(f64::min);
    let anchor = fit_path_loss(&anchor_pairs)?;
    // The coherence of the variants that use it (one setting for all of them).
    let f = &sc.filter;
    let coherence = f.rss_coherence_variants.first().map(|&v| Coherence {
        share: 1.0,
        ..f.rss_coherence(v)
    });
    let persistence = coherence
        .filter(|c| c.time_s > 0.0 || c.length_m > 0.0)
        .and_then(|c| measure_persistence(&anchor_residuals(&world, &anchors, anchor.model), c));
    let compass_bias_sigma_rad = f.heading_bias_calibrated.then(|| {
        // `pdr-map` runs `pdr`'s front-end (the map only weighs particles): replayed once.
        let [raw, corrected] =
            [Variant::PdrRaw, Variant::Pdr].map(|v| compass_bias_sigma_rad(&world, v, f, sc.floor.magnetic_north_rad));
        [raw, corrected, corrected]
    });
    Ok(RadioFits {
        floor_dbm,
        anchor,
        peer: fit_path_loss(&peer_pairs)?,
        persistence,
        compass_bias_sigma_rad,
    })
}

/// The compass-bias σ of `variant`'s front-end over the walk: each walker's (the AR(1) fit of
/// `step_errors::measure`), pooled as a variance weighted by its steps.
fn compass_bias_sigma_rad(world: &World, variant: Variant, f: &FilterConfig, north_rad: f64) -> f64 {
    let (var, steps) = world.users.iter().fold((0.0, 0usize), |(var, steps), rec| {
        let m = crate::step_errors::measure(rec, variant, f, north_rad);
        let n = m.steps.len();
        (var + n as f64 * m.errors.bias_sigma_rad.powi(2), steps + n)
    });
    if steps == 0 { 0.0 } else { (var / steps as f64).sqrt() }
}

/// Every anchor reading of the calibration walk as (its link, when, where the reader truly was,
/// its error against `model` at the true distance), in time order per reader.
fn anchor_residuals(world: &World, anchors: &[(TagId, P2)], model: PathLossModel) -> Vec<(UserAndTag, f64, P2, f64)> {
    world
        .users
        .iter()
        .flat_map(|rec| {
            anchor_readings(rec, anchors, &rec.rfid).map(|(r, true_m, anchor_m, rss)| {
                let e = rss - model.expected_rss_dbm(dist_m(true_m, anchor_m));
                ((rec.user.0, r.tag), r.stamp_ns as f64 * 1e-9, true_m, e)
            })
        })
        .collect()
}

/// The anchor readings among `rfid` (heard by `rec`) as (reading, the reader's true position then,
/// the anchor's position, the antennas' mean RSS).
pub(crate) fn anchor_readings<'a>(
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

/// The readings among `rfid` (heard by `rec`) of other users' tags as (reading, the reader's true
/// position then, the wearer's index, the wearer's true position then, the antennas' mean RSS).
pub(crate) fn peer_readings<'a>(
    world: &'a World,
    rec: &'a UserRecording,
    rfid: &'a [RfidReading],
) -> impl Iterator<Item = (&'a RfidReading, P2, usize, P2, f64)> + 'a {
    rfid.iter().filter_map(move |r| {
        let rss = r.mean_rss_dbm()?;
        let wearer = world.users.iter().position(|u| u.tag == r.tag && u.user != rec.user)?;
        let t_s = r.stamp_ns as f64 * 1e-9;
        Some((
            r,
            rec.walk.position_m(t_s),
            wearer,
            world.users[wearer].walk.position_m(t_s),
            rss,
        ))
    })
}

impl RunSetup<'_> {
    /// The scenario's filter settings for `variant`, with the shadowing's persistence as the
    /// calibration measured it unless the scenario sets it, and the compass bias it measured
    /// when asked to.
    pub(crate) fn filter(&self, variant: Variant) -> FilterConfig {
        FilterConfig {
            rss_coherence_share: self
                .sc
                .filter
                .rss_coherence_share
                .or(self.radio.persistence.map(|p| p.share)),
            heading_bias_sigma_rad: self
                .radio
                .compass_bias_of(variant)
                .unwrap_or(self.sc.filter.heading_bias_sigma_rad),
            ..self.sc.filter.clone()
        }
    }
}

/// What every run of a scenario shares.
#[derive(Debug, Clone)]
pub struct RunSetup<'a> {
    pub sc: &'a Scenario,
    pub map: Arc<FloorMap>,
    pub radio: RadioFits,
    pub variants: &'a [Variant],
    pub modes: &'a [Mode],
    /// Where the agents of the individual and decentralized modes run (the centralized filter
    /// always runs in-process), and how summaries are perturbed.
    pub exec: &'a Exec,
    /// Threads stepping the in-process agents of one seed (their results do not depend on it).
    pub agent_threads: usize,
}

/// The configuration of every user's agent in `mode` (cooperating with all the other users in
/// `decentralized`).
pub(crate) fn agent_configs(
    setup: &RunSetup<'_>,
    world: &World,
    mode: Mode,
    variant: Variant,
    seed: u64,
) -> Vec<AgentConfig> {
    let sc = setup.sc;
    let cooperate = mode == Mode::Decentralized;
    world
        .users
        .iter()
        .map(|rec| AgentConfig {
            user: rec.user,
            variant,
            filter: setup.filter(variant),
            path_loss: setup.radio.anchor.model,
            anchors: sc.anchor_positions(),
            map: Arc::clone(&setup.map),
            magnetic_north_map_rad: sc.floor.magnetic_north_rad,
            seed,
            cooperation: cooperate.then(|| Cooperation {
                path_loss: setup.radio.peer.model,
                tags: vec![rec.tag],
            }),
            ranging: None,
            rss_floor_dbm: setup.radio.floor_dbm,
        })
        .collect()
}

/// How summaries are delivered in a run of `seed` (the same rule in-process and over a
/// transport).
pub(crate) fn delivery(setup: &RunSetup<'_>, seed: u64) -> Delivery {
    let p = &setup.exec.perturb;
    let tick_ns = stamp_ns(setup.sc.run.tick_s);
    Delivery {
        loss: p.loss,
        loss_seed: seed,
        delay_ticks: p.delay_ticks(setup.sc.run.tick_s),
        tick_ns,
        delay_ms: p.delay_ms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn the_persisting_share_of_a_known_shadowing_is_measured_back() {
        // One link read every 2.5 s standing still, a time-only coherence of 5 s: the persisting
        // part is an AR(1) of correlation e^−0.5 per reading, the rest new every reading.
        let coherence = Coherence {
            time_s: 5.0,
            length_m: 0.0,
            share: 1.0,
        };
        let rho = (-0.5f64).exp();
        let measure = |share: f64, seed| {
            let mut rng = coloc_filter::stream(seed, "test", 0);
            let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
            let mut persisting = normal();
            let readings: Vec<_> = (0..20_000)
                .map(|k| {
                    persisting = rho * persisting + (1.0 - rho * rho).sqrt() * normal();
                    let e = 7.0 * (share.sqrt() * persisting + (1.0 - share).sqrt() * normal());
                    ((1, TagId(1)), k as f64 * 2.5, [0.0, 0.0], e)
                })
                .collect();
            measure_persistence(&readings, coherence).expect("pairs")
        };
        for (share, seed) in [(0.0, 1), (0.4, 2), (1.0, 3)] {
            let p = measure(share, seed);
            assert_eq!(p.pairs, 19_999);
            assert!((p.share - share).abs() < 0.05, "{share}: measured {}", p.share);
        }
        // Readings further apart than the gap are not paired.
        let far = [
            ((1, TagId(1)), 0.0, [0.0, 0.0], 1.0),
            ((1, TagId(1)), 30.0, [0.0, 0.0], 1.0),
        ];
        assert_eq!(measure_persistence(&far, coherence), None);
    }

    /// The calibration walk sees what the phones do: a raw compass with 2 µT of hard iron errs
    /// by a fraction of the default prior, one with the measured 60–100 µT (long-walk) cannot
    /// point north; the filter of each PDR variant takes its own, `rss` keeps the configured.
    #[test]
    fn the_compass_bias_is_measured_on_the_calibration_walk() {
        let bias = |name: &str| {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../scenarios/{name}.toml"));
            let mut sc = Scenario::load(&path).expect("scenario");
            sc.filter.heading_bias_calibrated = true;
            sc.calibration.duration_s = 120.0;
            let map = Arc::new(sc.floor_map().expect("map"));
            let radio = calibrate(&sc, &map).expect("calibration");
            let exec = Exec::default();
            let setup = RunSetup {
                sc: &sc,
                map,
                radio,
                variants: &Variant::ALL,
                modes: &[Mode::Individual],
                exec: &exec,
                agent_threads: 1,
            };
            let [raw, pdr, map_matched] = radio.compass_bias_sigma_rad.expect("measured");
            assert_eq!(pdr, map_matched, "one front-end");
            assert_eq!(setup.filter(Variant::Pdr).heading_bias_sigma_rad, pdr);
            assert_eq!(setup.filter(Variant::PdrRaw).heading_bias_sigma_rad, raw);
            assert_eq!(
                setup.filter(Variant::Rss).heading_bias_sigma_rad,
                sc.filter.heading_bias_sigma_rad
            );
            (raw, pdr)
        };
        let (raw, pdr) = bias("sparse-anchors");
        assert!(
            raw > 0.02 && raw < 0.3 && pdr > 0.02 && pdr < 0.3,
            "sparse-anchors: {raw} {pdr}"
        );
        let (raw, _) = bias("long-walk");
        assert!(raw > 1.0, "long-walk raw compass: {raw}");
    }
}
