//! An outsider on the network of a run over zenoh, as an attacker on the same host would be: it
//! finds the world's zenoh listener, joins it as one more peer, learns the run's keys from the
//! traffic, and then, without the run's key, says `Shutdown` as the world, sends agent 2 a fake
//! estimate, `Done { 2, 2^60 }`, fake, NaN and 40 000-cluster beliefs, replays agent 1's and 2's
//! real messages with a byte changed, and floods agent 2's control topic with garbage. The run
//! completes, every agent is heard to the end, the attack is counted, and `errors.csv` is
//! byte-identical to the same run in this process with nobody attacking. The same attack over
//! iceoryx2 (the outsider reads the run's id in an agent's command line and opens its services),
//! and from a thread on the bus of agents that are threads (`mem`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use coloc_agent::{AgentSpec, Clock, NodeError, NodeOptions, NodeReport, run_node};
use coloc_filter::Variant;
use coloc_lab::Mode;
use coloc_lab::{AgentProgram, Exec, TransportChoice};
use coloc_lab::{RunOptions, run_with};
use coloc_proto::{Control, EstimateReport, HEADER_LEN, Message, MessageKey, MessagePublisher, Origin, Stream};
use coloc_transport::iceoryx2::IceoryxTransport;
use coloc_transport::mem::MemTransport;
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{IceoryxOptions, MAX_DEPTH, Qos, Topic, Transport, ZenohOptions, loopback_endpoint};
use coloc_types::{BeliefSummary, Estimate, SummaryCluster, UserId};
use coloc_world::Scenario;

/// The loopback TCP ports this process listens on (from `/proc`: its sockets' inodes, matched
/// in the kernel's table of listening sockets).
fn listening_ports() -> HashSet<u16> {
    let inodes: HashSet<String> = std::fs::read_dir("/proc/self/fd")
        .map(|d| {
            d.flatten()
                .filter_map(|e| std::fs::read_link(e.path()).ok())
                .filter_map(|l| {
                    let l = l.to_string_lossy().to_string();
                    Some(l.strip_prefix("socket:[")?.strip_suffix(']')?.to_string())
                })
                .collect()
        })
        .unwrap_or_default();
    let table = std::fs::read_to_string("/proc/self/net/tcp").unwrap_or_default();
    table
        .lines()
        .skip(1)
        .filter_map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            let (local, state, inode) = (f.get(1)?, f.get(3)?, f.get(9)?);
            let (addr, port) = local.split_once(':')?;
            (*state == "0A" && addr == "0100007F" && inodes.contains(*inode))
                .then(|| u16::from_str_radix(port, 16).ok())
                .flatten()
        })
        .collect()
}

