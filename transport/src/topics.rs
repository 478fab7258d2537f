//! Topic names — the only place that builds them.
//!
//! A topic is a zenoh key expression `coloc/<run>/<agent>/<stream>` (one publisher per topic in
//! normal operation), plus the world's control topic `coloc/<run>/world/control`. The iceoryx2
//! service name of a topic is derived from the same key ([`Topic::iceoryx2_service_name`]), and
//! the zenoh liveliness keys of its publishers hang below it ([`Topic::liveliness_key`]).
//!
//! Run and agent tokens are 1 to 64 characters of `[A-Za-z0-9_.-]`, must not start with `.`,
//! and the agent token `world` is reserved; anything else (`/ * $ # ? @`, spaces, empty) is a
//! [`TopicError`].

/// Fixed first chunk of every key.
pub const ROOT: &str = "coloc";
/// The reserved scope of the world's own topics.
pub const WORLD: &str = "world";
/// Envelope sender id the world uses (agents use their own id).
pub const WORLD_SENDER: u32 = u32::MAX;
/// Longest run or agent token.
pub const MAX_TOKEN_LEN: usize = 64;

/// What flows on a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// World/phone → agent: [`crate::wire::SensorBatch`].
    Sensors,
    /// Agent → peers: [`crate::wire::BeliefSummary`].
    Belief,
    /// Agent → world: [`crate::wire::Estimate`].
    Estimate,
    /// Lockstep control: [`crate::wire::Control`] (agent → world on the agent's topic, world →
    /// agents on the world topic).
    Control,
}

impl Stream {
    /// Every stream.
    pub const ALL: [Stream; 4] = [Self::Sensors, Self::Belief, Self::Estimate, Self::Control];

    /// The key chunk.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sensors => "sensors",
            Self::Belief => "belief",
            Self::Estimate => "estimate",
            Self::Control => "control",
        }
    }

    /// Whether a sender should rather block than drop when the network is congested (zenoh
    /// `CongestionControl::Block`): true for control, sensors and estimates, false for belief
    /// summaries (a newer one supersedes a lost one; losses are still counted by subscribers).
    pub fn must_arrive(self) -> bool {
        !matches!(self, Self::Belief)
    }
}

/// A bad run or agent token.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TopicError {
    /// Empty token.
    #[error("{what} token is empty")]
    Empty {
        /// `run` or `agent`.
        what: &'static str,
    },
    /// Longer than [`MAX_TOKEN_LEN`].
    #[error("{what} token {token:?} is longer than {MAX_TOKEN_LEN} characters")]
    TooLong {
        /// `run` or `agent`.
        what: &'static str,
        /// The token.
        token: String,
    },
    /// A character outside `[A-Za-z0-9_.-]` (or a leading `.`).
    #[error("{what} token {token:?} contains {bad:?}; use only letters, digits, '_', '-' and '.' (not first)")]
    BadChar {
        /// `run` or `agent`.
        what: &'static str,
        /// The token.
        token: String,
        /// The offending character.
        bad: char,
    },
    /// The agent token `world`.
    #[error("agent token {WORLD:?} is reserved for the world's own topics")]
    Reserved,
}

fn check_token(what: &'static str, token: &str) -> Result<(), TopicError> {
    if token.is_empty() {
        return Err(TopicError::Empty { what });
    }
    if token.chars().count() > MAX_TOKEN_LEN {
        return Err(TopicError::TooLong {
            what,
            token: token.to_string(),
        });
    }
    for (i, c) in token.chars().enumerate() {
        let ok = c.is_ascii_alphanumeric() || c == '_' || c == '-' || (c == '.' && i > 0);
        if !ok {
            return Err(TopicError::BadChar {
                what,
                token: token.to_string(),
                bad: c,
            });
        }
    }
    Ok(())
}

/// Validates a run token.
pub fn check_run(run: &str) -> Result<(), TopicError> {
    check_token("run", run)
}

