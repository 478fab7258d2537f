//! The `coloc-agent` program as a user meets it: clear errors, and a free-running agent that
//! counts and skips bad messages, answers a batch with an estimate and leaves on `Shutdown`.
//! (Having an integration test also makes `cargo test --workspace` build the binary, which the
//! multi-process tests of `tests/` start.) Loopback only.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use coloc_agent::{AgentSpec, AnchorSpec, MapSpec};
use coloc_filter::{FilterConfig, PathLossModel, Variant};
use coloc_proto::{Control, Message, MessageKey, MessagePublisher, MessageSubscriber, Origin, Sensors, Stream, topic};
use coloc_transport::iceoryx2::IceoryxTransport;
use coloc_transport::{IceoryxOptions, Qos, Transport, wait_for_publishers, wait_for_subscribers};
use coloc_types::{AccelSample, RfidReading, SensorBatch, TagId, UserId};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_coloc-agent"))
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("coloc-agent-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn spec() -> AgentSpec {
    AgentSpec {
        user: UserId(7),
        variant: Variant::Pdr,
        filter: FilterConfig {
            particles: 200,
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
        seed: 3,
        cooperation: None,
        delivery: Default::default(),
        ranging: None,
        rss_floor_dbm: None,
    }
}

#[test]
fn errors_are_one_clear_line() {
    let d = dir("errors");
    let bad = d.join("bad.json");
    std::fs::write(&bad, "{ \"user\": 1, \"colour\": 3 }").unwrap();
    let out = Command::new(bin())
        .args(["--transport", "iceoryx2", "--run", "r1", "--spec"])
        .arg(&bad)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("bad.json") && err.contains("colour"), "{err}");

    let good = d.join("good.json");
    spec().write(&good).unwrap();
    let out = Command::new(bin())
        .args(["--transport", "mem", "--run", "r1", "--spec"])
        .arg(&good)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("only exists inside one process"), "{err}");

    let out = Command::new(bin())
        .args(["--transport", "iceoryx2", "--run", "a/b", "--spec"])
        .arg(&good)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("--run") && err.contains("'/'"), "{err}");

    // Lockstep without a world: a clear start-up error, not a hang.
    let started = Instant::now();
    let out = Command::new(bin())
        .args([
            "--transport",
            "iceoryx2",
            "--run",
            "no-world",
            "--lockstep",
            "--startup-timeout-s",
            "0.5",
        ])
        .arg("--spec")
        .arg(&good)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("no world subscribed"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(20));
    let _ = std::fs::remove_dir_all(d);
}

fn batch(tick: u64) -> Sensors {
    let t0 = tick * 500_000_000;
    let batch = SensorBatch {
        stamp_ns: t0 + 500_000_000,
        accel: (1..=25)
            .map(|i| AccelSample {
                stamp_ns: t0 + i * 20_000_000,
                accel_mps2: [0.0, 0.0, 9.81],
            })
            .collect(),
        mag: Vec::new(),
        rfid: vec![RfidReading {
            stamp_ns: t0 + 100_000_000,
            tag: TagId(1),
            rss_dbm: [Some(-55.0), None],
        }],
        ranges: Vec::new(),
    };
    Sensors {
        tick,
        active: true,
        batch,
    }
}

/// Sends batches 0..3 and checks each is answered by `user`'s finite estimate of that batch.
fn three_batches_three_estimates(sensors: &mut MessagePublisher, estimates: &mut MessageSubscriber, user: UserId) {
    for k in 0..3 {
        sensors.send(&Message::Sensors(batch(k)), 0).unwrap();
        let (_, m) = estimates
            .recv_timeout(Duration::from_secs(20))
            .unwrap()
            .expect("an estimate");
        let Message::Estimate(e) = m else { panic!("{m:?}") };
        assert_eq!((e.estimate.user, e.estimate.stamp_ns), (user, batch(k).batch.stamp_ns));
        assert!(e.estimate.position_m.iter().all(|v| v.is_finite()));
    }
}

