//! [`AgentSpec`]: everything an agent process needs to build its filter ([`AgentConfig`]),
//! as a JSON file. The simulator writes one per agent; in the field it is written by hand.
//!
//! ```json
//! {
//!   "user": 1,
//!   "variant": "pdr-map",
//!   "filter": { "particles": 2000 },
//!   "path_loss": { "p0_dbm": -42.4, "exponent": 2.46, "sigma_db": 7.2 },
//!   "anchors": [ { "tag": 1, "position_m": [5.0, 15.5] } ],
//!   "map": { "walls_m": [ [[0.0, 14.0], [4.0, 14.0]] ], "bounds_m": [0.0, 0.0, 50.0, 32.0], "cell_m": 2.0 },
//!   "magnetic_north_map_rad": 1.3,
//!   "seed": 1,
//!   "cooperation": {
//!     "path_loss": { "p0_dbm": -50.1, "exponent": 2.3, "sigma_db": 8.0 },
//!     "tags": [101],
//!     "peers": [2, 3],
//!     "peer_tags": { "2": [102], "3": [103] }
//!   }
//! }
//! ```
//!
//! `filter` keys left out take their defaults ([`FilterConfig::default`]); `cooperation`
//! absent (or `null`) = the individual filter; `cooperation.tags` are the tags this agent's user
//! wears (named in its summaries, which is how its peers know whose tag they hear);
//! `cooperation.peers` are the agents a simulation's agent subscribes to and, in lockstep, waits
//! for (a field agent has none: it discovers its peers), `cooperation.peer_tags` (optional) the
//! tags each of them wears; `delivery` (simulation only, see
//! [`coloc_filter::Delivery`]) absent = summaries delivered as received. Unknown keys are errors.
//! Floats survive the JSON round trip exactly (shortest round-trip formatting), so a simulated
//! agent process builds bit-for-bit the configuration the in-process runner uses.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use coloc_filter::{
    Agent, AgentConfig, ConfigError, Cooperation, Delivery, DeliveryError, FilterConfig, FloorMap, MapError,
    PathLossModel, RangeModel, Variant,
};
use coloc_proto::check_agent_id;
use coloc_types::{P2, TagId, UserId};

/// A fixed anchor tag.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorSpec {
    /// Tag id.
    pub tag: TagId,
    /// Position in the map frame, m.
    pub position_m: P2,
}

/// The floor map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapSpec {
    /// Every wall as a segment, m.
    #[serde(default)]
    pub walls_m: Vec<[P2; 2]>,
    /// `[x_min, y_min, x_max, y_max]` of the walkable area, m.
    pub bounds_m: [f64; 4],
    /// Cell of the wall grid (an index only: it does not change results), m.
    #[serde(default = "default_cell_m")]
    pub cell_m: f64,
}

fn default_cell_m() -> f64 {
    2.0
}

/// Cooperation: the user→user radio model, the tags worn, the peers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CooperationSpec {
    /// The calibrated user→user path-loss model.
    pub path_loss: PathLossModel,
    /// The tags this agent's user wears.
    pub tags: Vec<TagId>,
    /// A simulation's agent: the peers whose summaries it subscribes to (and, in lockstep,
    /// waits for). Empty for a field agent, which discovers its peers.
    #[serde(default)]
    pub peers: Vec<UserId>,
    /// A simulation's agent: the tags each of `peers` wears. With local cooperation
    /// (`filter.peer_max_fused` > 0) a free-running agent that knows them subscribes to a
    /// peer's summaries only while it wants them (see the runtime); empty: it subscribes to
    /// every one of `peers`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub peer_tags: BTreeMap<UserId, Vec<TagId>>,
}

/// Everything an agent process needs. See the module docs for the JSON form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    /// This agent's user id (also its topic token).
    pub user: UserId,
    /// Which filter variant.
    pub variant: Variant,
    /// The filter's tuning (missing keys: defaults).
    #[serde(default)]
    pub filter: FilterConfig,
    /// The calibrated anchor→user path-loss model.
    pub path_loss: PathLossModel,
    /// The anchors.
    pub anchors: Vec<AnchorSpec>,
    /// The floor map.
    pub map: MapSpec,
    /// Where magnetic north points in the map frame (radians, counter-clockwise from +x).
    pub magnetic_north_map_rad: f64,
    /// Seed of the filter's random stream.
    pub seed: u64,
    /// `None`: the individual filter.
    #[serde(default)]
    pub cooperation: Option<CooperationSpec>,
    /// How peer summaries are delivered (simulation perturbations); default: as received.
    #[serde(default)]
    pub delivery: Delivery,
    /// The model of range readings (e.g. Wi-Fi RTT); `None`: ranges are not used.
    #[serde(default)]
    pub ranging: Option<RangeModel>,
    /// The weakest RSS the reader reports (used with `filter.rss_censoring`).
    #[serde(default)]
    pub rss_floor_dbm: Option<f64>,
}

