//! [`Site`]: what a deployment knows about a building, shared by every agent of the site — the
//! floor, the anchors, the calibrated radio, the filter settings, the users and their tags —
//! as a TOML file. `coloc-sim run --export-logs DIR` writes one for a scenario (`DIR/site.toml`,
//! the radio fitted on its calibration walk); `coloc-sim eval getsensordata SITE LOGS…` reads it.
//!
//! ```toml
//! name = "small"
//! tick_s = 0.5                       # the agents' update period
//! # wgs84_origin_deg = [40.31, -3.48] # where x = y = 0 is, if POSI lines are latitude/longitude
//!
//! [floor]                            # the scenario format: bounds, walls, polylines, north
//! bounds_m = [0.0, 0.0, 20.0, 10.0]
//! polylines_m = [[[0.0, 0.0], [20.0, 0.0], [20.0, 10.0]]]
//! magnetic_north_rad = 1.5708
//!
//! # floor_geojson = "geojson_map.json" # walls from a GeoJSON plan too (relative to this file)
//!
//! [radio]                            # log-distance models, as `calibrate` fits them
//! anchor = { p0_dbm = -45.1, exponent = 2.2, sigma_db = 5.4 }
//! peer = { p0_dbm = -53.0, exponent = 2.3, sigma_db = 6.1 }   # optional: no cooperation without
//! floor_dbm = -90.0                  # optional: the weakest reading the readers report
//!
//! [filter]                           # optional, the scenario's [filter]
//! particles = 500
//!
//! [[anchors]]
//! tag = 1
//! position_m = [2.0, 2.0]
//!
//! [[users]]                          # optional: who wears which tag (cooperation needs it)
//! id = 1
//! tag = 101
//!
//! [zenoh]                            # optional; coloc-agent's --zenoh-* options win
//! connect = ["tcp/127.0.0.1:7447"]
//! # mode = "client"                  # no listener; through the routers in `connect`
//! # multicast_scouting = true        # off unless set
//! # listen = ["tcp/0.0.0.0:0"]; config_file = "zenoh.json5" (relative to this file)
//! ```

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use coloc_filter::{
    AgentConfig, Cooperation, FLOOR_CELL_M, FilterConfig, FloorMap, FloorSpec, PathLossModel, Variant, validate_filter,
};
use coloc_transport::ZenohMode;
use coloc_types::{P2, TagId, UserId};

use crate::floor_plan::{LocalFrame, parse_floor_geojson};
use crate::spec::AnchorSpec;

/// The site's calibrated radio.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteRadio {
    /// Anchor tag → a user's reader.
    pub anchor: PathLossModel,
    /// A user's tag → another user's reader (a body at both ends); absent: no cooperation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peer: Option<PathLossModel>,
    /// The weakest reading the readers report, dBm (censoring); absent: not modelled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor_dbm: Option<f64>,
}

/// How the site's agents reach each other over zenoh (command-line options win).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteZenoh {
    /// `"peer"` (the default: each agent listens, and links to the peers gossip tells it of)
    /// or `"client"` (agents open no listener and reach each other through the site's routers
    /// in `connect`, `coloc-sim router`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<ZenohMode>,
    /// Discover peers by multicast on the local network (off unless the site turns it on).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub multicast_scouting: bool,
    /// Endpoints to connect to, e.g. a site router `tls/198.51.100.1:7447`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub connect: Vec<String>,
    /// Endpoints to listen on (empty: an ephemeral loopback port; a client listens on nothing).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub listen: Vec<String>,
    /// A zenoh JSON5 config file, relative to the site file (TLS, interfaces; multicast
    /// scouting stays off unless it turns it on).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config_file: Option<PathBuf>,
}

/// A user of the site and the tag they wear.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteUser {
    pub id: UserId,
    pub tag: TagId,
}

/// A site file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Site {
    pub name: String,
    /// The agents' update period, s.
    pub tick_s: f64,
    /// Latitude and longitude (degrees) of the floor frame's origin, x pointing east and y
    /// north: set it when ground truth comes as WGS-84; absent: POSI lines hold floor metres
    /// (y in the Latitude field, x in the Longitude field, as coloc writes them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wgs84_origin_deg: Option<[f64; 2]>,
    pub floor: FloorSpec,
    /// A GeoJSON floor plan (the xyz10 format), relative to the site file: its outline's and
    /// shops' edges are walls besides `[floor]`'s, projected into the frame at
    /// `wgs84_origin_deg` (without one, at the plan's south-west corner).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor_geojson: Option<PathBuf>,
    /// The walls read from `floor_geojson` on load.
    #[serde(skip)]
    pub geojson_walls_m: Vec<[P2; 2]>,
    pub radio: SiteRadio,
    #[serde(default)]
    pub filter: FilterConfig,
    pub anchors: Vec<AnchorSpec>,
    #[serde(default)]
    pub users: Vec<SiteUser>,
    #[serde(default, skip_serializing_if = "is_default")]
    pub zenoh: SiteZenoh,
}

