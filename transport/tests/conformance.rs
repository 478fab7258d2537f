//! One conformance suite, run against every backend (`mem`, `iceoryx2`, `zenoh`), plus real
//! cross-process cases for iceoryx2 and zenoh (the remote side is the crate's
//! `coloc-transport-peer` binary). Loopback only.

// Test code: helpers outside #[test] functions unwrap too.
#![allow(clippy::unwrap_used)]

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

mod common;
use common::Peer;

use coloc_transport::iceoryx2::IceoryxTransport;
use coloc_transport::mem::MemTransport;
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{
    Audience, BackendKind, IceoryxOptions, MAX_DEPTH, MAX_PAYLOAD_BYTES, Qos, Subscriber, Topic, Transport,
    TransportError, ZenohOptions, loopback_endpoint, recv_timeout, wait_any, wait_for_publishers, wait_for_subscribers,
};

const WAIT: Duration = Duration::from_secs(5);

fn unique_run() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!("t{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// Something `Send` that opens the publishing side of a [`pair`] (on any thread).
#[derive(Clone)]
enum Side {
    Mem(MemTransport),
    Iceoryx2,
    Zenoh(ZenohTransport),
}

impl Side {
    fn open(&self) -> Box<dyn Transport> {
        match self {
            Side::Mem(m) => Box::new(m.clone()),
            Side::Iceoryx2 => Box::new(IceoryxTransport::new(&IceoryxOptions::new(4)).unwrap()),
            Side::Zenoh(z) => Box::new(z.clone()),
        }
    }
}

/// Two transports of one backend: `a` publishes, `b` subscribes (mem: one bus; iceoryx2: two
/// nodes; zenoh: two sessions, `b` connected to `a` over TCP loopback).
fn pair_side(kind: BackendKind) -> (Side, Box<dyn Transport>) {
    match kind {
        BackendKind::Mem => {
            let bus = MemTransport::new();
            (Side::Mem(bus.clone()), Box::new(bus))
        }
        BackendKind::Iceoryx2 => (
            Side::Iceoryx2,
            Box::new(IceoryxTransport::new(&IceoryxOptions::new(4)).unwrap()),
        ),
        BackendKind::Zenoh => {
            let ep = loopback_endpoint(free_port());
            let a = ZenohTransport::new(&ZenohOptions::endpoints(&[&ep], &[])).unwrap();
            let b = ZenohTransport::new(&ZenohOptions::endpoints(&[], &[&ep])).unwrap();
            assert_eq!(b.wait_for_peers(1, WAIT), 1, "zenoh peers did not connect");
            (Side::Zenoh(a), Box::new(b))
        }
    }
}

fn pair(kind: BackendKind) -> (Box<dyn Transport>, Box<dyn Transport>) {
    let (a, b) = pair_side(kind);
    (a.open(), b)
}

fn msg(tag: u8, i: u32, len: usize) -> Vec<u8> {
    let mut v: Vec<u8> = (0..len)
        .map(|k| (k as u32).wrapping_mul(31).wrapping_add(i) as u8)
        .collect();
    if len >= 5 {
        v[0] = tag;
        v[1..5].copy_from_slice(&i.to_le_bytes());
    }
    v
}

fn index(m: &[u8]) -> (u8, u32) {
    (m[0], u32::from_le_bytes(m[1..5].try_into().unwrap()))
}

fn recv(sub: &mut dyn Subscriber) -> Vec<u8> {
    recv_timeout(sub, WAIT)
        .unwrap()
        .expect("message did not arrive in time")
}

fn wait_until(mut cond: impl FnMut() -> bool, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    cond()
}

macro_rules! for_all_backends {
    ($($case:ident),* $(,)?) => {$(
        mod $case {
            use super::*;
            #[test]
            fn mem() {
                super::$case(BackendKind::Mem)
            }
            #[test]
            fn iceoryx2() {
                super::$case(BackendKind::Iceoryx2)
            }
            #[test]
            fn zenoh() {
                super::$case(BackendKind::Zenoh)
            }
        }
    )*};
}

for_all_backends!(
    ordering_per_publisher,
    late_subscriber,
    large_payloads,
    full_buffer,
    vanished_publisher,
    wait_any_many,
    pattern_subscriber
);

/// Two publishers on one topic: each one's messages arrive complete and in order.
fn ordering_per_publisher(kind: BackendKind) {
    let (a, b) = pair(kind);
    let topic = Topic::new(format!("{}/1/control", unique_run())).unwrap();
    let mut sub = b.subscriber(&topic, MAX_DEPTH).unwrap();
    let mut p1 = a.publisher(&topic, Qos::Reliable).unwrap();
    let mut p2 = a.publisher(&topic, Qos::Reliable).unwrap();
    assert!(wait_for_subscribers(p1.as_ref(), WAIT).unwrap());
    assert!(wait_for_subscribers(p2.as_ref(), WAIT).unwrap());
    for i in 0..15 {
        p1.send(&msg(1, i, 16)).unwrap();
        p2.send(&msg(2, i, 16)).unwrap();
    }
    let mut next = [0u32; 3];
    for _ in 0..30 {
        let (tag, i) = index(&recv(sub.as_mut()));
        assert_eq!(i, next[tag as usize], "publisher {tag} out of order");
        next[tag as usize] += 1;
    }
    assert_eq!(next, [0, 15, 15]);
    assert_eq!(sub.try_recv().unwrap(), None);
    assert_eq!(sub.dropped(), 0);
}

/// A subscriber gets only what is published after it exists: no history, on every backend.
fn late_subscriber(kind: BackendKind) {
    let (a, b) = pair(kind);
    let topic = Topic::new(format!("{}/2/sensors", unique_run())).unwrap();
    let mut publisher = a.publisher(&topic, Qos::Reliable).unwrap();
    for i in 0..5 {
        publisher.send(&msg(0, i, 32)).unwrap();
    }
    let mut sub = b.subscriber(&topic, MAX_DEPTH).unwrap();
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    for i in 5..10 {
        publisher.send(&msg(0, i, 32)).unwrap();
    }
    let mut got = Vec::new();
    while got.last() != Some(&9) {
        got.push(index(&recv(sub.as_mut())).1);
    }
    // zenoh may also hand over messages that were still on their way when the subscription was
    // declared (it routes by what each session knows at the time); never out of order, and never
    // on the shared-memory or in-process buses.
    let early = got.iter().take_while(|i| **i < 5).count();
    if kind != BackendKind::Zenoh {
        assert_eq!(early, 0, "late subscriber got early messages: {got:?}");
    }
    assert_eq!(got[early..], [5, 6, 7, 8, 9], "{got:?}");
    assert!(got.windows(2).all(|w| w[0] < w[1]), "{got:?}");
    assert!(!wait_any(&[sub.as_ref()], Duration::from_millis(100)).unwrap());
    assert_eq!(sub.dropped(), 0);
}

/// 200 B, then 300 KiB (far beyond iceoryx2's first 4 KiB slice), then small again.
fn large_payloads(kind: BackendKind) {
    let (a, b) = pair(kind);
    let topic = Topic::new(format!("{}/3/estimate", unique_run())).unwrap();
    let mut sub = b.subscriber(&topic, 8).unwrap();
    let mut publisher = a.publisher(&topic, Qos::Reliable).unwrap();
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    let sizes = [200, 300 * 1024, 200, 5000, 300 * 1024, 0, 900 * 1024];
    for (i, &len) in sizes.iter().enumerate() {
        let m = msg(9, i as u32, len);
        publisher.send(&m).unwrap();
        let got = recv(sub.as_mut());
        assert_eq!(got.len(), len);
        assert!(got == m, "payload {i} ({len} B) corrupted");
    }
    let too_big = vec![0u8; MAX_PAYLOAD_BYTES + 1];
    assert!(matches!(
        publisher.send(&too_big),
        Err(TransportError::PayloadTooLarge { .. })
    ));
}

/// Depth 4, ten messages, nobody reading: the six oldest are dropped and counted.
fn full_buffer(kind: BackendKind) {
    let (a, b) = pair(kind);
    let topic = Topic::new(format!("{}/4/control", unique_run())).unwrap();
    assert!(matches!(b.subscriber(&topic, 0), Err(TransportError::BadDepth { .. })));
    assert!(matches!(
        b.subscriber(&topic, MAX_DEPTH + 1),
        Err(TransportError::BadDepth { .. })
    ));
    let mut sub = b.subscriber(&topic, 4).unwrap();
    let mut publisher = a.publisher(&topic, Qos::Reliable).unwrap();
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    for i in 0..10 {
        publisher.send(&msg(0, i, 24)).unwrap();
    }
    // mem and zenoh count a drop when it happens; iceoryx2 overwrites silently and the gap is
    // counted when the next sample of that publisher is read.
    if kind != BackendKind::Iceoryx2 {
        assert!(
            wait_until(|| sub.dropped() >= 6, WAIT),
            "only {} drops counted",
            sub.dropped()
        );
    }
    let mut got = vec![];
    while let Some(m) = sub.try_recv().unwrap() {
        got.push(index(&m).1);
    }
    assert_eq!(got, vec![6, 7, 8, 9], "the newest messages are kept");
    assert_eq!(sub.dropped(), 6);
    // The queue works normally afterwards.
    publisher.send(&msg(0, 10, 24)).unwrap();
    assert_eq!(index(&recv(sub.as_mut())).1, 10);
    assert_eq!(sub.dropped(), 6);
}

/// A pattern subscriber hears publishers of matching topics, those that start after it
/// too, sees each one's presence, and loses it when that publisher goes; iceoryx2 refuses one.
fn pattern_subscriber(kind: BackendKind) {
    let (a, b) = pair(kind);
    let run = unique_run();
    let pattern = Topic::pattern(format!("{run}/*/belief")).unwrap();
    if kind == BackendKind::Iceoryx2 {
        let e = b.subscriber(&pattern, 4).unwrap_err();
        assert!(matches!(e, TransportError::NoPatterns(..)), "{e}");
        return;
    }
    assert!(matches!(
        a.publisher(&pattern, Qos::Latest),
        Err(TransportError::PatternPublisher(_))
    ));
    let mut sub = b.subscriber(&pattern, 8).unwrap();
    let key = |agent: u32| format!("{run}/{agent}/belief");
    let mut p1 = a.publisher(&Topic::new(key(1)).unwrap(), Qos::Reliable).unwrap();
    let mut p2 = a.publisher(&Topic::new(key(2)).unwrap(), Qos::Reliable).unwrap();
    let _other = a
        .publisher(&Topic::new(format!("{run}/3/estimate")).unwrap(), Qos::Reliable)
        .unwrap();
    assert!(
        wait_until(|| sub.live_keys().unwrap() == vec![key(1), key(2)], WAIT),
        "presence: {:?}",
        sub.live_keys().unwrap()
    );
    assert!(wait_for_subscribers(p1.as_ref(), WAIT).unwrap() && wait_for_subscribers(p2.as_ref(), WAIT).unwrap());
    p1.send(&msg(1, 0, 8)).unwrap();
    p2.send(&msg(2, 0, 8)).unwrap();
    let mut got = vec![index(&recv(sub.as_mut())), index(&recv(sub.as_mut()))];
    got.sort_unstable();
    assert_eq!(got, vec![(1, 0), (2, 0)]);
    drop(p1);
    assert!(
        wait_until(|| sub.live_keys().unwrap() == vec![key(2)], WAIT),
        "a publisher that left is still present: {:?}",
        sub.live_keys().unwrap()
    );
    assert_eq!(sub.publishers().unwrap(), 1);
}

/// A publisher that goes away: no panic, no hang, the subscriber sees the publisher count drop.
fn vanished_publisher(kind: BackendKind) {
    let (a, b) = pair(kind);
    let topic = Topic::new(format!("{}/5/belief", unique_run())).unwrap();
    let mut sub = b.subscriber(&topic, 4).unwrap();
    let mut publisher = a.publisher(&topic, Qos::Reliable).unwrap();
    assert_eq!(wait_for_publishers(sub.as_mut(), 1, WAIT).unwrap(), 1);
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    publisher.send(&msg(0, 0, 8)).unwrap();
    assert_eq!(index(&recv(sub.as_mut())).1, 0);
    drop(publisher);
    assert!(
        wait_until(|| sub.publishers().unwrap() == 0, WAIT),
        "publisher still counted"
    );
    let t = Instant::now();
    assert!(!wait_any(&[sub.as_ref()], Duration::from_millis(150)).unwrap());
    assert!(t.elapsed() < Duration::from_secs(2), "wait_any overran its timeout");
    assert_eq!(sub.try_recv().unwrap(), None);
}

/// wait_any over several subscribers wakes for the one that got a message, and times out
/// when none does.
fn wait_any_many(kind: BackendKind) {
    let (side, b) = pair_side(kind);
    let run = unique_run();
    let topics: Vec<Topic> = (0..3)
        .map(|i| Topic::new(format!("{run}/{i}/belief")).unwrap())
        .collect();
    let mut subs: Vec<Box<dyn Subscriber>> = topics.iter().map(|t| b.subscriber(t, 4).unwrap()).collect();
    let t = Instant::now();
    {
        let refs: Vec<&dyn Subscriber> = subs.iter().map(|s| s.as_ref()).collect();
        assert!(!wait_any(&refs, Duration::from_millis(100)).unwrap());
    }
    let waited = t.elapsed();
    assert!(
        waited >= Duration::from_millis(90) && waited < Duration::from_secs(2),
        "timeout took {waited:?}"
    );
    // Another thread publishes on the third topic while this one blocks.
    let (ready_tx, ready_rx) = mpsc::channel();
    let topic = topics[2].clone();
    let sender = std::thread::spawn(move || {
        let a = side.open();
        let mut publisher = a.publisher(&topic, Qos::Reliable).unwrap();
        assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
        ready_tx.send(()).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        publisher.send(&msg(0, 7, 8)).unwrap();
        // Keep the publisher (and its shared memory) alive until the message is read.
        std::thread::sleep(Duration::from_millis(300));
    });
    ready_rx.recv_timeout(WAIT).unwrap();
    let t = Instant::now();
    let refs: Vec<&dyn Subscriber> = subs.iter().map(|s| s.as_ref()).collect();
    assert!(wait_any(&refs, WAIT).unwrap());
    assert!(
        t.elapsed() >= Duration::from_millis(30),
        "woke before the message was sent"
    );
    assert_eq!(subs[0].try_recv().unwrap(), None);
    assert_eq!(index(&subs[2].try_recv().unwrap().unwrap()).1, 7);
    sender.join().unwrap();
}

// ---------------------------------------------------------------------------------------------
// Cross-process cases: the peer binary is the remote side.

/// The parent's transport and the arguments that let a peer process reach it.
fn parent(kind: BackendKind) -> (Box<dyn Transport>, Vec<String>) {
    match kind {
        BackendKind::Iceoryx2 => (
            Box::new(IceoryxTransport::new(&IceoryxOptions::new(4)).unwrap()),
            vec!["--backend".into(), "iceoryx2".into(), "--max-agents".into(), "4".into()],
        ),
        BackendKind::Zenoh => {
            let ep = loopback_endpoint(free_port());
            let t = ZenohTransport::new(&ZenohOptions::endpoints(&[&ep], &[])).unwrap();
            (
                Box::new(t),
                vec!["--backend".into(), "zenoh".into(), "--connect".into(), ep],
            )
        }
        BackendKind::Mem => unreachable!("mem does not cross processes"),
    }
}

fn args(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

/// Parent → peer → parent: every message comes back intact and in order, 200 B and 300 KiB
/// alike, one at a time and in a burst.
fn cross_process_echo(kind: BackendKind) {
    let (t, mut peer_args) = parent(kind);
    let run = unique_run();
    let to_peer = Topic::new(format!("{run}/1/belief")).unwrap();
    let from_peer = Topic::new(format!("{run}/1/estimate")).unwrap();
    let mut sub = t.subscriber(&from_peer, MAX_DEPTH).unwrap();
    let mut publisher = t.publisher(&to_peer, Qos::Reliable).unwrap();
    peer_args.extend(args(&["--in", to_peer.key(), "--out", from_peer.key()]));
    let mut peer = Peer::spawn([vec!["echo".to_string()], peer_args].concat(), false);
    peer.expect("READY");
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    for i in 0..30u32 {
        let len = if i % 5 == 3 { 300 * 1024 } else { 200 };
        let m = msg(1, i, len);
        publisher.send(&m).unwrap();
        assert!(recv(sub.as_mut()) == m, "echo {i} ({len} B) differs");
    }
    for i in 0..20u32 {
        publisher.send(&msg(2, i, 200)).unwrap();
    }
    for i in 0..20u32 {
        assert_eq!(index(&recv(sub.as_mut())), (2, i), "burst out of order");
    }
    assert_eq!(sub.dropped(), 0);
    publisher.send(&[]).unwrap();
    peer.expect("DONE");
    let status = peer.child.wait().unwrap();
    assert!(status.success(), "peer exited with {status}");
}

/// A publisher process that is killed: the subscriber neither panics nor hangs, sees the
/// publisher count drop to zero, and a new publisher on the same topic works (iceoryx2: the
/// dead node's resources are cleaned up).
fn cross_process_killed_publisher(kind: BackendKind) {
    let (t, mut peer_args) = parent(kind);
    let run = unique_run();
    let topic = Topic::new(format!("{run}/7/sensors")).unwrap();
    let mut sub = t.subscriber(&topic, MAX_DEPTH).unwrap();
    peer_args.extend(args(&["--out", topic.key(), "--count", "0", "--interval-us", "1000"]));
    let mut peer = Peer::spawn([vec!["publish".to_string()], peer_args].concat(), false);
    peer.expect("READY");
    let mut last = None;
    let mut in_order = |m: &[u8], when: &str| {
        let i = u64::from_le_bytes(m[..8].try_into().unwrap());
        assert!(last.is_none_or(|l| i > l), "out of order {when}");
        last = Some(i);
    };
    for _ in 0..20 {
        in_order(&recv(sub.as_mut()), "before the kill");
    }
    assert_eq!(wait_for_publishers(sub.as_mut(), 1, WAIT).unwrap(), 1);
    peer.child.kill().unwrap();
    peer.child.wait().unwrap();
    let t0 = Instant::now();
    // What was already on the wire when the process died may still come, in order; then nothing
    // more arrives, and waiting returns on time.
    while wait_any(&[sub.as_ref()], Duration::from_millis(200)).unwrap() {
        while let Some(m) = sub.try_recv().unwrap() {
            in_order(&m, "after the kill");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(2),
            "messages still arrive 2 s after the kill"
        );
    }
    assert!(
        wait_until(|| sub.publishers().unwrap() == 0, WAIT),
        "killed publisher still counted"
    );
    assert!(t0.elapsed() < Duration::from_secs(6));
    // A new run on the same topic starts and delivers.
    let mut publisher = t.publisher(&topic, Qos::Reliable).unwrap();
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    publisher.send(&msg(3, 1, 16)).unwrap();
    assert_eq!(index(&recv(sub.as_mut())), (3, 1));
}

/// A subscriber process that is killed: the publisher keeps sending without error or blocking,
/// and stops seeing a subscriber (iceoryx2: once a dead-node cleanup ran, here by a new
/// transport starting).
fn cross_process_killed_subscriber(kind: BackendKind) {
    let (t, mut peer_args) = parent(kind);
    let run = unique_run();
    let to_peer = Topic::new(format!("{run}/2/sensors")).unwrap();
    let from_peer = Topic::new(format!("{run}/2/estimate")).unwrap();
    let mut sub = t.subscriber(&from_peer, MAX_DEPTH).unwrap();
    let mut publisher = t.publisher(&to_peer, Qos::Reliable).unwrap();
    peer_args.extend(args(&["--in", to_peer.key(), "--out", from_peer.key()]));
    let mut peer = Peer::spawn([vec!["echo".to_string()], peer_args].concat(), false);
    peer.expect("READY");
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    publisher.send(&msg(0, 0, 64)).unwrap();
    assert_eq!(index(&recv(sub.as_mut())).1, 0);
    peer.child.kill().unwrap();
    peer.child.wait().unwrap();
    let t0 = Instant::now();
    for i in 1..200 {
        publisher.send(&msg(0, i, 64)).unwrap();
    }
    assert!(
        t0.elapsed() < Duration::from_secs(2),
        "sending to a dead subscriber blocked"
    );
    if kind == BackendKind::Iceoryx2 {
        let _fresh = IceoryxTransport::new(&IceoryxOptions::new(4)).unwrap();
    }
    assert!(
        wait_until(|| !publisher.has_subscribers().unwrap(), WAIT),
        "dead subscriber still counted"
    );
    publisher.send(&msg(0, 200, 64)).unwrap();
}

mod cross_process {
    use super::*;

    #[test]
    fn iceoryx2_echo() {
        cross_process_echo(BackendKind::Iceoryx2)
    }
    #[test]
    fn zenoh_echo() {
        cross_process_echo(BackendKind::Zenoh)
    }
    #[test]
    fn iceoryx2_killed_publisher() {
        cross_process_killed_publisher(BackendKind::Iceoryx2)
    }
    #[test]
    fn zenoh_killed_publisher() {
        cross_process_killed_publisher(BackendKind::Zenoh)
    }
    #[test]
    fn iceoryx2_killed_subscriber() {
        cross_process_killed_subscriber(BackendKind::Iceoryx2)
    }
    #[test]
    fn zenoh_killed_subscriber() {
        cross_process_killed_subscriber(BackendKind::Zenoh)
    }
}

#[test]
fn iceoryx2_fresh_transport_after_a_crash_starts() {
    // Start-up cleanup runs (it may find nothing; another test may have cleaned already).
    let t = IceoryxTransport::new(&IceoryxOptions::new(4)).unwrap();
    let _ = t.cleaned_at_start();
    let every = Topic::new("coloc/r/1/belief").unwrap();
    assert_eq!(t.limits(&every).max_subscribers, 6);
    assert_eq!(t.limits(&every.read_by(Audience::Few)).max_subscribers, 4);
    assert!(IceoryxTransport::new(&IceoryxOptions::new(0)).is_err());
}

#[test]
fn mixed_wait_is_an_error() {
    let m = MemTransport::new();
    let other = MemTransport::new();
    let topic = Topic::new(format!("{}/1/belief", unique_run())).unwrap();
    let s1 = m.subscriber(&topic, 1).unwrap();
    let s2 = other.subscriber(&topic, 1).unwrap();
    assert!(matches!(
        wait_any(&[s1.as_ref(), s2.as_ref()], Duration::ZERO),
        Err(TransportError::MixedWait)
    ));
}

#[test]
fn iceoryx2_mismatched_limits_are_a_clear_error() {
    let topic = Topic::new(format!("{}/1/belief", unique_run())).unwrap();
    let small = IceoryxTransport::new(&IceoryxOptions::new(2)).unwrap();
    let _p = small.publisher(&topic, Qos::Reliable).unwrap();
    let big = IceoryxTransport::new(&IceoryxOptions::new(8)).unwrap();
    let e = big.subscriber(&topic, 4).unwrap_err().to_string();
    eprintln!("{e}");
    assert!(e.contains("same iceoryx2 version and max_agents"), "{e}");
    assert!(e.contains(topic.key()), "{e}");
}

/// Processes that all connect to one well-known peer (the world) also reach each other:
/// gossip tells each the others' loopback locators and they connect directly.
#[test]
fn zenoh_star_connections_become_a_mesh() {
    let ep = loopback_endpoint(free_port());
    let world = ZenohTransport::new(&ZenohOptions::endpoints(&[&ep], &[])).unwrap();
    let a = ZenohTransport::new(&ZenohOptions::endpoints(&[], &[&ep])).unwrap();
    let b = ZenohTransport::new(&ZenohOptions::endpoints(&[], &[&ep])).unwrap();
    assert_eq!(world.wait_for_peers(2, WAIT), 2);
    assert_eq!(a.wait_for_peers(2, WAIT), 2, "a did not meet b");
    assert_eq!(b.wait_for_peers(2, WAIT), 2, "b did not meet a");
    let topic = Topic::new(format!("{}/1/belief", unique_run())).unwrap();
    let mut sub = b.subscriber(&topic, 4).unwrap();
    let mut publisher = a.publisher(&topic, Qos::Reliable).unwrap();
    assert!(wait_for_subscribers(publisher.as_ref(), WAIT).unwrap());
    publisher.send(&msg(0, 1, 16)).unwrap();
    assert_eq!(index(&recv(sub.as_mut())).1, 1);
}
