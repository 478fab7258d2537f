//! The topic scheme — the only place that builds topic names.
//!
//! `coloc/<run>/<agent>/<stream>` for an agent's streams and `coloc/<run>/world/control` for the
//! world's; the bus derives iceoryx2 service names and zenoh liveliness keys from these keys.
//! A run token is 1 to 64 characters of `[A-Za-z0-9_.-]`, not starting with `.`; an agent's
//! token is its decimal id (`u32::MAX` is reserved for the world in envelopes).

use crate::ProtoError;
use coloc_transport::{Audience, Qos, Topic, TopicError, check_chunk};
use coloc_types::UserId;

/// Fixed first chunk of every key.
pub const ROOT: &str = "coloc";
/// The world's scope token.
pub const WORLD: &str = "world";
/// The envelope sender id of the world.
const WORLD_ID: u32 = u32::MAX;

/// Who a topic belongs to, or who sent a message: the world (or a phone feeding an agent) or an
/// agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Origin {
    /// The simulated world (or whatever drives the agents).
    World,
    /// An agent.
    Agent(UserId),
}

impl Origin {
    /// The envelope's sender field.
    pub fn to_wire(self) -> u32 {
        match self {
            Origin::World => WORLD_ID,
            Origin::Agent(u) => u.0,
        }
    }

    /// The sender of an envelope's sender field.
    pub fn from_wire(id: u32) -> Self {
        match id {
            WORLD_ID => Origin::World,
            id => Origin::Agent(UserId(id)),
        }
    }
}

/// Whether `user` can be an agent (its id is not the world's).
pub fn check_agent_id(user: UserId) -> Result<(), ProtoError> {
    if user.0 == WORLD_ID {
        return Err(ProtoError::ReservedId(user.0));
    }
    Ok(())
}

/// What flows on a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// World/phone → agent: [`crate::Sensors`].
    Sensors,
    /// Agent → peers: [`coloc_types::BeliefSummary`] (and start-up pings).
    Belief,
    /// Agent → world: [`crate::EstimateReport`].
    Estimate,
    /// Lockstep control: [`crate::Control`] (agent → world on the agent's topic, world →
    /// agents on the world's).
    Control,
    /// A field agent's [`crate::Status`], once a second.
    Status,
    /// Feeder → scorers: a recorded user's [`crate::Truth`].
    Truth,
}

impl Stream {
    /// Every stream.
    pub const ALL: [Stream; 6] = [
        Self::Sensors,
        Self::Belief,
        Self::Estimate,
        Self::Control,
        Self::Status,
        Self::Truth,
    ];

    /// The key chunk.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sensors => "sensors",
            Self::Belief => "belief",
            Self::Estimate => "estimate",
            Self::Control => "control",
            Self::Status => "status",
            Self::Truth => "truth",
        }
    }

    /// Who reads this stream in `scope`'s namespace: every agent a peer's summaries and the
    /// world's control, one reader (and tools) the rest: an agent's sensors, estimates,
    /// control, status and truth.
    pub fn audience(self, scope: Origin) -> Audience {
        match (scope, self) {
            (Origin::World, _) | (_, Self::Belief) => Audience::Every,
            _ => Audience::Few,
        }
    }

    /// Block rather than drop under congestion for control, sensors and estimates; drop belief
    /// summaries and statuses (a newer one supersedes a lost one; losses are still counted by
    /// subscribers).
    pub fn qos(self) -> Qos {
        match self {
            Self::Belief | Self::Status => Qos::Latest,
            Self::Sensors | Self::Estimate | Self::Control | Self::Truth => Qos::Reliable,
        }
    }
}

/// Validates a run token.
pub fn check_run(run: &str) -> Result<(), TopicError> {
    check_chunk(run, run)
}

/// The topic of `stream` in `scope`'s namespace of run `run`.
pub fn topic(run: &str, scope: Origin, stream: Stream) -> Result<Topic, ProtoError> {
    check_run(run)?;
    let scope_key = match scope {
        Origin::World => WORLD.to_string(),
        Origin::Agent(u) => {
            check_agent_id(u)?;
            u.0.to_string()
        }
    };
    let topic = Topic::new(format!("{ROOT}/{run}/{scope_key}/{}", stream.name()))?;
    Ok(topic.read_by(stream.audience(scope)))
}

/// The pattern of `stream` for every agent of run `run`: `coloc/<run>/*/<stream>` (discovery).
pub fn every_agent(run: &str, stream: Stream) -> Result<Topic, ProtoError> {
    check_run(run)?;
    Ok(Topic::pattern(format!("{ROOT}/{run}/*/{}", stream.name()))?)
}

