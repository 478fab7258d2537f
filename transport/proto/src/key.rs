//! The key that authenticates envelopes, and where it comes from and goes to (a 0600 file).
//!
//! Every binary envelope ends with a tag: the first [`TAG_LEN`] bytes of HMAC-SHA256 over the
//! header and payload (`ring`). A run's processes share one secret key, drawn from the OS for
//! each run, so a process that does not hold it (it cannot read the 0600 file) can neither make
//! a message the run accepts nor alter one unnoticed. Without a secret key the tag is computed
//! under the all-zero [`MessageKey::public`] key: it still catches a corrupted or truncated
//! message, but anyone can make one — so a secret-keyed receiver refuses public-keyed envelopes
//! and JSON (which carries no tag) alike.
//!
//! Inside a run the key is shared, so it tells members from outsiders, not members apart: a
//! process holding it could claim to be another member. Sender ids are held to their topics
//! (`MessageSubscriber`), and in the field TLS with per-agent certificates and the site's ACL
//! bind each agent to its own keys.

use std::io::{Read, Write};
use std::path::Path;

use ring::hmac;

/// Bytes of the tag that ends every binary envelope (HMAC-SHA256 truncated to 128 bits).
pub const TAG_LEN: usize = 16;

/// Bytes of a secret key.
pub const KEY_LEN: usize = 32;

/// Why a key could not be made, read or written.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The OS gave no random bytes.
    #[error("the OS random source failed")]
    Random,
    /// A key file could not be read or written.
    #[error("{what} key file {path}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file.
        path: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A key file that does not hold one key.
    #[error("key file {path}: expected {} hexadecimal digits on one line", 2 * KEY_LEN)]
    Format {
        /// The file.
        path: String,
    },
    /// A key file others can read.
    #[error("key file {path} is readable by others (mode {mode:o}); make it 0600")]
    Exposed {
        /// The file.
        path: String,
        /// Its permission bits.
        mode: u32,
    },
}

/// `N` bytes from the OS's random source.
pub fn random_bytes<const N: usize>() -> Result<[u8; N], KeyError> {
    use ring::rand::SecureRandom;
    let mut bytes = [0u8; N];
    ring::rand::SystemRandom::new()
        .fill(&mut bytes)
        .map_err(|_| KeyError::Random)?;
    Ok(bytes)
}

/// Lower-case hexadecimal of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The key envelopes are tagged and checked with.
#[derive(Clone)]
pub struct MessageKey {
    hmac: hmac::Key,
    bytes: [u8; KEY_LEN],
    secret: bool,
}

impl std::fmt::Debug for MessageKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the key itself: it ends up in logs.
        f.write_str(if self.secret {
            "MessageKey(secret)"
        } else {
            "MessageKey(public)"
        })
    }
}

impl MessageKey {
    fn with(bytes: [u8; KEY_LEN], secret: bool) -> Self {
        Self {
            hmac: hmac::Key::new(hmac::HMAC_SHA256, &bytes),
            bytes,
            secret,
        }
    }

    /// The all-zero key: integrity against corruption, no authenticity.
    pub fn public() -> Self {
        Self::with([0; KEY_LEN], false)
    }

