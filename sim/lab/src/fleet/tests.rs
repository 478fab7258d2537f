//! The fleet's start-up, barrier and shutdown logic over `mem`, on a ticking manual clock (time
//! passes as fast as the code reads it, so timeouts of seconds expire in milliseconds of real
//! time), with planted agents that misbehave.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use coloc_agent::{AgentSpec, Clock, ManualClock, NodeError, NodeOptions, NodeReport, run_node};
use coloc_filter::Variant;
use coloc_proto::{Control, EstimateReport, Message, MessagePublisher, MessageSubscriber, NodeStats, Origin, Stream};
use coloc_transport::mem::MemTransport;
use coloc_types::{Estimate, UserId};
use coloc_world::Scenario;

use crate::error::LabError;
use crate::exec::{AgentThread, Exec, TransportChoice};
use crate::experiment::{RunOptions, RunReport, run_with};
use crate::mode::Mode;

fn small() -> Scenario {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/scenarios/small.toml");
    Scenario::load(&path).expect("the test scenario loads")
}

/// One seed of `rss`, individual mode, agents as threads running `agent_thread`.
/// `step`: how far the world's clock moves at each read.
fn run_small(agent_thread: AgentThread, step: Duration, tune: impl FnOnce(&mut Exec)) -> Result<RunReport, LabError> {
    let sc = small();
    let out = std::env::temp_dir().join(format!("coloc-fleet-test-{}-{:?}", std::process::id(), Instant::now()));
    let opts = RunOptions {
        runs: 1,
        seed: 1,
        out: out.clone(),
        jobs: 1,
        variants: vec![Variant::Rss],
        modes: vec![Mode::Individual],
    };
    let mut exec = Exec {
        transport: TransportChoice::Mem,
        clock: Arc::new(ManualClock::ticking(step)),
        agent_thread,
        ..Exec::default()
    };
    tune(&mut exec);
    let r = run_with(&sc, &opts, &exec, &|| {});
    let _ = std::fs::remove_dir_all(out);
    r
}

/// Agent 2's ports, opened as a real agent would.
struct FakeAgent {
    sensors: MessageSubscriber,
    world: MessageSubscriber,
    control: MessagePublisher,
    estimate: MessagePublisher,
    me: UserId,
}

impl FakeAgent {
    fn open(spec: &AgentSpec, bus: &MemTransport, opts: &NodeOptions) -> Result<Self, NodeError> {
        let (me, run, key) = (Origin::Agent(spec.user), opts.run.as_str(), &opts.key);
        Ok(FakeAgent {
            world: MessageSubscriber::open(bus, run, Origin::World, Stream::Control, 32, key)?,
            sensors: MessageSubscriber::open(bus, run, me, Stream::Sensors, 32, key)?,
            control: MessagePublisher::open(bus, run, me, Stream::Control, me, key)?,
            estimate: MessagePublisher::open(bus, run, me, Stream::Estimate, me, key)?,
            me: spec.user,
        })
    }

    fn hello(&mut self) -> Result<(), NodeError> {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !self.control.inner().has_subscribers()? && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
        let hello = Control::Hello {
            agent: self.me,
            incarnation: 1,
        };
        self.control.send(&Message::Control(hello), 0)?;
        Ok(())
    }

    /// Answers batches until tick `last` (inclusive), then stays silent until `Shutdown`.
    fn serve(&mut self, last: u64) -> Result<NodeReport, NodeError> {
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if let Some((_, Message::Control(Control::Shutdown))) = self.world.try_recv()? {
                break;
            }
            let Some((_, Message::Sensors(s))) = self.sensors.recv_timeout(Duration::from_millis(5))? else {
                continue;
            };
            if s.tick > last {
                continue;
            }
            if s.active {
                let e = EstimateReport {
                    estimate: Estimate {
                        user: self.me,
                        stamp_ns: s.batch.stamp_ns,
                        ..Estimate::default()
                    },
                    ..EstimateReport::default()
                };
                self.estimate.send(&Message::Estimate(e), 0)?;
            }
            let done = Control::Done {
                agent: self.me,
                tick: s.tick,
            };
            self.control.send(&Message::Control(done), 0)?;
        }
        let bye = Control::Bye {
            agent: self.me,
            stats: NodeStats::default(),
        };
        self.control.send(&Message::Control(bye), 0)?;
        Ok(NodeReport {
            exit: coloc_agent::ExitReason::Shutdown,
            stats: NodeStats::default(),
        })
    }
}

/// How long the agent that never says `Hello` stays alive (real time).
const HUNG_FOR: Duration = Duration::from_secs(10);

/// User 2 never says `Hello` (its thread stays alive a while, as a hung process would).
fn agent2_never_says_hello(
    spec: &AgentSpec,
    bus: &MemTransport,
    opts: &NodeOptions,
    clock: &dyn Clock,
) -> Result<NodeReport, NodeError> {
    if spec.user != UserId(2) {
        return run_node(spec, bus, opts, clock);
    }
    std::thread::sleep(HUNG_FOR);
    Err(NodeError::NoWorld {
        run: opts.run.clone(),
        timeout_s: 0.0,
    })
}

