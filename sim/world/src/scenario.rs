//! Scenario files: strict TOML, checked on load; every error names the file, the line and the key.

use coloc_filter::{
    CentralResampling, ConfigError, FilterConfig, FloorMap, FloorSpec, MAX_PARTICLES, MapError, segments_intersect,
};
use coloc_types::{P2, TagId};
use serde::Deserialize;
use std::path::Path;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub run: RunSection,
    pub floor: FloorSpec,
    pub radio: RadioSection,
    pub earth_field: EarthFieldSection,
    pub sensors: SensorsSection,
    pub calibration: CalibrationSection,
    #[serde(default)]
    pub filter: FilterConfig,
    pub anchors: Vec<AnchorSection>,
    pub users: Vec<UserSection>,
    /// Users generated in groups on drawn routes, added after the listed ones.
    #[serde(default)]
    pub crowd: Option<CrowdSection>,
}

/// `[crowd]`: `users` more users, in groups of `group_size` that walk one closed route of `legs`
/// legs (each at least `min_leg_m`, in line of sight: no wall crossed), `start_gap_s` apart, so a
/// group walks together. Routes are drawn over the floor's bounds from `seed` alone, so one file
/// holds one crowd whatever the run's seed. Each generated user is a copy of the first
/// `[[users]]` entry (gait, phone, speed) with its own id, tag (after every listed id and tag),
/// route and start.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrowdSection {
    pub users: usize,
    pub group_size: usize,
    #[serde(default = "default_crowd_legs")]
    pub legs: usize,
    #[serde(default = "default_min_leg_m")]
    pub min_leg_m: f64,
    #[serde(default = "default_start_gap_s")]
    pub start_gap_s: f64,
    pub seed: u64,
}

fn default_crowd_legs() -> usize {
    8
}

fn default_min_leg_m() -> f64 {
    5.0
}

/// About two paces apart at a walking speed of 1.2 m/s.
fn default_start_gap_s() -> f64 {
    1.5
}

/// Attempts at a whole route, and at each of its waypoints, before a crowd is refused.
const ROUTE_TRIES: usize = 200;

/// A closed route of `legs` waypoints over `map`'s bounds: each leg at least `min_leg_m` long and
/// crossing no wall, the closing leg too. `None` when `ROUTE_TRIES` attempts all failed.
fn draw_route(map: &FloorMap, legs: usize, min_leg_m: f64, rng: &mut impl rand::Rng) -> Option<Vec<P2>> {
    let [x0, y0, x1, y1] = map.bounds_m();
    let mut point = || [rng.random_range(x0..x1), rng.random_range(y0..y1)];
    let long_and_clear = |a: P2, b: P2| coloc_filter::dist_m(a, b) >= min_leg_m && map.line_of_sight(a, b);
    for _ in 0..ROUTE_TRIES {
        let mut route = vec![point()];
        while route.len() < legs {
            let last = route[route.len() - 1];
            let closing = route.len() + 1 == legs;
            let next = (0..ROUTE_TRIES)
                .map(|_| point())
                .find(|&q| long_and_clear(last, q) && (!closing || long_and_clear(q, route[0])));
            match next {
                Some(q) => route.push(q),
                None => break,
            }
        }
        if route.len() == legs {
            return Some(route);
        }
    }
    None
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    pub duration_s: f64,
    /// The agents' update period; errors are scored once per tick.
    pub tick_s: f64,
    pub seed: u64,
    /// Seeds `seed, seed + 1, …` when the command line does not say.
    pub runs: u32,
    /// Particles of the centralized filter (default: `filter.particles`): per user with per-user
    /// resampling, whole tuples with joint; either way about one agent's filter's CPU per user.
    #[serde(default)]
    pub centralized_particles: Option<usize>,
    /// `"per-user"` (default) or `"joint"` (the paper's): see [`CentralResampling`].
    #[serde(default)]
    pub centralized_resampling: CentralResampling,
    /// Whole tuples of the reference mode (default: `filter.particles` per user, times 4).
    #[serde(default)]
    pub reference_particles: Option<usize>,
}

