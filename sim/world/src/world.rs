//! The simulated world: ground-truth walks and the raw signals of each user's phone and reader.
//!
//! The world is deliberately richer than the filter's model: walls and bodies attenuate, the two
//! antennas fade independently on top of a shared shadowing, weak beacons are lost below the
//! reader's sensitivity, tags differ in transmit level, and the phone sways and lags in turns.

use crate::cosine;
use crate::scenario::{GaitModel, RadioSection, Scenario, UserSection};
use coloc_filter::{FloorMap, GRAVITY_MPS2, Stream, dist_m, stream};
use coloc_types::{AccelSample, MagSample, P2, RfidReading, TagId, UserId};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use std::collections::HashMap;
use std::f64::consts::TAU;

pub fn stamp_ns(t_s: f64) -> u64 {
    (t_s.max(0.0) * 1e9).round() as u64
}

fn normal(rng: &mut Stream) -> f64 {
    StandardNormal.sample(rng)
}

/// Where a user is along the route: steps and their arc lengths, from which any instant follows.
#[derive(Debug, Clone)]
pub struct Walk {
    route_m: Vec<P2>,
    loop_route: bool,
    /// Cumulative arc length at each waypoint (and back at the first, when looping).
    leg_start_m: Vec<f64>,
    pub start_s: f64,
    pub walk_start_s: f64,
    /// Step k spans `step_t_s[k]..step_t_s[k + 1]` and covers `step_s_m[k]..step_s_m[k + 1]`.
    pub step_t_s: Vec<f64>,
    pub step_s_m: Vec<f64>,
    /// Per-step factor on the bounce: how far this step strays from Weinberg's model.
    bounce: Vec<f64>,
}

impl Walk {
    fn new(u: &UserSection, end_s: f64, rng: &mut Stream) -> Walk {
        let mut pts = u.route_m.clone();
        if u.loop_route {
            pts.push(u.route_m[0]);
        }
        let mut leg_start_m = vec![0.0];
        for w in pts.windows(2) {
            leg_start_m.push(leg_start_m[leg_start_m.len() - 1] + dist_m(w[0], w[1]));
        }
        let total = leg_start_m[leg_start_m.len() - 1];
        let walk_start_s = u.start_s + u.initial_turn_s;
        let (mut t, mut s) = (walk_start_s, 0.0);
        let (mut step_t_s, mut step_s_m) = (vec![t], vec![s]);
        let nominal_m = u.speed_mps / u.step_hz;
        let mut bounce = Vec::new();
        // Pauses come as a Poisson process over the distance walked, each of exponential length;
        // the pause's own stream keeps the steps' draws what they are without pauses.
        let mut pause_rng = rng.clone();
        pause_rng.set_stream(rng.get_stream().wrapping_add(1));
        while t < end_s && (u.loop_route || s < total) {
            bounce.push((1.0 + u.gait_bounce_sigma * normal(rng)).max(0.2));
            t += (1.0 + 0.04 * normal(rng)).clamp(0.8, 1.2) / u.step_hz;
            let len = nominal_m * (1.0 + 0.06 * normal(rng)).clamp(0.7, 1.3);
            s = if u.loop_route { s + len } else { (s + len).min(total) };
            step_t_s.push(t);
            step_s_m.push(s);
            if u.pause_every_m > 0.0 && pause_rng.random::<f64>() < len / u.pause_every_m {
                // A pause is a "step" of zero length: the phone does not bounce.
                bounce.push(0.0);
                t += -u.pause_mean_s * (1.0 - pause_rng.random::<f64>()).ln();
                step_t_s.push(t);
                step_s_m.push(s);
            }
        }
        Walk {
            route_m: pts,
            loop_route: u.loop_route,
            leg_start_m,
            start_s: u.start_s,
            walk_start_s,
            step_t_s,
            step_s_m,
            bounce,
        }
    }

    /// Steps taken (pauses are not steps).
    pub fn steps(&self) -> usize {
        self.step_s_m.windows(2).filter(|w| w[1] > w[0]).count()
    }

    /// The step under way at `t_s`, if walking.
    fn step_at(&self, t_s: f64) -> Option<usize> {
        if t_s < self.walk_start_s {
            return None;
        }
        let k = self.step_t_s.partition_point(|&x| x <= t_s);
        (k < self.step_t_s.len()).then(|| k - 1)
    }

    fn arc_m(&self, t_s: f64) -> f64 {
        match self.step_at(t_s) {
            None if t_s < self.walk_start_s => 0.0,
            None => self.step_s_m[self.step_s_m.len() - 1],
            Some(k) => {
                let f = (t_s - self.step_t_s[k]) / (self.step_t_s[k + 1] - self.step_t_s[k]);
                self.step_s_m[k] + f * (self.step_s_m[k + 1] - self.step_s_m[k])
            }
        }
    }

