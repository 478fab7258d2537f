//! coloc-proto: what coloc's processes say to each other, over any `coloc-transport` bus.
//!
//! - [`Message`]s: sensor batches in ([`Sensors`]), belief summaries between agents
//!   ([`coloc_types::BeliefSummary`]), estimates out ([`EstimateReport`]), and the lockstep
//!   [`Control`] messages. Samples, summaries and estimates are the vocabulary's own types.
//! - The envelope and its codec ([`encode`], [`decode`]): magic, schema version, kind, sender,
//!   sequence number and timestamp around a bincode payload, with a size limit, ending in a tag
//!   under the run's [`MessageKey`] (`key.rs`); bad bytes give a [`CodecError`], never a panic. `codec.rs` is the only file that names bincode.
//! - The JSON contract (`json.rs`, schemas in `schemas/`): the same messages as JSON objects, for
//!   phones, scripts and monitors in any language; [`decode`] takes either form, a
//!   [`MessagePublisher::json`] writes JSON.
//! - The topic scheme ([`topic`]): `coloc/<run>/<agent>/<stream>`, `coloc/<run>/world/control`,
//!   and each stream's quality of service.
//! - Typed ports ([`MessagePublisher`], [`MessageSubscriber`]): encode on send, decode (skipping
//!   and counting bad bytes) on receive, count bytes.

#![deny(missing_docs)]

mod codec;
mod json;
mod key;
mod messages;
mod ports;
mod topics;

pub use codec::{
    CodecError, HEADER_LEN, Header, MAGIC, MAX_MESSAGE_BYTES, MessageKind, SCHEMA_VERSION, decode_envelope,
    decode_header, encode, encode_into, encoded_len,
};
pub use json::{JSON_SCHEMAS, JSON_VERSION, decode_any as decode, encode_json_into, looks_like_json};
pub use key::{KEY_LEN, KeyError, MessageKey, TAG_LEN, hex, random_bytes};
pub use messages::{
    Control, EstimateReport, FilterHealth, InputStatus, Message, NodeStats, PeerStatus, Sensors, Status, SummaryRef,
    Truth, Versions, add_counts,
};
pub use ports::{MessagePublisher, MessageSubscriber};
pub use topics::{Origin, Stream, agent_of_key, check_agent_id, check_run, every_agent, topic};

use coloc_transport::{TopicError, TransportError};

/// Why a protocol operation failed.
#[derive(Debug, thiserror::Error)]
pub enum ProtoError {
    /// A bad run token.
    #[error(transparent)]
    Topic(#[from] TopicError),
    /// An agent id that is reserved.
    #[error("agent id {0} is reserved for the world")]
    ReservedId(u32),
    /// A key that could not be made or read.
    #[error(transparent)]
    Key(#[from] KeyError),
    /// A message that does not encode.
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// The bus failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
}