/// The true radio world, richer than the filter's log-distance model.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadioSection {
    /// Loss at 1 m; RSS = tx − loss_1m − 10·n·log10(d) − walls − body + shadowing.
    pub loss_at_1m_db: f64,
    pub exponent: f64,
    /// Shadowing common to both antennas of a reader, per beacon.
    pub shadowing_sigma_db: f64,
    /// Fast fading, independent per antenna.
    pub antenna_sigma_db: f64,
    pub wall_attenuation_db: f64,
    /// Extra loss when the user's body is between the tag and the reader held in front.
    pub body_attenuation_db: f64,
    pub sensitivity_dbm: f64,
    pub beacon_period_s: f64,
    /// Transmit level of the tags users wear.
    pub user_tag_tx_dbm: f64,
    /// Gudmundson's decorrelation distance of the shadowing: a link's shadowing is a Gaussian
    /// field over the reader's (and a worn tag's) position with correlation `exp(−Δ/d)`, the same
    /// for both directions of a link between two users. 0 (the default): independent per
    /// beacon.
    #[serde(default)]
    pub shadowing_decorrelation_m: f64,
    /// Coherence time of a temporally correlated shadowing component per link (people and
    /// doors moving around it), correlation `exp(−Δt/τ)`. 0 (the default): none. With both keys
    /// set, each component carries half of the shadowing's variance.
    #[serde(default)]
    pub shadowing_coherence_s: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EarthFieldSection {
    pub horizontal_ut: f64,
    /// Positive up (negative in the northern hemisphere).
    pub vertical_ut: f64,
    /// σ of the building's horizontal field disturbance (steel, wiring), per component.
    pub anomaly_ut: f64,
    /// Correlation length of that disturbance.
    pub anomaly_length_m: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorsSection {
    pub accel_hz: f64,
    pub mag_hz: f64,
    pub accel_noise_mps2: f64,
    pub mag_noise_ut: f64,
    /// σ of the phone's yaw sway around the walking direction.
    pub phone_sway_rad: f64,
}

/// The calibration walk: the users walk with its own seed, ground truth known.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationSection {
    pub seed: u64,
    pub duration_s: f64,
    /// Routes walked (looping) for the calibration, user i taking route `i mod n`; empty (the
    /// default): the users' own routes, i.e. the calibration walks the test routes.
    #[serde(default)]
    pub routes_m: Vec<Vec<P2>>,
    /// How many users walk the calibration (the first ones); default every user. A survey is
    /// walked by a few people, not by a crowd: with a crowd of N the walk's readings grow as N².
    #[serde(default)]
    pub walkers: Option<usize>,
}