    /// Position and walking direction at arc length `s`.
    fn on_route(&self, s: f64) -> (P2, f64) {
        let total = self.leg_start_m[self.leg_start_m.len() - 1];
        let s = if self.loop_route {
            s.rem_euclid(total)
        } else {
            s.clamp(0.0, total)
        };
        let leg = (self.leg_start_m.partition_point(|&x| x <= s).max(1) - 1).min(self.route_m.len() - 2);
        let (a, b) = (self.route_m[leg], self.route_m[leg + 1]);
        let f = ((s - self.leg_start_m[leg]) / dist_m(a, b)).clamp(0.0, 1.0);
        (
            [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])],
            (b[1] - a[1]).atan2(b[0] - a[0]),
        )
    }

    pub fn position_m(&self, t_s: f64) -> P2 {
        self.on_route(self.arc_m(t_s)).0
    }

    pub fn direction_rad(&self, t_s: f64) -> f64 {
        self.on_route(self.arc_m(t_s)).1
    }

    /// [`Walk::position_m`] and [`Walk::direction_rad`] at once.
    pub fn pose(&self, t_s: f64) -> (P2, f64) {
        self.on_route(self.arc_m(t_s))
    }

    pub fn present(&self, t_s: f64) -> bool {
        t_s >= self.start_s
    }
}

/// Everything one user's phone and reader produced, in time order.
#[derive(Debug, Clone)]
pub struct UserRecording {
    pub user: UserId,
    pub tag: TagId,
    pub walk: Walk,
    pub accel: Vec<AccelSample>,
    pub mag: Vec<MagSample>,
    pub rfid: Vec<RfidReading>,
}

#[derive(Debug, Clone)]
pub struct World {
    pub users: Vec<UserRecording>,
}