/// The run id of the first message seen under `coloc/<prefix>…` before `deadline` or `stop`.
fn learn_run(t: &ZenohTransport, prefix: &str, deadline: Instant, stop: &AtomicBool) -> Option<String> {
    let mut tap = t.subscriber(&Topic::pattern("coloc/*/*/*").ok()?, MAX_DEPTH).ok()?;
    while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
        while let Ok(Some((key, _))) = tap.try_recv_keyed() {
            if let Some(run) = key.split('/').nth(1).filter(|r| r.starts_with(prefix)) {
                return Some(run.to_string());
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

/// Joins the world that starts listening after `before` was taken, learns the id of run
/// `prefix…` from its traffic, then attacks it until `stop`. Returns how many rounds it made.
///
/// It joins again, with every loopback listener new since `before`, until it hears the run: the
/// first port it sees may be the world's free-port probe (bound and closed just before zenoh
/// binds the same port) or another test's session in this process.
fn attacker(before: HashSet<u16>, prefix: &str, stop: &AtomicBool) -> u64 {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
        let ports: Vec<u16> = listening_ports().difference(&before).copied().collect();
        if ports.is_empty() {
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        let eps: Vec<String> = ports.iter().map(|p| loopback_endpoint(*p)).collect();
        let eps: Vec<&str> = eps.iter().map(String::as_str).collect();
        let Ok(t) = ZenohTransport::new(&ZenohOptions::endpoints(&[], &eps)) else {
            continue;
        };
        let listen_until = Instant::now() + Duration::from_millis(500);
        if let Some(run) = learn_run(&t, prefix, listen_until, stop) {
            return attack(&t, &run, stop);
        }
    }
    0
}

/// The `--run` and `--max-agents` of a running `coloc-agent` whose run starts with `prefix`, as
/// any user of the host reads them in `/proc/PID/cmdline`.
fn run_from_cmdlines(prefix: &str, stop: &AtomicBool) -> Option<(String, usize)> {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
        for e in std::fs::read_dir("/proc").ok()?.flatten() {
            let Ok(cmdline) = std::fs::read(e.path().join("cmdline")) else {
                continue;
            };
            let args: Vec<String> = cmdline
                .split(|&b| b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            let after = |flag: &str| Some(args.get(args.iter().position(|a| a == flag)? + 1)?.clone());
            if let (Some(run), Some(n)) = (after("--run"), after("--max-agents"))
                && run.starts_with(prefix)
                && let Ok(n) = n.parse()
            {
                return Some((run, n));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    None
}

/// Attack rounds on run `run` over `t` until `stop`; returns how many.
fn attack(t: &dyn Transport, run: &str, stop: &AtomicBool) -> u64 {
    let (two, one) = (Origin::Agent(UserId(2)), Origin::Agent(UserId(1)));
    let foreign = MessageKey::generate().expect("a key");
    let public = MessageKey::public();
    let open = |scope, stream, sender, key: &MessageKey| {
        MessagePublisher::open(t, run, scope, stream, sender, key).expect("a publisher")
    };
    let topic = |scope, stream| coloc_proto::topic(run, scope, stream).expect("a topic");
    let raw = |scope, stream| {
        t.publisher(&topic(scope, stream), Qos::Latest)
            .expect("a raw publisher")
    };
    let mut shutdowns = [&foreign, &public].map(|k| open(Origin::World, Stream::Control, Origin::World, k));
    let mut estimate = open(two, Stream::Estimate, two, &foreign);
    let mut control = open(two, Stream::Control, two, &foreign);
    let mut belief = open(two, Stream::Belief, two, &foreign);
    let mut garbage = raw(two, Stream::Control);
    let mut replays =
        [(one, Stream::Belief), (two, Stream::Estimate), (one, Stream::Sensors)].map(|(scope, stream)| {
            let tap = t.subscriber(&topic(scope, stream), MAX_DEPTH).expect("a tap");
            (tap, raw(scope, stream))
        });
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
    // What the attacker itself sent: its taps hear it too, and replaying its own replays would
    // soon replay nothing the run sent (over iceoryx2, a tap reads its own publisher's full queue
    // first).
    let mut own = HashSet::new();
    let digest = |bytes: &[u8]| {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        std::hash::Hash::hash(bytes, &mut h);
        std::hash::Hasher::finish(&h)
    };
    let mut round = 0u64;
    while !stop.load(Ordering::Relaxed) {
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
        // The 960 KB belief once every 40 rounds: often enough to be tried many times, not so
        // often that the attack becomes a bandwidth flood (which congests the loopback links
        // until zenoh drops real summaries, a network-level attack no key check can stop).
        let clusters = beliefs[if round % 40 == 39 { 2 } else { (round % 2) as usize }].clone();
        let summary = BeliefSummary {
            user: UserId(2),
            tags: Vec::new(),
            seq: round,
            stamp_ns: 0,
            clusters,
        };
        let _ = belief.send(&Message::Belief(summary), 0);
        for (tap, out) in &mut replays {
            // At most a few of the run's messages a round, each sent again as it was, and with a
            // byte changed.
            let heard = std::iter::from_fn(|| tap.try_recv().ok().flatten());
            let fresh: Vec<Vec<u8>> = heard.filter(|b| !own.contains(&digest(b))).take(8).collect();
            for mut bytes in fresh {
                own.insert(digest(&bytes));
                let _ = out.send(&bytes);
                if bytes.len() > HEADER_LEN {
                    let at = HEADER_LEN + (round as usize % (bytes.len() - HEADER_LEN));
                    bytes[at] ^= 0x10;
                    own.insert(digest(&bytes));
                    let _ = out.send(&bytes);
                }
            }
        }
        for i in 0..100u32 {
            let _ = garbage.send(&i.to_le_bytes());
        }
        round += 1;
        std::thread::sleep(Duration::from_millis(5));
    }
    round
}

/// The attacked run over `choice` (agents as processes, run ids starting `prefix`) beside the
/// `attacker`, which returns its rounds: the rounds and the run's transport outcome, checked to
/// have lost no agent and heard every one to the end.
fn attacked_run(
    sc: &Scenario,
    out: &Path,
    choice: TransportChoice,
    prefix: &str,
    attacker: impl FnOnce(&AtomicBool) -> u64 + Send + 'static,
) -> (u64, coloc_lab::TransportOutcome) {
    let exec = Exec {
        program: Some(AgentProgram::next_to_current_exe().unwrap_or_else(|e| panic!("{e:#}"))),
        run_prefix: prefix.to_string(),
        ..Exec::with_transport(choice)
    };
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    let attack = std::thread::spawn(move || attacker(&s));
    let report = run_with(sc, &options(out.to_path_buf()), &exec, &|| {});
    stop.store(true, Ordering::Relaxed);
    let rounds = attack.join().expect("the attacker");
    let t = transport_of(report);
    eprintln!("attack: {rounds} rounds; {t:?}");
    assert!(
        rounds > 20,
        "the attacker found the run and attacked it ({rounds} rounds)"
    );
    assert!(
        t.bytes.iter().all(|b| b.complete),
        "every agent said Bye: {:?}",
        t.bytes
    );
    (rounds, t)
}

/// Raised once the mem run under attack has ended.
static MEM_RUN_OVER: AtomicBool = AtomicBool::new(false);

/// Agent 2 runs as usual, with an outsider on the bus beside it.
fn agent2_with_an_attacker_beside(
    spec: &AgentSpec,
    bus: &MemTransport,
    opts: &NodeOptions,
    clock: &dyn Clock,
) -> Result<NodeReport, NodeError> {
    if spec.user == UserId(2) {
        let (bus, run) = (bus.clone(), opts.run.clone());
        std::thread::spawn(move || attack(&bus, &run, &MEM_RUN_OVER));
    }
    run_node(spec, bus, opts, clock)
}

fn options(out: PathBuf) -> RunOptions {
    RunOptions {
        runs: 1,
        seed: 5,
        out,
        jobs: 1,
        variants: vec![Variant::Pdr],
        modes: vec![Mode::Decentralized],
    }
}

/// The world and the agents refused the forged and the replayed messages they were sent, and
/// counted each reason.
fn assert_refused_by_reason(t: &coloc_lab::TransportOutcome) {
    for (who, by_reason) in [
        ("world", &t.world_rejected_by_reason),
        ("agents", &t.agents_rejected_by_reason),
    ] {
        for reason in ["unauthenticated", "replayed"] {
            let n = by_reason.get(reason).copied().unwrap_or(0);
            assert!(n > 0, "the {who}: no {reason} refusals: {by_reason:?}");
        }
    }
}

fn errors_csv(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("errors.csv")).expect("errors.csv")
}

/// The small scenario (`duration_s` of it) in this process with nobody attacking (written under
/// `base`), and the folder the attacked run writes to.
fn clean_run(base: &Path, duration_s: f64) -> (Scenario, PathBuf, PathBuf) {
    let mut sc = Scenario::load(Path::new("scenarios/small.toml")).expect("valid");
    sc.run.duration_s = duration_s;
    let (clean_dir, attacked_dir) = (base.join("in-process"), base.join("attacked"));
    run_with(&sc, &options(clean_dir.clone()), &Exec::default(), &|| {}).expect("the clean run");
    (sc, clean_dir, attacked_dir)
}

/// 150 s instead of the scenario's 60: an outsider slowed by a loaded machine still finds the
/// run while it lasts (about 2.7 s of wall time under attack).
const ATTACKED_S: f64 = 150.0;
/// Over zenoh the outsider must find the world's port and join before it hears anything, and a
/// run not yet attacked goes fast (150 s took 0.56 s of wall time in a run whose outsider, starved
/// of CPU by a build beside it, never joined): 600 s.
const ATTACKED_OVER_ZENOH_S: f64 = 600.0;

/// The attacked run's transport outcome, once it is checked to have lost no agent.
fn transport_of(report: Result<coloc_lab::RunReport, coloc_lab::LabError>) -> coloc_lab::TransportOutcome {
    let report = report.expect("the attacked run completes");
    let t = report.outcomes[0].outcomes[0]
        .transport
        .clone()
        .expect("a transport outcome");
    assert!(t.outages.is_empty() && t.barrier_timeouts == 0, "{t:?}");
    t
}

/// The refusals counted by reason, and the same errors as with nobody attacking.
fn assert_nothing_changed(t: &coloc_lab::TransportOutcome, clean_dir: &Path, attacked_dir: &Path) {
    assert_refused_by_reason(t);
    assert!(
        errors_csv(clean_dir) == errors_csv(attacked_dir),
        "errors.csv changed under attack"
    );
}

#[test]
fn an_outsider_on_the_zenoh_network_without_the_runs_key_changes_nothing() {
    let base = std::env::temp_dir().join(format!("coloc-attacks-{}", std::process::id()));
    let (sc, clean_dir, attacked_dir) = clean_run(&base, ATTACKED_OVER_ZENOH_S);
    let prefix = format!("atk{}", std::process::id());
    let before = listening_ports();
    let p = prefix.clone();
    let (rounds, t) = attacked_run(&sc, &attacked_dir, TransportChoice::Zenoh, &prefix, move |stop| {
        attacker(before, &p, stop)
    });
    assert!(
        t.rejected_messages > 100 * rounds / 2,
        "the attack was refused and counted: {} messages over {rounds} rounds",
        t.rejected_messages
    );
    assert_nothing_changed(&t, &clean_dir, &attacked_dir);
    let _ = std::fs::remove_dir_all(&base);
}

/// The same attack over iceoryx2: the outsider reads the run's id and agent count in an agent's
/// command line and opens the run's services as one more process would. iceoryx2 keeps one queue
/// per publisher and subscriber pair, and the world and the agents check every sample's tag.
#[test]
fn an_outsider_on_the_iceoryx2_bus_without_the_runs_key_changes_nothing() {
    let base = std::env::temp_dir().join(format!("coloc-attacks-iox-{}", std::process::id()));
    let (sc, clean_dir, attacked_dir) = clean_run(&base, ATTACKED_S);
    let prefix = format!("atki{}", std::process::id());
    let p = prefix.clone();
    let (rounds, t) = attacked_run(&sc, &attacked_dir, TransportChoice::Iceoryx2, &prefix, move |stop| {
        let Some((run, max_agents)) = run_from_cmdlines(&p, stop) else {
            return 0;
        };
        let t = IceoryxTransport::new(&IceoryxOptions::new(max_agents)).expect("an iceoryx2 node");
        attack(&t, &run, stop)
    });
    // Most of the garbage flood never reaches a check: the outsider's own queue to the world
    // overflows, and iceoryx2 drops (and counts) what does not fit.
    assert!(
        t.rejected_messages + t.transport_dropped > 100 * rounds / 2,
        "the attack was refused or dropped, and counted: {} refused, {} dropped over {rounds} rounds",
        t.rejected_messages,
        t.transport_dropped
    );
    assert_nothing_changed(&t, &clean_dir, &attacked_dir);
    let _ = std::fs::remove_dir_all(&base);
}

/// The same attack from a thread on the bus of agents that are threads (`--transport mem`).
/// Without the run's key the test fails: replace the world's key by the public one and the
/// spoofed `Shutdown` ends every agent at the first tick.
#[test]
fn an_outsider_on_the_mem_bus_without_the_runs_key_changes_nothing() {
    let base = std::env::temp_dir().join(format!("coloc-attacks-mem-{}", std::process::id()));
    let (sc, clean_dir, attacked_dir) = clean_run(&base, ATTACKED_S);
    let exec = Exec {
        agent_thread: agent2_with_an_attacker_beside,
        ..Exec::with_transport(TransportChoice::Mem)
    };
    let report = run_with(&sc, &options(attacked_dir.clone()), &exec, &|| {});
    MEM_RUN_OVER.store(true, Ordering::Relaxed);
    let t = transport_of(report);
    assert!(
        t.rejected_messages > 10_000,
        "the attack was refused and counted: {t:?}"
    );
    assert_nothing_changed(&t, &clean_dir, &attacked_dir);
    let _ = std::fs::remove_dir_all(&base);
}
