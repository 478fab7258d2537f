//! zenoh backend: TCP or TLS peers, for the field (and for multi-process runs without shared
//! memory).
//!
//! - **Links**: `tcp/` and `tls/` (with client certificates when the config file sets
//!   `transport/link/tls/enable_mtls`; [`crate::certs`] makes them), user/password
//!   authentication; a config section this build cannot honour is refused naming its key
//!   ([`crate::TransportError::ZenohUnsupported`]).
//! - **Peer mode** with explicit endpoints. Unless the user's config file sets them, this
//!   backend sets: `mode = "peer"`, `scouting/multicast/enabled = false` (no multicast
//!   discovery), `scouting/gossip/enabled = true` (a peer learns the loopback/listen locators of
//!   the peers of its peers and connects to them, so processes that all connect to one
//!   well-known peer — the world — form a full mesh), `listen/endpoints =
//!   ["tcp/127.0.0.1:0"]` (or [`ZenohOptions::listen`]), `connect/endpoints =
//!   `[`ZenohOptions::connect`] and a faster connect retry (50 ms → 1 s instead of 1 s → 4 s).
//!   A JSON5 config file ([`ZenohOptions::config_file`]) is the base; any key it sets is left
//!   alone (giving the same key both in the file and as an option is an error).
//! - **Client mode** ([`ZenohOptions::mode`] or the file's `mode: "client"`): no listener at all
//!   (`listen/endpoints: []`; one given is refused), at least one router in
//!   `connect/endpoints`, and `connect/timeout_ms` [`CLIENT_CONNECT_TIMEOUT_MS`], after which
//!   opening fails naming the routers. Router mode listens where it is told.
//! - A multi-thread tokio runtime with one worker is owned by the transport (zenoh panics on a
//!   current-thread runtime); session and declarations are resolved on it, puts are
//!   synchronous. Do not call this API from inside an async runtime.
//! - Subscribers are callbacks that push into a bounded queue (drop oldest, counted) and wake
//!   the transport's condition variable; [`crate::wait_any`] blocks on it.
//! - Each put carries a 16-byte attachment (publisher id, sequence number): subscribers count
//!   sequence gaps as lost messages (e.g. belief summaries dropped under congestion).
//! - `CongestionControl::Block` for [`crate::Qos::Reliable`] publishers, `Drop` for
//!   [`crate::Qos::Latest`] ones.
//! - Liveness: each publisher declares a liveliness token below its topic
//!   ([`crate::Topic::liveliness_key`]); each subscriber watches them, so
//!   [`crate::Subscriber::publishers`] drops within milliseconds when a publisher process is
//!   killed (its TCP link closes), or after the link lease (10 s by default) when it freezes.
//! - Publications sent before a subscriber's declaration has reached the publisher's session
//!   are lost: use [`crate::wait_for_subscribers`] or [`ZenohTransport::wait_for_peers`].

use std::collections::{HashSet, VecDeque};
use std::hash::{Hash, Hasher};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ::zenoh::Wait;
use ::zenoh::qos::CongestionControl;
use ::zenoh::sample::{Sample, SampleKind};

use crate::{
    Admit, BackendKind, Encoding, GapCounter, Publisher, Qos, Signal, Subscriber, Topic, Transport, TransportError,
    WaitHandle, WaitInner, ZenohMode, ZenohOptions, check_depth, check_payload, check_publishable,
};

/// A zenoh failure while doing `context`.
fn zen<E: Into<crate::BoxError>>(context: impl Into<String>) -> impl FnOnce(E) -> TransportError {
    TransportError::backend(BackendKind::Zenoh, context)
}

/// What the user's file sets at `path` (`/`-separated), if anything.
fn user_value<'a>(user: &'a serde_json::Value, path: &str) -> Option<&'a serde_json::Value> {
    path.split('/').try_fold(user, |v, chunk| v.get(chunk))
}

fn user_sets(user: &serde_json::Value, path: &str) -> bool {
    user_value(user, path).is_some()
}

fn json_list(items: &[String]) -> String {
    serde_json::Value::from(items.to_vec()).to_string()
}