/// The phone's yaw: the walking direction through a 0.4 s lag (people turn the phone smoothly),
/// plus an AR(1) sway; during the initial turn it sweeps a full circle.
fn phone_yaw(u: &UserSection, walk: &Walk, sway_rad: f64, times_s: &[f64], rng: &mut Stream) -> Vec<f64> {
    let mut yaw = walk.direction_rad(walk.walk_start_s);
    let mut sway = 0.0;
    let mut last = times_s.first().copied().unwrap_or(0.0);
    times_s
        .iter()
        .map(|&t| {
            let dt = (t - last).max(0.0);
            last = t;
            let rho = (-dt / 1.5).exp();
            sway = rho * sway + (1.0 - rho * rho).sqrt() * sway_rad * normal(rng);
            if t < walk.walk_start_s {
                let f = (t - u.start_s) / u.initial_turn_s.max(1e-9);
                return yaw - TAU * (1.0 - f.clamp(0.0, 1.0)) + sway + u.phone_yaw_offset_rad;
            }
            let target = walk.direction_rad(t);
            let diff = (target - yaw + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI;
            yaw += diff * (1.0 - (-dt / 0.4).exp());
            yaw + sway + u.phone_yaw_offset_rad
        })
        .collect()
}

/// `v_phone = Rx(tilt)ᵀ · v_level`, with the level frame (right, forward, up) of the phone.
fn to_phone(tilt: f64, v: [f64; 3]) -> [f64; 3] {
    let (s, c) = tilt.sin_cos();
    [v[0], c * v[1] + s * v[2], -s * v[1] + c * v[2]]
}

fn sample_times(start_s: f64, end_s: f64, hz: f64) -> Vec<f64> {
    let n = ((end_s - start_s) * hz).floor().max(0.0) as usize;
    (1..=n).map(|i| start_s + i as f64 / hz).collect()
}

/// A smooth random horizontal disturbance of the Earth field (map frame), from random Fourier
/// features: stationary, with the scenario's σ and correlation length. The same building for
/// every user of a run.
#[derive(Debug, Clone)]
pub struct MagneticAnomaly {
    waves: Vec<([f64; 2], f64, [f64; 2])>,
}

impl MagneticAnomaly {
    const WAVES: usize = 24;

    pub fn new(sigma_ut: f64, length_m: f64, rng: &mut Stream) -> Self {
        let amp = sigma_ut * (2.0 / Self::WAVES as f64).sqrt();
        let waves = (0..Self::WAVES)
            .map(|_| {
                let k = [normal(rng) / length_m, normal(rng) / length_m];
                (
                    k,
                    rng.random::<f64>() * TAU,
                    [amp * normal(rng).signum(), amp * normal(rng).signum()],
                )
            })
            .collect();
        MagneticAnomaly { waves }
    }

    pub fn field_ut(&self, p: P2) -> [f64; 2] {
        self.waves.iter().fold([0.0, 0.0], |acc, (k, phase, a)| {
            let c = (k[0] * p[0] + k[1] * p[1] + phase).cos();
            [acc[0] + a[0] * c, acc[1] + a[1] * c]
        })
    }
}

fn phone_signals(sc: &Scenario, i: usize, walk: &Walk, seed: u64, end_s: f64) -> (Vec<AccelSample>, Vec<MagSample>) {
    let u = &sc.users[i];
    let idx = u64::from(u.id);
    let sn = &sc.sensors;
    let accel_t = sample_times(u.start_s, end_s, sn.accel_hz);
    let mag_t = sample_times(u.start_s, end_s, sn.mag_hz);
    let mut rng_noise = stream(seed, "accel-noise", idx);
    let accel = accel_t
        .iter()
        .map(|&t| {
            // One bounce per step, a sinusoid of the gait model's swing (2A); none in a pause.
            let (vert, fwd) = match walk.step_at(t) {
                Some(k) => {
                    let (t0, t1) = (walk.step_t_s[k], walk.step_t_s[k + 1]);
                    let len = walk.step_s_m[k + 1] - walk.step_s_m[k];
                    let amp = 0.5 * bounce_swing_mps2(u, len, t1 - t0) * walk.bounce[k];
                    let ph = TAU * (t - t0) / (t1 - t0);
                    (amp * ph.sin(), 0.3 * amp * ph.cos())
                }
                None => (0.0, 0.0),
            };
            let f = to_phone(u.phone_tilt_rad, [0.0, fwd, GRAVITY_MPS2 + vert]);
            let accel_mps2 = std::array::from_fn(|k| f[k] + sn.accel_noise_mps2 * normal(&mut rng_noise));
            AccelSample {
                stamp_ns: stamp_ns(t),
                accel_mps2,
            }
        })
        .collect();
    let yaw = phone_yaw(u, walk, sn.phone_sway_rad, &mag_t, &mut stream(seed, "sway", idx));
    let mut rng_noise = stream(seed, "mag-noise", idx);
    let (bh, bv, north) = (
        sc.earth_field.horizontal_ut,
        sc.earth_field.vertical_ut,
        sc.floor.magnetic_north_rad,
    );
    let soft = nalgebra::Matrix3::from_fn(|r, c| u.soft_iron[r][c]);
    let anomaly = MagneticAnomaly::new(
        sc.earth_field.anomaly_ut,
        sc.earth_field.anomaly_length_m,
        &mut stream(seed, "mag-anomaly", 0),
    );
    let mag = mag_t
        .iter()
        .zip(&yaw)
        .map(|(&t, &psi)| {
            // The horizontal field in the map frame, then in the phone's level frame.
            let d = anomaly.field_ut(walk.position_m(t));
            let (bx, by) = (bh * north.cos() + d[0], bh * north.sin() + d[1]);
            let (s, c) = psi.sin_cos();
            let level = [bx * s - by * c, bx * c + by * s, bv];
            let m = soft * nalgebra::Vector3::from(to_phone(u.phone_tilt_rad, level));
            let mag_ut = std::array::from_fn(|k| m[k] + u.hard_iron_ut[k] + sn.mag_noise_ut * normal(&mut rng_noise));
            MagSample {
                stamp_ns: stamp_ns(t),
                mag_ut,
            }
        })
        .collect();
    (accel, mag)
}

/// A stationary Gaussian random function of unit variance, from random Fourier features: over
/// the plane with correlation `exp(−|Δp|/d)`, or over time with `exp(−|Δt|/τ)` (frequencies
/// from the kernel's spectral density, a Cauchy distribution of scale 1/d or 1/τ).
#[derive(Debug, Clone)]
struct RandomField {
    /// (frequency, phase) per feature; a time field uses only the first frequency component.
    features: Vec<([f64; 2], f64)>,
    /// The largest |frequency| per axis: how large an argument of the cosines can be.
    max_k: [f64; 2],
}

impl RandomField {
    const FEATURES: usize = 64;

    fn new(scale: f64, dims: usize, rng: &mut Stream) -> Self {
        let features = (0..Self::FEATURES)
            .map(|_| {
                let c = normal(rng).abs().max(1e-12);
                let k = [
                    normal(rng) / (scale * c),
                    if dims == 2 { normal(rng) / (scale * c) } else { 0.0 },
                ];
                (k, rng.random::<f64>() * TAU)
            })
            .collect::<Vec<_>>();
        let max_k = [0, 1].map(|a| features.iter().map(|(k, _)| k[a].abs()).fold(0.0, f64::max));
        RandomField { features, max_k }
    }

    fn at(&self, x: [f64; 2]) -> f64 {
        let arg = |(k, ph): &([f64; 2], f64)| k[0] * x[0] + k[1] * x[1] + ph;
        // A feature of a very high frequency (rare: its draw divides by a near-zero normal) puts
        // the argument beyond what the vectorized cosine reduces accurately.
        let largest = self.max_k[0] * x[0].abs() + self.max_k[1] * x[1].abs() + TAU;
        let sum: f64 = if largest <= cosine::MAX_ARG {
            // The cosines first (a loop that vectorizes), then their sum in order.
            let mut c = [0.0; Self::FEATURES];
            for (c, f) in c.iter_mut().zip(&self.features) {
                *c = cosine::cos(arg(f));
            }
            c.iter().sum()
        } else {
            self.features.iter().map(|f| arg(f).cos()).sum()
        };
        sum * (2.0 / Self::FEATURES as f64).sqrt()
    }
}

/// The shadowing of a run's links: independent per beacon, or correlated in space (Gudmundson,
/// over where the reader and a worn tag are) and in time, the same for both directions of a link
/// between two users.
#[derive(Debug)]
struct Shadowing {
    seed: u64,
    sigma_db: f64,
    decorrelation_m: f64,
    coherence_s: f64,
    /// Per anchor tag: its field over the reader's position.
    anchors: HashMap<u64, Option<RandomField>>,
    /// Per link (see [`Shadowing::db`]) in use: its own fields, made on first use.
    links: HashMap<u64, LinkFields>,
}

/// A link's fields: over each end's position (links between users) and over time.
#[derive(Debug, Default)]
struct LinkFields {
    lo: Option<RandomField>,
    hi: Option<RandomField>,
    time: Option<RandomField>,
}

impl Shadowing {
    fn new(sc: &Scenario, seed: u64) -> Self {
        Shadowing {
            seed,
            sigma_db: sc.radio.shadowing_sigma_db,
            decorrelation_m: sc.radio.shadowing_decorrelation_m,
            coherence_s: sc.radio.shadowing_coherence_s,
            anchors: HashMap::new(),
            links: HashMap::new(),
        }
    }

    fn correlated(&self) -> bool {
        self.decorrelation_m > 0.0 || self.coherence_s > 0.0
    }

    /// Drops the links' own fields (kept: the anchors'): for links that are done with.
    fn forget_links(&mut self) {
        self.links.clear();
    }

    /// The field of `purpose` and `key`, made from its own stream on first use.
    fn field<'a>(
        slot: &'a mut Option<RandomField>,
        seed: u64,
        purpose: &str,
        key: u64,
        scale: f64,
        dims: usize,
    ) -> &'a RandomField {
        slot.get_or_insert_with(|| RandomField::new(scale, dims, &mut stream(seed, purpose, key)))
    }

    /// The shadowing (dB) at `t_s` of the link from `tag` (an anchor, or worn by the user of
    /// index `wearer` at `tag_m`) to the reader of user `reader` at `reader_m`; `iid` is the
    /// link's own draw for this beacon, used when the shadowing is not correlated.
    fn db(&mut self, tag: TagId, wearer: Option<(UserId, P2)>, reader: (UserId, P2), t_s: f64, iid: f64) -> f64 {
        if !self.correlated() {
            return self.sigma_db * iid;
        }
        // Links between two users are keyed by the unordered pair: reciprocal.
        let link = match wearer {
            None => u64::from(tag.0) << 32 | u64::from(reader.0.0),
            Some((w, _)) => {
                let (a, b) = (w.0.min(reader.0.0), w.0.max(reader.0.0));
                1 << 63 | u64::from(a) << 32 | u64::from(b)
            }
        };
        let (seed, d, tau) = (self.seed, self.decorrelation_m, self.coherence_s);
        let fields = self.links.entry(link).or_default();
        let spatial = (d > 0.0).then(|| match wearer {
            None => {
                let key = u64::from(tag.0);
                Self::field(self.anchors.entry(key).or_default(), seed, "shadow-anchor", key, d, 2).at(reader.1)
            }
            Some((w, w_m)) => {
                // One field per end of the pair, each over that end's position.
                let (lo, hi) = if w.0 < reader.0.0 {
                    (w_m, reader.1)
                } else {
                    (reader.1, w_m)
                };
                let a = Self::field(&mut fields.lo, seed, "shadow-pair-lo", link, d, 2).at(lo);
                let b = Self::field(&mut fields.hi, seed, "shadow-pair-hi", link, d, 2).at(hi);
                (a + b) / std::f64::consts::SQRT_2
            }
        });
        let temporal =
            (tau > 0.0).then(|| Self::field(&mut fields.time, seed, "shadow-time", link, tau, 1).at([t_s, 0.0]));
        let unit = match (spatial, temporal) {
            (Some(s), Some(t)) => (s + t) / std::f64::consts::SQRT_2,
            (Some(v), None) | (None, Some(v)) => v,
            (None, None) => iid,
        };
        self.sigma_db * unit
    }
}

