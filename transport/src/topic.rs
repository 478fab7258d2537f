//! Topic keys: what a publisher and its subscribers meet under.
//!
//! A key is at most [`MAX_KEY_LEN`] bytes of chunks joined by `/`; a chunk is 1 to
//! [`MAX_CHUNK_LEN`] characters of `[A-Za-z0-9_.-]` and does not start with `.`. That is a zenoh key expression
//! without wildcards and a valid iceoryx2 service name, so every backend uses the key as it is.
//! A **pattern** ([`Topic::pattern`]) may also have `*` chunks, each matching any one chunk: a
//! subscriber's key only (zenoh and mem; iceoryx2 has no wildcard services).
//! Which keys exist is not this crate's business (the protocol builds them); the liveliness keys
//! of a topic's publishers are (zenoh).

/// Longest chunk.
pub const MAX_CHUNK_LEN: usize = 64;
/// Longest key, bytes (iceoryx2 service names must stay under 255).
pub const MAX_KEY_LEN: usize = 200;

/// A bad key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TopicError {
    /// An empty chunk (an empty key, or `//`).
    #[error("{key:?}: empty chunk")]
    Empty {
        /// The key.
        key: String,
    },
    /// A chunk longer than [`MAX_CHUNK_LEN`].
    #[error("{key:?}: chunk {chunk:?} is longer than {MAX_CHUNK_LEN} characters")]
    TooLong {
        /// The key.
        key: String,
        /// The chunk.
        chunk: String,
    },
    /// Longer than [`MAX_KEY_LEN`].
    #[error("{key:?} is longer than {MAX_KEY_LEN} bytes")]
    KeyTooLong {
        /// The key.
        key: String,
    },
    /// A character outside `[A-Za-z0-9_.-]` (or a leading `.`).
    #[error("{key:?}: chunk {chunk:?} contains {bad:?}; use only letters, digits, '_', '-' and '.' (not first)")]
    BadChar {
        /// The key.
        key: String,
        /// The chunk.
        chunk: String,
        /// The offending character.
        bad: char,
    },
}

/// Checks one chunk of a key; `key` names the whole key in errors.
pub fn check_chunk(key: &str, chunk: &str) -> Result<(), TopicError> {
    if chunk.is_empty() {
        return Err(TopicError::Empty { key: key.to_string() });
    }
    if chunk.chars().count() > MAX_CHUNK_LEN {
        return Err(TopicError::TooLong {
            key: key.to_string(),
            chunk: chunk.to_string(),
        });
    }
    for (i, c) in chunk.chars().enumerate() {
        if !(c.is_ascii_alphanumeric() || c == '_' || c == '-' || (c == '.' && i > 0)) {
            return Err(TopicError::BadChar {
                key: key.to_string(),
                chunk: chunk.to_string(),
                bad: c,
            });
        }
    }
    Ok(())
}

/// Who reads a topic: what a backend that sizes its queues ahead (iceoryx2) makes room for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub enum Audience {
    /// One reader (the world, an agent, a monitor) and a few tools.
    Few,
    /// Every agent of the run.
    #[default]
    Every,
}

/// A validated key (or pattern).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Topic {
    key: String,
    pattern: bool,
    audience: Audience,
}

impl Topic {
    /// Validates `key`.
    pub fn new(key: impl Into<String>) -> Result<Self, TopicError> {
        let key = key.into();
        if key.len() > MAX_KEY_LEN {
            return Err(TopicError::KeyTooLong { key });
        }
        for chunk in key.split('/') {
            check_chunk(&key, chunk)?;
        }
        Ok(Self {
            key,
            pattern: false,
            audience: Audience::Every,
        })
    }

    /// Validates a pattern: a key whose chunks may also be `*` (any one chunk).
    pub fn pattern(key: impl Into<String>) -> Result<Self, TopicError> {
        let key = key.into();
        if key.len() > MAX_KEY_LEN {
            return Err(TopicError::KeyTooLong { key });
        }
        for chunk in key.split('/').filter(|c| *c != "*") {
            check_chunk(&key, chunk)?;
        }
        let pattern = key.split('/').any(|c| c == "*");
        Ok(Self {
            key,
            pattern,
            audience: Audience::Every,
        })
    }