/// The link protocols this build of zenoh has (cargo features `transport_tcp`,
/// `transport_tls`).
pub const LINK_PROTOCOLS: [&str; 2] = ["tcp", "tls"];

/// Config sections that select something this build was compiled without: zenoh would ignore
/// them (or fail later with a message naming no key), leaving a deployment less protected than
/// its file says. (key, what to do instead).
const NOT_COMPILED: [(&str, &str); 4] = [
    (
        "transport/auth/pubkey",
        "public-key authentication is not compiled in (zenoh 1.10 never reads its known_keys_file); \
         use transport/auth/usrpwd or TLS client certificates (transport/link/tls/enable_mtls)",
    ),
    (
        "transport/shared_memory",
        "zenoh shared memory is not compiled in; processes on one host use --transport iceoryx2",
    ),
    ("transport/unicast/compression", "link compression is not compiled in"),
    (
        "plugins",
        "zenoh plugins are not compiled in; run a zenohd router for them",
    ),
];

/// The endpoints of a `listen/endpoints` or `connect/endpoints` value: a list, or per mode
/// (`{ router: [...], peer: [...], client: [...] }`).
fn endpoints_of(value: &serde_json::Value) -> Vec<&str> {
    match value {
        serde_json::Value::Array(items) => items.iter().filter_map(serde_json::Value::as_str).collect(),
        serde_json::Value::Object(modes) => modes.values().flat_map(endpoints_of).collect(),
        _ => Vec::new(),
    }
}

fn unsupported(key: &str, why: String) -> TransportError {
    TransportError::ZenohUnsupported {
        key: key.to_string(),
        why,
    }
}

/// Refuses the sections of the user's file that this build cannot honour (before zenoh reads
/// the file, whose own message for half a credential names no key).
fn check_sections(user: &serde_json::Value) -> Result<(), TransportError> {
    for (key, why) in NOT_COMPILED {
        let value = user_value(user, key);
        // `enabled: false` (or an empty section) asks for nothing.
        let asks = value.is_some_and(|v| match v.get("enabled") {
            Some(enabled) => enabled.as_bool() != Some(false),
            None => v.as_object().is_none_or(|o| !o.is_empty()),
        });
        if asks {
            return Err(unsupported(key, why.to_string()));
        }
    }
    let usrpwd = user_value(user, "transport/auth/usrpwd");
    if let Some(u) = usrpwd {
        let has = |k: &str| u.get(k).is_some_and(|v| !v.is_null());
        if has("user") != has("password") {
            return Err(unsupported(
                "transport/auth/usrpwd",
                "`user` and `password` go together (a listener checks them against its \
                 dictionary_file)"
                    .into(),
            ));
        }
    }
    Ok(())
}

/// The endpoints `config` holds under `key` (`listen/endpoints` or `connect/endpoints`).
fn endpoints(config: &::zenoh::Config, key: &str) -> Result<Vec<String>, TransportError> {
    let bad = |e: crate::BoxError| TransportError::ZenohConfig {
        what: key.to_string(),
        source: e,
    };
    let json = config.get_json(key).map_err(bad)?;
    let value: serde_json::Value = serde_json::from_str(&json).map_err(|e| bad(e.into()))?;
    Ok(endpoints_of(&value).into_iter().map(str::to_string).collect())
}