/// The swing `a_max − a_min` of the vertical acceleration over a step of `len_m` taking
/// `dur_s`: by Weinberg's formula (the filter's own model) or by the inverted pendulum.
fn bounce_swing_mps2(u: &UserSection, len_m: f64, dur_s: f64) -> f64 {
    match u.gait_model {
        // A sinusoid whose swing satisfies Weinberg for this step's true length, so
        // a_max − a_min carries the step length exactly as the model assumes.
        GaitModel::Weinberg => (len_m / u.gait_weinberg_k).powi(4),
        GaitModel::Pendulum => {
            let l = u.leg_length_m;
            let h = l - (l * l - 0.25 * len_m * len_m).max(0.0).sqrt();
            h * (TAU / dur_s.max(1e-3)).powi(2)
        }
    }
}

/// Whether `from`'s body blocks the path towards `to` for someone facing `facing_rad`.
fn behind(from: P2, facing_rad: f64, to: P2) -> bool {
    let d = [to[0] - from[0], to[1] - from[1]];
    d[0] * facing_rad.cos() + d[1] * facing_rad.sin() < 0.0
}

/// Simulates the scenario's users for `[0, end_s)` with `seed`.
/// Below this distance the path loss stops growing (the near field of the antennas).
pub const NEAR_FIELD_M: f64 = 0.5;

