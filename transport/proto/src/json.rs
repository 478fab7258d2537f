//! The JSON contract — the only file that names serde_json: what a phone, a script or a monitor
//! written in any language sends a field agent and reads from it, over zenoh with the encoding
//! `application/json`. JSON Schemas of every message are in `transport/proto/schemas/`.
//!
//! Every message is one JSON object with a common head and the fields of its type:
//!
//! ```json
//! {"type": "sensors", "version": 1, "agent": 2, "seq": 17, "sent_ns": 1765950000123456789,
//!  "batch": {"stamp_ns": 1765950000100000000, "accel": [...], "mag": [...], "rfid": [...], "ranges": []}}
//! ```
//!
//! - `type`: `sensors` (in), `estimate`, `status`, `control` (out), `truth` (a feeder's
//!   recorded positions), `belief` (agent to agent; binary on the hot path, JSON accepted);
//! - `version`: [`JSON_VERSION`]; any other is refused (`unsupported-version`);
//! - `agent`: the agent the topic belongs to (for `sensors`, the agent the batch is for);
//! - `seq`: the sender's counter on that topic; `sent_ns`: when it was sent, Unix ns.
//!
//! All stamps are Unix time in ns (a phone stamps its samples with its own clock mapped to Unix
//! time — Android: `SensorEvent.timestamp` plus the offset between `elapsedRealtimeNanos()` and
//! `currentTimeMillis()` taken once at start); agents measure each other's clock offsets from
//! these stamps. Positions are metres in the site's floor frame, named by `frame`.
//!
//! Decoding never panics: `NaN`/`Infinity` (which Python's `json.dumps` writes for a NaN) give
//! [`CodecError::NonFinite`], a cut message [`CodecError::Truncated`], anything else that is not
//! the contract [`CodecError::Malformed`].

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::codec::{CodecError, Header, MAX_MESSAGE_BYTES, MessageKind};
use crate::key::MessageKey;
use crate::messages::{Control, EstimateReport, Message, Sensors, Status, SummaryRef, Truth};
use crate::topics::Origin;
use coloc_types::{BeliefSummary, Estimate, SensorBatch, SummaryCluster, UserId};

/// The JSON Schemas of the contract (`transport/proto/schemas/`), by message `type`.
pub const JSON_SCHEMAS: [(&str, &str); 5] = [
    ("sensors", include_str!("../schemas/sensors.schema.json")),
    ("estimate", include_str!("../schemas/estimate.schema.json")),
    ("status", include_str!("../schemas/status.schema.json")),
    ("control", include_str!("../schemas/control.schema.json")),
    ("truth", include_str!("../schemas/truth.schema.json")),
];

/// The version of the JSON contract this build writes and the only one it reads.
pub const JSON_VERSION: u16 = 1;

/// Whether `bytes` are a JSON message rather than a binary envelope: the first byte that is
/// not white space is `{` (a binary envelope starts with `CLOC`).
pub fn looks_like_json(bytes: &[u8]) -> bool {
    bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'{')
}

#[derive(Debug, Serialize, Deserialize)]
struct Head {
    #[serde(rename = "type")]
    kind: String,
    version: u16,
    agent: u32,
    seq: u64,
    sent_ns: u64,
}

/// The body of a JSON estimate: the estimate as a client needs it.
#[derive(Debug, Serialize, Deserialize)]
struct EstimateBody {
    stamp_ns: u64,
    frame: String,
    position_m: [f64; 2],
    /// The heaviest cluster's covariance `[xx, xy, yy]`, m² (`None`: no belief).
    cov_m2: Option<[f64; 3]>,
    radius90_m: Option<f64>,
    heading_rad: Option<f64>,
    clusters: Vec<SummaryCluster>,
    steps: u32,
    recoveries: u32,
    rejected_samples: u32,
    peer_updates: u32,
    unused_readings: u32,
    filter_ns: u64,
    #[serde(default)]
    peer_summaries: Vec<SummaryRef>,
}

#[derive(Debug, Serialize, Deserialize)]
struct SensorsBody {
    batch: SensorBatch,
}

#[derive(Debug, Serialize, Deserialize)]
struct ControlBody {
    control: Control,
}

#[derive(Debug, Serialize, Deserialize)]
struct TruthBody {
    stamp_ns: u64,
    frame: String,
    position_m: [f64; 2],
}