/// How a walker's steps move the phone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GaitModel {
    /// The bounce satisfies Weinberg's formula for the step's true length with the walker's
    /// `gait_weinberg_k`: the filter's own model.
    #[default]
    Weinberg,
    /// An inverted pendulum (Zijlstra & Hof 1997): a step of length L lifts the centre of mass
    /// by `h = l − √(l² − L²/4)` (leg length l), and a sinusoidal bounce at the step's rate f
    /// swings the acceleration by `h·(2πf)²`.
    Pendulum,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorSection {
    pub tag: u32,
    pub position_m: P2,
    pub tx_dbm: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UserSection {
    pub id: u32,
    /// The tag this user wears.
    pub tag: u32,
    pub route_m: Vec<P2>,
    /// Walk the route again from its first point when it ends (the closing leg is checked too);
    /// otherwise the user stops at the last waypoint.
    #[serde(default = "yes")]
    pub loop_route: bool,
    pub speed_mps: f64,
    pub step_hz: f64,
    /// This walker's true Weinberg constant: sets how hard each step bounces.
    pub gait_weinberg_k: f64,
    /// Relative σ of each step's bounce around the Weinberg value (the model is not exact).
    pub gait_bounce_sigma: f64,
    pub phone_tilt_rad: f64,
    /// How far the phone points away from the walking direction (how it is held).
    #[serde(default)]
    pub phone_yaw_offset_rad: f64,
    pub hard_iron_ut: [f64; 3],
    /// Row-major; symmetric, as soft iron physically is.
    pub soft_iron: [[f64; 3]; 3],
    #[serde(default)]
    pub start_s: f64,
    /// Turning on the spot for this long before walking (a compass calibration gesture).
    #[serde(default)]
    pub initial_turn_s: f64,
    /// How the steps move the phone (default: Weinberg's formula).
    #[serde(default)]
    pub gait_model: GaitModel,
    /// Leg length of the pendulum gait.
    #[serde(default = "default_leg_length_m")]
    pub leg_length_m: f64,
    /// Mean distance walked between pauses (exponential); 0 (the default): never pauses.
    #[serde(default)]
    pub pause_every_m: f64,
    /// Mean length of a pause (exponential).
    #[serde(default)]
    pub pause_mean_s: f64,
}

fn default_leg_length_m() -> f64 {
    0.9
}

fn yes() -> bool {
    true
}

/// One clear line: `file:line: key `k`: what was expected`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}{}: {}{message}", line.map(|l| format!(":{l}")).unwrap_or_default(), key.as_ref().map(|k| format!("key `{k}`: ")).unwrap_or_default())]
pub struct ScenarioError {
    pub file: String,
    pub line: Option<usize>,
    pub key: Option<String>,
    pub message: String,
}

/// A path into the document, e.g. `users[2].route_m`.
#[derive(Debug, Clone, Copy)]
enum Seg<'a> {
    Key(&'a str),
    Index(usize),
}

fn path_string(path: &[Seg<'_>]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) if s.is_empty() => s.push_str(k),
            Seg::Key(k) => {
                s.push('.');
                s.push_str(k);
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

fn line_of_offset(text: &str, offset: usize) -> usize {
    text.as_bytes()[..offset.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// The line where the value at `path` starts (or its deepest existing parent).
fn line_of_path(text: &str, path: &[Seg<'_>]) -> Option<usize> {
    use toml::de::{DeTable, DeValue};
    let root = DeTable::parse(text).ok()?;
    let mut table = root.get_ref();
    let mut value: Option<&toml::Spanned<DeValue<'_>>> = None;
    let mut span = None;
    for seg in path {
        let next = match (seg, value.map(|v| v.get_ref())) {
            (Seg::Key(k), None) => table
                .iter()
                .find(|(key, _)| key.get_ref().as_ref() == *k)
                .map(|(_, v)| v),
            (Seg::Key(k), Some(DeValue::Table(t))) => {
                t.iter().find(|(key, _)| key.get_ref().as_ref() == *k).map(|(_, v)| v)
            }
            (Seg::Index(i), Some(DeValue::Array(a))) => a.get(*i),
            _ => None,
        };
        let Some(next) = next else { break };
        span = Some(next.span());
        if let DeValue::Table(t) = next.get_ref() {
            table = t;
        }
        value = Some(next);
    }
    span.map(|s| line_of_offset(text, s.start))
}

struct Checker<'a> {
    file: &'a str,
    text: &'a str,
}

/// The most ticks a run may have: 10 M, at 0.5 s ticks about 58 days of walking.
const MAX_TICKS: f64 = 1e7;
/// Seeds of one run: each is a whole simulation, so this is already days of CPU.
pub const MAX_RUNS: u32 = 1000;
/// Users of one scenario (the scalability experiments go to about a thousand).
const MAX_USERS: usize = 4096;
/// A user's speed: a sprint is about 10 m/s.
const MAX_SPEED_MPS: f64 = 10.0;

impl Checker<'_> {
    fn err(&self, path: &[Seg<'_>], message: impl Into<String>) -> ScenarioError {
        ScenarioError {
            file: self.file.to_string(),
            line: line_of_path(self.text, path),
            key: Some(path_string(path)),
            message: message.into(),
        }
    }

    fn positive(&self, path: &[Seg<'_>], v: f64) -> Result<(), ScenarioError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.err(path, format!("expected a positive finite number, got {v}")))
        }
    }

    fn non_negative(&self, path: &[Seg<'_>], v: f64) -> Result<(), ScenarioError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(self.err(path, format!("expected a finite number ≥ 0, got {v}")))
        }
    }

    fn finite(&self, path: &[Seg<'_>], v: &[f64]) -> Result<(), ScenarioError> {
        if v.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(self.err(path, format!("expected finite numbers, got {v:?}")))
        }
    }
}

impl Scenario {
    /// Reads and checks a scenario file.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        Scenario::load_sized(path, None)
    }

    /// Reads and checks a scenario file, its `[crowd]` sized so that the scenario has `users`
    /// users in all (the listed ones and the crowd's); `None`: as the file says.
    pub fn load_sized(path: &Path, users: Option<usize>) -> Result<Scenario, ScenarioError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError {
            file: file.clone(),
            line: None,
            key: None,
            message: format!("cannot read the scenario: {e}"),
        })?;
        Scenario::parse_sized(&file, &text, users)
    }

    pub fn parse(file: &str, text: &str) -> Result<Scenario, ScenarioError> {
        Scenario::parse_sized(file, text, None)
    }

    /// [`Scenario::parse`], with the crowd sized as in [`Scenario::load_sized`].
    pub fn parse_sized(file: &str, text: &str, users: Option<usize>) -> Result<Scenario, ScenarioError> {
        let scenario: Scenario = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| line_of_offset(text, s.start));
            // Rendered without the input, the error names the key path on its last line.
            let mut bare = e.clone();
            bare.set_input(None);
            let rendered = bare.to_string();
            let mut key = rendered
                .lines()
                .rev()
                .find_map(|l| l.strip_prefix("in `").and_then(|k| k.strip_suffix('`')))
                .map(str::to_string);
            // For an unknown key, name the key itself rather than the table holding it.
            if let Some(unknown) = e
                .message()
                .strip_prefix("unknown field `")
                .and_then(|m| m.split('`').next())
            {
                key = Some(key.map_or_else(|| unknown.to_string(), |k| format!("{k}.{unknown}")));
            }
            ScenarioError {
                file: file.to_string(),
                line,
                key,
                message: e.message().trim().replace('\n', " "),
            }
        })?;
        let mut scenario = scenario;
        let checker = Checker { file, text };
        if let Some(n) = users {
            let listed = scenario.users.len();
            let Some(crowd) = scenario.crowd.as_mut() else {
                return Err(ScenarioError {
                    file: file.to_string(),
                    line: None,
                    key: None,
                    message: format!("has no [crowd] section to make {n} users of"),
                });
            };
            if n <= listed {
                return Err(checker.err(
                    &[Seg::Key("crowd"), Seg::Key("users")],
                    format!("cannot make {n} users in all: {listed} are listed before the crowd"),
                ));
            }
            crowd.users = n - listed;
        }
        scenario.expand_crowd(&checker)?;
        scenario.check(&checker)?;
        Ok(scenario)
    }

    /// Adds the `[crowd]`'s users (see [`CrowdSection`]). A floor that does not load is left to
    /// [`Scenario::check`] to report.
    fn expand_crowd(&mut self, c: &Checker<'_>) -> Result<(), ScenarioError> {
        let Some(crowd) = self.crowd.clone() else {
            return Ok(());
        };
        let key = |k| [Seg::Key("crowd"), Seg::Key(k)];
        let room = MAX_USERS.saturating_sub(self.users.len());
        if crowd.users == 0 || crowd.users > room {
            return Err(c.err(
                &key("users"),
                format!(
                    "expected between 1 and {room} (at most {MAX_USERS} users in all), got {}",
                    crowd.users
                ),
            ));
        }
        if crowd.group_size == 0 {
            return Err(c.err(&key("group_size"), "expected at least 1"));
        }
        if crowd.legs < 2 {
            return Err(c.err(&key("legs"), format!("expected at least 2, got {}", crowd.legs)));
        }
        c.positive(&key("min_leg_m"), crowd.min_leg_m)?;
        c.non_negative(&key("start_gap_s"), crowd.start_gap_s)?;
        let (Some(template), Ok(map)) = (self.users.first().cloned(), self.floor.floor_map()) else {
            return Ok(());
        };
        let first_id = self.users.iter().map(|u| u.id).max().unwrap_or(0) + 1;
        let listed_tags = self
            .users
            .iter()
            .map(|u| u.tag)
            .chain(self.anchors.iter().map(|a| a.tag));
        let first_tag = listed_tags.max().unwrap_or(0) + 1;
        for g in 0..crowd.users.div_ceil(crowd.group_size) {
            let mut rng = coloc_filter::stream(crowd.seed, "crowd-route", g as u64);
            let route = draw_route(&map, crowd.legs, crowd.min_leg_m, &mut rng).ok_or_else(|| {
                c.err(
                    &[Seg::Key("crowd")],
                    format!(
                        "could not draw group {g}'s route of {} legs, each at least {} m and crossing no wall, in {ROUTE_TRIES} tries (fewer or shorter legs?)",
                        crowd.legs, crowd.min_leg_m
                    ),
                )
            })?;
            let members = crowd.group_size.min(crowd.users - g * crowd.group_size);
            for j in 0..members {
                let i = (g * crowd.group_size + j) as u32;
                self.users.push(UserSection {
                    id: first_id + i,
                    tag: first_tag + i,
                    route_m: route.clone(),
                    loop_route: true,
                    start_s: template.start_s + j as f64 * crowd.start_gap_s,
                    ..template.clone()
                });
            }
        }
        Ok(())
    }

    /// All walls: the segments plus the polylines' legs.
    pub fn walls_m(&self) -> Vec<[P2; 2]> {
        self.floor.all_walls_m()
    }

    /// Whole tuples of the reference mode: `run.reference_particles`, or four times the
    /// particles of every user's own filter.
    pub fn reference_particles(&self) -> usize {
        self.run
            .reference_particles
            .unwrap_or(4 * self.filter.particles * self.users.len())
    }

    /// Every anchor's tag and position, m.
    pub fn anchor_positions(&self) -> Vec<(TagId, P2)> {
        self.anchors.iter().map(|a| (TagId(a.tag), a.position_m)).collect()
    }

    pub fn floor_map(&self) -> Result<FloorMap, MapError> {
        self.floor.floor_map()
    }

    fn check(&self, c: &Checker<'_>) -> Result<(), ScenarioError> {
        self.check_sections(c)?;
        let map = self.check_floor(c)?;
        let mut tags = self.check_anchors(c, &map)?;
        self.check_calibration_routes(c, &map)?;
        if self.users.is_empty() || self.users.len() > MAX_USERS {
            return Err(c.err(
                &[Seg::Key("users")],
                format!(
                    "expected between 1 and {MAX_USERS} [[users]] entries, got {}",
                    self.users.len()
                ),
            ));
        }
        let mut ids = std::collections::BTreeSet::new();
        for (i, u) in self.users.iter().enumerate() {
            self.check_user(c, &map, i, u, &mut ids, &mut tags)?;
        }
        coloc_filter::validate_filter(&self.filter).map_err(|e| match e {
            ConfigError::Bad { key, expected, value } => {
                let key = key.strip_prefix("step_detector.").map_or_else(
                    || vec![Seg::Key("filter"), Seg::Key(key)],
                    |k| vec![Seg::Key("filter"), Seg::Key("step_detector"), Seg::Key(k)],
                );
                c.err(&key, format!("expected {expected}, got {value}"))
            }
            ConfigError::Model { .. } => c.err(&[Seg::Key("filter")], e.to_string()),
        })
    }

    /// `[run]`, `[calibration]`, `[radio]`, `[earth_field]`, `[sensors]`.
    fn check_sections(&self, c: &Checker<'_>) -> Result<(), ScenarioError> {
        use Seg::Key;
        let run = |k| [Key("run"), Key(k)];
        c.positive(&run("duration_s"), self.run.duration_s)?;
        c.positive(&run("tick_s"), self.run.tick_s)?;
        if self.run.tick_s > self.run.duration_s {
            return Err(c.err(&run("tick_s"), "expected a tick no longer than run.duration_s"));
        }
        // Every tick of every user is kept for scoring: a bound instead of an endless run.
        if self.run.duration_s / self.run.tick_s > MAX_TICKS {
            return Err(c.err(
                &run("duration_s"),
                format!("expected at most {MAX_TICKS:.0} ticks (run.duration_s / run.tick_s)"),
            ));
        }
        if !(1..=MAX_RUNS).contains(&self.run.runs) {
            return Err(c.err(&run("runs"), format!("expected between 1 and {MAX_RUNS} runs")));
        }
        for (k, n) in [
            ("centralized_particles", self.run.centralized_particles),
            ("reference_particles", self.run.reference_particles),
        ] {
            if n.is_some_and(|n| !(1..=MAX_PARTICLES).contains(&n)) {
                return Err(c.err(&run(k), format!("expected between 1 and {MAX_PARTICLES} particles")));
            }
        }
        c.positive(&[Key("calibration"), Key("duration_s")], self.calibration.duration_s)?;
        if self.calibration.walkers.is_some_and(|n| n < 2) {
            // Two walkers at least: the peer model is fitted on their readings of each other.
            return Err(c.err(&[Key("calibration"), Key("walkers")], "expected at least 2"));
        }
        let radio = |k| [Key("radio"), Key(k)];
        for (k, v) in [
            ("loss_at_1m_db", self.radio.loss_at_1m_db),
            ("sensitivity_dbm", self.radio.sensitivity_dbm),
            ("user_tag_tx_dbm", self.radio.user_tag_tx_dbm),
        ] {
            c.finite(&radio(k), &[v])?;
        }
        c.positive(&radio("exponent"), self.radio.exponent)?;
        c.positive(&radio("beacon_period_s"), self.radio.beacon_period_s)?;
        c.non_negative(
            &radio("shadowing_decorrelation_m"),
            self.radio.shadowing_decorrelation_m,
        )?;
        c.non_negative(&radio("shadowing_coherence_s"), self.radio.shadowing_coherence_s)?;
        for (k, v) in [
            ("shadowing_sigma_db", self.radio.shadowing_sigma_db),
            ("antenna_sigma_db", self.radio.antenna_sigma_db),
            ("wall_attenuation_db", self.radio.wall_attenuation_db),
            ("body_attenuation_db", self.radio.body_attenuation_db),
        ] {
            c.non_negative(&radio(k), v)?;
        }
        c.positive(
            &[Key("earth_field"), Key("horizontal_ut")],
            self.earth_field.horizontal_ut,
        )?;
        c.finite(
            &[Key("earth_field"), Key("vertical_ut")],
            &[self.earth_field.vertical_ut],
        )?;
        let sensors = |k| [Key("sensors"), Key(k)];
        c.positive(&sensors("accel_hz"), self.sensors.accel_hz)?;
        c.positive(&sensors("mag_hz"), self.sensors.mag_hz)?;
        c.non_negative(&sensors("accel_noise_mps2"), self.sensors.accel_noise_mps2)?;
        c.non_negative(&sensors("mag_noise_ut"), self.sensors.mag_noise_ut)?;
        c.non_negative(&sensors("phone_sway_rad"), self.sensors.phone_sway_rad)
    }

    /// `[floor]`: the map it builds.
    fn check_floor(&self, c: &Checker<'_>) -> Result<FloorMap, ScenarioError> {
        use Seg::{Index, Key};
        c.finite(
            &[Key("floor"), Key("magnetic_north_rad")],
            &[self.floor.magnetic_north_rad],
        )?;
        let map = self.floor_map().map_err(|e| match e {
            MapError::BadWall { index } if index < self.floor.walls_m.len() => {
                c.err(&[Key("floor"), Key("walls_m"), Index(index)], e.to_string())
            }
            MapError::BadWall { .. } => c.err(
                &[Key("floor"), Key("polylines_m")],
                "a polyline has a non-finite or zero-length leg",
            ),
            _ => c.err(&[Key("floor"), Key("bounds_m")], e.to_string()),
        })?;
        for (i, line) in self.floor.polylines_m.iter().enumerate() {
            if line.len() < 2 {
                return Err(c.err(
                    &[Key("floor"), Key("polylines_m"), Index(i)],
                    "expected a polyline of at least 2 points",
                ));
            }
        }
        Ok(map)
    }

    /// `[[anchors]]`: their tags.
    fn check_anchors(&self, c: &Checker<'_>, map: &FloorMap) -> Result<std::collections::BTreeSet<u32>, ScenarioError> {
        use Seg::{Index, Key};
        let mut tags = std::collections::BTreeSet::new();
        for (i, a) in self.anchors.iter().enumerate() {
            let at = |k| [Key("anchors"), Index(i), Key(k)];
            if !tags.insert(a.tag) {
                return Err(c.err(&at("tag"), format!("tag {} is used twice", a.tag)));
            }
            c.finite(&at("position_m"), &a.position_m)?;
            if !map.contains(a.position_m) {
                return Err(c.err(
                    &at("position_m"),
                    format!("expected a point inside floor.bounds_m, got {:?}", a.position_m),
                ));
            }
            c.finite(&at("tx_dbm"), &[a.tx_dbm])?;
        }
        Ok(tags)
    }

    /// User `i`: its ids and tags must be new (`ids`, `tags` collect them), its gait and phone
    /// physical, its route inside the floor and through the doors.
    fn check_user(
        &self,
        c: &Checker<'_>,
        map: &FloorMap,
        i: usize,
        u: &UserSection,
        ids: &mut std::collections::BTreeSet<u32>,
        tags: &mut std::collections::BTreeSet<u32>,
    ) -> Result<(), ScenarioError> {
        use Seg::{Index, Key};
        let at = |k| [Key("users"), Index(i), Key(k)];
        if !ids.insert(u.id) {
            return Err(c.err(&at("id"), format!("user id {} is used twice", u.id)));
        }
        if !tags.insert(u.tag) {
            return Err(c.err(
                &at("tag"),
                format!("tag {} is already used by an anchor or another user", u.tag),
            ));
        }
        c.positive(&at("speed_mps"), u.speed_mps)?;
        if u.speed_mps > MAX_SPEED_MPS {
            return Err(c.err(
                &at("speed_mps"),
                format!("expected at most {MAX_SPEED_MPS} m/s (a sprint), got {}", u.speed_mps),
            ));
        }
        c.positive(&at("step_hz"), u.step_hz)?;
        c.positive(&at("gait_weinberg_k"), u.gait_weinberg_k)?;
        c.non_negative(&at("gait_bounce_sigma"), u.gait_bounce_sigma)?;
        c.positive(&at("leg_length_m"), u.leg_length_m)?;
        c.non_negative(&at("pause_every_m"), u.pause_every_m)?;
        c.non_negative(&at("pause_mean_s"), u.pause_mean_s)?;
        if u.pause_every_m > 0.0 && u.pause_mean_s <= 0.0 {
            return Err(c.err(
                &at("pause_mean_s"),
                "expected a positive pause length with pause_every_m",
            ));
        }
        if u.gait_model == GaitModel::Pendulum && 2.0 * u.leg_length_m <= u.speed_mps / u.step_hz * 1.3 {
            return Err(c.err(&at("leg_length_m"), "expected legs longer than half the longest step"));
        }
        c.finite(&at("phone_yaw_offset_rad"), &[u.phone_yaw_offset_rad])?;
        c.non_negative(&at("start_s"), u.start_s)?;
        c.non_negative(&at("initial_turn_s"), u.initial_turn_s)?;
        if u.start_s + u.initial_turn_s >= self.run.duration_s {
            return Err(c.err(
                &at("start_s"),
                "expected the user to start walking before run.duration_s",
            ));
        }
        if !(u.phone_tilt_rad.is_finite() && u.phone_tilt_rad.abs() < 1.3) {
            return Err(c.err(
                &at("phone_tilt_rad"),
                format!(
                    "expected |tilt| < 1.3 rad (a phone held up to 75° from flat), got {}",
                    u.phone_tilt_rad
                ),
            ));
        }
        c.finite(&at("hard_iron_ut"), &u.hard_iron_ut)?;
        let s = u.soft_iron;
        c.finite(&at("soft_iron"), &s.concat())?;
        let symmetric = (0..3).all(|r| (0..3).all(|k| (s[r][k] - s[k][r]).abs() < 1e-9));
        let det = nalgebra::Matrix3::from_fn(|r, k| s[r][k]).determinant();
        if !symmetric || det.abs() < 1e-3 {
            return Err(c.err(&at("soft_iron"), "expected a symmetric, invertible 3×3 matrix"));
        }
        if u.route_m.len() < 2 {
            return Err(c.err(&at("route_m"), "expected a route of at least 2 waypoints"));
        }
        Self::check_route(c, map, i, u)
    }

    /// User `i`'s route: inside the floor, never through a wall.
    fn check_route(c: &Checker<'_>, map: &FloorMap, i: usize, u: &UserSection) -> Result<(), ScenarioError> {
        Self::check_path(
            c,
            map,
            &[Seg::Key("users"), Seg::Index(i), Seg::Key("route_m")],
            &u.route_m,
            u.loop_route,
        )
    }

    /// A route at `at` (a key path): inside the floor, legs never through a wall (the closing
    /// leg too when it loops).
    fn check_path(
        c: &Checker<'_>,
        map: &FloorMap,
        at: &[Seg<'_>],
        route: &[P2],
        looped: bool,
    ) -> Result<(), ScenarioError> {
        let here = |k: usize| [at, &[Seg::Index(k)]].concat();
        for (k, p) in route.iter().enumerate() {
            c.finite(&here(k), p)?;
            if !map.contains(*p) {
                return Err(c.err(
                    &here(k),
                    format!("expected a waypoint inside floor.bounds_m, got {p:?}"),
                ));
            }
        }
        let legs = route.len() - usize::from(!looped);
        for k in 0..legs {
            let (a, b) = (route[k], route[(k + 1) % route.len()]);
            if a == b {
                return Err(c.err(&here(k), "expected consecutive waypoints to differ"));
            }
            if let Some(w) = map.walls_m().iter().position(|w| segments_intersect(a, b, w[0], w[1])) {
                return Err(c.err(
                    &here(k),
                    format!(
                        "the leg {a:?} → {b:?} goes through wall {w} {:?}; routes must use the doors",
                        map.walls_m()[w]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `[calibration] routes_m`: routes like the users', looping.
    fn check_calibration_routes(&self, c: &Checker<'_>, map: &FloorMap) -> Result<(), ScenarioError> {
        for (i, route) in self.calibration.routes_m.iter().enumerate() {
            let at = [Seg::Key("calibration"), Seg::Key("routes_m"), Seg::Index(i)];
            if route.len() < 2 {
                return Err(c.err(&at, "expected a route of at least 2 waypoints"));
            }
            Self::check_path(c, map, &at, route, true)?;
        }
        Ok(())
    }

    /// The scenario the calibration walk simulates: the users on `[calibration] routes_m` when
    /// it has any (looping), else on their own routes; only the first `[calibration] walkers`
    /// of them when given.
    pub fn for_calibration(&self) -> Scenario {
        let mut sc = self.clone();
        if let Some(n) = self.calibration.walkers {
            sc.users.truncate(n);
        }
        let routes = &self.calibration.routes_m;
        if !routes.is_empty() {
            for (i, u) in sc.users.iter_mut().enumerate() {
                u.route_m = routes[i % routes.len()].clone();
                u.loop_route = true;
            }
        }
        sc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"name = "t"
[run]
duration_s = 60.0
tick_s = 0.5
seed = 1
runs = 1
[floor]
bounds_m = [0.0, 0.0, 20.0, 10.0]
walls_m = [[[10.0, 0.0], [10.0, 8.0]]]
magnetic_north_rad = 1.5708
[radio]
loss_at_1m_db = 40.0
exponent = 2.0
shadowing_sigma_db = 4.0
antenna_sigma_db = 1.0
wall_attenuation_db = 3.0
body_attenuation_db = 5.0
sensitivity_dbm = -95.0
beacon_period_s = 1.0
user_tag_tx_dbm = 0.0
[earth_field]
horizontal_ut = 22.0
vertical_ut = -40.0
anomaly_ut = 2.0
anomaly_length_m = 3.0
[sensors]
accel_hz = 50.0
mag_hz = 50.0
accel_noise_mps2 = 0.3
mag_noise_ut = 0.5
phone_sway_rad = 0.05
[calibration]
seed = 99
duration_s = 30.0
[[anchors]]
tag = 1
position_m = [1.0, 1.0]
tx_dbm = 0.0
[[users]]
id = 1
tag = 101
route_m = [[2.0, 9.0], [18.0, 9.0]]
loop_route = true
speed_mps = 1.2
step_hz = 1.8
gait_weinberg_k = 0.45
gait_bounce_sigma = 0.1
phone_tilt_rad = 0.5
hard_iron_ut = [5.0, -3.0, 1.0]
soft_iron = [[1.1, 0.05, 0.0], [0.05, 0.9, 0.0], [0.0, 0.0, 1.0]]
"#;

    fn parse_err(text: &str) -> ScenarioError {
        Scenario::parse("x.toml", text).expect_err("must fail")
    }

    #[test]
    fn minimal_scenario_loads() {
        let s = Scenario::parse("x.toml", MINIMAL).expect("valid");
        assert_eq!(s.users.len(), 1);
        assert_eq!(s.filter, FilterConfig::default());
    }

    #[test]
    fn unknown_key_names_line_and_key() {
        let e = parse_err(&MINIMAL.replace("speed_mps = 1.2", "speed_mps = 1.2\nspeed = 3.0"));
        assert_eq!(e.line, Some(45), "{e}");
        assert!(e.message.contains("unknown field `speed`"), "{e}");
        assert_eq!(e.key.as_deref(), Some("users.speed"), "{e}");
    }

    #[test]
    fn wrong_type_names_the_key() {
        let e = parse_err(&MINIMAL.replace("tick_s = 0.5", "tick_s = \"fast\""));
        assert_eq!(e.line, Some(4), "{e}");
        assert_eq!(e.key.as_deref(), Some("run.tick_s"), "{e}");
    }

    #[test]
    fn the_centralized_resampling_is_per_user_unless_named() {
        let s = Scenario::parse("x.toml", MINIMAL).expect("valid");
        assert_eq!(s.run.centralized_resampling, CentralResampling::PerUser);
        let joint = MINIMAL.replace("tick_s = 0.5", "tick_s = 0.5\ncentralized_resampling = \"joint\"");
        let s = Scenario::parse("x.toml", &joint).expect("valid");
        assert_eq!(s.run.centralized_resampling, CentralResampling::Joint);
        let e = parse_err(&joint.replace("\"joint\"", "\"tuples\""));
        assert_eq!(e.key.as_deref(), Some("run.centralized_resampling"), "{e}");
        assert!(e.message.contains("expected `per-user` or `joint`"), "{e}");
    }

    #[test]
    fn semantic_errors_point_at_the_value() {
        let e = parse_err(&MINIMAL.replace("speed_mps = 1.2", "speed_mps = -1.2"));
        assert_eq!(
            e.to_string(),
            "x.toml:44: key `users[0].speed_mps`: expected a positive finite number, got -1.2"
        );
        let e = parse_err(&MINIMAL.replace("[[2.0, 9.0], [18.0, 9.0]]", "[[2.0, 5.0], [18.0, 5.0]]"));
        assert_eq!(e.line, Some(42), "{e}");
        assert!(e.message.contains("goes through wall 0"), "{e}");
        let e = parse_err(&MINIMAL.replace("[calibration]\n", "[calibration]\nwalkers = 1\n"));
        assert!(
            e.to_string().contains("key `calibration.walkers`: expected at least 2"),
            "{e}"
        );
    }

    fn with_crowd(crowd: &str) -> String {
        format!("{MINIMAL}[crowd]\n{crowd}\n")
    }

    #[test]
    fn a_crowd_adds_groups_that_walk_one_clear_closed_route_each() {
        let s = Scenario::parse(
            "x.toml",
            &with_crowd("users = 7\ngroup_size = 3\nlegs = 4\nmin_leg_m = 3.0\nseed = 1"),
        )
        .expect("valid");
        assert_eq!(s.users.len(), 8);
        let generated = &s.users[1..];
        let ids: Vec<u32> = generated.iter().map(|u| u.id).collect();
        assert_eq!(ids, (2..=8).collect::<Vec<u32>>());
        assert!(generated.iter().all(|u| u.tag > 101), "tags after the listed ones");
        let map = s.floor_map().expect("map");
        for (g, group) in generated.chunks(3).enumerate() {
            assert!(
                group.iter().all(|u| u.route_m == group[0].route_m),
                "group {g} walks one route"
            );
            let starts: Vec<f64> = group.iter().map(|u| u.start_s).collect();
            assert_eq!(starts, [0.0, 1.5, 3.0][..group.len()]);
            let r = &group[0].route_m;
            assert_eq!(r.len(), 4);
            for k in 0..r.len() {
                let (a, b) = (r[k], r[(k + 1) % r.len()]);
                assert!(map.line_of_sight(a, b), "group {g} leg {k} crosses a wall");
                assert!(coloc_filter::dist_m(a, b) >= 3.0, "group {g} leg {k} is short");
            }
        }
        assert_ne!(
            generated[0].route_m, generated[3].route_m,
            "groups walk their own routes"
        );
        assert_eq!(generated[6].route_m.len(), 4, "the last group holds the remainder");
    }

    /// Every scenario shipped in `scenarios/` loads, its crowd (if any) drawn.
    #[test]
    fn every_shipped_scenario_loads() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios");
        let mut loaded = 0;
        for entry in std::fs::read_dir(dir).expect("scenarios/") {
            let path = entry.expect("an entry").path();
            if path.extension().is_some_and(|e| e == "toml") {
                let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
                assert!(!s.users.is_empty() && !s.anchors.is_empty(), "{}", path.display());
                loaded += 1;
            }
        }
        assert!(loaded >= 6, "{loaded} scenarios");
        let mall = Scenario::load(Path::new(&format!("{dir}/mall.toml"))).expect("mall");
        assert_eq!((mall.users.len(), mall.anchors.len()), (64, 49));
        let [x0, y0, x1, y1] = mall.floor.bounds_m;
        assert!((x1 - x0) * (y1 - y0) >= 20_000.0);
    }

    /// `coloc-sim scale` sizes one file's crowd to each N of its sweep; the groups already drawn
    /// for a smaller N stay as they were.
    #[test]
    fn a_crowd_is_sized_to_a_total_number_of_users() {
        let text = with_crowd("users = 3\ngroup_size = 2\nlegs = 4\nmin_leg_m = 3.0\nseed = 1");
        let as_written = Scenario::parse("x.toml", &text).expect("valid");
        assert_eq!(as_written.users.len(), 4);
        let big = Scenario::parse_sized("x.toml", &text, Some(9)).expect("valid");
        assert_eq!(big.users.len(), 9);
        assert_eq!(big.users[1].route_m, as_written.users[1].route_m);
        let e = Scenario::parse_sized("x.toml", &text, Some(1)).expect_err("too few");
        assert!(e.message.contains("1 are listed before the crowd"), "{e}");
        let e = Scenario::parse_sized("x.toml", MINIMAL, Some(9)).expect_err("no crowd");
        assert!(e.message.contains("no [crowd] section"), "{e}");
    }

    #[test]
    fn a_crowd_is_drawn_from_its_seed_alone() {
        let routes = |seed: u64| -> Vec<Vec<P2>> {
            let text = with_crowd(&format!("users = 4\ngroup_size = 2\nseed = {seed}"));
            let s = Scenario::parse("x.toml", &text).expect("valid");
            s.users.iter().map(|u| u.route_m.clone()).collect()
        };
        assert_eq!(routes(3), routes(3));
        assert_ne!(routes(3), routes(4));
    }

    #[test]
    fn a_crowd_that_cannot_be_made_is_refused_naming_the_key() {
        for (crowd, key, says) in [
            (
                "users = 0\ngroup_size = 2\nseed = 1",
                "crowd.users",
                "expected between 1 and 4095",
            ),
            ("users = 4\ngroup_size = 0\nseed = 1", "crowd.group_size", "at least 1"),
            (
                "users = 4\ngroup_size = 2\nlegs = 1\nseed = 1",
                "crowd.legs",
                "at least 2",
            ),
            (
                "users = 4\ngroup_size = 2\nmin_leg_m = 100.0\nseed = 1",
                "crowd",
                "could not draw group 0's route",
            ),
        ] {
            let e = parse_err(&with_crowd(crowd));
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.message.contains(says), "{e}");
            assert!(e.line.is_some(), "{e}");
        }
    }
}