/// The mean RSS (dBm) of a beacon: everything of the world's link but shadowing and fading.
/// `reader`: the reader's position and the facing of the user holding it in front; `tag`: where
/// the tag is and its transmit level; `wearer_facing_rad`: the facing of the user wearing the tag
/// (`None` for an anchor). A body between tag and reader costs `body_attenuation_db` per body.
pub fn link_mean_dbm(
    r: &RadioSection,
    map: &FloorMap,
    reader: (P2, f64),
    tag: (P2, f64),
    wearer_facing_rad: Option<f64>,
) -> f64 {
    let ((p, facing), (tag_m, tx_dbm)) = (reader, tag);
    let mut loss = r.loss_at_1m_db + 10.0 * r.exponent * dist_m(p, tag_m).max(NEAR_FIELD_M).log10();
    loss += r.wall_attenuation_db * map.walls_crossed(p, tag_m) as f64;
    if behind(p, facing, tag_m) {
        loss += r.body_attenuation_db;
    }
    if wearer_facing_rad.is_some_and(|w| behind(tag_m, w, p)) {
        loss += r.body_attenuation_db;
    }
    tx_dbm - loss
}

/// The σ (dB) of a reading (the antennas' mean) about its link mean: the shadowing the antennas
/// share, the fading of each averaged over two, and the 1 dB rounding of each.
pub fn reading_sigma_db(r: &RadioSection) -> f64 {
    (r.shadowing_sigma_db.powi(2) + (r.antenna_sigma_db.powi(2) + 1.0 / 12.0) / 2.0).sqrt()
}

pub fn simulate(sc: &Scenario, map: &FloorMap, seed: u64, end_s: f64) -> World {
    simulate_on(sc, map, seed, end_s, 1)
}