/// Why a spec could not be read or used.
#[derive(Debug, Error)]
pub enum SpecError {
    /// The file could not be read or written (the OS error is the source).
    #[error("{path}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not valid JSON for a spec (the source names line, column and key).
    #[error("{path}")]
    Json {
        /// The file (or `<string>`).
        path: String,
        /// Why.
        source: serde_json::Error,
    },
    /// The map is unusable.
    #[error("map")]
    Map(#[source] MapError),
    /// The filter configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The delivery perturbations are out of range.
    #[error(transparent)]
    Delivery(#[from] DeliveryError),
    /// A number that must be finite is not.
    #[error("{key} must be finite, got {value}")]
    NotFinite {
        /// The key.
        key: String,
        /// Its value.
        value: f64,
    },
    /// A user id that cannot be an agent's.
    #[error("user")]
    BadUser(#[from] coloc_proto::ProtoError),
    /// The agent lists itself as a peer.
    #[error("cooperation.peers[{index}] is this agent itself (user {user})")]
    PeerIsSelf {
        /// The entry.
        index: usize,
        /// The user.
        user: u32,
    },
    /// A peer listed twice.
    #[error("cooperation.peers[{index}]: user {user} listed twice")]
    PeerTwice {
        /// The entry.
        index: usize,
        /// The user.
        user: u32,
    },
    /// Tags of a user who is not a peer.
    #[error("cooperation.peer_tags: user {user} is not in cooperation.peers")]
    PeerTagsUnlisted {
        /// The user.
        user: u32,
    },
}

impl AgentSpec {
    /// The spec of an existing configuration (`cell_m`: the wall grid cell its map was built
    /// with) that subscribes to `peers` (none: a field agent), each with the tags it wears
    /// (none: not told).
    pub fn from_config(cfg: &AgentConfig, cell_m: f64, delivery: Delivery, peers: &[(UserId, Vec<TagId>)]) -> Self {
        AgentSpec {
            user: cfg.user,
            variant: cfg.variant,
            filter: cfg.filter.clone(),
            path_loss: cfg.path_loss,
            anchors: cfg
                .anchors
                .iter()
                .map(|&(tag, position_m)| AnchorSpec { tag, position_m })
                .collect(),
            map: MapSpec {
                walls_m: cfg.map.walls_m().to_vec(),
                bounds_m: cfg.map.bounds_m(),
                cell_m,
            },
            magnetic_north_map_rad: cfg.magnetic_north_map_rad,
            seed: cfg.seed,
            cooperation: cfg.cooperation.as_ref().map(|c| CooperationSpec {
                path_loss: c.path_loss,
                tags: c.tags.clone(),
                peers: peers.iter().map(|(u, _)| *u).collect(),
                peer_tags: peers
                    .iter()
                    .filter(|(_, tags)| !tags.is_empty())
                    .map(|(u, tags)| (*u, tags.clone()))
                    .collect(),
            }),
            delivery,
            ranging: cfg.ranging,
            rss_floor_dbm: cfg.rss_floor_dbm,
        }
    }

    /// Builds the filter's configuration (the map included).
    pub fn to_config(&self) -> Result<AgentConfig, SpecError> {
        self.check()?;
        let map =
            FloorMap::new(self.map.walls_m.clone(), self.map.bounds_m, self.map.cell_m).map_err(SpecError::Map)?;
        Ok(AgentConfig {
            user: self.user,
            variant: self.variant,
            filter: self.filter.clone(),
            path_loss: self.path_loss,
            anchors: self.anchors.iter().map(|a| (a.tag, a.position_m)).collect(),
            map: Arc::new(map),
            magnetic_north_map_rad: self.magnetic_north_map_rad,
            seed: self.seed,
            cooperation: self.cooperation.as_ref().map(|c| Cooperation {
                path_loss: c.path_loss,
                tags: c.tags.clone(),
            }),
            ranging: self.ranging,
            rss_floor_dbm: self.rss_floor_dbm,
        })
    }

    /// Builds the agent itself.
    pub fn build_agent(&self) -> Result<Agent, SpecError> {
        Ok(Agent::new(self.to_config()?)?)
    }

    /// The peers' user ids (empty without cooperation).
    pub fn peer_ids(&self) -> Vec<UserId> {
        self.cooperation.as_ref().map(|c| c.peers.clone()).unwrap_or_default()
    }

    fn check(&self) -> Result<(), SpecError> {
        check_agent_id(self.user)?;
        let finite = |key: &str, value: f64| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(SpecError::NotFinite {
                    key: key.to_string(),
                    value,
                })
            }
        };
        finite("magnetic_north_map_rad", self.magnetic_north_map_rad)?;
        for (i, a) in self.anchors.iter().enumerate() {
            finite(&format!("anchors[{i}].position_m"), a.position_m[0])?;
            finite(&format!("anchors[{i}].position_m"), a.position_m[1])?;
        }
        if let Some(c) = &self.cooperation {
            for (i, &p) in c.peers.iter().enumerate() {
                check_agent_id(p)?;
                if p == self.user {
                    return Err(SpecError::PeerIsSelf { index: i, user: p.0 });
                }
                if c.peers[..i].contains(&p) {
                    return Err(SpecError::PeerTwice { index: i, user: p.0 });
                }
            }
            if let Some(u) = c.peer_tags.keys().find(|u| !c.peers.contains(u)) {
                return Err(SpecError::PeerTagsUnlisted { user: u.0 });
            }
        }
        Ok(self.delivery.check()?)
    }

    /// Parses a spec; `origin` names the source in errors.
    pub fn from_json(origin: &str, text: &str) -> Result<Self, SpecError> {
        let spec: AgentSpec = serde_json::from_str(text).map_err(|source| SpecError::Json {
            path: origin.to_string(),
            source,
        })?;
        spec.check()?;
        Ok(spec)
    }

    /// Reads a spec file.
    pub fn load(path: &Path) -> Result<Self, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|source| SpecError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json(&path.display().to_string(), &text)
    }