    /// A secret key of these bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self::with(bytes, true)
    }

    /// A new secret key from the OS's random source.
    pub fn generate() -> Result<Self, KeyError> {
        Ok(Self::with(random_bytes()?, true))
    }

    /// Whether this is a secret key (not [`MessageKey::public`]).
    pub fn is_secret(&self) -> bool {
        self.secret
    }

    /// The tag of `bytes` under this key.
    pub(crate) fn tag(&self, bytes: &[u8]) -> [u8; TAG_LEN] {
        let full = hmac::sign(&self.hmac, bytes);
        let mut tag = [0u8; TAG_LEN];
        tag.copy_from_slice(&full.as_ref()[..TAG_LEN]);
        tag
    }

    /// Whether `tag` is the tag of `bytes`, in time that does not depend on where they differ.
    pub(crate) fn verify(&self, bytes: &[u8], tag: &[u8]) -> bool {
        let want = self.tag(bytes);
        tag.len() == TAG_LEN && want.iter().zip(tag).fold(0u8, |d, (a, b)| d | (a ^ b)) == 0
    }

    /// Writes the key to a new file at `path` with mode 0600 (a file or link already there is
    /// refused, never followed).
    pub fn write(&self, path: &Path) -> Result<(), KeyError> {
        let io = |what, source| KeyError::Io {
            what,
            path: path.display().to_string(),
            source,
        };
        let mut opts = std::fs::OpenOptions::new();
        opts.write(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
        let mut f = opts.open(path).map_err(|e| io("creating", e))?;
        writeln!(f, "{}", hex(&self.bytes)).map_err(|e| io("writing", e))
    }

    /// The key in `file` (a `--key-file`), or the public key when none is given.
    pub fn from_file(file: Option<&Path>) -> Result<Self, KeyError> {
        file.map_or_else(|| Ok(Self::public()), Self::load)
    }

    /// Reads a secret key written by [`MessageKey::write`]; a file that group or others can
    /// read is refused.
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let shown = || path.display().to_string();
        let io = |what, source| KeyError::Io {
            what,
            path: shown(),
            source,
        };
        let f = std::fs::File::open(path).map_err(|e| io("opening", e))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = f.metadata().map_err(|e| io("reading", e))?.permissions().mode() & 0o777;
            if mode & 0o077 != 0 {
                return Err(KeyError::Exposed { path: shown(), mode });
            }
        }
        let mut text = String::new();
        f.take(4 * KEY_LEN as u64)
            .read_to_string(&mut text)
            .map_err(|e| io("reading", e))?;
        let digits = text.trim();
        let format = || KeyError::Format { path: shown() };
        if digits.len() != 2 * KEY_LEN || !digits.is_ascii() {
            return Err(format());
        }
        let mut bytes = [0u8; KEY_LEN];
        for (i, b) in bytes.iter_mut().enumerate() {
            *b = u8::from_str_radix(&digits[2 * i..2 * i + 2], 16).map_err(|_| format())?;
        }
        Ok(Self::from_bytes(bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_key_goes_to_a_private_new_file_and_comes_back() {
        let dir = std::env::temp_dir().join(format!("coloc-key-test-{}", hex(&random_bytes::<6>().unwrap())));
        std::fs::create_dir(&dir).unwrap();
        let path = dir.join("run.key");
        let key = MessageKey::generate().unwrap();
        key.write(&path).unwrap();
        let back = MessageKey::load(&path).unwrap();
        assert!(back.is_secret());
        assert_eq!(back.tag(b"message"), key.tag(b"message"));
        assert_ne!(MessageKey::generate().unwrap().tag(b"message"), key.tag(b"message"));
        assert_eq!(format!("{key:?}"), "MessageKey(secret)");
        // Never over an existing file; never from a file others can read; never a short key.
        assert!(matches!(key.write(&path), Err(KeyError::Io { what: "creating", .. })));
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
            let e = MessageKey::load(&path).unwrap_err();
            assert!(e.to_string().contains("readable by others (mode 644)"), "{e}");
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        std::fs::write(&path, "abcd\n").unwrap();
        assert!(matches!(MessageKey::load(&path), Err(KeyError::Format { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_tag_changes_with_any_bit_and_only_its_key_verifies_it() {
        let key = MessageKey::generate().unwrap();
        let msg = b"CLOC a message".to_vec();
        let tag = key.tag(&msg);
        assert!(key.verify(&msg, &tag));
        assert!(!MessageKey::public().verify(&msg, &tag));
        assert!(!key.verify(&msg, &tag[..TAG_LEN - 1]));
        for i in 0..msg.len() * 8 {
            let mut m = msg.clone();
            m[i / 8] ^= 1 << (i % 8);
            assert!(!key.verify(&m, &tag), "bit {i}");
        }
    }
}
