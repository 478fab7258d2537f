//! The versioned envelope and its bincode payload — the only file that names bincode.
//!
//! Layout of an encoded message (all integers little-endian):
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `b"CLOC"` |
//! | 4 | 2 | schema version ([`SCHEMA_VERSION`]) |
//! | 6 | 1 | message kind ([`MessageKind`]) |
//! | 7 | 4 | sender id (an agent's id; `u32::MAX`: the world) |
//! | 11 | 8 | sequence number (per sender and stream) |
//! | 19 | 8 | timestamp, ns (when the sender encoded it) |
//! | 27 | .. | payload: the message (`messages.rs`, the vocabulary's types), bincode 2 `standard()` (varint) |
//! | end − 16 | 16 | tag: HMAC-SHA256 of everything before it, truncated ([`crate::MessageKey`], `key.rs`) |
//!
//! (The JSON form of the same messages is `json.rs`.) Decoding never panics. Every failure is a [`CodecError`]: short input, wrong magic, another
//! schema version, an unknown kind, more than [`MAX_MESSAGE_BYTES`], a tag that the receiver's
//! key does not verify (checked before the payload is parsed), bytes after the payload, or
//! a payload that does not decode. The payload must also be the canonical encoding of the value
//! it decodes to (bincode accepts over-long varints; we do not), so every accepted buffer is
//! exactly `encode(decode(buffer))`.

use bincode::config::{Configuration, Limit, LittleEndian, Varint};
use bincode::error::DecodeError;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::key::{MessageKey, TAG_LEN};
use crate::messages::Message;
use crate::topics::Origin;

/// First four bytes of every envelope.
pub const MAGIC: [u8; 4] = *b"CLOC";
/// The schema version this build writes and the only one it reads (2: the samples are the
/// vocabulary's types; an RFID reading no longer carries a reader number; 3: an estimate
/// carries a heading, and agents publish a status; 4: a summary names its wearer's tags, an
/// estimate the peer summaries its step was given; 5: every envelope ends with a tag; 6: an
/// agent's `Bye` counts what it refused by reason).
pub const SCHEMA_VERSION: u16 = 6;
/// Size of the fixed envelope header in bytes.
pub const HEADER_LEN: usize = 27;
/// Largest accepted envelope (header + payload), bytes. Also the bincode decode limit.
pub const MAX_MESSAGE_BYTES: usize = 1 << 20;

fn config() -> Configuration<LittleEndian, Varint, Limit<MAX_MESSAGE_BYTES>> {
    bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>()
}

/// What a message is; its byte in the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageKind {
    /// [`crate::Sensors`].
    Sensors = 1,
    /// [`coloc_types::BeliefSummary`].
    Belief = 2,
    /// [`crate::EstimateReport`].
    Estimate = 3,
    /// [`crate::Control`].
    Control = 4,
    /// [`crate::Status`].
    Status = 5,
    /// [`crate::Truth`].
    Truth = 6,
}

impl MessageKind {
    /// Every kind, in byte order.
    pub const ALL: [MessageKind; 6] = [
        Self::Sensors,
        Self::Belief,
        Self::Estimate,
        Self::Control,
        Self::Status,
        Self::Truth,
    ];

    /// The kind for an envelope byte, if any.
    pub fn from_byte(byte: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|k| *k as u8 == byte)
    }

    /// Lower-case name (`sensors`, `belief`, `estimate`, `control`, `status`): also the
    /// `type` of a JSON message.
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
}

impl std::fmt::Display for MessageKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Message {
    /// The kind byte this message is sent under.
    pub fn kind(&self) -> MessageKind {
        match self {
            Self::Sensors(_) => MessageKind::Sensors,
            Self::Belief(_) => MessageKind::Belief,
            Self::Estimate(_) => MessageKind::Estimate,
            Self::Control(_) => MessageKind::Control,
            Self::Status(_) => MessageKind::Status,
            Self::Truth(_) => MessageKind::Truth,
        }
    }
}

/// The envelope header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Schema version: [`SCHEMA_VERSION`] for every binary envelope this build encodes or
    /// accepts, [`crate::JSON_VERSION`] for a decoded JSON message.
    pub version: u16,
    /// Kind of the payload.
    pub kind: MessageKind,
    /// Who sent it.
    pub sender: Origin,
    /// Sequence number, per sender and stream.
    pub seq: u64,
    /// When the sender encoded the message, ns (sender's clock).
    pub stamp_ns: u64,
}

