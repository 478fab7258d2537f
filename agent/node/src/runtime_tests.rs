//! The agent's lockstep protocol over `mem` on a manual clock: the test plays the world and the
//! agent's one peer, and moves time itself.

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use coloc_filter::{FilterConfig, PathLossModel, Variant};
use coloc_proto::{
    Control, Message, MessageKey, MessagePublisher, MessageSubscriber, NodeStats, Origin, Sensors, Stream,
};
use coloc_transport::mem::MemTransport;
use coloc_types::{BeliefSummary, RfidReading, SensorBatch, SummaryCluster, TagId, UserId};

use super::*;
use crate::clock::ManualClock;
use crate::spec::{AnchorSpec, CooperationSpec, MapSpec};

const RUN: &str = "rt";
const TICK_NS: u64 = 500_000_000;
const ME: UserId = UserId(1);
const PEER: UserId = UserId(2);

/// The run's secret key: the agent takes only what it tags.
fn key() -> MessageKey {
    MessageKey::from_bytes([5; coloc_proto::KEY_LEN])
}

fn spec() -> AgentSpec {
    AgentSpec {
        user: ME,
        variant: Variant::Rss,
        filter: FilterConfig {
            particles: 100,
            ..FilterConfig::default()
        },
        path_loss: PathLossModel {
            p0_dbm: -40.0,
            exponent: 2.0,
            sigma_db: 4.0,
        },
        anchors: vec![AnchorSpec {
            tag: TagId(1),
            position_m: [1.0, 1.0],
        }],
        map: MapSpec {
            walls_m: vec![],
            bounds_m: [0.0, 0.0, 20.0, 20.0],
            cell_m: 2.0,
        },
        magnetic_north_map_rad: 0.0,
        seed: 1,
        cooperation: Some(CooperationSpec {
            path_loss: PathLossModel {
                p0_dbm: -50.0,
                exponent: 2.0,
                sigma_db: 6.0,
            },
            tags: vec![TagId(101)],
            peers: vec![PEER],
            peer_tags: Default::default(),
        }),
        delivery: Default::default(),
        ranging: None,
        rss_floor_dbm: None,
    }
}

/// The world and the peer, as the agent under test sees them.
struct Stage {
    bus: MemTransport,
    clock: Arc<ManualClock>,
    world: Option<MessagePublisher>,
    sensors: MessagePublisher,
    control: MessageSubscriber,
    peer: MessagePublisher,
    node: Option<JoinHandle<Result<NodeReport, NodeError>>>,
}

impl Stage {
    /// Starts the agent and takes it through start-up (the peer pings until the agent says
    /// `Hello` to the world).
    fn start() -> Stage {
        Self::start_with(None)
    }

