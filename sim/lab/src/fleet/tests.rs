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