/// User 2 answers ticks 0..=3, then goes silent without exiting.
fn agent2_goes_silent(
    spec: &AgentSpec,
    bus: &MemTransport,
    opts: &NodeOptions,
    clock: &dyn Clock,
) -> Result<NodeReport, NodeError> {
    if spec.user != UserId(2) {
        return run_node(spec, bus, opts, clock);
    }
    let mut a = FakeAgent::open(spec, bus, opts)?;
    a.hello()?;
    a.serve(3)
}

#[test]
fn an_agent_that_never_says_hello_fails_start_up_at_the_timeout() {
    let started = Instant::now();
    let r = run_small(agent2_never_says_hello, Duration::from_millis(50), |e| {
        e.startup_timeout = Duration::from_secs(60)
    });
    match r {
        Err(LabError::StartupTimeout { missing, timeout_s, .. }) => {
            assert_eq!(missing, vec![2]);
            assert_eq!(timeout_s, 60.0);
        }
        other => panic!("expected a start-up timeout, got {other:?}"),
    }
    // Sixty clock seconds, but the clock ticks as it is read: before the hung agent ends.
    assert!(started.elapsed() < HUNG_FOR, "{:?}", started.elapsed());
}

#[test]
fn an_agent_that_stops_answering_is_marked_lost_at_the_barrier_and_the_run_goes_on() {
    let r = run_small(agent2_goes_silent, Duration::from_millis(5), |e| {
        e.barrier_timeout = Duration::from_secs(15)
    })
    .expect("the run completes");
    let outcome = &r.outcomes[0].outcomes[0];
    let t = outcome.transport.as_ref().expect("a transport outcome");
    assert_eq!(t.barrier_timeouts, 1, "{t:?}");
    assert_eq!(t.outages.len(), 1, "{:?}", t.outages);
    let o = &t.outages[0];
    assert_eq!(
        (o.user, o.detected_by, o.killed_at_s),
        (UserId(2), "barrier timeout", None)
    );
    // Lost at the barrier of tick 4 (the first it did not answer), which ends at 2.5 s.
    assert_eq!(o.lost_at_s, 2.5);
    // User 2 starts walking later than that: every tick of its walk is one without an estimate,
    // and user 1 is scored at every tick.
    let sc = small();
    let ticks_walking = |start_s: f64| {
        (1..=outcome.ticks)
            .filter(|k| *k as f64 * sc.run.tick_s > start_s + 1e-9)
            .count()
    };
    let scored = |u: u32| outcome.rows.iter().filter(|row| row.user == UserId(u)).count();
    assert_eq!(scored(1), ticks_walking(sc.users[0].start_s));
    assert_eq!(scored(2), 0);
    assert_eq!(o.ticks_without_estimate, ticks_walking(sc.users[1].start_s));
    assert!(o.ticks_without_estimate > 100, "{}", o.ticks_without_estimate);
    // The healthy agent said Bye with its counts.
    let bytes: Vec<_> = t.bytes.iter().map(|b| (b.user, b.complete)).collect();
    assert!(bytes.contains(&(UserId(1), true)), "{bytes:?}");
}

#[cfg(unix)]
#[test]
fn the_spec_folder_is_new_private_and_unguessable() {
    use std::os::unix::fs::PermissionsExt;
    let (a, b) = (
        super::private_dir("c1-0-r0-test").unwrap(),
        super::private_dir("c1-0-r0-test").unwrap(),
    );
    assert_ne!(a, b, "the same name twice");
    for d in [&a, &b] {
        let mode = std::fs::metadata(d).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o700, "{}: {mode:o}", d.display());
        std::fs::remove_dir(d).unwrap();
    }
}

