//! Round-trip latency of a belief summary (8 clusters, encoded + sent + echoed + received +
//! decoded) per backend: mem (echo on another thread of this process), iceoryx2 (event-driven,
//! echo in a `coloc-transport-peer` process) and zenoh (TCP loopback, echo in a peer process).
//!
//! `cargo bench -p coloc-transport --bench round_trip`

#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use coloc_transport::codec::{Header, Message, decode, encode};
use coloc_transport::iceoryx2::{IceoryxOptions, IceoryxTransport};
use coloc_transport::mem::MemTransport;
use coloc_transport::wire::{BeliefSummary, WireCluster};
use coloc_transport::zenoh::{ZenohOptions, ZenohTransport, loopback_endpoint};
use coloc_transport::{MAX_DEPTH, Publisher, Stream, Subscriber, Topic, Transport, recv_timeout, wait_for_subscribers};
use criterion::{Criterion, criterion_group, criterion_main};

fn summary() -> Message {
    Message::Belief(BeliefSummary {
        agent: 1,
        seq: 0,
        stamp_ns: 1_700_000_000_000_000_000,
        clusters: (0..8)
            .map(|i| WireCluster {
                weight: 0.125,
                mean_m: [10.0 + i as f32, 5.0],
                cov_m2: [0.8, 0.01, 1.2],
            })
            .collect(),
    })
}

struct Echo(Child);

impl Drop for Echo {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_echo(run: &str, backend_args: &[String]) -> Echo {
    let mut child = Command::new(env!("CARGO_BIN_EXE_coloc-transport-peer"))
        .arg("echo")
        .args(backend_args)
        .args([
            "--run",
            run,
            "--agent",
            "1",
            "--in-stream",
            "belief",
            "--out-stream",
            "estimate",
        ])
        .stdout(Stdio::piped())
        .stdin(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "READY", "echo peer did not start");
    Echo(child)
}

type Ports = (Box<dyn Publisher>, Box<dyn Subscriber>);

/// The parent's ports; subscribe before the echo peer starts (it waits for a subscriber).
fn ports(t: &dyn Transport, run: &str) -> Ports {
    let sub = t
        .subscriber(&Topic::agent(run, "1", Stream::Estimate).unwrap(), MAX_DEPTH)
        .unwrap();
    let publisher = t.publisher(&Topic::agent(run, "1", Stream::Belief).unwrap()).unwrap();
    (publisher, sub)
}

fn measure(c: &mut Criterion, name: &str, (mut publisher, mut sub): Ports) {
    assert!(wait_for_subscribers(publisher.as_ref(), Duration::from_secs(10)).unwrap());
    let msg = summary();
    let mut seq = 0u64;
    let probe = encode(&Header::for_message(&msg, 1, 0, 0), &msg).unwrap();
    eprintln!("{name}: {} bytes per message", probe.len());
    c.bench_function(&format!("round_trip/{name}"), |b| {
        b.iter(|| {
            seq += 1;
            let bytes = encode(&Header::for_message(&msg, 1, seq, seq), &msg).unwrap();
            publisher.send(&bytes).unwrap();
            let back = recv_timeout(sub.as_mut(), Duration::from_secs(2))
                .unwrap()
                .expect("echo lost");
            let (h, _) = decode(&back).unwrap();
            assert_eq!(h.seq, seq);
        })
    });
    publisher.send(&[]).unwrap();
}

fn bench(c: &mut Criterion) {
    let pid = std::process::id();
    {
        let run = format!("bench-mem-{pid}");
        let bus = MemTransport::new();
        let peer_bus = bus.clone();
        let peer_run = run.clone();
        let echo = std::thread::spawn(move || {
            let mut sub = peer_bus
                .subscriber(&Topic::agent(&peer_run, "1", Stream::Belief).unwrap(), MAX_DEPTH)
                .unwrap();
            let mut publisher = peer_bus
                .publisher(&Topic::agent(&peer_run, "1", Stream::Estimate).unwrap())
                .unwrap();
            while let Some(m) = recv_timeout(sub.as_mut(), Duration::from_secs(30)).unwrap() {
                if m.is_empty() {
                    break;
                }
                publisher.send(&m).unwrap();
            }
        });
        let p = ports(&bus, &run);
        measure(c, "mem_thread", p);
        echo.join().unwrap();
    }
    {
        let run = format!("bench-iox-{pid}");
        let t = IceoryxTransport::new(&IceoryxOptions::new(4)).unwrap();
        let p = ports(&t, &run);
        let _echo = spawn_echo(
            &run,
            &["--backend".into(), "iceoryx2".into(), "--max-agents".into(), "4".into()],
        );
        measure(c, "iceoryx2_process", p);
    }
    {
        let run = format!("bench-zenoh-{pid}");
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let ep = loopback_endpoint(port);
        let t = ZenohTransport::new(&ZenohOptions::endpoints(&[&ep], &[])).unwrap();
        let p = ports(&t, &run);
        let _echo = spawn_echo(&run, &["--backend".into(), "zenoh".into(), "--connect".into(), ep]);
        measure(c, "zenoh_tcp_process", p);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(4)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