/// As [`simulate`], the links shared among `threads` threads: the same world for any number.
pub fn simulate_on(sc: &Scenario, map: &FloorMap, seed: u64, end_s: f64, threads: usize) -> World {
    let walks: Vec<Walk> = sc
        .users
        .iter()
        .map(|u| Walk::new(u, end_s, &mut stream(seed, "walk", u64::from(u.id))))
        .collect();
    let mut users: Vec<UserRecording> = sc
        .users
        .iter()
        .enumerate()
        .map(|(i, u)| {
            let (accel, mag) = phone_signals(sc, i, &walks[i], seed, end_s);
            UserRecording {
                user: UserId(u.id),
                tag: TagId(u.tag),
                walk: walks[i].clone(),
                accel,
                mag,
                rfid: Vec::new(),
            }
        })
        .collect();
    let r = &sc.radio;
    let anchors: Vec<Beacons> = sc
        .anchors
        .iter()
        .map(|a| Beacons::new(TagId(a.tag), a.tx_dbm, Err(a.position_m), r, seed, end_s))
        .collect();
    let worn: Vec<Beacons> = sc
        .users
        .iter()
        .enumerate()
        .map(|(i, u)| Beacons::new(TagId(u.tag), r.user_tag_tx_dbm, Ok((i, &walks[i])), r, seed, end_s))
        .collect();
    let links = Links {
        sc,
        map,
        seed,
        walks: &walks,
        users: users.iter().map(|u| u.user).collect(),
    };
    // Reader a's anchor links, and every pair (a, b > a) in both directions, on the thread
    // a mod threads: a pair's shadowing fields serve both directions and are dropped after.
    let n = walks.len();
    let threads = threads.clamp(1, n.max(1));
    let heard: Vec<Vec<Vec<RfidReading>>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let (links, anchors, worn) = (&links, &anchors, &worn);
                s.spawn(move || {
                    let mut heard = vec![Vec::new(); n];
                    let mut shadowing = Shadowing::new(sc, seed);
                    for a in (k..n).step_by(threads) {
                        for tag in anchors {
                            links.readings(&mut shadowing, tag, a, &mut heard[a]);
                            shadowing.forget_links();
                        }
                        for b in a + 1..n {
                            links.readings(&mut shadowing, &worn[b], a, &mut heard[a]);
                            links.readings(&mut shadowing, &worn[a], b, &mut heard[b]);
                            shadowing.forget_links();
                        }
                    }
                    heard
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    for (i, rec) in users.iter_mut().enumerate() {
        rec.rfid = heard.iter().flat_map(|h| h[i].iter().copied()).collect();
        // (stamp, tag) is unique to a reading: the order does not depend on the threads.
        rec.rfid.sort_unstable_by_key(|r| (r.stamp_ns, r.tag));
    }
    World { users }
}

/// When a tag beacons (the times of beacons 1, 2, …, with its own phase and period jitter),
/// and from where: an anchor's place, or the index of the user wearing it and, per beacon,
/// where that user is and faces (`None`: absent).
struct Beacons {
    tag: TagId,
    tx_dbm: f64,
    wearer: Option<usize>,
    times_s: Vec<f64>,
    from: Vec<Option<(P2, Option<f64>)>>,
}

impl Beacons {
    fn new(tag: TagId, tx_dbm: f64, at: Result<(usize, &Walk), P2>, r: &RadioSection, seed: u64, end_s: f64) -> Self {
        let mut rng = stream(seed, "beacon", u64::from(tag.0));
        let mut t = rng.random::<f64>() * r.beacon_period_s;
        let mut times_s = Vec::new();
        while t < end_s {
            times_s.push(t);
            t += r.beacon_period_s * (1.0 + 0.02 * normal(&mut rng)).clamp(0.9, 1.1);
        }
        let from = times_s
            .iter()
            .map(|&t| match at {
                Err(anchor_m) => Some((anchor_m, None)),
                Ok((_, walk)) => walk.present(t).then(|| {
                    let (p, facing) = walk.pose(t);
                    (p, Some(facing))
                }),
            })
            .collect();
        Beacons {
            tag,
            tx_dbm,
            wearer: at.ok().map(|(w, _)| w),
            times_s,
            from,
        }
    }
}

/// What every link of a run shares.
struct Links<'a> {
    sc: &'a Scenario,
    map: &'a FloorMap,
    seed: u64,
    walks: &'a [Walk],
    users: Vec<UserId>,
}

impl Links<'_> {
    /// The readings, by the reader of user index `reader`, of every beacon of `tag`.
    fn readings(&self, shadowing: &mut Shadowing, tag: &Beacons, reader: usize, out: &mut Vec<RfidReading>) {
        let (r, walks) = (&self.sc.radio, self.walks);
        if tag.wearer == Some(reader) {
            return;
        }
        let user = self.users[reader];
        for (k, (&t, from)) in tag.times_s.iter().zip(&tag.from).enumerate() {
            let Some((tag_pos, wearer_facing_rad)) = *from else {
                continue;
            };
            if !walks[reader].present(t) {
                continue;
            }
            // One stream per link and beacon: links stay independent of each other.
            let beacon = k as u64 + 1;
            let link = u64::from(tag.tag.0) << 40 | u64::from(user.0) << 24 | beacon;
            let mut rng = stream(self.seed, "radio", link);
            let (p, facing) = walks[reader].pose(t);
            let mean_dbm = link_mean_dbm(r, self.map, (p, facing), (tag_pos, tag.tx_dbm), wearer_facing_rad);
            let wearer_at = tag.wearer.map(|w| (self.users[w], tag_pos));
            let shared = shadowing.db(tag.tag, wearer_at, (user, p), t, normal(&mut rng));
            let rss_dbm: [Option<f64>; 2] = std::array::from_fn(|_| {
                let v = (mean_dbm + shared + r.antenna_sigma_db * normal(&mut rng)).round();
                (v >= r.sensitivity_dbm).then_some(v)
            });
            if rss_dbm.iter().any(Option::is_some) {
                out.push(RfidReading {
                    stamp_ns: stamp_ns(t),
                    tag: tag.tag,
                    rss_dbm,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::GaitModel;
    use coloc_filter::{StepDetector, StepDetectorConfig};

    fn small() -> (Scenario, FloorMap) {
        let sc =
            Scenario::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/scenarios/small.toml"))
                .expect("fixture");
        let map = sc.floor_map().expect("map");
        (sc, map)
    }

    #[test]
    fn the_detector_counts_the_simulated_steps_within_two_percent() {
        let (sc, map) = small();
        let world = simulate(&sc, &map, 3, 120.0);
        for u in &world.users {
            let mut det = StepDetector::new(StepDetectorConfig::default());
            let found = u
                .accel
                .iter()
                .filter_map(|s| det.push(s.stamp_ns, s.accel_mps2))
                .count() as f64;
            let walked = u.walk.steps() as f64;
            assert!(walked > 150.0, "{walked}");
            assert!(
                (found / walked - 1.0).abs() <= 0.02,
                "{}: {found} detected, {walked} walked",
                u.user
            );
        }
    }

    #[test]
    fn true_walks_never_cross_a_wall() {
        let (sc, map) = small();
        let world = simulate(&sc, &map, 4, 60.0);
        for u in &world.users {
            let pts: Vec<P2> = (0..6000).map(|i| u.walk.position_m(i as f64 * 0.01)).collect();
            assert!(
                pts.windows(2).all(|w| w[0] == w[1] || !map.crosses_wall(w[0], w[1])),
                "{}",
                u.user
            );
        }
    }

    #[test]
    fn readings_respect_the_floor_and_never_include_the_own_tag() {
        let (sc, map) = small();
        let world = simulate(&sc, &map, 5, 60.0);
        for u in &world.users {
            assert!(!u.rfid.is_empty());
            assert!(u.rfid.iter().all(|r| r.tag != u.tag));
            assert!(
                u.rfid
                    .iter()
                    .flat_map(|r| r.rss_dbm.iter().flatten())
                    .all(|v| *v >= sc.radio.sensitivity_dbm)
            );
            assert!(u.rfid.iter().any(|r| r.tag.0 > 100), "peers' tags are heard too");
            assert!(u.rfid.windows(2).all(|w| w[0].stamp_ns <= w[1].stamp_ns));
        }
    }

    #[test]
    fn same_seed_same_world_and_streams_are_independent() {
        let (mut sc, map) = small();
        let a = simulate(&sc, &map, 6, 30.0);
        let b = simulate(&sc, &map, 6, 30.0);
        assert_eq!(a.users[0].accel, b.users[0].accel);
        assert_eq!(a.users[0].rfid, b.users[0].rfid);
        // More magnetometer noise changes the magnetometer, not the accelerometer or the radio.
        sc.sensors.mag_noise_ut *= 2.0;
        let c = simulate(&sc, &map, 6, 30.0);
        assert_eq!(a.users[0].accel, c.users[0].accel);
        assert_eq!(a.users[0].rfid, c.users[0].rfid);
        assert_ne!(a.users[0].mag, c.users[0].mag);
    }

    #[test]
    fn the_links_shared_among_threads_make_the_same_world() {
        let (mut sc, map) = small();
        // Correlated shadowing: the fields are made per thread and per pair.
        sc.radio.shadowing_decorrelation_m = 2.0;
        sc.radio.shadowing_coherence_s = 3.0;
        let one = simulate(&sc, &map, 4, 30.0);
        assert!(
            one.users.iter().all(|u| u.rfid.iter().any(|r| r.tag.0 > 100)),
            "peers heard"
        );
        for threads in [2, 3, 64] {
            let many = simulate_on(&sc, &map, 4, 30.0, threads);
            for (a, b) in one.users.iter().zip(&many.users) {
                assert_eq!(a.rfid, b.rfid, "{threads} threads");
            }
        }
    }

    #[test]
    fn pauses_stop_the_walker_and_its_bounce() {
        let (mut sc, map) = small();
        sc.users[0].pause_every_m = 10.0;
        sc.users[0].pause_mean_s = 4.0;
        let plain = simulate(&small().0, &map, 4, 60.0);
        let paused = simulate(&sc, &map, 4, 60.0);
        let w = &paused.users[0].walk;
        let pauses: Vec<(f64, f64)> = (1..w.step_t_s.len())
            .filter(|&k| w.step_s_m[k] == w.step_s_m[k - 1])
            .map(|k| (w.step_t_s[k - 1], w.step_t_s[k]))
            .collect();
        // About 60 m walked, a pause per 10 m on average.
        assert!((2..=12).contains(&pauses.len()), "{pauses:?}");
        let (t0, t1) = pauses
            .iter()
            .copied()
            .find(|(a, b)| b - a > 1.0)
            .expect("a pause longer than 1 s");
        assert_eq!(
            w.position_m(t0 + 0.1),
            w.position_m(t1 - 0.1),
            "the walker stands still"
        );
        let accel = &paused.users[0].accel;
        let still: Vec<f64> = accel
            .iter()
            .filter(|a| (a.stamp_ns as f64 * 1e-9) > t0 + 0.1 && (a.stamp_ns as f64 * 1e-9) < t1 - 0.1)
            .map(|a| a.accel_mps2.iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect();
        let spread = still.iter().fold(0.0_f64, |m, g| m.max((g - GRAVITY_MPS2).abs()));
        assert!(spread < 1.5, "only gravity and noise while paused: {spread}");
        assert!(w.steps() < plain.users[0].walk.steps(), "fewer steps in the same time");
        assert_eq!(w.steps(), w.step_s_m.windows(2).filter(|p| p[1] > p[0]).count());
    }

    #[test]
    fn the_pendulum_gait_swings_as_an_inverted_pendulum_not_as_weinberg() {
        let (mut sc, _) = small();
        let u = &mut sc.users[0];
        u.gait_model = GaitModel::Pendulum;
        u.leg_length_m = 0.9;
        // A 0.7 m step at 1.8 Hz lifts the centre of mass 7.1 cm: swing h·(2πf)² ≈ 9.06 m/s².
        let swing = bounce_swing_mps2(u, 0.7, 1.0 / 1.8);
        assert!((swing - 9.06).abs() < 0.05, "{swing}");
        // Weinberg with K 0.45 would read that swing as a 0.78 m step.
        assert!((0.45 * swing.powf(0.25) - 0.78).abs() < 0.01);
        u.gait_model = GaitModel::Weinberg;
        assert!((0.45 * bounce_swing_mps2(u, 0.7, 1.0 / 1.8).powf(0.25) - 0.7 * 0.45 / u.gait_weinberg_k).abs() < 1e-9);
    }

    #[test]
    fn correlated_shadowing_decorrelates_over_its_distance_and_is_reciprocal() {
        let (mut sc, _) = small();
        sc.radio.shadowing_sigma_db = 1.0;
        sc.radio.shadowing_decorrelation_m = 2.0;
        // The correlation of fields at points d apart, over many fields, is exp(−1).
        let mut sh = Shadowing::new(&sc, 1);
        let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
        for tag in 0..4000 {
            let x = sh.db(TagId(tag), None, (UserId(1), [3.0, 4.0]), 0.0, 0.0);
            let y = sh.db(
                TagId(tag),
                None,
                (UserId(1), [3.0 + 2.0 * 0.6, 4.0 + 2.0 * 0.8]),
                0.0,
                0.0,
            );
            sxy += x * y;
            sxx += x * x;
            syy += y * y;
        }
        let corr = sxy / (sxx * syy).sqrt();
        assert!((corr - (-1.0f64).exp()).abs() < 0.06, "correlation {corr}");
        assert!((sxx / 4000.0 - 1.0).abs() < 0.1, "unit variance: {}", sxx / 4000.0);
        // i hears j's tag as j hears i's, at the same places and time.
        sc.radio.shadowing_coherence_s = 3.0;
        let mut sh = Shadowing::new(&sc, 2);
        let (pi, pj) = ([1.0, 2.0], [7.0, 5.0]);
        let ij = sh.db(TagId(102), Some((UserId(2), pj)), (UserId(1), pi), 12.5, 0.3);
        let ji = sh.db(TagId(101), Some((UserId(1), pi)), (UserId(2), pj), 12.5, -1.2);
        assert_eq!(ij, ji);
        let later = sh.db(TagId(102), Some((UserId(2), pj)), (UserId(1), pi), 40.0, 0.3);
        assert_ne!(ij, later, "the temporal part moves");
        // Without the keys, the link's own draw, as before.
        let (plain, _) = small();
        let mut sh = Shadowing::new(&plain, 3);
        let s = plain.radio.shadowing_sigma_db;
        assert_eq!(sh.db(TagId(1), None, (UserId(1), pi), 0.0, 0.7), s * 0.7);
    }

    #[test]
    fn the_calibration_walks_its_own_routes() {
        let (mut sc, map) = small();
        sc.calibration.routes_m = vec![vec![[2.0, 2.0], [8.0, 2.0], [8.0, 8.0]]];
        let cal = sc.for_calibration();
        assert!(
            cal.users
                .iter()
                .all(|u| u.route_m == sc.calibration.routes_m[0] && u.loop_route)
        );
        let world = simulate(&cal, &map, 70, 30.0);
        let p = world.users[1].walk.position_m(20.0);
        assert!(p[0] <= 8.0 + 1e-9 && p[1] <= 8.0 + 1e-9, "{p:?}");
        assert_eq!(small().0.for_calibration().users[0].route_m, sc.users[0].route_m);
    }
}
