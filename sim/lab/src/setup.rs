//! What every run of a scenario shares: the map, the calibrated radio, which variants and
//! modes, where the agents run; and what each agent is built from.

use crate::exec::Exec;
use crate::mode::Mode;
use coloc_filter::{
    AgentConfig, Cooperation, Delivery, FitError, FloorMap, PathLossFit, Variant, dist_m, fit_path_loss,
};
use coloc_types::{P2, RfidReading, TagId};
use coloc_world::{Scenario, UserRecording, World, simulate, stamp_ns};
use std::sync::Arc;

/// The calibrated radio: anchor→user and user→user links are fitted apart, because a worn tag
/// has a body on both ends of the link.
#[derive(Debug, Clone, Copy)]
pub struct RadioFits {
    pub anchor: PathLossFit,
    pub peer: PathLossFit,
    /// The weakest reading of the calibration walk: where the readers stop reporting.
    pub floor_dbm: Option<f64>,
}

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
    Ok(RadioFits {
        floor_dbm,
        anchor: fit_path_loss(&anchor_pairs)?,
        peer: fit_path_loss(&peer_pairs)?,
    })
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
            filter: sc.filter.clone(),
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