/// Nested: a summary's own `seq` is not the topic's.
#[derive(Debug, Serialize, Deserialize)]
struct BeliefBody {
    belief: BeliefSummary,
}

#[derive(Serialize)]
struct Out<'a, B: Serialize> {
    #[serde(flatten)]
    head: &'a Head,
    #[serde(flatten)]
    body: B,
}

fn malformed(e: impl std::fmt::Display) -> CodecError {
    CodecError::Malformed(e.to_string())
}

/// Appends the JSON form of `msg` under `header` to `out`: `agent` is the agent whose topic it
/// goes on, `frame` names the floor frame of estimates. Lockstep control messages other than
/// `Hello` and `Bye` have no JSON form.
pub fn encode_json_into(
    header: &Header,
    msg: &Message,
    agent: UserId,
    frame: &str,
    out: &mut Vec<u8>,
) -> Result<(), CodecError> {
    let head = Head {
        kind: msg.kind().name().to_string(),
        version: JSON_VERSION,
        agent: agent.0,
        seq: header.seq,
        sent_ns: header.stamp_ns,
    };
    let start = out.len();
    let written = match msg {
        Message::Sensors(s) => write(out, &head, SensorsBody { batch: s.batch.clone() }),
        Message::Belief(b) => write(out, &head, BeliefBody { belief: b.clone() }),
        Message::Estimate(e) => write(out, &head, estimate_body(e, frame)),
        Message::Status(s) => write(out, &head, s),
        Message::Truth(t) => write(
            out,
            &head,
            TruthBody {
                stamp_ns: t.stamp_ns,
                frame: frame.to_string(),
                position_m: t.position_m,
            },
        ),
        Message::Control(c @ (Control::Hello { .. } | Control::Bye { .. })) => {
            write(out, &head, ControlBody { control: c.clone() })
        }
        Message::Control(_) => Err(CodecError::NoJsonForm("lockstep control")),
    };
    let len = out.len() - start;
    if written.is_ok() && len > MAX_MESSAGE_BYTES {
        out.truncate(start);
        return Err(CodecError::Oversized {
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    if written.is_err() {
        out.truncate(start);
    }
    written
}

fn write<B: Serialize>(out: &mut Vec<u8>, head: &Head, body: B) -> Result<(), CodecError> {
    serde_json::to_writer(out, &Out { head, body }).map_err(malformed)
}

fn estimate_body(e: &EstimateReport, frame: &str) -> EstimateBody {
    let est = &e.estimate;
    EstimateBody {
        stamp_ns: est.stamp_ns,
        frame: frame.to_string(),
        position_m: est.position_m,
        cov_m2: est.clusters.first().map(|c| c.cov_m2.map(f64::from)),
        radius90_m: est.credible90_m.is_finite().then_some(est.credible90_m),
        heading_rad: est.heading_rad,
        clusters: est.clusters.clone(),
        steps: e.steps,
        recoveries: e.recoveries,
        rejected_samples: e.rejected_samples,
        peer_updates: e.peer_updates,
        unused_readings: e.unused_readings,
        filter_ns: e.filter_ns,
        peer_summaries: e.peer_summaries.clone(),
    }
}

fn parse_error(bytes: &[u8], e: &serde_json::Error) -> CodecError {
    let text = String::from_utf8_lossy(bytes);
    if e.classify() == serde_json::error::Category::Eof {
        CodecError::Truncated { len: bytes.len() }
    } else if ["NaN", "Infinity"].iter().any(|t| text.contains(t)) {
        CodecError::NonFinite
    } else {
        malformed(e)
    }
}

/// Decodes one message in either form: JSON when the first byte that is not white space is
/// `{`, else the binary envelope (`codec.rs`).
pub fn decode_any(bytes: &[u8], key: &MessageKey) -> Result<(Header, Message), CodecError> {
    match (looks_like_json(bytes), key.is_secret()) {
        (true, false) => decode(bytes),
        (true, true) => Err(CodecError::Unauthenticated(
            "a JSON message carries no tag, and this receiver takes only messages tagged with its run's key",
        )),
        (false, _) => crate::codec::decode_envelope(bytes, key),
    }
}

/// Decodes one JSON message (see the module docs). The header's `version` is [`JSON_VERSION`],
/// its `sender` the message's `agent` (for `sensors`: the agent the batch is for).
pub fn decode(bytes: &[u8]) -> Result<(Header, Message), CodecError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(CodecError::Oversized {
            len: bytes.len(),
            max: MAX_MESSAGE_BYTES,
        });
    }
    let value: Value = serde_json::from_slice(bytes).map_err(|e| parse_error(bytes, &e))?;
    let version = value
        .get("version")
        .and_then(Value::as_u64)
        .ok_or_else(|| malformed("no integer \"version\""))?;
    if version != u64::from(JSON_VERSION) {
        return Err(CodecError::UnsupportedVersion {
            got: u16::try_from(version).unwrap_or(u16::MAX),
            supported: JSON_VERSION,
        });
    }
    let head: Head = Head::deserialize(&value).map_err(malformed)?;
    let kind = MessageKind::ALL
        .into_iter()
        .find(|k| k.name() == head.kind)
        .ok_or_else(|| CodecError::UnknownType(head.kind.clone()))?;
    let body = |v: &Value| -> Result<Message, serde_json::Error> {
        Ok(match kind {
            MessageKind::Sensors => Message::Sensors(Sensors {
                tick: head.seq,
                active: true,
                batch: SensorsBody::deserialize(v)?.batch,
            }),
            MessageKind::Belief => Message::Belief(BeliefBody::deserialize(v)?.belief),
            MessageKind::Estimate => Message::Estimate(report(UserId(head.agent), EstimateBody::deserialize(v)?)),
            MessageKind::Status => Message::Status(Status::deserialize(v)?),
            MessageKind::Truth => {
                let t = TruthBody::deserialize(v)?;
                Message::Truth(Truth {
                    user: UserId(head.agent),
                    stamp_ns: t.stamp_ns,
                    position_m: t.position_m,
                })
            }
            MessageKind::Control => Message::Control(ControlBody::deserialize(v)?.control),
        })
    };
    let msg = body(&value).map_err(malformed)?;
    crate::codec::check_content(&msg)?;
    let header = Header {
        version: JSON_VERSION,
        kind,
        sender: Origin::from_wire(head.agent),
        seq: head.seq,
        stamp_ns: head.sent_ns,
    };
    Ok((header, msg))
}

fn report(user: UserId, b: EstimateBody) -> EstimateReport {
    EstimateReport {
        estimate: Estimate {
            user,
            stamp_ns: b.stamp_ns,
            position_m: b.position_m,
            credible90_m: b.radius90_m.unwrap_or(f64::INFINITY),
            heading_rad: b.heading_rad,
            clusters: b.clusters,
        },
        steps: b.steps,
        recoveries: b.recoveries,
        rejected_samples: b.rejected_samples,
        peer_updates: b.peer_updates,
        unused_readings: b.unused_readings,
        summary_bytes: 0,
        filter_ns: b.filter_ns,
        peer_summaries: b.peer_summaries,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::SCHEMA_VERSION;
    use crate::messages::NodeStats;

    fn header(msg: &Message, agent: u32) -> Header {
        Header {
            version: SCHEMA_VERSION,
            kind: msg.kind(),
            sender: Origin::Agent(UserId(agent)),
            seq: 4,
            stamp_ns: 1_765_950_000_000_000_000,
        }
    }

    fn json(msg: &Message) -> Vec<u8> {
        let mut out = Vec::new();
        encode_json_into(&header(msg, 2), msg, UserId(2), "site/floor", &mut out).expect("encodes");
        out
    }

    #[test]
    fn every_message_with_a_json_form_round_trips_through_the_generic_decoder() {
        for msg in crate::codec::tests::samples() {
            let mut out = Vec::new();
            let encoded = encode_json_into(&header(&msg, 2), &msg, UserId(2), "site/floor", &mut out);
            match &msg {
                Message::Control(Control::Hello { .. } | Control::Bye { .. }) | Message::Sensors(_) => {}
                Message::Control(_) => {
                    assert!(matches!(encoded, Err(CodecError::NoJsonForm(_))), "{msg:?}");
                    assert!(out.is_empty());
                    continue;
                }
                _ => {}
            }
            encoded.expect("encodes");
            assert!(looks_like_json(&out));
            let (h, back) = decode_any(&out, &MessageKey::public()).expect("decodes");
            let refused = decode_any(&out, &crate::codec::tests::key()).expect_err("a keyed receiver");
            assert_eq!(refused.reason(), "unauthenticated");
            assert_eq!(
                (h.version, h.seq, h.sender),
                (JSON_VERSION, 4, Origin::Agent(UserId(2)))
            );
            match (&msg, &back) {
                // A JSON batch is always active; its tick is the sender's counter.
                (Message::Sensors(a), Message::Sensors(b)) => {
                    assert_eq!((b.tick, b.active, &b.batch), (4, true, &a.batch));
                }
                // The estimate's user is the message's agent; the summary size is the binary's.
                (Message::Estimate(a), Message::Estimate(b)) => {
                    assert_eq!(b.estimate.clusters, a.estimate.clusters);
                    assert_eq!(b.estimate.position_m, a.estimate.position_m);
                    assert_eq!(b.estimate.credible90_m, a.estimate.credible90_m);
                    assert_eq!(b.estimate.heading_rad, a.estimate.heading_rad);
                    assert_eq!((b.steps, b.peer_updates, b.summary_bytes), (a.steps, a.peer_updates, 0));
                }
                _ => assert_eq!(back, msg),
            }
        }
    }

    #[test]
    fn each_schema_parses_and_names_its_type() {
        for (name, text) in JSON_SCHEMAS {
            let schema: Value = serde_json::from_str(text).expect(name);
            assert_eq!(schema["properties"]["type"]["const"], name, "{name}");
            let kinds: Vec<&str> = MessageKind::ALL.iter().map(|k| k.name()).collect();
            assert!(kinds.contains(&name), "{name} names no message kind");
        }
    }

    #[test]
    fn an_estimate_names_its_frame_and_an_infinite_radius_is_null() {
        let msg = Message::Estimate(EstimateReport {
            estimate: Estimate {
                user: UserId(2),
                credible90_m: f64::INFINITY,
                ..Estimate::default()
            },
            ..EstimateReport::default()
        });
        let v: Value = serde_json::from_slice(&json(&msg)).expect("JSON");
        assert_eq!(v["frame"], "site/floor");
        assert_eq!(v["type"], "estimate");
        assert!(v["radius90_m"].is_null() && v["cov_m2"].is_null() && v["heading_rad"].is_null());
        let Message::Estimate(back) = decode(&json(&msg)).expect("decodes").1 else {
            panic!("an estimate")
        };
        assert_eq!(back.estimate.credible90_m, f64::INFINITY);
    }

    #[test]
    fn bad_json_is_refused_with_its_reason() {
        let good = json(&Message::Control(Control::Bye {
            agent: UserId(2),
            stats: NodeStats::default(),
        }));
        let text = String::from_utf8(good.clone()).expect("utf-8");
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..good.len() / 2].to_vec(), "truncated"),
            (text.replace("\"version\":1", "\"version\":9").into_bytes(), "unsupported-version"),
            (text.replace("\"version\":1", "\"version\":\"1\"").into_bytes(), "malformed"),
            (text.replace("\"type\":\"control\"", "\"type\":\"selfie\"").into_bytes(), "unknown-type"),
            (
                br#"{"type":"sensors","version":1,"agent":1,"seq":0,"sent_ns":0,"batch":{"stamp_ns":0,"accel":[{"stamp_ns":0,"accel_mps2":[NaN,0,9.8]}],"mag":[],"rfid":[],"ranges":[]}}"#.to_vec(),
                "non-finite",
            ),
            (
                br#"{"type":"sensors","version":1,"agent":1,"seq":0,"sent_ns":0,"batch":{"stamp_ns":0}}"#.to_vec(),
                "malformed",
            ),
            (b"{}".to_vec(), "malformed"),
            (b"{\"version\":1}".to_vec(), "malformed"),
        ];
        for (bytes, reason) in cases {
            let e = decode_any(&bytes, &MessageKey::public()).expect_err(&String::from_utf8_lossy(&bytes));
            assert_eq!(e.reason(), reason, "{e}: {}", String::from_utf8_lossy(&bytes));
        }
        assert_eq!(
            decode_any(b"garbage", &MessageKey::public())
                .expect_err("garbage")
                .reason(),
            "not-coloc"
        );
    }
}