/// The agent whose `stream` topic of run `run` has the key `key`, if it is one.
pub fn agent_of_key(run: &str, stream: Stream, key: &str) -> Option<UserId> {
    let rest = key
        .strip_prefix(ROOT)?
        .strip_prefix('/')?
        .strip_prefix(run)?
        .strip_prefix('/')?;
    agent_token(rest.strip_suffix(stream.name())?.strip_suffix('/')?)
}

/// Whether `sender` may publish under `key` (`coloc/<run>/<scope>/<stream>`): the world's keys
/// are the world's; an agent's keys are the agent's, but for the sensors and truth that the
/// world (or a phone, as the world) sends it. A key of no scope makes no claim.
pub fn may_send_on(key: &str, sender: Origin) -> bool {
    let mut chunks = key.split('/');
    let [Some(ROOT), Some(_), Some(scope), Some(stream), None] = std::array::from_fn::<_, 5, _>(|_| chunks.next())
    else {
        return true;
    };
    let from_world = [Stream::Sensors.name(), Stream::Truth.name()].contains(&stream);
    match (scope, agent_token(scope), sender) {
        (WORLD, _, sender) => sender == Origin::World,
        (_, Some(owner), Origin::Agent(u)) => u == owner,
        (_, Some(_), Origin::World) => from_world,
        (_, None, _) => true,
    }
}

/// The agent an agent token names: its decimal id as `topic` writes it (no sign, no leading
/// zero).
fn agent_token(chunk: &str) -> Option<UserId> {
    let id: u32 = chunk.parse().ok()?;
    (id != WORLD_ID && id.to_string() == chunk).then_some(UserId(id))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys() {
        let t = |scope, stream| topic("r1", scope, stream).unwrap().key().to_string();
        assert_eq!(t(Origin::Agent(UserId(3)), Stream::Belief), "coloc/r1/3/belief");
        assert_eq!(t(Origin::World, Stream::Control), "coloc/r1/world/control");
        assert_eq!(
            topic("paper-replica_1.2", Origin::Agent(UserId(7)), Stream::Estimate)
                .unwrap()
                .key(),
            "coloc/paper-replica_1.2/7/estimate"
        );
        assert!(topic("r", Origin::Agent(UserId(u32::MAX)), Stream::Belief).is_err());
        for o in [Origin::World, Origin::Agent(UserId(0)), Origin::Agent(UserId(9))] {
            assert_eq!(Origin::from_wire(o.to_wire()), o);
        }
        let (world, three, four) = (Origin::World, Origin::Agent(UserId(3)), Origin::Agent(UserId(4)));
        assert!(may_send_on("coloc/r1/3/belief", three));
        assert!(!may_send_on("coloc/r1/3/belief", four));
        assert!(!may_send_on("coloc/r1/3/estimate", world));
        assert!(may_send_on("coloc/r1/3/sensors", world) && may_send_on("coloc/r1/3/truth", world));
        assert!(may_send_on("coloc/r1/world/control", world));
        assert!(!may_send_on("coloc/r1/world/control", three));
        for other in ["coloc/r1/03/belief", "coloc/r1/3", "x/r1/3/belief"] {
            assert!(may_send_on(other, four), "{other}");
        }
    }

    #[test]
    fn every_agents_pattern_and_the_agent_of_a_key() {
        let p = every_agent("site", Stream::Belief).unwrap();
        assert_eq!(p.key(), "coloc/site/*/belief");
        let k = topic("site", Origin::Agent(UserId(12)), Stream::Belief).unwrap();
        assert!(p.matches(k.key()));
        assert_eq!(agent_of_key("site", Stream::Belief, k.key()), Some(UserId(12)));
        for other in [
            "coloc/site/world/belief",
            "coloc/site/012/belief",
            "coloc/site/12/estimate",
            "coloc/other/12/belief",
            "coloc/site/+1/belief",
        ] {
            assert_eq!(agent_of_key("site", Stream::Belief, other), None, "{other}");
        }
    }

    #[test]
    fn bad_run_tokens() {
        for bad in ["", "a/b", "*", "**", "a$b", "#", "a?", "@x", "a b", ".hidden", "é"] {
            assert!(topic(bad, Origin::World, Stream::Control).is_err(), "run {bad:?}");
        }
        assert!(check_run(&"x".repeat(65)).is_err());
        assert!(check_run(&"x".repeat(64)).is_ok());
        let e = check_run("a/b").unwrap_err().to_string();
        assert!(e.contains("'/'"), "{e}");
    }
}