/// Everything an outsider on the bus can try without the run's key, in rounds until the run
/// ends: `Shutdown` as the world, a fake estimate and `Done { 2, 2^60 }` for agent 2, fake,
/// NaN and 40 000-cluster beliefs for agent 2, real messages of agent 1 and 2 replayed with a
/// byte changed, and a garbage flood on agent 2's control topic.
fn attack(bus: &MemTransport, run: &str) {
    use coloc_proto::MessageKey;
    use coloc_transport::{Qos, Transport};
    use coloc_types::{BeliefSummary, SummaryCluster};
    let (two, one) = (Origin::Agent(UserId(2)), Origin::Agent(UserId(1)));
    let foreign = MessageKey::generate().expect("a key");
    let public = MessageKey::public();
    let open = |scope, stream, sender, key: &MessageKey| {
        MessagePublisher::open(bus, run, scope, stream, sender, key).expect("a publisher")
    };
    let raw = |scope, stream| {
        bus.publisher(&coloc_proto::topic(run, scope, stream).expect("a topic"), Qos::Reliable)
            .expect("a raw publisher")
    };
    let tap = |scope, stream| {
        bus.subscriber(
            &coloc_proto::topic(run, scope, stream).expect("a topic"),
            coloc_transport::MAX_DEPTH,
        )
        .expect("a tap")
    };
    let mut shutdowns = [&foreign, &public].map(|k| open(Origin::World, Stream::Control, Origin::World, k));
    let mut estimate = open(two, Stream::Estimate, two, &foreign);
    let mut control = open(two, Stream::Control, two, &foreign);
    let mut belief = open(two, Stream::Belief, two, &foreign);
    let (mut garbage, mut replay_1, mut replay_2) = (
        raw(two, Stream::Control),
        raw(one, Stream::Belief),
        raw(two, Stream::Estimate),
    );
    let (mut heard_1, mut heard_2) = (tap(one, Stream::Belief), tap(two, Stream::Estimate));
    let cluster = |weight, mean_m| SummaryCluster {
        weight,
        mean_m,
        cov_m2: [0.01, 0.0, 0.01],
    };
    let beliefs = [
        vec![cluster(1.0, [19.0, 9.0])],
        vec![cluster(1.0, [f32::NAN, 1.0])],
        vec![cluster(1.0 / 40_000.0, [1.0, 1.0]); 40_000],
    ];
    let deadline = Instant::now() + Duration::from_secs(120);
    while !shutdowns[0].inner().has_subscribers().unwrap_or(false) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut round = 0u64;
    while shutdowns[0].inner().has_subscribers().unwrap_or(false) && Instant::now() < deadline {
        for s in &mut shutdowns {
            let _ = s.send(&Message::Control(Control::Shutdown), 0);
        }
        let fake = EstimateReport {
            estimate: Estimate {
                user: UserId(2),
                stamp_ns: round * 500_000_000,
                ..Estimate::default()
            },
            ..EstimateReport::default()
        };
        let _ = estimate.send(&Message::Estimate(fake), 0);
        let done = Control::Done {
            agent: UserId(2),
            tick: 1 << 60,
        };
        let _ = control.send(&Message::Control(done), 0);
        let clusters = beliefs[(round % 3) as usize].clone();
        let _ = belief.send(
            &Message::Belief(BeliefSummary {
                user: UserId(2),
                tags: Vec::new(),
                seq: round,
                stamp_ns: 0,
                clusters,
            }),
            0,
        );
        for (tap, out) in [(&mut heard_1, &mut replay_1), (&mut heard_2, &mut replay_2)] {
            // At most a few a round: the tap hears the replays too. Each sent again as it was, and
            // with a byte changed.
            for mut bytes in std::iter::from_fn(|| tap.try_recv().ok().flatten()).take(8) {
                let _ = out.send(&bytes);
                let at = coloc_proto::HEADER_LEN + (round as usize % (bytes.len() - coloc_proto::HEADER_LEN));
                bytes[at] ^= 0x10;
                let _ = out.send(&bytes);
            }
        }
        for i in 0..200u32 {
            let _ = garbage.send(&i.to_le_bytes());
        }
        round += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Agent 2 runs as usual, with an outsider on the bus beside it.
fn agent2_with_an_attacker_beside(
    spec: &AgentSpec,
    bus: &MemTransport,
    opts: &NodeOptions,
    clock: &dyn Clock,
) -> Result<NodeReport, NodeError> {
    if spec.user == UserId(2) {
        let (bus, run) = (bus.clone(), opts.run.clone());
        std::thread::spawn(move || attack(&bus, &run));
    }
    run_node(spec, bus, opts, clock)
}

/// One seed of decentralized `pdr`, agents as threads on the real clock: the report and
/// errors.csv.
fn run_decentralized(agent_thread: AgentThread) -> (RunReport, String) {
    let out = std::env::temp_dir().join(format!(
        "coloc-fleet-attack-{}-{:?}",
        std::process::id(),
        Instant::now()
    ));
    let opts = RunOptions {
        runs: 1,
        seed: 3,
        out: out.clone(),
        jobs: 1,
        variants: vec![Variant::Pdr],
        modes: vec![Mode::Decentralized],
    };
    let exec = Exec {
        agent_thread,
        ..Exec::with_transport(TransportChoice::Mem)
    };
    let r = run_with(&small(), &opts, &exec, &|| {}).expect("the run completes");
    let csv = std::fs::read_to_string(out.join("errors.csv")).expect("errors.csv");
    let _ = std::fs::remove_dir_all(out);
    (r, csv)
}

#[test]
fn an_outsider_without_the_runs_key_changes_nothing() {
    let (clean, clean_csv) = run_decentralized(|s, b, o, c| run_node(s, b, o, c));
    let (attacked, attacked_csv) = run_decentralized(agent2_with_an_attacker_beside);
    let t = |r: &RunReport| {
        r.outcomes[0].outcomes[0]
            .transport
            .clone()
            .expect("a transport outcome")
    };
    let (ct, at) = (t(&clean), t(&attacked));
    assert!(at.outages.is_empty() && at.barrier_timeouts == 0, "{at:?}");
    assert!(
        at.rejected_messages > 1000 + ct.rejected_messages,
        "the attack was refused and counted: {} vs {} clean",
        at.rejected_messages,
        ct.rejected_messages
    );
    assert!(at.bytes.iter().all(|b| b.complete), "{:?}", at.bytes);
    assert!(clean_csv.lines().count() > 200, "{}", clean_csv.lines().count());
    assert!(clean_csv == attacked_csv, "errors.csv changed under attack");
}