    /// The same topic, read by `audience` (default: every agent).
    pub fn read_by(mut self, audience: Audience) -> Self {
        self.audience = audience;
        self
    }

    /// Who reads it.
    pub fn audience(&self) -> Audience {
        self.audience
    }

    /// Whether this is a pattern with at least one `*` (only subscribers take one).
    pub fn is_pattern(&self) -> bool {
        self.pattern
    }

    /// Whether the key `key` is this topic, or matches this pattern.
    pub fn matches(&self, key: &str) -> bool {
        let mut theirs = key.split('/');
        for mine in self.key.split('/') {
            match theirs.next() {
                Some(c) if mine == "*" || mine == c => {}
                _ => return false,
            }
        }
        theirs.next().is_none()
    }

    /// The key (a zenoh key expression).
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The iceoryx2 service name: the key itself. The pub/sub service and its paired event
    /// service share it (iceoryx2 tells them apart by messaging pattern).
    pub fn iceoryx2_service_name(&self) -> &str {
        &self.key
    }

    /// Liveliness key a zenoh publisher of this topic declares: `<key>/publisher/<id>`.
    pub fn liveliness_key(&self, publisher_id: u64) -> String {
        format!("{}/publisher/{publisher_id:016x}", self.key)
    }

    /// Key expression matching every publisher liveliness key of this topic (or pattern).
    pub fn liveliness_pattern(&self) -> String {
        format!("{}/publisher/*", self.key)
    }

    /// The topic key of a publisher liveliness key ([`Topic::liveliness_key`]).
    pub fn of_liveliness_key(token: &str) -> Option<&str> {
        let (key, id) = token.rsplit_once("/publisher/")?;
        (id.len() == 16 && id.chars().all(|c| c.is_ascii_hexdigit())).then_some(key)
    }
}

impl std::fmt::Display for Topic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.key)
    }
}

impl std::str::FromStr for Topic {
    type Err = TopicError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_their_liveliness_keys() {
        let t = Topic::new("coloc/paper-replica_1.2/a-7/estimate").unwrap();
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
    fn patterns_match_one_chunk_per_star() {
        let p = Topic::pattern("coloc/site-1/*/belief").unwrap();
        assert!(p.is_pattern() && !Topic::new("a/b").unwrap().is_pattern());
        assert!(p.matches("coloc/site-1/7/belief"));
        for other in [
            "coloc/site-1/7/estimate",
            "coloc/site-1/7/belief/x",
            "coloc/site-2/7/belief",
            "coloc/site-1/belief",
        ] {
            assert!(!p.matches(other), "{other}");
        }
        assert!(Topic::new("a/*").is_err(), "a key is never a pattern");
        assert!(Topic::pattern("a/**").is_err() && Topic::pattern("a/*x").is_err());
        let token = Topic::new("coloc/s/7/belief").unwrap().liveliness_key(0xab);
        assert_eq!(Topic::of_liveliness_key(&token), Some("coloc/s/7/belief"));
        assert_eq!(Topic::of_liveliness_key("coloc/s/7/belief"), None);
    }

    #[test]
    fn bad_keys() {
        for bad in [
            "", "a//b", "/a", "a/", "*", "a/**", "a$b", "#", "a?", "@x", "a b", ".hidden", "é",
        ] {
            assert!(Topic::new(bad).is_err(), "{bad:?}");
        }
        assert!(Topic::new(format!("a/{}", "x".repeat(65))).is_err());
        assert!(Topic::new(format!("a/{}", "x".repeat(64))).is_ok());
        assert!(Topic::new(vec!["x".repeat(64); 4].join("/")).is_err(), "over 200 bytes");
        let e = Topic::new("a/b$").unwrap_err().to_string();
        assert!(e.contains("'$'"), "{e}");
    }
}