    /// The JSON form (pretty-printed).
    pub fn to_json(&self) -> String {
        // A spec holds only plain numbers, strings and lists: serialization cannot fail, and a
        // non-finite float becomes `null`, which `from_json` rejects.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Writes the spec to a new file `path`, readable by its owner only.
    pub fn write(&self, path: &Path) -> Result<(), SpecError> {
        use std::io::Write;
        let mut opts = std::fs::OpenOptions::new();
        // A new file only: an existing one, or a link planted in its place, is refused (O_EXCL
        // does not follow a symlink), and nobody else may read it.
        opts.write(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
        opts.open(path)
            .and_then(|mut f| f.write_all((self.to_json() + "\n").as_bytes()))
            .map_err(|source| SpecError::Io {
                path: path.display().to_string(),
                source,
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> AgentSpec {
        AgentSpec {
            user: UserId(1),
            variant: Variant::PdrMap,
            filter: FilterConfig {
                particles: 300,
                ..FilterConfig::default()
            },
            path_loss: PathLossModel {
                p0_dbm: -42.123_456_789_012_34,
                exponent: 2.460_000_000_000_001,
                sigma_db: 7.2,
            },
            anchors: vec![AnchorSpec {
                tag: TagId(1),
                position_m: [5.0, 15.5],
            }],
            map: MapSpec {
                walls_m: vec![[[0.0, 14.0], [4.0, 14.0]]],
                bounds_m: [0.0, 0.0, 50.0, 32.0],
                cell_m: 2.0,
            },
            magnetic_north_map_rad: 1.3,
            seed: 9,
            cooperation: Some(CooperationSpec {
                path_loss: PathLossModel {
                    p0_dbm: -50.1,
                    exponent: 2.3,
                    sigma_db: 8.0,
                },
                tags: vec![TagId(101)],
                peers: vec![UserId(2)],
                peer_tags: BTreeMap::from([(UserId(2), vec![TagId(102)])]),
            }),
            delivery: Delivery::default(),
            ranging: Some(RangeModel::gaussian(0.75, 1.1)),
            rss_floor_dbm: Some(-85.0),
        }
    }

    #[cfg(unix)]
    #[test]
    fn a_spec_goes_to_a_new_private_file_never_through_a_planted_link() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("coloc-spec-write-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let target = dir.join("victim");
        std::fs::write(&target, "keep").unwrap();
        let planted = dir.join("agent-1.json");
        std::os::unix::fs::symlink(&target, &planted).unwrap();
        let err = spec().write(&planted).unwrap_err().to_string();
        assert!(err.contains("agent-1.json"), "{err}");
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
        let fresh = dir.join("agent-2.json");
        spec().write(&fresh).unwrap();
        let mode = std::fs::metadata(&fresh).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "{mode:o}");
        assert!(spec().write(&fresh).is_err(), "overwrote an existing spec");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn json_round_trip_is_exact_and_builds_the_same_config() {
        let s = spec();
        let back = AgentSpec::from_json("test", &s.to_json()).expect("parses");
        assert_eq!(back, s);
        let cfg = back.to_config().expect("config");
        assert_eq!(cfg.path_loss, s.path_loss);
        let peers = [(UserId(2), vec![TagId(102)])];
        assert_eq!(AgentSpec::from_config(&cfg, 2.0, Delivery::default(), &peers), s);
        assert!(back.build_agent().is_ok());
        assert!(
            s.to_json().contains("\"peer_tags\": {\n      \"2\": [\n        102"),
            "{}",
            s.to_json()
        );
    }

    #[test]
    fn the_tags_of_a_user_who_is_not_a_peer_are_refused() {
        let mut s = spec();
        if let Some(c) = s.cooperation.as_mut() {
            c.peer_tags.insert(UserId(7), vec![TagId(107)]);
        }
        let e = AgentSpec::from_json("test", &s.to_json()).unwrap_err().to_string();
        assert!(
            e.contains("cooperation.peer_tags: user 7 is not in cooperation.peers"),
            "{e}"
        );
    }

    #[test]
    fn every_float_survives_the_json_round_trip() {
        use rand::Rng;
        let mut rng = coloc_filter::stream(1, "spec-test", 0);
        let mut s = spec();
        for _ in 0..2000 {
            let v: f64 = rng.random_range(-100.0..100.0) * 10f64.powi(rng.random_range(-8..8));
            s.path_loss.p0_dbm = v;
            s.magnetic_north_map_rad = v.sin();
            let back = AgentSpec::from_json("test", &s.to_json()).expect("parses");
            assert_eq!(back.path_loss.p0_dbm.to_bits(), v.to_bits(), "{v:e}");
            assert_eq!(back.magnetic_north_map_rad.to_bits(), v.sin().to_bits());
        }
    }

    #[test]
    fn a_hand_written_spec_with_defaults() {
        let text = r#"{ "user": 3, "variant": "pdr", "path_loss": { "p0_dbm": -40, "exponent": 2, "sigma_db": 4 },
            "anchors": [], "map": { "bounds_m": [0, 0, 10, 10] }, "magnetic_north_map_rad": 0, "seed": 1 }"#;
        let s = AgentSpec::from_json("hand.json", text).expect("parses");
        assert_eq!(s.filter, FilterConfig::default());
        assert_eq!(s.map.cell_m, 2.0);
        assert!(s.cooperation.is_none());
        assert!(s.peer_ids().is_empty());
    }

    /// The error and its causes, as the program prints them.
    fn chain(e: &dyn std::error::Error) -> String {
        let mut msg = e.to_string();
        let mut source = e.source();
        while let Some(s) = source {
            msg = format!("{msg}: {s}");
            source = s.source();
        }
        msg
    }

    #[test]
    fn errors_name_the_problem() {
        let e = chain(&AgentSpec::from_json("bad.json", r#"{ "user": 1, "colour": 2 }"#).unwrap_err());
        assert!(e.starts_with("bad.json: ") && e.contains("colour"), "{e}");
        let mut s = spec();
        s.cooperation.as_mut().expect("coop").peers.push(UserId(1));
        let e = AgentSpec::from_json("self.json", &s.to_json()).unwrap_err().to_string();
        assert!(e.contains("itself"), "{e}");
        let mut s = spec();
        s.map.bounds_m = [0.0, 0.0, -1.0, 1.0];
        assert!(matches!(s.to_config(), Err(SpecError::Map(_))));
        let mut s = spec();
        s.filter.particles = 0;
        assert!(matches!(s.build_agent(), Err(SpecError::Config(_))));
        let e = chain(&AgentSpec::load(Path::new("/nonexistent/spec.json")).unwrap_err());
        assert!(e.contains("/nonexistent/spec.json: No such file"), "{e}");
        assert_eq!(e.matches("No such file").count(), 1, "the cause once: {e}");
    }
}