fn is_default(z: &SiteZenoh) -> bool {
    *z == SiteZenoh::default()
}

/// A site file that cannot be used: one line naming the file, the line when known, and what
/// was expected.
#[derive(Debug, Error, PartialEq)]
#[error("{file}{}: {message}", .line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct SiteError {
    pub file: String,
    pub line: Option<usize>,
    pub message: String,
}

impl Site {
    /// Reads and checks a site file.
    pub fn load(path: &Path) -> Result<Site, SiteError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SiteError {
            file: file.clone(),
            line: None,
            message: format!("cannot read the site file: {e}"),
        })?;
        let mut site = Self::parse(&file, &text)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        if let Some(rel) = &site.zenoh.config_file {
            site.zenoh.config_file = Some(dir.join(rel));
        }
        if let Some(rel) = &site.floor_geojson {
            let plan_path = dir.join(rel);
            let plan_file = plan_path.display().to_string();
            let err = |line, message: String| SiteError {
                file: plan_file.clone(),
                line,
                message,
            };
            let text = std::fs::read_to_string(&plan_path)
                .map_err(|e| err(None, format!("cannot read the floor_geojson of {file}: {e}")))?;
            let frame = site.wgs84_origin_deg.map(|[lat, lon]| LocalFrame::at(lat, lon));
            let plan = parse_floor_geojson(&text, frame).map_err(|e| err(e.line, e.message))?;
            site.geojson_walls_m = plan.walls_m;
            site.check().map_err(|message| SiteError {
                file,
                line: None,
                message,
            })?;
        }
        Ok(site)
    }

    /// Parses and checks the text of a site file named `file`.
    pub fn parse(file: &str, text: &str) -> Result<Site, SiteError> {
        let err = |line, message: String| SiteError {
            file: file.to_string(),
            line,
            message,
        };
        let site: Site = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| {
                text.as_bytes()[..s.start.min(text.len())]
                    .iter()
                    .filter(|&&b| b == b'\n')
                    .count()
                    + 1
            });
            err(line, e.message().trim().replace('\n', " "))
        })?;
        site.check().map_err(|m| err(None, m))?;
        Ok(site)
    }

    /// The site as TOML text ([`Site::parse`] gives it back).
    pub fn to_toml(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    fn check(&self) -> Result<(), String> {
        if !(self.tick_s.is_finite() && self.tick_s > 0.0) {
            return Err(format!(
                "tick_s must be a positive number of seconds, got {}",
                self.tick_s
            ));
        }
        if let Some([lat, lon]) = self.wgs84_origin_deg
            && !(lat.is_finite() && lon.is_finite() && lat.abs() < 90.0 && lon.abs() <= 180.0)
        {
            return Err(format!(
                "wgs84_origin_deg must be [latitude, longitude] in degrees, got [{lat}, {lon}]"
            ));
        }
        self.build_map().map_err(|e| format!("[floor]: {e}"))?;
        validate_filter(&self.filter).map_err(|e| format!("[filter]: {e}"))?;
        let models = [("anchor", Some(self.radio.anchor)), ("peer", self.radio.peer)];
        for (what, m) in models {
            if let Some(m) = m
                && !(m.p0_dbm.is_finite() && m.exponent.is_finite() && m.exponent > 0.0 && m.sigma_db > 0.0)
            {
                return Err(format!(
                    "radio.{what} needs a finite p0_dbm, a positive exponent and a positive sigma_db, got {m:?}"
                ));
            }
        }
        if self.anchors.is_empty() {
            return Err("the site lists no [[anchors]]".to_string());
        }
        if self.zenoh.mode == Some(ZenohMode::Router) {
            return Err(
                "zenoh.mode: an agent is a \"peer\" or a \"client\"; the site's router is `coloc-sim router`"
                    .to_string(),
            );
        }
        let [x0, y0, x1, y1] = self.floor.bounds_m;
        let mut tags = HashSet::new();
        for a in &self.anchors {
            let [x, y] = a.position_m;
            if !(x >= x0 && x <= x1 && y >= y0 && y <= y1) {
                return Err(format!(
                    "anchor {} at {:?} is outside floor.bounds_m",
                    a.tag.0, a.position_m
                ));
            }
            if !tags.insert(a.tag) {
                return Err(format!("tag {} is listed twice", a.tag.0));
            }
        }
        let mut ids = HashSet::new();
        for u in &self.users {
            if !ids.insert(u.id) {
                return Err(format!("user {} is listed twice", u.id.0));
            }
            if !tags.insert(u.tag) {
                return Err(format!("tag {} (user {}) is listed twice", u.tag.0, u.id.0));
            }
        }
        Ok(())
    }

    fn build_map(&self) -> Result<FloorMap, coloc_filter::MapError> {
        FloorMap::new(self.walls_m(), self.floor.bounds_m, FLOOR_CELL_M)
    }

    /// The map the site's agents walk on: `[floor]`'s walls and the GeoJSON plan's (checked on
    /// load; an error only for a `Site` changed since).
    pub fn floor_map(&self) -> Result<Arc<FloorMap>, coloc_filter::MapError> {
        self.build_map().map(Arc::new)
    }

    /// Every wall of the site.
    pub fn walls_m(&self) -> Vec<[P2; 2]> {
        let mut walls = self.floor.all_walls_m();
        walls.extend_from_slice(&self.geojson_walls_m);
        walls
    }

    /// The site's user `id`, if listed.
    pub fn user(&self, id: UserId) -> Option<&SiteUser> {
        self.users.iter().find(|u| u.id == id)
    }

    /// The name of the frame the site's positions are in, as estimates give it: `<name>/floor`,
    /// metres (x east and y north of `wgs84_origin_deg` when the site has one).
    pub fn frame_id(&self) -> String {
        format!("{}/floor", self.name)
    }

    /// Whether agents of this site can cooperate: a peer radio model and the users' tags.
    pub fn can_cooperate(&self) -> bool {
        self.radio.peer.is_some() && self.users.len() >= 2
    }

    /// The configuration of `user`'s agent; cooperating when `cooperate` (and the site
    /// [can](Site::can_cooperate)): its summaries name the tag the site lists for it, and it
    /// fuses any peer whose summaries name the tag it hears.
    pub fn agent_config(
        &self,
        map: &Arc<FloorMap>,
        user: UserId,
        variant: Variant,
        cooperate: bool,
        seed: u64,
    ) -> AgentConfig {
        let cooperation = match self.radio.peer {
            Some(path_loss) if cooperate => Some(Cooperation {
                path_loss,
                tags: self.user(user).map(|u| u.tag).into_iter().collect(),
            }),
            _ => None,
        };
        AgentConfig {
            user,
            variant,
            filter: self.filter.clone(),
            path_loss: self.radio.anchor,
            anchors: self.anchors.iter().map(|a| (a.tag, a.position_m)).collect(),
            map: Arc::clone(map),
            magnetic_north_map_rad: self.floor.magnetic_north_rad,
            seed,
            cooperation,
            ranging: None,
            rss_floor_dbm: self.radio.floor_dbm,
        }
    }

    /// A POSI point `(latitude field, longitude field)` in floor metres: as written when the
    /// site has no WGS-84 origin, else projected on the tangent plane at the origin (x east,
    /// y north; well under a centimetre of error across a building).
    pub fn posi_to_floor_m(&self, latitude: f64, longitude: f64) -> [f64; 2] {
        match self.wgs84_origin_deg {
            None => [longitude, latitude],
            Some([lat0, lon0]) => LocalFrame::at(lat0, lon0).to_m(latitude, longitude),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SITE: &str = r#"
name = "t"
tick_s = 0.5
[floor]
bounds_m = [0.0, 0.0, 20.0, 10.0]
polylines_m = [[[0.0, 0.0], [20.0, 0.0]]]
magnetic_north_rad = 1.5708
[radio]
anchor = { p0_dbm = -45.0, exponent = 2.2, sigma_db = 5.0 }
peer = { p0_dbm = -53.0, exponent = 2.3, sigma_db = 6.0 }
[[anchors]]
tag = 1
position_m = [2.0, 2.0]
[[users]]
id = 1
tag = 101
[[users]]
id = 2
tag = 102
"#;

    #[test]
    fn a_site_round_trips_through_its_toml() {
        let site = Site::parse("t.toml", SITE).expect("valid");
        assert!(site.can_cooperate());
        let back = Site::parse("back.toml", &site.to_toml().expect("serializes")).expect("parses back");
        assert_eq!(back, site);
        let map = site.floor_map().expect("map");
        let cfg = site.agent_config(&map, UserId(1), Variant::PdrMap, true, 3);
        let coop = cfg.cooperation.expect("cooperates");
        assert_eq!(coop.tags, vec![TagId(101)]);
        assert!(
            site.agent_config(&map, UserId(1), Variant::Rss, false, 3)
                .cooperation
                .is_none()
        );
    }

    #[test]
    fn refusals_name_the_file_the_line_and_what_was_expected() {
        let unknown = Site::parse("s.toml", &SITE.replace("tick_s = 0.5", "tick_s = 0.5\nspeed = 1")).unwrap_err();
        assert_eq!(unknown.line, Some(4), "{unknown}");
        assert!(
            unknown.to_string().starts_with("s.toml:4: unknown field `speed`"),
            "{unknown}"
        );
        let outside = Site::parse("s.toml", &SITE.replace("[2.0, 2.0]", "[30.0, 2.0]")).unwrap_err();
        assert_eq!(
            outside.to_string(),
            "s.toml: anchor 1 at [30.0, 2.0] is outside floor.bounds_m"
        );
        let twice = Site::parse("s.toml", &SITE.replace("tag = 102", "tag = 101")).unwrap_err();
        assert!(
            twice.to_string().contains("tag 101 (user 2) is listed twice"),
            "{twice}"
        );
        let tick = Site::parse("s.toml", &SITE.replace("tick_s = 0.5", "tick_s = -1.0")).unwrap_err();
        assert!(tick.to_string().contains("tick_s must be a positive"), "{tick}");
        assert!(!Site::parse("s.toml", "name = ").unwrap_err().to_string().contains('\n'));
    }

    #[test]
    fn a_geojson_plan_beside_the_site_adds_its_walls() {
        let dir = std::env::temp_dir().join(format!("coloc-site-geojson-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        // A square floor: 0.0001° is 11.1 m north, 9.6 m east at 30°.
        let plan = r#"{"type":"FeatureCollection","features":[{"type":"Feature","properties":{"type":"floor"},
            "geometry":{"type":"Polygon","coordinates":[[[120.0,30.0],[120.0001,30.0],[120.0001,30.0001],[120.0,30.0001]]]}}]}"#;
        std::fs::write(dir.join("plan.json"), plan).expect("plan");
        let text = SITE.replace(
            "tick_s = 0.5",
            "tick_s = 0.5\nfloor_geojson = \"plan.json\"\nwgs84_origin_deg = [30.0, 120.0]",
        ) + "[zenoh]\nconfig_file = \"z.json5\"\n";
        std::fs::write(dir.join("site.toml"), &text).expect("site");
        let site = Site::load(&dir.join("site.toml")).expect("loads");
        assert_eq!(
            site.zenoh.config_file,
            Some(dir.join("z.json5")),
            "relative to the site file"
        );
        assert_eq!(site.geojson_walls_m.len(), 4);
        let map = site.floor_map().expect("map");
        assert!(
            map.crosses_wall([5.0, 5.0], [5.0, 12.0]),
            "the plan's north edge at 11.1 m"
        );
        assert!(!map.crosses_wall([5.0, 5.0], [5.0, 10.0]));
        std::fs::write(dir.join("plan.json"), "{").expect("plan");
        let err = Site::load(&dir.join("site.toml")).unwrap_err();
        assert!(err.to_string().contains("plan.json:1: not JSON"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_zenoh_mode_is_a_peer_or_a_client_and_multicast_stays_off() {
        let with = |zenoh: &str| Site::parse("t.toml", &format!("{SITE}[zenoh]\n{zenoh}\n"));
        let client = with("mode = \"client\"\nconnect = [\"tls/198.51.100.1:7447\"]").expect("valid");
        assert_eq!(client.zenoh.mode, Some(ZenohMode::Client));
        assert!(!client.zenoh.multicast_scouting);
        assert_eq!(
            Site::parse("t.toml", &client.to_toml().expect("toml")).expect("again"),
            client
        );
        let err = with("mode = \"router\"").unwrap_err().to_string();
        assert!(err.contains("zenoh.mode") && err.contains("coloc-sim router"), "{err}");
        assert!(with("mode = \"hub\"").is_err());
    }

    #[test]
    fn wgs84_posi_points_land_on_the_tangent_plane() {
        let mut site = Site::parse("t.toml", SITE).expect("valid");
        assert_eq!(site.posi_to_floor_m(3.0, 4.0), [4.0, 3.0]);
        site.wgs84_origin_deg = Some([40.0, -3.0]);
        let [x, y] = site.posi_to_floor_m(40.0 + 1e-4, -3.0 + 1e-4);
        // 1e-4° of latitude ≈ 11.13 m; of longitude at 40° ≈ 8.53 m.
        assert!((y - 11.13).abs() < 0.01 && (x - 8.53).abs() < 0.01, "{x} {y}");
    }
}