    /// [`Stage::start`], the agent an agent process whose world is `world_parent`.
    fn start_with(world_parent: Option<u32>) -> Stage {
        let bus = MemTransport::new();
        let clock = Arc::new(ManualClock::new());
        let me = Origin::Agent(ME);
        let mut stage = Stage {
            world: Some(
                MessagePublisher::open(&bus, RUN, Origin::World, Stream::Control, Origin::World, &key()).unwrap(),
            ),
            sensors: MessagePublisher::open(&bus, RUN, me, Stream::Sensors, Origin::World, &key()).unwrap(),
            control: MessageSubscriber::open(&bus, RUN, me, Stream::Control, 32, &key()).unwrap(),
            peer: MessagePublisher::open(
                &bus,
                RUN,
                Origin::Agent(PEER),
                Stream::Belief,
                Origin::Agent(PEER),
                &key(),
            )
            .unwrap(),
            bus: bus.clone(),
            clock: Arc::clone(&clock),
            node: None,
        };
        let opts = NodeOptions {
            incarnation: 11,
            key: key(),
            world_parent,
            ..NodeOptions::lockstep(RUN)
        };
        stage.node = Some(std::thread::spawn(move || {
            run_node(&spec(), &bus, &opts, clock.as_ref())
        }));
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            stage.ping(7);
            if let Some((_, Message::Control(Control::Hello { agent, .. }))) =
                stage.control.recv_timeout(Duration::from_millis(10)).unwrap()
            {
                assert_eq!(agent, ME);
                return stage;
            }
            assert!(Instant::now() < deadline, "the agent never said Hello");
        }
    }

    /// The peer's start-up ping of incarnation `incarnation`.
    fn ping(&mut self, incarnation: u32) {
        let hello = Control::Hello {
            agent: PEER,
            incarnation,
        };
        self.peer.send(&Message::Control(hello), 0).unwrap();
    }

    /// The peer's summary of tick `k`.
    fn summary(&mut self, k: u64) {
        let s = BeliefSummary {
            user: PEER,
            tags: Vec::new(),
            seq: k,
            stamp_ns: (k + 1) * TICK_NS,
            clusters: vec![SummaryCluster {
                weight: 1.0,
                mean_m: [10.0, 10.0],
                cov_m2: [1.0, 0.0, 1.0],
            }],
        };
        self.peer.send(&Message::Belief(s), 0).unwrap();
    }

    fn tick(&mut self, k: u64) {
        let s = Sensors {
            tick: k,
            active: true,
            batch: SensorBatch {
                stamp_ns: (k + 1) * TICK_NS,
                ..SensorBatch::default()
            },
        };
        self.sensors.send(&Message::Sensors(s), 0).unwrap();
    }

    /// The agent's next `Done` within `wait` (real time), skipping other control messages.
    fn done(&mut self, wait: Duration) -> Option<u64> {
        self.next_control(wait, |c| match c {
            Control::Done { tick, .. } => Some(tick),
            _ => None,
        })
    }

    /// The agent's next control message that `pick` takes, within `wait` (real time).
    fn next_control<T>(&mut self, wait: Duration, mut pick: impl FnMut(Control) -> Option<T>) -> Option<T> {
        let deadline = Instant::now() + wait;
        while Instant::now() < deadline {
            if let Some((_, Message::Control(c))) = self.control.recv_timeout(Duration::from_millis(10)).unwrap()
                && let Some(t) = pick(c)
            {
                return Some(t);
            }
        }
        None
    }

    /// Advances the clock by `by` in steps of 100 ms (each step a real 5 ms), so the agent sees
    /// time pass as a running process would, not as one jump (a pause).
    fn pass(&self, by: Duration) {
        let step = Duration::from_millis(100);
        for _ in 0..(by.as_millis() / step.as_millis()) {
            self.clock.advance(step);
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn running(&self) -> bool {
        self.node.as_ref().is_some_and(|n| !n.is_finished())
    }

    /// `Shutdown`, then the agent's `Bye`; the agent leaves once the world's topic closes.
    fn shut_down(mut self) -> NodeStats {
        self.world
            .as_mut()
            .unwrap()
            .send(&Message::Control(Control::Shutdown), 0)
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        let stats = loop {
            if let Some((_, Message::Control(Control::Bye { stats, .. }))) =
                self.control.recv_timeout(Duration::from_millis(10)).unwrap()
            {
                break stats;
            }
            assert!(Instant::now() < deadline, "no Bye");
        };
        self.world = None;
        let report = self.node.take().unwrap().join().unwrap().unwrap();
        assert_eq!(report.exit, ExitReason::Shutdown);
        stats
    }
}

const SOON: Duration = Duration::from_secs(5);
const NOT_YET: Duration = Duration::from_millis(200);

/// Polls `cond` for up to [`SOON`] (real time).
fn eventually(mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + SOON;
    while Instant::now() < deadline {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

/// Free-running with local cooperation (one peer fused) and its peers' tags known: the agent
/// subscribes to the peer it starts wanting, keeps a peer it stopped wanting for the linger
/// time (`peer_max_age_s` of its batches' stamps) and then drops it, and never subscribes to a peer it does not want.
#[test]
fn a_free_running_agent_subscribes_to_the_peers_it_wants_only_while_it_wants_them() {
    let bus = MemTransport::new();
    let clock = Arc::new(ManualClock::new());
    let me = Origin::Agent(ME);
    let (two, three, four) = (UserId(2), UserId(3), UserId(4));
    let mut world = MessagePublisher::open(&bus, RUN, Origin::World, Stream::Control, Origin::World, &key()).unwrap();
    let mut sensors = MessagePublisher::open(&bus, RUN, me, Stream::Sensors, Origin::World, &key()).unwrap();
    let mut control = MessageSubscriber::open(&bus, RUN, me, Stream::Control, 32, &key()).unwrap();
    let belief = |u| MessagePublisher::open(&bus, RUN, Origin::Agent(u), Stream::Belief, Origin::Agent(u), &key());
    let beliefs = [belief(two).unwrap(), belief(three).unwrap(), belief(four).unwrap()];
    let subscribed = |i: usize| beliefs[i].inner().has_subscribers().unwrap();
    let mut s = spec();
    s.filter.peer_max_fused = 1;
    if let Some(c) = s.cooperation.as_mut() {
        c.peers = vec![two, three, four];
        c.peer_tags = [
            (two, vec![TagId(102)]),
            (three, vec![TagId(103)]),
            (four, vec![TagId(104)]),
        ]
        .into();
    }
    let opts = NodeOptions {
        key: key(),
        lockstep: false,
        ..NodeOptions::lockstep(RUN)
    };
    let node = {
        let (bus, clock) = (bus.clone(), Arc::clone(&clock));
        std::thread::spawn(move || run_node(&s, &bus, &opts, clock.as_ref()))
    };
    assert!(eventually(|| matches!(
        control.try_recv().unwrap(),
        Some((_, Message::Control(Control::Hello { .. })))
    )));
    assert!(!subscribed(0) && !subscribed(1) && !subscribed(2));
    let mut k = 0;
    let mut batch = |heard: &[(u32, f64)]| {
        let stamp_ns = (k + 1) * TICK_NS;
        let rfid = heard
            .iter()
            .map(|&(tag, rss)| RfidReading {
                stamp_ns,
                tag: TagId(tag),
                rss_dbm: [Some(rss), None],
            })
            .collect();
        let batch = SensorBatch {
            stamp_ns,
            rfid,
            ..SensorBatch::default()
        };
        let m = Message::Sensors(Sensors {
            tick: k,
            active: true,
            batch,
        });
        sensors.send(&m, 0).unwrap();
        k += 1;
    };
    batch(&[(102, -60.0), (104, -80.0)]);
    assert!(eventually(|| subscribed(0)), "the wanted peer is not followed");
    // 3 is heard stronger than 2: it is wanted instead; 2 lingers.
    batch(&[(103, -55.0), (104, -80.0)]);
    assert!(eventually(|| subscribed(1)));
    assert!(subscribed(0), "dropped before its linger time");
    // Past the linger time (5 s of the batches' stamps, whatever the clock does), hearing 3 only.
    for _ in 0..12 {
        batch(&[(103, -55.0)]);
    }
    assert!(
        eventually(|| !subscribed(0)),
        "a peer no longer wanted is still followed"
    );
    assert!(subscribed(1) && !subscribed(2), "4 was never wanted");
    world.send(&Message::Control(Control::Shutdown), 0).unwrap();
    drop(world);
    let report = node.join().unwrap().unwrap();
    assert_eq!(report.exit, ExitReason::Shutdown);
}

#[test]
fn the_barrier_waits_for_a_late_summary_and_marks_a_silent_peer_lost_only_at_its_timeout() {
    let mut s = Stage::start();
    s.tick(0);
    assert_eq!(s.done(SOON), Some(0), "the first tick has no barrier");
    // A late summary: tick 1 waits for the peer's summary of tick 0, however long it takes.
    s.tick(1);
    assert_eq!(s.done(NOT_YET), None, "tick 1 must wait for the peer");
    s.summary(0);
    assert_eq!(s.done(SOON), Some(1));
    // A peer that never answers: still waited for while the clock stands...
    s.tick(2);
    assert_eq!(s.done(NOT_YET), None);
    s.clock.advance(Duration::from_secs(4));
    assert_eq!(s.done(NOT_YET), None, "4 s is within the 5 s peer timeout");
    // ...and marked lost once the timeout has passed.
    s.clock.advance(Duration::from_secs(2));
    assert_eq!(s.done(SOON), Some(2));
    // A lost peer is not waited for; its next summary makes it count again.
    s.tick(3);
    assert_eq!(s.done(SOON), Some(3));
    s.summary(3);
    s.tick(4);
    assert_eq!(s.done(SOON), Some(4));
    s.tick(5);
    assert_eq!(s.done(NOT_YET), None, "the peer is waited for again");
    s.summary(4);
    assert_eq!(s.done(SOON), Some(5));
    let stats = s.shut_down();
    assert_eq!((stats.steps, stats.peers_marked_lost), (6, 1), "{stats:?}");
}

#[test]
fn a_peer_that_restarts_is_marked_lost_until_it_publishes_again() {
    let mut s = Stage::start();
    s.tick(0);
    assert_eq!(s.done(SOON), Some(0));
    s.summary(0);
    s.tick(1);
    assert_eq!(s.done(SOON), Some(1));
    // A ping with another incarnation: the peer restarted, its old summaries stop.
    s.ping(8);
    s.tick(2);
    assert_eq!(s.done(SOON), Some(2), "a restarted peer is not waited for");
    let stats = s.shut_down();
    assert_eq!(stats.peers_marked_lost, 1, "{stats:?}");
}

#[test]
fn a_world_that_vanishes_ends_an_agent_thread() {
    let mut s = Stage::start();
    s.tick(0);
    assert_eq!(s.done(SOON), Some(0));
    s.world = None;
    s.clock.advance(Duration::from_secs(2));
    let report = s.node.take().unwrap().join().unwrap().unwrap();
    assert_eq!(report.exit, ExitReason::WorldVanished);
}

/// An agent that answered and has no next batch 2 s later asks for it (`Hello`, every second),
/// and answers a repeated batch again without stepping twice: the world lost its answer.
#[test]
fn an_agent_whose_next_batch_is_late_asks_for_it_and_answers_a_repeated_batch_again() {
    let mut s = Stage::start();
    s.tick(0);
    assert_eq!(s.done(SOON), Some(0));
    let hello =
        |s: &mut Stage, wait| s.next_control(wait, |c| matches!(c, Control::Hello { agent: ME, .. }).then_some(()));
    s.pass(Duration::from_millis(1500));
    assert_eq!(hello(&mut s, NOT_YET), None, "1.5 s late is not yet late");
    s.pass(Duration::from_millis(1000));
    assert_eq!(hello(&mut s, SOON), Some(()), "no Hello 2.5 s after its Done");
    s.tick(0);
    assert_eq!(s.done(SOON), Some(0), "a repeated batch is answered again");
    s.summary(0);
    s.tick(1);
    assert_eq!(s.done(SOON), Some(1));
    let stats = s.shut_down();
    assert_eq!(stats.steps, 2, "a repeated batch is answered, not stepped: {stats:?}");
}

/// An agent process whose world (its parent) still lives takes a world gone from the bus as
/// paused (zenoh drops a stopped process after its 10 s link lease): it waits, carries on when
/// the world is back, and leaves only after `world_timeout` (60 s) of silence.
#[test]
fn an_agent_process_waits_for_a_world_gone_from_the_bus_up_to_the_world_timeout() {
    let mut s = Stage::start_with(Some(std::os::unix::process::parent_id()));
    s.tick(0);
    assert_eq!(s.done(SOON), Some(0));
    s.world = None;
    s.pass(Duration::from_secs(50));
    assert!(s.running(), "a world away for 50 s is waited for");
    s.world = Some(MessagePublisher::open(&s.bus, RUN, Origin::World, Stream::Control, Origin::World, &key()).unwrap());
    s.summary(0);
    s.tick(1);
    assert_eq!(s.done(SOON), Some(1), "the agent carries on once the world is back");
    s.world = None;
    s.pass(Duration::from_secs(59));
    assert!(s.running(), "59 s of silence is within the 60 s world timeout");
    s.pass(Duration::from_secs(2));
    let report = s.node.take().unwrap().join().unwrap().unwrap();
    assert_eq!(report.exit, ExitReason::WorldSilent);
}

/// A field agent over `mem`: the test plays the phone (raw bytes, JSON and binary) and a peer
/// that the agent discovers and then sees leave.
mod field {
    use super::*;
    use coloc_transport::{Qos, Transport};

    fn json_batch(seq: u64, stamp_ns: u64) -> Vec<u8> {
        format!(
            r#"{{"type":"sensors","version":1,"agent":1,"seq":{seq},"sent_ns":{stamp_ns},
               "batch":{{"stamp_ns":{stamp_ns},"accel":[],"mag":[],"ranges":[],
               "rfid":[{{"stamp_ns":{stamp_ns},"tag":1,"rss_dbm":[-55.0,null]}}]}}}}"#
        )
        .into_bytes()
    }

    /// The next message of `sub` that `pick` accepts, within 5 s of real time.
    fn next<T>(sub: &mut MessageSubscriber, mut pick: impl FnMut(&coloc_proto::Header, Message) -> Option<T>) -> T {
        let deadline = Instant::now() + SOON;
        loop {
            if let Some((h, m)) = sub.recv_timeout(Duration::from_millis(10)).unwrap()
                && let Some(t) = pick(&h, m)
            {
                return t;
            }
            assert!(Instant::now() < deadline, "nothing of the kind came");
        }
    }

    #[test]
    fn bad_input_is_counted_by_reason_on_the_status_and_the_next_valid_batch_is_used() {
        let bus = MemTransport::new();
        let clock = Arc::new(ManualClock::new());
        clock.advance(Duration::from_secs(1_765_950_000));
        let me = Origin::Agent(ME);
        let topic = coloc_proto::topic(RUN, me, Stream::Sensors).unwrap();
        let mut phone = bus.publisher(&topic, Qos::Reliable).unwrap();
        let mut estimates =
            MessageSubscriber::open(&bus, RUN, me, Stream::Estimate, 32, &MessageKey::public()).unwrap();
        let mut status = MessageSubscriber::open(&bus, RUN, me, Stream::Status, 32, &MessageKey::public()).unwrap();
        let mut control = MessageSubscriber::open(&bus, RUN, me, Stream::Control, 32, &MessageKey::public()).unwrap();
        let mut peer = MessagePublisher::open(
            &bus,
            RUN,
            Origin::Agent(PEER),
            Stream::Belief,
            Origin::Agent(PEER),
            &MessageKey::public(),
        )
        .unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        // A field agent without a key: the phone's JSON is taken.
        let opts = NodeOptions::field(RUN, Arc::clone(&stop), "rt/floor");
        let (c, b) = (Arc::clone(&clock), bus.clone());
        let node = std::thread::spawn(move || run_node(&spec(), &b, &opts, c.as_ref()));
        next(&mut control, |_, m| {
            matches!(m, Message::Control(Control::Hello { .. })).then_some(())
        });
        let t0 = clock.wall_ns();
        let good = json_batch(0, t0);
        let text = String::from_utf8(good.clone()).unwrap();
        let bad: [Vec<u8>; 5] = [
            b"\x00\x01garbage".to_vec(),
            text.replace("\"version\":1", "\"version\":7").into_bytes(),
            good[..40].to_vec(),
            text.replace("-55.0", "NaN").into_bytes(),
            text.replace("\"agent\":1", "\"agent\":5").into_bytes(),
        ];
        for b in &bad {
            phone.send(b).unwrap();
        }
        phone.send(&good).unwrap();
        let e = next(&mut estimates, |h, m| match m {
            Message::Estimate(e) => Some((h.version, e)),
            _ => None,
        });
        assert_eq!(e.0, coloc_proto::JSON_VERSION, "a field agent's estimates are JSON");
        assert_eq!(e.1.estimate.stamp_ns, t0);
        assert!(e.1.estimate.position_m.iter().all(|v| v.is_finite()));
        // A peer whose phone runs 30 s ahead of ours: reported once both clocks are known.
        peer.send(
            &Message::Belief(BeliefSummary {
                user: PEER,
                tags: Vec::new(),
                seq: 0,
                stamp_ns: t0 + 30_000_000_000,
                clusters: vec![],
            }),
            t0,
        )
        .unwrap();
        std::thread::sleep(Duration::from_millis(50));
        clock.advance(Duration::from_secs(1));
        let st = next(&mut status, |_, m| match m {
            Message::Status(s) if s.peers.first().is_some_and(|p| p.summaries > 0) => Some(s),
            _ => None,
        });
        for reason in [
            "not-coloc",
            "unsupported-version",
            "truncated",
            "non-finite",
            "wrong-agent",
        ] {
            assert_eq!(st.rejected.get(reason), Some(&1), "{reason}: {:?}", st.rejected);
        }
        assert_eq!(st.inputs.batches, 1);
        assert_eq!(st.filter.steps, 1);
        let offset = st.peers[0].clock_offset_s.expect("both clocks known");
        assert!((offset - 30.0).abs() < 1e-6, "{offset}");
        assert!(st.peers[0].alive, "discovered from its summary and its token");
        drop(peer);
        clock.advance(Duration::from_secs(1));
        next(&mut status, |_, m| match m {
            Message::Status(s) if s.peers.first().is_some_and(|p| !p.alive) => Some(()),
            _ => None,
        });
        stop.store(true, Ordering::Relaxed);
        let stats = next(&mut control, |_, m| match m {
            Message::Control(Control::Bye { stats, .. }) => Some(stats),
            _ => None,
        });
        assert_eq!(stats.steps, 1);
        let report = node.join().unwrap().unwrap();
        assert_eq!(report.exit, ExitReason::Stopped);
    }
}