impl Header {
    /// A header of the current schema version for `msg`.
    pub fn for_message(msg: &Message, sender: Origin, seq: u64, stamp_ns: u64) -> Self {
        Self {
            version: SCHEMA_VERSION,
            kind: msg.kind(),
            sender,
            seq,
            stamp_ns,
        }
    }
}

/// Why bytes could not be decoded (or a message could not be encoded).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// The input ends before the header or payload does.
    #[error("message truncated: {len} bytes is shorter than the envelope needs")]
    Truncated {
        /// Bytes received.
        len: usize,
    },
    /// The first four bytes are not `CLOC`.
    #[error("not a coloc message (bad magic {found:02x?})")]
    BadMagic {
        /// The bytes found (at most four).
        found: Vec<u8>,
    },
    /// Another schema version.
    #[error("schema version {got} is not supported (this build speaks {supported})")]
    UnsupportedVersion {
        /// Version in the envelope.
        got: u16,
        /// The version this build speaks.
        supported: u16,
    },
    /// The kind byte names no message kind.
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    /// More than [`MAX_MESSAGE_BYTES`].
    #[error("message of {len} bytes exceeds the {max}-byte limit")]
    Oversized {
        /// Size of the input (or of the encoding), bytes; 0 when the decoder's limit tripped.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// Bytes left after the payload.
    #[error("{extra} trailing bytes after the payload")]
    TrailingBytes {
        /// How many.
        extra: usize,
    },
    /// The payload does not decode (or does not encode): the decoder's message (bincode's
    /// error type stays behind this file).
    #[error("malformed payload: {0}")]
    Malformed(String),
    /// The payload decodes but is not the canonical encoding of what it decodes to (e.g. an
    /// over-long varint), so two byte strings would mean one message.
    #[error("malformed payload: non-canonical encoding")]
    NonCanonical,
    /// The message is not of the expected kind (or the header names another kind than the body).
    #[error("expected a {expected} message, got {got}")]
    KindMismatch {
        /// Kind wanted.
        expected: MessageKind,
        /// Kind found.
        got: MessageKind,
    },
    /// A JSON message whose `type` names no message kind.
    #[error("unknown message type {0:?}")]
    UnknownType(String),
    /// A JSON message holding `NaN` or `Infinity` (not JSON; a sensor with no value sends no
    /// sample).
    #[error("non-finite number (NaN or Infinity) in a JSON message")]
    NonFinite,
    /// A message that cannot be written as JSON (a lockstep control message).
    #[error("a {0} message has no JSON form")]
    NoJsonForm(&'static str),
    /// A message that decodes but cannot be what a filter sent (a belief summary with NaN,
    /// weights that do not sum to 1, more clusters than any filter publishes…).
    #[error("implausible content: {0}")]
    Implausible(String),
    /// The tag does not verify under the receiver's key (made without the run's key, or altered
    /// on the way), or a secret-keyed receiver got a message that carries no tag (JSON).
    #[error("not authenticated: {0}")]
    Unauthenticated(&'static str),
}

impl CodecError {
    /// A short stable name for the reason, as counted on an agent's status topic.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::Truncated { .. } => "truncated",
            Self::BadMagic { .. } => "not-coloc",
            Self::UnsupportedVersion { .. } => "unsupported-version",
            Self::UnknownKind(_) | Self::UnknownType(_) => "unknown-type",
            Self::Oversized { .. } => "oversized",
            Self::TrailingBytes { .. } | Self::Malformed(_) | Self::NonCanonical | Self::NoJsonForm(_) => "malformed",
            Self::KindMismatch { .. } => "wrong-kind",
            Self::NonFinite => "non-finite",
            Self::Implausible(_) => "implausible",
            Self::Unauthenticated(_) => "unauthenticated",
        }
    }
}

fn write_header(h: &Header, out: &mut Vec<u8>) {
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&h.version.to_le_bytes());
    out.push(h.kind as u8);
    out.extend_from_slice(&h.sender.to_wire().to_le_bytes());
    out.extend_from_slice(&h.seq.to_le_bytes());
    out.extend_from_slice(&h.stamp_ns.to_le_bytes());
}