/// Refuses endpoints of a link protocol this build has not (from the file or the options).
fn check_endpoints(config: &::zenoh::Config) -> Result<(), TransportError> {
    for key in ["listen/endpoints", "connect/endpoints"] {
        for ep in endpoints(config, key)? {
            let proto = ep.split_once('/').map_or(ep.as_str(), |p| p.0);
            if !LINK_PROTOCOLS.contains(&proto) {
                return Err(unsupported(
                    key,
                    format!(
                        "endpoint `{ep}`: this build has zenoh links {} only",
                        LINK_PROTOCOLS.join(" and ")
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// How long a client waits for a link to one of its routers before giving up.
pub const CLIENT_CONNECT_TIMEOUT_MS: u64 = 10_000;

/// The zenoh config this backend opens with (exposed for inspection and tests).
pub fn build_config(options: &ZenohOptions) -> Result<::zenoh::Config, TransportError> {
    let (mut config, user) = match &options.config_file {
        Some(path) => {
            let bad = |e: crate::BoxError| TransportError::ZenohConfig {
                what: path.display().to_string(),
                source: e,
            };
            let text = std::fs::read_to_string(path).map_err(|e| bad(e.into()))?;
            let user: serde_json::Value = json5::from_str(&text).map_err(|e| bad(e.into()))?;
            check_sections(&user)?;
            let config = ::zenoh::Config::from_json5(&text).map_err(bad)?;
            (config, user)
        }
        None => (::zenoh::Config::default(), serde_json::Value::Null),
    };
    let mut set = |key: &str, json: String| -> Result<(), TransportError> {
        if user_sets(&user, key) {
            return Ok(());
        }
        config
            .insert_json5(key, &json)
            .map_err(|e| TransportError::ZenohConfig {
                what: format!("{key} = {json}"),
                source: e,
            })
    };
    let file_mode = user_value(&user, "mode").and_then(serde_json::Value::as_str);
    if let (Some(m), Some(f)) = (options.mode, file_mode)
        && m.as_str() != f
    {
        return Err(TransportError::ZenohConflict("mode"));
    }
    let mode = options.mode.map(ZenohMode::as_str).or(file_mode).unwrap_or("peer");
    set("mode", format!("{mode:?}"))?;
    if options.multicast_scouting && user_sets(&user, "scouting/multicast/enabled") {
        return Err(TransportError::ZenohConflict("scouting/multicast/enabled"));
    }
    set("scouting/multicast/enabled", options.multicast_scouting.to_string())?;
    set("scouting/gossip/enabled", "true".into())?;
    set(
        "connect/retry",
        "{ period_init_ms: 50, period_max_ms: 1000, period_increase_factor: 2 }".into(),
    )?;
    for (key, given) in [
        ("listen/endpoints", &options.listen),
        ("connect/endpoints", &options.connect),
    ] {
        if !given.is_empty() && user_sets(&user, key) {
            return Err(TransportError::ZenohConflict(key));
        }
    }
    set("connect/endpoints", json_list(&options.connect))?;
    let file_lists = |key| user_value(&user, key).is_some_and(|v| !endpoints_of(v).is_empty());
    if mode == ZenohMode::Client.as_str() {
        if !options.listen.is_empty() || file_lists("listen/endpoints") {
            return Err(unsupported(
                "listen/endpoints",
                "a client opens no listener: it reaches the site through the routers it connects to".into(),
            ));
        }
        if options.connect.is_empty() && !file_lists("connect/endpoints") {
            return Err(unsupported(
                "connect/endpoints",
                "a client needs the site's router(s) to connect to".into(),
            ));
        }
        set("listen/endpoints", "[]".into())?;
        // Wait for a router that starts a little later, then fail naming it, not forever.
        set("connect/timeout_ms", CLIENT_CONNECT_TIMEOUT_MS.to_string())?;
    } else {
        let listen = if options.listen.is_empty() {
            // A session with a TLS certificate listens on TLS only.
            let proto = if user_sets(&user, "transport/link/tls/listen_certificate") {
                "tls"
            } else {
                "tcp"
            };
            vec![format!("{proto}/127.0.0.1:0")]
        } else {
            options.listen.clone()
        };
        set("listen/endpoints", json_list(&listen))?;
    }
    check_endpoints(&config)?;
    Ok(config)
}

#[derive(Debug)]
struct Inner {
    runtime: tokio::runtime::Runtime,
    session: ::zenoh::Session,
    signal: Arc<Signal>,
    zid_hash: u64,
    next_publisher: AtomicU64,
}

impl Drop for Inner {
    fn drop(&mut self) {
        let session = self.session.clone();
        let _ = self.runtime.block_on(async move { session.close().await });
    }
}

/// The zenoh backend: one session (cheap to clone; clones share it). `Send + Sync`.
#[derive(Debug, Clone)]
pub struct ZenohTransport {
    inner: Arc<Inner>,
}

impl ZenohTransport {
    /// Opens a session (see the module docs for the settings).
    pub fn new(options: &ZenohOptions) -> Result<Self, TransportError> {
        let config = build_config(options)?;
        let context = match config.get_json("mode").as_deref() {
            Ok("\"client\"") => format!(
                "opening a client session: no link to its routers {} within {} s (is a router up there? \
                 do this identity's certificate authority and credentials match the site's?)",
                endpoints(&config, "connect/endpoints")?.join(", "),
                CLIENT_CONNECT_TIMEOUT_MS / 1000
            ),
            _ => "opening session".to_string(),
        };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("coloc-zenoh")
            .enable_all()
            .build()
            .map_err(zen("tokio runtime"))?;
        let session = runtime
            .block_on(async { ::zenoh::open(config).await })
            .map_err(zen(context))?;
        let mut h = std::collections::hash_map::DefaultHasher::new();
        session.zid().to_string().hash(&mut h);
        std::process::id().hash(&mut h);
        let zid_hash = h.finish();
        Ok(Self {
            inner: Arc::new(Inner {
                runtime,
                session,
                signal: Arc::new(Signal::default()),
                zid_hash,
                next_publisher: AtomicU64::new(0),
            }),
        })
    }

    /// This session's zenoh id.
    pub fn zid(&self) -> String {
        self.inner.session.zid().to_string()
    }

    /// Number of peers this session is connected to.
    pub fn peers(&self) -> usize {
        let session = self.inner.session.clone();
        self.inner
            .runtime
            .block_on(async move { session.info().peers_zid().await.count() })
    }

    /// Polls (every 2 ms) until at least `n` peers are connected or `timeout` passes; returns
    /// the last count.
    pub fn wait_for_peers(&self, n: usize, timeout: Duration) -> usize {
        let deadline = Instant::now() + timeout;
        loop {
            let count = self.peers();
            if count >= n || Instant::now() >= deadline {
                return count;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Transport for ZenohTransport {
    fn kind(&self) -> BackendKind {
        BackendKind::Zenoh
    }

    fn publisher(&self, topic: &Topic, qos: Qos) -> Result<Box<dyn Publisher>, TransportError> {
        check_publishable(topic)?;
        let congestion = match qos {
            Qos::Reliable => CongestionControl::Block,
            Qos::Latest => CongestionControl::Drop,
        };
        let n = self.inner.next_publisher.fetch_add(1, Ordering::Relaxed);
        let id = self.inner.zid_hash.wrapping_add(n.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let session = self.inner.session.clone();
        let key = topic.key().to_string();
        let token_key = topic.liveliness_key(id);
        let (publisher, token) = self
            .inner
            .runtime
            .block_on(async move {
                let publisher = session.declare_publisher(key).congestion_control(congestion).await?;
                let token = session.liveliness().declare_token(token_key).await?;
                Ok::<_, ::zenoh::Error>((publisher, token))
            })
            .map_err(zen(format!("publisher on {topic}")))?;
        Ok(Box::new(ZPublisher {
            topic: topic.clone(),
            publisher,
            _token: token,
            id,
            seq: 0,
        }))
    }

    fn subscriber(&self, topic: &Topic, depth: usize) -> Result<Box<dyn Subscriber>, TransportError> {
        self.subscribe(topic, depth, None)
    }

    fn subscriber_admitting(
        &self,
        topic: &Topic,
        depth: usize,
        admit: Admit,
    ) -> Result<Box<dyn Subscriber>, TransportError> {
        self.subscribe(topic, depth, Some(admit))
    }
}

impl ZenohTransport {
    fn subscribe(
        &self,
        topic: &Topic,
        depth: usize,
        admit: Option<Admit>,
    ) -> Result<Box<dyn Subscriber>, TransportError> {
        check_depth(depth)?;
        let shared = Arc::new(Shared {
            depth,
            state: Mutex::new(State {
                queue: VecDeque::new(),
                dropped: 0,
                refused: 0,
                gaps: GapCounter::new(),
            }),
            alive: Mutex::new(HashSet::new()),
            admit,
        });
        let session = self.inner.session.clone();
        let key = topic.key().to_string();
        let pattern = topic.liveliness_pattern();
        let (on_data, on_alive) = (shared.clone(), shared.clone());
        let (sig_data, sig_alive) = (self.inner.signal.clone(), self.inner.signal.clone());
        let (subscriber, liveliness) = self
            .inner
            .runtime
            .block_on(async move {
                let subscriber = session
                    .declare_subscriber(key)
                    .callback(move |sample: Sample| {
                        on_data.push(&sample);
                        sig_data.notify();
                    })
                    .await?;
                let liveliness = session
                    .liveliness()
                    .declare_subscriber(pattern)
                    .history(true)
                    .callback(move |sample: Sample| {
                        let key = sample.key_expr().as_str().to_string();
                        let mut alive = on_alive.alive.lock().unwrap_or_else(|e| e.into_inner());
                        match sample.kind() {
                            SampleKind::Put => alive.insert(key),
                            SampleKind::Delete => alive.remove(&key),
                        };
                        drop(alive);
                        sig_alive.notify();
                    })
                    .await?;
                Ok::<_, ::zenoh::Error>((subscriber, liveliness))
            })
            .map_err(zen(format!("subscriber on {topic}")))?;
        Ok(Box::new(ZSubscriber {
            topic: topic.clone(),
            shared,
            signal: self.inner.signal.clone(),
            _subscriber: subscriber,
            _liveliness: liveliness,
        }))
    }
}

struct ZPublisher {
    topic: Topic,
    publisher: ::zenoh::pubsub::Publisher<'static>,
    _token: ::zenoh::liveliness::LivelinessToken,
    id: u64,
    seq: u64,
}

impl std::fmt::Debug for ZPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZPublisher")
            .field("topic", &self.topic)
            .field("seq", &self.seq)
            .finish()
    }
}

impl Publisher for ZPublisher {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn send_as(&mut self, bytes: &[u8], encoding: Encoding) -> Result<(), TransportError> {
        check_payload(bytes)?;
        let mut attachment = Vec::with_capacity(16);
        attachment.extend_from_slice(&self.id.to_le_bytes());
        attachment.extend_from_slice(&self.seq.to_le_bytes());
        self.publisher
            .put(bytes.to_vec())
            .encoding(match encoding {
                Encoding::Binary => ::zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM,
                Encoding::Json => ::zenoh::bytes::Encoding::APPLICATION_JSON,
            })
            .attachment(attachment)
            .wait()
            .map_err(zen(format!("put on {}", self.topic)))?;
        self.seq += 1;
        Ok(())
    }

    fn has_subscribers(&self) -> Result<bool, TransportError> {
        self.publisher
            .matching_status()
            .wait()
            .map(|s| s.matching())
            .map_err(zen(format!("matching status on {}", self.topic)))
    }
}

#[derive(Debug)]
struct State {
    /// Each message with the key it came under.
    queue: VecDeque<crate::Keyed>,
    dropped: u64,
    refused: u64,
    gaps: GapCounter<u64>,
}

struct Shared {
    depth: usize,
    state: Mutex<State>,
    alive: Mutex<HashSet<String>>,
    admit: Option<Admit>,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared")
            .field("depth", &self.depth)
            .finish_non_exhaustive()
    }
}

impl Shared {
    fn push(&self, sample: &Sample) {
        let bytes = sample.payload().to_bytes().into_owned();
        let admitted = self.admit.as_ref().is_none_or(|admit| admit(&bytes));
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if !admitted {
            // Before its sequence number is looked at: a forged attachment cannot hide a gap.
            st.refused += 1;
            return;
        }
        if let Some(att) = sample.attachment() {
            let att = att.to_bytes();
            if let (Some(id), Some(seq)) = (
                att.get(0..8).and_then(|s| <[u8; 8]>::try_from(s).ok()),
                att.get(8..16).and_then(|s| <[u8; 8]>::try_from(s).ok()),
            ) {
                st.gaps.observe(u64::from_le_bytes(id), u64::from_le_bytes(seq), false);
            }
        }
        if st.queue.len() >= self.depth {
            st.queue.pop_front();
            st.dropped += 1;
        }
        st.queue.push_back((sample.key_expr().as_str().into(), bytes));
    }
}

struct ZSubscriber {
    topic: Topic,
    shared: Arc<Shared>,
    signal: Arc<Signal>,
    _subscriber: ::zenoh::pubsub::Subscriber<()>,
    _liveliness: ::zenoh::pubsub::Subscriber<()>,
}

impl std::fmt::Debug for ZSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZSubscriber").field("topic", &self.topic).finish()
    }
}

impl Subscriber for ZSubscriber {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn try_recv_keyed(&mut self) -> Result<Option<crate::Keyed>, TransportError> {
        Ok(self
            .shared
            .state
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .queue
            .pop_front())
    }

    fn has_pending(&self) -> Result<bool, TransportError> {
        Ok(!self
            .shared
            .state
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .queue
            .is_empty())
    }

    fn dropped(&self) -> u64 {
        let st = self.shared.state.lock().unwrap_or_else(|e| e.into_inner());
        st.dropped + st.gaps.lost()
    }

    fn refused(&self) -> u64 {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner()).refused
    }

    fn publishers(&mut self) -> Result<usize, TransportError> {
        Ok(self.shared.alive.lock().unwrap_or_else(|e| e.into_inner()).len())
    }

    fn live_keys(&mut self) -> Result<Vec<String>, TransportError> {
        let alive = self.shared.alive.lock().unwrap_or_else(|e| e.into_inner());
        let keys: std::collections::BTreeSet<&str> = alive.iter().filter_map(|t| Topic::of_liveliness_key(t)).collect();
        Ok(keys.into_iter().map(str::to_string).collect())
    }

    fn wait_handle(&self) -> WaitHandle<'_> {
        WaitHandle(WaitInner::Signal(&self.signal))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(config: &::zenoh::Config, key: &str) -> String {
        config.get_json(key).unwrap()
    }

    #[test]
    fn safe_defaults_without_a_file() {
        let c = build_config(&ZenohOptions::endpoints(&[], &["tcp/127.0.0.1:7447"])).unwrap();
        assert_eq!(get(&c, "mode"), "\"peer\"");
        assert_eq!(get(&c, "scouting/multicast/enabled"), "false");
        assert_eq!(get(&c, "scouting/gossip/enabled"), "true");
        assert_eq!(get(&c, "listen/endpoints"), "[\"tcp/127.0.0.1:0\"]");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tcp/127.0.0.1:7447\"]");
    }

    #[test]
    fn a_client_listens_on_nothing_and_needs_a_router() {
        let client = |listen: &[&str], connect: &[&str]| {
            build_config(&ZenohOptions {
                mode: Some(ZenohMode::Client),
                ..ZenohOptions::endpoints(listen, connect)
            })
        };
        let c = client(&[], &["tls/198.51.100.1:7447"]).unwrap();
        assert_eq!(get(&c, "mode"), "\"client\"");
        assert_eq!(get(&c, "listen/endpoints"), "[]");
        assert_eq!(get(&c, "connect/timeout_ms"), CLIENT_CONNECT_TIMEOUT_MS.to_string());
        let refused = |r: Result<::zenoh::Config, TransportError>| match r {
            Err(TransportError::ZenohUnsupported { key, .. }) => key,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            refused(client(&["tcp/127.0.0.1:0"], &["tcp/127.0.0.1:7447"])),
            "listen/endpoints"
        );
        assert_eq!(refused(client(&[], &[])), "connect/endpoints");
        // Multicast only when asked; a mode the file contradicts is an error, one it repeats is not.
        let multicast = build_config(&ZenohOptions {
            multicast_scouting: true,
            ..ZenohOptions::default()
        })
        .unwrap();
        assert_eq!(get(&multicast, "scouting/multicast/enabled"), "true");
        let path = std::env::temp_dir().join(format!("coloc-zenoh-mode-{}.json5", std::process::id()));
        std::fs::write(
            &path,
            "{ mode: \"client\", connect: { endpoints: [\"tcp/127.0.0.1:7447\"] } }",
        )
        .unwrap();
        let with = |mode| {
            build_config(&ZenohOptions {
                mode: Some(mode),
                config_file: Some(path.clone()),
                ..ZenohOptions::default()
            })
        };
        assert!(with(ZenohMode::Client).is_ok());
        assert!(matches!(
            with(ZenohMode::Router),
            Err(TransportError::ZenohConflict("mode"))
        ));
        // A session holding a TLS certificate listens on TLS by default.
        std::fs::write(
            &path,
            "{ transport: { link: { tls: { listen_certificate: \"c.pem\" } } } }",
        )
        .unwrap();
        let tls = build_config(&ZenohOptions {
            config_file: Some(path.clone()),
            ..ZenohOptions::default()
        })
        .unwrap();
        assert_eq!(get(&tls, "listen/endpoints"), "[\"tls/127.0.0.1:0\"]");
        std::fs::remove_file(&path).ok();
    }

    #[test]
    fn the_users_file_wins() {
        let dir = std::env::temp_dir().join(format!("coloc-zenoh-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("field.json5");
        std::fs::write(
            &path,
            "{ // field config\n  scouting: { multicast: { enabled: true } },\n  listen: { endpoints: [\"tcp/127.0.0.1:17447\"] },\n}\n",
        )
        .unwrap();
        let options = ZenohOptions {
            config_file: Some(path.clone()),
            ..Default::default()
        };
        let c = build_config(&options).unwrap();
        assert_eq!(
            get(&c, "scouting/multicast/enabled"),
            "true",
            "user's multicast setting kept"
        );
        assert_eq!(get(&c, "listen/endpoints"), "[\"tcp/127.0.0.1:17447\"]");
        assert_eq!(get(&c, "scouting/gossip/enabled"), "true");
        assert_eq!(get(&c, "mode"), "\"peer\"");
        // Setting the same key twice is refused rather than silently resolved.
        let both = ZenohOptions {
            listen: vec!["tcp/127.0.0.1:1".into()],
            ..options
        };
        assert!(matches!(
            build_config(&both),
            Err(TransportError::ZenohConflict("listen/endpoints"))
        ));
        std::fs::write(&path, "{ mode: ").unwrap();
        let e = build_config(&ZenohOptions {
            config_file: Some(path.clone()),
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("field.json5"), "{e}");
        let missing = ZenohOptions {
            config_file: Some(dir.join("nope.json5")),
            ..Default::default()
        };
        assert!(build_config(&missing).unwrap_err().to_string().contains("nope.json5"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_section_this_build_cannot_honour_is_refused_by_its_key() {
        let dir = std::env::temp_dir().join(format!("coloc-zenoh-unsupported-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("field.json5");
        let refused = |text: &str| -> String {
            std::fs::write(&path, text).unwrap();
            match build_config(&ZenohOptions {
                config_file: Some(path.clone()),
                ..Default::default()
            }) {
                Err(TransportError::ZenohUnsupported { key, .. }) => key,
                other => panic!("{text}: {other:?}"),
            }
        };
        assert_eq!(
            refused("{ transport: { auth: { pubkey: { key_size: 2048 } } } }"),
            "transport/auth/pubkey"
        );
        assert_eq!(
            refused("{ transport: { auth: { usrpwd: { user: \"a\" } } } }"),
            "transport/auth/usrpwd"
        );
        assert_eq!(
            refused("{ transport: { shared_memory: { enabled: true } } }"),
            "transport/shared_memory"
        );
        assert_eq!(
            refused("{ listen: { endpoints: [\"quic/127.0.0.1:17448\"] } }"),
            "listen/endpoints"
        );
        assert_eq!(
            refused("{ connect: { endpoints: { peer: [\"udp/127.0.0.1:17448\"] } } }"),
            "connect/endpoints"
        );
        // What it can honour passes, and so does a section switched off.
        std::fs::write(
            &path,
            "{ transport: { shared_memory: { enabled: false }, auth: { usrpwd: { user: \"a\", password: \"b\" } } },\n  listen: { endpoints: [\"tls/127.0.0.1:17448\"] } }",
        )
        .unwrap();
        build_config(&ZenohOptions {
            config_file: Some(path.clone()),
            ..Default::default()
        })
        .unwrap();
        let e = build_config(&ZenohOptions::endpoints(&["udp/127.0.0.1:17449"], &[])).unwrap_err();
        assert!(e.to_string().contains("udp/127.0.0.1:17449"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