/// Validates an agent token (and rejects the reserved `world`).
pub fn check_agent(agent: &str) -> Result<(), TopicError> {
    check_token("agent", agent)?;
    if agent == WORLD {
        return Err(TopicError::Reserved);
    }
    Ok(())
}

/// The agent token of a numeric agent id (its decimal form).
pub fn agent_token(agent: u32) -> String {
    agent.to_string()
}

/// A validated topic.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Topic {
    key: String,
    stream: Stream,
}

impl Topic {
    /// `coloc/<run>/<agent>/<stream>`.
    pub fn agent(run: &str, agent: &str, stream: Stream) -> Result<Self, TopicError> {
        check_run(run)?;
        check_agent(agent)?;
        Ok(Self::build(run, agent, stream))
    }

    /// `coloc/<run>/<id>/<stream>` for a numeric agent id.
    pub fn agent_id(run: &str, agent: u32, stream: Stream) -> Result<Self, TopicError> {
        Self::agent(run, &agent_token(agent), stream)
    }

    /// The world's control topic `coloc/<run>/world/control` (ticks, shutdown).
    pub fn world_control(run: &str) -> Result<Self, TopicError> {
        check_run(run)?;
        Ok(Self::build(run, WORLD, Stream::Control))
    }

    fn build(run: &str, scope: &str, stream: Stream) -> Self {
        Self {
            key: format!("{ROOT}/{run}/{scope}/{}", stream.name()),
            stream,
        }
    }

    /// The zenoh key expression.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The stream.
    pub fn stream(&self) -> Stream {
        self.stream
    }

    /// The iceoryx2 service name (the same string as the key; at most 4 + 2·64 + 18 bytes, well
    /// under iceoryx2's 255-byte limit). The pub/sub service and its paired event service share
    /// this name (iceoryx2 tells them apart by messaging pattern).
    pub fn iceoryx2_service_name(&self) -> &str {
        &self.key
    }

    /// Liveliness key a zenoh publisher of this topic declares: `<key>/publisher/<id>`.
    pub fn liveliness_key(&self, publisher_id: u64) -> String {
        format!("{}/publisher/{publisher_id:016x}", self.key)
    }

    /// Key expression matching every publisher liveliness key of this topic.
    pub fn liveliness_pattern(&self) -> String {
        format!("{}/publisher/*", self.key)
    }
}

impl std::fmt::Display for Topic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys() {
        assert_eq!(
            Topic::agent("r1", "3", Stream::Belief).unwrap().key(),
            "coloc/r1/3/belief"
        );
        assert_eq!(
            Topic::agent_id("r1", 3, Stream::Sensors).unwrap().key(),
            "coloc/r1/3/sensors"
        );
        assert_eq!(Topic::world_control("r1").unwrap().key(), "coloc/r1/world/control");
        let t = Topic::agent("paper-replica_1.2", "a-7", Stream::Estimate).unwrap();
        assert_eq!(t.iceoryx2_service_name(), t.key());
        assert_eq!(
            t.liveliness_key(255),
            "coloc/paper-replica_1.2/a-7/estimate/publisher/00000000000000ff"
        );
        assert_eq!(
            t.liveliness_pattern(),
            "coloc/paper-replica_1.2/a-7/estimate/publisher/*"
        );
    }

    #[test]
    fn bad_tokens() {
        for bad in ["", "a/b", "*", "**", "a$b", "#", "a?", "@x", "a b", ".hidden", "é"] {
            assert!(Topic::agent(bad, "1", Stream::Belief).is_err(), "run {bad:?}");
            assert!(Topic::agent("r", bad, Stream::Belief).is_err(), "agent {bad:?}");
        }
        assert_eq!(Topic::agent("r", "world", Stream::Control), Err(TopicError::Reserved));
        assert!(matches!(check_run(&"x".repeat(65)), Err(TopicError::TooLong { .. })));
        assert!(check_run(&"x".repeat(64)).is_ok());
        let e = Topic::agent("a/b", "1", Stream::Belief).unwrap_err().to_string();
        assert!(e.contains("'/'"), "{e}");
    }
}