/// The agent's `Bye` on its control topic, waiting up to 20 s.
fn bye(control: &mut MessageSubscriber) -> Option<(UserId, coloc_proto::NodeStats)> {
    let deadline = Instant::now() + Duration::from_secs(20);
    while Instant::now() < deadline {
        if let Some((_, Message::Control(Control::Bye { agent, stats }))) =
            control.recv_timeout(Duration::from_millis(200)).unwrap()
        {
            return Some((agent, stats));
        }
    }
    None
}

#[test]
fn free_running_agent_skips_bad_messages_and_leaves_on_shutdown() {
    let d = dir("free");
    let path = d.join("agent.json");
    spec().write(&path).unwrap();
    let key = MessageKey::generate().unwrap();
    key.write(&d.join("run.key")).unwrap();
    let run = format!("cli{}", std::process::id());
    let world = IceoryxTransport::new(&IceoryxOptions::new(2)).unwrap();
    let agent = Origin::Agent(UserId(7));
    let mut control = MessageSubscriber::open(&world, &run, agent, Stream::Control, 32, &key).unwrap();
    let mut estimates = MessageSubscriber::open(&world, &run, agent, Stream::Estimate, 32, &key).unwrap();
    let mut raw = world
        .publisher(&topic(&run, agent, Stream::Sensors).unwrap(), Qos::Reliable)
        .unwrap();
    let mut sensors = MessagePublisher::open(&world, &run, agent, Stream::Sensors, Origin::World, &key).unwrap();
    let mut shutdown =
        MessagePublisher::open(&world, &run, Origin::World, Stream::Control, Origin::World, &key).unwrap();
    // Someone without the run's key, saying Shutdown as the world.
    let mut outsider = MessagePublisher::open(
        &world,
        &run,
        Origin::World,
        Stream::Control,
        Origin::World,
        &MessageKey::public(),
    )
    .unwrap();
    let mut child = Command::new(bin())
        .args(["--transport", "iceoryx2", "--max-agents", "2", "--run", &run, "--spec"])
        .arg(&path)
        .arg("--key-file")
        .arg(d.join("run.key"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(wait_for_subscribers(sensors.inner(), Duration::from_secs(20)).unwrap());
    assert_eq!(
        wait_for_publishers(estimates.inner_mut(), 1, Duration::from_secs(20)).unwrap(),
        1
    );
    raw.send(b"not a coloc message").unwrap();
    sensors.send(&Message::Control(Control::Shutdown), 0).unwrap(); // wrong kind for the topic
    assert!(wait_for_subscribers(outsider.inner(), Duration::from_secs(20)).unwrap());
    outsider.send(&Message::Control(Control::Shutdown), 0).unwrap(); // not the run's key
    three_batches_three_estimates(&mut sensors, &mut estimates, UserId(7));
    shutdown.send(&Message::Control(Control::Shutdown), 0).unwrap();
    let (agent, stats) = bye(&mut control).expect("Bye after Shutdown");
    assert_eq!(agent, UserId(7));
    assert_eq!(stats.steps, 3);
    assert_eq!(stats.rejected_messages, 3, "{stats:?}");
    assert!(stats.estimate_bytes > 0);
    drop(shutdown); // tells the agent its Bye arrived
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    let _ = std::fs::remove_dir_all(d);
}

/// A site with users 1 and 2 (tags 101, 102), a peer model, one anchor, a 20 m square floor.
const SITE: &str = r#"
name = "field-test"
tick_s = 0.5
[floor]
bounds_m = [0.0, 0.0, 20.0, 20.0]
magnetic_north_rad = 0.0
[radio]
anchor = { p0_dbm = -40.0, exponent = 2.0, sigma_db = 4.0 }
peer = { p0_dbm = -50.0, exponent = 2.0, sigma_db = 6.0 }
[filter]
particles = 200
[[anchors]]
tag = 1
position_m = [1.0, 1.0]
[[users]]
id = 1
tag = 101
[[users]]
id = 2
tag = 102
"#;

/// A fresh folder `name` holding [`SITE`] as `site.toml`, and a free loopback zenoh endpoint.
fn site_and_endpoint(name: &str) -> (PathBuf, PathBuf, String) {
    let d = dir(name);
    let site = d.join("site.toml");
    std::fs::write(&site, SITE).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .unwrap()
        .port();
    (d, site, coloc_transport::loopback_endpoint(port))
}

/// `coloc-agent --site SITE --id ID` over zenoh, connecting to `ep`, stderr piped.
fn field_agent(site: &std::path::Path, id: u32, ep: &str, run: &str) -> std::process::Child {
    Command::new(bin())
        .args(["--site"])
        .arg(site)
        .args(["--id", &id.to_string(), "--variant", "pdr", "--transport", "zenoh"])
        .args(["--zenoh-connect", ep, "--run", run])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The field agent as a user starts it: from a site file, over zenoh on loopback, no world.
/// It answers batches with estimates although its peer never shows up, and on SIGTERM says
/// `Bye` with its statistics and exits 0.
#[test]
fn field_agent_runs_from_a_site_file_until_sigterm() {
    use coloc_transport::ZenohOptions;
    use coloc_transport::zenoh::ZenohTransport;
    let (d, site, ep) = site_and_endpoint("field");
    let phone = ZenohTransport::new(&ZenohOptions::endpoints(&[&ep], &[])).unwrap();
    let run = format!("field{}", std::process::id());
    let me = Origin::Agent(UserId(1));
    let mut control = MessageSubscriber::open(&phone, &run, me, Stream::Control, 32, &MessageKey::public()).unwrap();
    let mut estimates = MessageSubscriber::open(&phone, &run, me, Stream::Estimate, 32, &MessageKey::public()).unwrap();
    let mut sensors =
        MessagePublisher::open(&phone, &run, me, Stream::Sensors, Origin::World, &MessageKey::public()).unwrap();
    let mut child = field_agent(&site, 1, &ep, &run);
    assert!(wait_for_subscribers(sensors.inner(), Duration::from_secs(20)).unwrap());
    assert_eq!(
        wait_for_publishers(estimates.inner_mut(), 1, Duration::from_secs(20)).unwrap(),
        1
    );
    three_batches_three_estimates(&mut sensors, &mut estimates, UserId(1));
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let (agent, stats) = bye(&mut control).expect("Bye after SIGTERM");
    assert_eq!((agent, stats.steps), (UserId(1), 3), "{stats:?}");
    let status = child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(status.success(), "{status}: {err}");
    assert!(err.contains("coloc-agent: stopped; 3 steps"), "{err}");

    // A user the site does not list: one clear line.
    let out = Command::new(bin())
        .args(["--site"])
        .arg(&site)
        .args(["--id", "9", "--transport", "zenoh"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--id 9") && err.contains("[1, 2]") && err.lines().count() == 1,
        "{err}"
    );

    // A zenoh config asking for what this build cannot honour: exit 1, one line naming the key.
    for (config, key) in [
        (
            "{ transport: { auth: { pubkey: { key_size: 2048 } } } }",
            "transport/auth/pubkey",
        ),
        (
            "{ listen: { endpoints: [\"quic/127.0.0.1:7447\"] } }",
            "listen/endpoints",
        ),
    ] {
        let file = d.join("unsupported.json5");
        std::fs::write(&file, config).unwrap();
        let out = Command::new(bin())
            .args(["--site"])
            .arg(&site)
            .args(["--id", "1", "--transport", "zenoh", "--zenoh-config"])
            .arg(&file)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(
            err.contains(&format!("key {key}:")) && err.lines().count() == 1,
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(d);
}

/// Discovery with no peer list: agent 1 takes user 2 as a peer from its first summary on
/// `coloc/RUN/*/belief`, fuses a reading of tag 102 against it (the summary names the tag),
/// shows it alive on its status, and marks it gone once agent 2's token goes (SIGTERM).
#[test]
fn a_field_agent_discovers_a_peer_and_forgets_it_when_it_leaves() {
    use coloc_transport::ZenohOptions;
    use coloc_transport::zenoh::ZenohTransport;
    let (d, site, ep) = site_and_endpoint("discovery");
    let phone = ZenohTransport::new(&ZenohOptions::endpoints(&[&ep], &[])).unwrap();
    let run = format!("disc{}", std::process::id());
    let [one, two] = [UserId(1), UserId(2)].map(Origin::Agent);
    let mut status = MessageSubscriber::open(&phone, &run, one, Stream::Status, 32, &MessageKey::public()).unwrap();
    let mut sensors = [one, two].map(|o| {
        MessagePublisher::open(&phone, &run, o, Stream::Sensors, Origin::World, &MessageKey::public()).unwrap()
    });
    let mut estimates = [one, two]
        .map(|o| MessageSubscriber::open(&phone, &run, o, Stream::Estimate, 32, &MessageKey::public()).unwrap());
    let mut agents = [1, 2].map(|id| field_agent(&site, id, &ep, &run));
    for (s, e) in sensors.iter().zip(&mut estimates) {
        assert!(wait_for_subscribers(s.inner(), Duration::from_secs(20)).unwrap());
        assert_eq!(
            wait_for_publishers(e.inner_mut(), 1, Duration::from_secs(20)).unwrap(),
            1
        );
    }
    // Agent 2 steps first each tick, so its summary of the tick is out when agent 1 hears tag 102.
    let peer_2 = |status: &mut MessageSubscriber, until: &dyn Fn(&coloc_proto::PeerStatus) -> bool| {
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Some((_, Message::Status(s))) = status.recv_timeout(Duration::from_millis(200)).unwrap()
                && let Some(p) = s.peers.iter().find(|p| p.agent == UserId(2))
                && until(p)
            {
                return Some(*p);
            }
        }
        None
    };
    for k in 0..8 {
        for (i, (s, e)) in sensors.iter_mut().zip(&mut estimates).enumerate().rev() {
            let mut b = batch(k);
            if i == 0 {
                b.batch.rfid.push(RfidReading {
                    stamp_ns: b.batch.stamp_ns - 200_000_000,
                    tag: TagId(102),
                    rss_dbm: [Some(-62.0), None],
                });
            }
            s.send(&Message::Sensors(b), 0).unwrap();
            assert!(
                e.recv_timeout(Duration::from_secs(20)).unwrap().is_some(),
                "agent {} answered batch {k}",
                i + 1
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let seen = peer_2(&mut status, &|p| p.alive && p.fused > 0);
    assert!(seen.is_some(), "agent 1 never showed peer 2 alive and fused");
    let kill = Command::new("kill")
        .args(["-TERM", &agents[1].id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success() && agents[1].wait().unwrap().success());
    let gone = peer_2(&mut status, &|p| !p.alive);
    assert!(
        gone.is_some(),
        "agent 1 still shows peer 2 alive 10 s after it left: {seen:?}"
    );
    agents[0].kill().unwrap();
    let _ = agents[0].wait();
    let _ = std::fs::remove_dir_all(d);
}

/// The language-neutral contract, tried with the stock Python zenoh client
/// (`tests/python/field_client.py --check`): JSON batches in, JSON estimates, statuses and
/// control out, every message valid against `transport/proto/schemas/`, bad input counted by
/// reason. Needs `COLOC_PYTHON`: a Python with `tests/python/requirements.txt` (`.ci/run` makes
/// that venv); skipped, and said so, without it.
#[test]
fn a_stock_python_zenoh_client_speaks_json_with_a_field_agent() {
    let Some(python) = std::env::var_os("COLOC_PYTHON") else {
        eprintln!(
            "SKIPPED a_stock_python_zenoh_client_speaks_json_with_a_field_agent: set COLOC_PYTHON to a Python with tests/python/requirements.txt (.ci/run does)"
        );
        return;
    };
    let (d, site, ep) = site_and_endpoint("python");
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let client = Command::new(python)
        .arg(root.join("tests/python/field_client.py"))
        .args([
            "--listen",
            &ep,
            "--site",
            "field-test",
            "--agent",
            "1",
            "--anchor-tag",
            "1",
            "--check",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let mut agent = Command::new(bin())
        .args(["--site"])
        .arg(&site)
        .args(["--id", "1", "--transport", "zenoh", "--zenoh-connect", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = client.wait_with_output().unwrap();
    let _ = Command::new("kill").args(["-TERM", &agent.id().to_string()]).status();
    let status = agent.wait().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "the Python client failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("bad input counted by reason"), "{stdout}");
    assert!(status.success(), "{status}");
    let _ = std::fs::remove_dir_all(d);
}