fn encode_body<T: Serialize>(value: &T, out: &mut Vec<u8>) -> Result<(), CodecError> {
    bincode::serde::encode_into_std_write(value, out, config())
        .map(|_| ())
        .map_err(|e| CodecError::Malformed(e.to_string()))
}

fn encode_payload(msg: &Message, out: &mut Vec<u8>) -> Result<(), CodecError> {
    match msg {
        Message::Sensors(v) => encode_body(v, out),
        Message::Belief(v) => encode_body(v, out),
        Message::Estimate(v) => encode_body(v, out),
        Message::Control(v) => encode_body(v, out),
        Message::Status(v) => encode_body(v, out),
        Message::Truth(v) => encode_body(v, out),
    }
}

/// Appends the encoding of `msg` under `header`, tagged with `key`, to `out` (which is not
/// cleared).
///
/// Fails with [`CodecError::KindMismatch`] if `header.kind` is not `msg.kind()`,
/// [`CodecError::UnsupportedVersion`] if `header.version` is not [`SCHEMA_VERSION`] and
/// [`CodecError::Oversized`] if the envelope would exceed [`MAX_MESSAGE_BYTES`] (then `out` is
/// left as it was).
pub fn encode_into(header: &Header, msg: &Message, key: &MessageKey, out: &mut Vec<u8>) -> Result<(), CodecError> {
    if header.kind != msg.kind() {
        return Err(CodecError::KindMismatch {
            expected: header.kind,
            got: msg.kind(),
        });
    }
    if header.version != SCHEMA_VERSION {
        return Err(CodecError::UnsupportedVersion {
            got: header.version,
            supported: SCHEMA_VERSION,
        });
    }
    let start = out.len();
    write_header(header, out);
    let result = encode_payload(msg, out);
    let tag = key.tag(&out[start..]);
    out.extend_from_slice(&tag);
    let len = out.len() - start;
    if result.is_err() || len > MAX_MESSAGE_BYTES {
        out.truncate(start);
    }
    result?;
    if len > MAX_MESSAGE_BYTES {
        return Err(CodecError::Oversized {
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    Ok(())
}

/// Encodes `msg` under `header`, tagged with `key` (see [`encode_into`]).
pub fn encode(header: &Header, msg: &Message, key: &MessageKey) -> Result<Vec<u8>, CodecError> {
    let mut out = Vec::with_capacity(HEADER_LEN + TAG_LEN + 64);
    encode_into(header, msg, key, &mut out)?;
    Ok(out)
}

/// Size in bytes of the envelope [`encode`] would produce for `msg` (for byte accounting).
pub fn encoded_len(msg: &Message) -> Result<usize, CodecError> {
    let mut sizer = bincode::enc::write::SizeWriter::default();
    let r = match msg {
        Message::Sensors(v) => bincode::serde::encode_into_writer(v, &mut sizer, config()),
        Message::Belief(v) => bincode::serde::encode_into_writer(v, &mut sizer, config()),
        Message::Estimate(v) => bincode::serde::encode_into_writer(v, &mut sizer, config()),
        Message::Control(v) => bincode::serde::encode_into_writer(v, &mut sizer, config()),
        Message::Status(v) => bincode::serde::encode_into_writer(v, &mut sizer, config()),
        Message::Truth(v) => bincode::serde::encode_into_writer(v, &mut sizer, config()),
    };
    r.map_err(|e| CodecError::Malformed(e.to_string()))?;
    Ok(HEADER_LEN + sizer.bytes_written + TAG_LEN)
}

fn read_array<const N: usize>(bytes: &[u8], at: usize) -> Result<[u8; N], CodecError> {
    bytes
        .get(at..at + N)
        .and_then(|s| <[u8; N]>::try_from(s).ok())
        .ok_or(CodecError::Truncated { len: bytes.len() })
}

/// Decodes only the envelope header (checks magic, version, kind and size; not the payload).
pub fn decode_header(bytes: &[u8]) -> Result<Header, CodecError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(CodecError::Oversized {
            len: bytes.len(),
            max: MAX_MESSAGE_BYTES,
        });
    }
    let prefix = &bytes[..bytes.len().min(MAGIC.len())];
    if prefix != &MAGIC[..prefix.len()] {
        return Err(CodecError::BadMagic { found: prefix.to_vec() });
    }
    if bytes.len() < MAGIC.len() + 2 {
        return Err(CodecError::Truncated { len: bytes.len() });
    }
    let version = u16::from_le_bytes(read_array(bytes, 4)?);
    if version != SCHEMA_VERSION {
        return Err(CodecError::UnsupportedVersion {
            got: version,
            supported: SCHEMA_VERSION,
        });
    }
    let [kind_byte] = read_array::<1>(bytes, 6)?;
    let kind = MessageKind::from_byte(kind_byte).ok_or(CodecError::UnknownKind(kind_byte))?;
    let sender = Origin::from_wire(u32::from_le_bytes(read_array(bytes, 7)?));
    let seq = u64::from_le_bytes(read_array(bytes, 11)?);
    let stamp_ns = u64::from_le_bytes(read_array(bytes, 19)?);
    Ok(Header {
        version,
        kind,
        sender,
        seq,
        stamp_ns,
    })
}

fn decode_body<T: DeserializeOwned + Serialize>(payload: &[u8]) -> Result<T, CodecError> {
    let (value, used): (T, usize) = bincode::serde::decode_from_slice(payload, config()).map_err(|e| match e {
        DecodeError::UnexpectedEnd { .. } => CodecError::Truncated {
            len: payload.len() + HEADER_LEN,
        },
        DecodeError::LimitExceeded => CodecError::Oversized {
            len: 0,
            max: MAX_MESSAGE_BYTES,
        },
        other => CodecError::Malformed(other.to_string()),
    })?;
    if used != payload.len() {
        return Err(CodecError::TrailingBytes {
            extra: payload.len() - used,
        });
    }
    // Canonical form only: bincode also accepts over-long varints, which would make two byte
    // strings mean the same message.
    let mut again = Vec::with_capacity(payload.len());
    encode_body(&value, &mut again)?;
    if again != payload {
        return Err(CodecError::NonCanonical);
    }
    Ok(value)
}

/// Whether `bytes` are an envelope of this schema whose tag `key` verifies, judged before the
/// payload is parsed.
pub(crate) fn authentic(bytes: &[u8], key: &MessageKey) -> bool {
    decode_header(bytes).is_ok()
        && bytes.len() >= HEADER_LEN + TAG_LEN
        && key.verify(&bytes[..bytes.len() - TAG_LEN], &bytes[bytes.len() - TAG_LEN..])
}

/// Decodes one binary envelope whose tag `key` verifies ([`crate::decode`] takes JSON too).
pub fn decode_envelope(bytes: &[u8], key: &MessageKey) -> Result<(Header, Message), CodecError> {
    let header = decode_header(bytes)?;
    if bytes.len() < HEADER_LEN + TAG_LEN {
        return Err(CodecError::Truncated { len: bytes.len() });
    }
    let (signed, tag) = bytes.split_at(bytes.len() - TAG_LEN);
    if !key.verify(signed, tag) {
        return Err(CodecError::Unauthenticated(if key.is_secret() {
            "the tag does not verify under the run's key"
        } else {
            "the tag does not verify (corrupted, or made with a secret key)"
        }));
    }
    let payload = &signed[HEADER_LEN..];
    let msg = match header.kind {
        MessageKind::Sensors => Message::Sensors(decode_body(payload)?),
        MessageKind::Belief => Message::Belief(decode_body(payload)?),
        MessageKind::Estimate => Message::Estimate(decode_body(payload)?),
        MessageKind::Control => Message::Control(decode_body(payload)?),
        MessageKind::Status => Message::Status(decode_body(payload)?),
        MessageKind::Truth => Message::Truth(decode_body(payload)?),
    };
    check_content(&msg)?;
    Ok((header, msg))
}

/// Refuses a decoded message no honest sender makes (binary or JSON alike): a belief summary
/// that cannot be a filter's ([`coloc_types::BeliefSummary::implausible`]).
pub(crate) fn check_content(msg: &Message) -> Result<(), CodecError> {
    match msg {
        Message::Belief(b) => b.implausible().map_or(Ok(()), |why| Err(CodecError::Implausible(why))),
        _ => Ok(()),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::messages::{Control, EstimateReport, NodeStats, Sensors};
    use coloc_types::{
        AccelSample, BeliefSummary, Estimate, MagSample, RangeReading, RfidReading, SensorBatch, SummaryCluster, TagId,
        UserId,
    };
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cluster(i: u32) -> SummaryCluster {
        let f = i as f32;
        SummaryCluster {
            weight: 0.125,
            mean_m: [f * 1.5, -f],
            cov_m2: [0.5 + f, 0.01 * f, 0.7],
        }
    }

    fn status() -> crate::messages::Status {
        use crate::messages::{FilterHealth, InputStatus, PeerStatus, Status, Versions};
        Status {
            uptime_s: 12.5,
            versions: Versions {
                coloc: "0.1.0".into(),
                json: 1,
                binary: SCHEMA_VERSION,
            },
            inputs: InputStatus {
                batches: 25,
                batches_per_s: 2.0,
                samples_per_s: 104.0,
                last_batch_age_s: Some(0.25),
            },
            rejected: [("truncated".to_string(), 2), ("not-coloc".to_string(), 1)].into(),
            peers: vec![PeerStatus {
                agent: UserId(3),
                alive: true,
                summaries: 20,
                last_summary_age_s: Some(0.5),
                fused: 12,
                last_fused_age_s: None,
                clock_offset_s: Some(-30.0),
            }],
            filter: FilterHealth {
                steps: 25,
                ess_fraction: 0.625,
                recoveries: 1,
                peer_updates: 7,
                radius90_m: None,
            },
            sensor_clock_offset_s: Some(0.125),
        }
    }

    pub(crate) fn samples() -> Vec<Message> {
        let batch = SensorBatch {
            stamp_ns: 500_000_000,
            accel: (0..25)
                .map(|i| AccelSample {
                    stamp_ns: i * 20_000_000,
                    accel_mps2: [0.1 * i as f64, -0.2, 9.81],
                })
                .collect(),
            mag: (0..25)
                .map(|i| MagSample {
                    stamp_ns: i * 20_000_000,
                    mag_ut: [21.0, -3.5, 40.0 + i as f64],
                })
                .collect(),
            rfid: vec![
                RfidReading {
                    stamp_ns: 1,
                    tag: TagId(7),
                    rss_dbm: [Some(-61.0), None],
                },
                RfidReading {
                    stamp_ns: 2,
                    tag: TagId(1_000_001),
                    rss_dbm: [None, Some(-80.5)],
                },
                RfidReading {
                    stamp_ns: 3,
                    tag: TagId(3),
                    rss_dbm: [Some(-55.25), Some(-57.0)],
                },
            ],
            ranges: vec![RangeReading {
                stamp_ns: 4,
                tag: TagId(3),
                range_m: 4.25,
            }],
        };
        vec![
            Message::Sensors(Sensors {
                tick: 1,
                active: true,
                batch,
            }),
            Message::Sensors(Sensors::default()),
            Message::Belief(BeliefSummary {
                user: UserId(3),
                tags: vec![TagId(102), TagId(7)],
                seq: 99,
                stamp_ns: u64::MAX,
                clusters: (0..8).map(cluster).collect(),
            }),
            Message::Estimate(EstimateReport {
                estimate: Estimate {
                    user: UserId(1),
                    stamp_ns: 123,
                    position_m: [12.5, -3.25],
                    credible90_m: 4.5,
                    heading_rad: Some(-1.25),
                    clusters: (0..3).map(cluster).collect(),
                },
                steps: 1000,
                recoveries: 2,
                rejected_samples: 5,
                peer_updates: 3,
                unused_readings: 1,
                summary_bytes: 233,
                filter_ns: 1_234_567,
                peer_summaries: vec![crate::messages::SummaryRef {
                    agent: UserId(2),
                    seq: 41,
                    stamp_ns: u64::MAX - 1,
                }],
            }),
            Message::Control(Control::Hello {
                agent: UserId(2),
                incarnation: 4242,
            }),
            Message::Status(status()),
            Message::Truth(crate::messages::Truth {
                user: UserId(2),
                stamp_ns: 77,
                position_m: [1.5, -2.25],
            }),
            Message::Control(Control::Tick {
                stamp_ns: 1 << 40,
                tick: 300,
            }),
            Message::Control(Control::Done {
                agent: UserId(2),
                tick: 300,
            }),
            Message::Control(Control::Bye {
                agent: UserId(2),
                stats: NodeStats {
                    belief_bytes: 1 << 33,
                    estimate_bytes: 77,
                    control_bytes: 5,
                    steps: 720,
                    rejected_messages: 1,
                    transport_dropped: 2,
                    summaries_lost: 3,
                    peers_marked_lost: 4,
                    rejected_by_reason: [("replayed".to_string(), 1)].into(),
                    summaries_received: 6,
                    belief_bytes_received: 1 << 20,
                    peak_resident_kb: 9_000,
                },
            }),
            Message::Control(Control::Shutdown),
        ]
    }

    /// The run key of these tests.
    pub(crate) fn key() -> MessageKey {
        MessageKey::from_bytes([7; crate::KEY_LEN])
    }

    fn decode(bytes: &[u8]) -> Result<(Header, Message), CodecError> {
        decode_envelope(bytes, &key())
    }

    fn enc(msg: &Message) -> Vec<u8> {
        encode(
            &Header::for_message(msg, Origin::Agent(UserId(7)), 42, 1_000),
            msg,
            &key(),
        )
        .unwrap()
    }

    #[test]
    fn round_trip_every_kind() {
        for msg in samples() {
            let bytes = enc(&msg);
            assert_eq!(encoded_len(&msg).unwrap(), bytes.len());
            let (h, back) = decode(&bytes).unwrap();
            assert_eq!(back, msg);
            assert_eq!(
                h,
                Header {
                    version: SCHEMA_VERSION,
                    kind: msg.kind(),
                    sender: Origin::Agent(UserId(7)),
                    seq: 42,
                    stamp_ns: 1_000
                }
            );
        }
    }

    #[test]
    fn header_layout_is_fixed() {
        let msg = Message::Control(Control::Shutdown);
        let bytes = encode(
            &Header::for_message(&msg, Origin::Agent(UserId(0x0102_0304)), 5, 6),
            &msg,
            &key(),
        )
        .unwrap();
        assert_eq!(&bytes[..4], b"CLOC");
        assert_eq!(&bytes[4..6], &[6, 0]);
        assert_eq!(bytes[6], 4);
        assert_eq!(&bytes[7..11], &[4, 3, 2, 1]);
        assert_eq!(bytes[11], 5);
        assert_eq!(bytes[19], 6);
        assert_eq!(bytes.len(), HEADER_LEN + 1 + TAG_LEN);
        assert_eq!(bytes[HEADER_LEN + 1..], key().tag(&bytes[..HEADER_LEN + 1]));
    }

    /// `body` (header and payload) with the tag the run's key gives it: what an insider could
    /// send.
    fn tagged(body: &[u8]) -> Vec<u8> {
        let mut out = body.to_vec();
        out.extend_from_slice(&key().tag(body));
        out
    }

    fn untagged(bytes: &[u8]) -> &[u8] {
        &bytes[..bytes.len() - TAG_LEN]
    }

    #[test]
    fn each_error() {
        let msg = &samples()[2];
        let good = enc(msg);
        let body = untagged(&good);
        assert_eq!(decode(&[]), Err(CodecError::Truncated { len: 0 }));
        assert_eq!(decode(b"CL"), Err(CodecError::Truncated { len: 2 }));
        assert_eq!(decode(&good[..10]), Err(CodecError::Truncated { len: 10 }));
        assert_eq!(decode(&good[..good.len() - 1]).unwrap_err().reason(), "unauthenticated");
        assert!(matches!(
            decode(&tagged(&body[..body.len() - 1])),
            Err(CodecError::Truncated { .. })
        ));
        assert!(matches!(decode(b"XLOC\x01\x00"), Err(CodecError::BadMagic { .. })));
        let mut v7 = good.clone();
        v7[4] = 7;
        let err = decode(&v7).unwrap_err();
        assert_eq!(err, CodecError::UnsupportedVersion { got: 7, supported: 6 });
        assert_eq!(
            err.to_string(),
            "schema version 7 is not supported (this build speaks 6)"
        );
        let mut k = good.clone();
        k[6] = 9;
        assert_eq!(decode(&k), Err(CodecError::UnknownKind(9)));
        let mut trailing = body.to_vec();
        trailing.push(0);
        assert_eq!(decode(&tagged(&trailing)), Err(CodecError::TrailingBytes { extra: 1 }));
        let big = vec![0u8; MAX_MESSAGE_BYTES + 1];
        assert!(matches!(decode(&big), Err(CodecError::Oversized { .. })));
        // A control payload with an unknown variant index.
        let mut bad = untagged(&enc(&Message::Control(Control::Shutdown))).to_vec();
        bad[HEADER_LEN] = 200;
        assert!(matches!(decode(&tagged(&bad)), Err(CodecError::Malformed(_))));
        // An over-long varint for the agent id (3 as a 0xfb-prefixed u16) decodes in bincode but
        // is not canonical.
        let mut long = body[..HEADER_LEN].to_vec();
        long.extend_from_slice(&[0xfb, 3, 0]);
        long.extend_from_slice(&body[HEADER_LEN + 1..]);
        assert_eq!(decode(&tagged(&long)), Err(CodecError::NonCanonical));
        let h = Header::for_message(&Message::Control(Control::Shutdown), Origin::World, 0, 0);
        assert!(matches!(encode(&h, msg, &key()), Err(CodecError::KindMismatch { .. })));
        let h = Header {
            version: 1,
            ..Header::for_message(msg, Origin::World, 0, 0)
        };
        assert!(matches!(
            encode(&h, msg, &key()),
            Err(CodecError::UnsupportedVersion { got: 1, .. })
        ));
    }

    #[test]
    fn only_the_runs_key_makes_a_message_the_run_takes() {
        let msg = &samples()[2];
        let h = Header::for_message(msg, Origin::Agent(UserId(2)), 0, 0);
        let other = encode(&h, msg, &MessageKey::from_bytes([8; crate::KEY_LEN])).unwrap();
        let public = encode(&h, msg, &MessageKey::public()).unwrap();
        for bytes in [&other, &public] {
            let e = decode(bytes).unwrap_err();
            assert_eq!(e.reason(), "unauthenticated", "{e}");
        }
        // The public key still catches corruption, and takes what it made.
        assert_eq!(decode_envelope(&public, &MessageKey::public()).unwrap().1, *msg);
        let mut flipped = public.clone();
        flipped[HEADER_LEN + 2] ^= 4;
        assert_eq!(
            decode_envelope(&flipped, &MessageKey::public()).unwrap_err().reason(),
            "unauthenticated"
        );
        assert_eq!(
            decode_envelope(&enc(msg), &MessageKey::public()).unwrap_err().reason(),
            "unauthenticated"
        );
    }

    #[test]
    fn a_belief_no_filter_sends_is_refused_as_implausible() {
        let c = |weight, mean_m: [f32; 2], cov_m2| SummaryCluster { weight, mean_m, cov_m2 };
        let belief = |clusters: Vec<SummaryCluster>| {
            Message::Belief(BeliefSummary {
                user: UserId(2),
                clusters,
                ..Default::default()
            })
        };
        let ok = belief(vec![c(0.7, [3.0, 4.0], [0.5, 0.1, 0.4]), c(0.3, [9.0, 1.0], [0.0; 3])]);
        assert_eq!(decode(&enc(&ok)).unwrap().1, ok);
        let nan = belief(vec![c(1.0, [f32::NAN, 4.0], [0.5, 0.0, 0.5])]);
        let negative = belief(vec![c(1.0, [1.0, 4.0], [-2.0, 0.0, 0.5])]);
        let heavy = belief(vec![c(0.9, [1.0, 4.0], [1.0, 0.0, 1.0]); 2]);
        let crowd = belief(vec![c(1.0 / 40_000.0, [1.0, 1.0], [1.0, 0.0, 1.0]); 40_000]);
        for bad in [nan, negative, heavy, crowd] {
            let e = decode(&enc(&bad)).unwrap_err();
            assert_eq!(e.reason(), "implausible", "{e}");
        }
    }

    #[test]
    fn oversized_encode_and_length_claims() {
        let huge = Message::Belief(BeliefSummary {
            clusters: vec![
                SummaryCluster {
                    weight: 1.0,
                    mean_m: [0.0; 2],
                    cov_m2: [0.0; 3]
                };
                60_000
            ],
            ..Default::default()
        });
        let mut out = vec![1, 2, 3];
        assert!(matches!(
            encode_into(
                &Header::for_message(&huge, Origin::World, 0, 0),
                &huge,
                &key(),
                &mut out
            ),
            Err(CodecError::Oversized { .. })
        ));
        assert_eq!(out, vec![1, 2, 3]);
        // A sensor batch claiming 2^40 accel samples must not allocate them.
        let mut claim = enc(&Message::Sensors(Sensors::default()));
        claim.truncate(HEADER_LEN + 1);
        claim.push(0xfd); // u64 varint follows
        claim.extend_from_slice(&(1u64 << 40).to_le_bytes());
        assert!(decode(&tagged(&claim)).is_err());
    }

    /// One random mutation of `buf`, of kind `class` (0..6): random bytes (half of them with a
    /// valid magic, version and kind), bit flips, an inserted, removed or replaced byte, a cut.
    fn mutate(rng: &mut ChaCha8Rng, buf: &mut Vec<u8>, class: u32) {
        match class {
            0 => {
                let n = rng.random_range(0..300);
                *buf = (0..n).map(|_| rng.random()).collect();
                if rng.random_bool(0.5) && buf.len() >= 6 {
                    buf[..4].copy_from_slice(&MAGIC);
                    buf[4..6].copy_from_slice(&SCHEMA_VERSION.to_le_bytes());
                    if buf.len() > 6 {
                        buf[6] = rng.random_range(1..=6);
                    }
                }
            }
            1 => {
                for _ in 0..rng.random_range(1..4) {
                    let at = rng.random_range(0..buf.len());
                    buf[at] ^= 1 << rng.random_range(0..8);
                }
            }
            2 => {
                let at = rng.random_range(0..=buf.len());
                buf.insert(at, rng.random());
            }
            3 => {
                let at = rng.random_range(0..buf.len());
                buf.remove(at);
            }
            4 => {
                let at = rng.random_range(0..buf.len());
                buf.truncate(at);
            }
            _ => {
                if buf.len() > HEADER_LEN {
                    let at = rng.random_range(HEADER_LEN..buf.len());
                    buf[at] = rng.random();
                }
            }
        }
    }

    /// 10⁶ random and mutated real envelopes: never a panic, and not one that differs from the
    /// message it was made from is taken (the tag).
    #[test]
    fn a_million_fuzzed_envelopes_never_panic_and_no_altered_one_is_taken() {
        let mut rng = ChaCha8Rng::seed_from_u64(0xC010C);
        let valid: Vec<Vec<u8>> = samples().iter().map(enc).collect();
        let (mut altered, mut unchanged_taken) = (0u32, 0u32);
        for i in 0..1_000_000 {
            let original = &valid[rng.random_range(0..valid.len())];
            let mut buf = original.clone();
            mutate(&mut rng, &mut buf, i % 6);
            let taken = decode(&buf).is_ok();
            if buf == *original {
                unchanged_taken += u32::from(taken);
            } else {
                altered += 1;
                assert!(!taken, "an altered envelope was taken: {buf:02x?}");
            }
        }
        eprintln!("fuzz: {altered} altered, none taken; {unchanged_taken} unchanged, taken");
        assert!(altered > 990_000, "{altered}");
    }

    /// Mutated bytes under a valid tag (what a process holding the key could send) exercise the
    /// payload decoder itself: never a panic; each an error or a message whose encoding is
    /// exactly the input.
    #[test]
    fn fuzzed_payloads_under_a_valid_tag_never_panic() {
        let mut rng = ChaCha8Rng::seed_from_u64(0xC010D);
        let valid: Vec<Vec<u8>> = samples().iter().map(|m| untagged(&enc(m)).to_vec()).collect();
        let (mut ok, mut err) = (0u32, 0u32);
        let total = 120_000;
        for i in 0..total {
            let mut body = valid[rng.random_range(0..valid.len())].clone();
            mutate(&mut rng, &mut body, i % 6);
            let buf = tagged(&body);
            match decode(&buf) {
                Ok((h, msg)) => {
                    ok += 1;
                    assert_eq!(
                        encode(&h, &msg, &key()).unwrap(),
                        buf,
                        "accepted bytes must re-encode identically"
                    );
                }
                Err(_) => err += 1,
            }
        }
        eprintln!("fuzz under a valid tag: {ok} accepted, {err} rejected");
        assert!(err > total / 2, "most mutations must be rejected ({err} of {total})");
    }
}
