//! The same scenario and seeds over every way of running the agents — in this process, as
//! threads over `mem`, as `coloc-agent` processes over iceoryx2 and over zenoh (loopback) —
//! give byte-identical `errors.csv`, in the individual and decentralized modes, and the same
//! `summary.json` apart from what the clock and the transport measured.
//!
//! The agent processes are the `coloc-agent` binary of this build (`cargo test --workspace`
//! builds it; alone, `cargo build -p coloc-agent` first).

use coloc_filter::Variant;
use coloc_lab::Mode;
use coloc_lab::{AgentProgram, Exec, TransportChoice, ZenohAgents};
use coloc_lab::{RunOptions, run_with};
use coloc_world::Scenario;
use std::path::{Path, PathBuf};

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("coloc-transports-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn program() -> AgentProgram {
    match AgentProgram::next_to_current_exe() {
        Ok(p) => p,
        Err(e) => panic!("{e:#}"),
    }
}

/// The summary without what the clock or the transport measured.
fn comparable_summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json written");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("valid JSON");
    let o = v.as_object_mut().expect("an object");
    for key in ["timing", "transport", "exec"] {
        o.remove(key).expect("present");
    }
    for e in o["results"].as_array_mut().expect("results") {
        let e = e.as_object_mut().expect("an entry");
        e.remove("cpu_ms_per_tick").expect("has cpu_ms_per_tick");
        e.remove("transport").expect("has transport");
    }
    v
}

#[test]
fn every_transport_gives_byte_identical_errors() {
    let sc = Scenario::load(Path::new("scenarios/small.toml")).expect("valid");
    let program = program();
    let mut dirs = Vec::new();
    for transport in TransportChoice::ALL {
        let dir = out_dir(transport.name());
        let opts = RunOptions {
            runs: 2,
            seed: 7,
            out: dir.clone(),
            // Two seeds at once: their agents must not hear each other.
            jobs: 2,
            variants: vec![Variant::Rss, Variant::PdrMap],
            modes: vec![Mode::Individual, Mode::Decentralized],
        };
        let exec = Exec {
            program: Some(program.clone()),
            ..Exec::with_transport(transport)
        };
        let report = run_with(&sc, &opts, &exec, &|| {}).unwrap_or_else(|e| panic!("{transport}: {e:#}"));
        assert_eq!(report.summary.transport, transport.name());
        for e in &report.summary.results {
            match (&e.transport, transport) {
                (None, TransportChoice::InProcess) => {}
                (Some(t), _) if transport != TransportChoice::InProcess => {
                    assert_eq!(t.barrier_timeouts, 0, "{transport} {} {}", e.mode, e.variant);
                    assert_eq!(t.peers_marked_lost, 0, "{transport} {} {}", e.mode, e.variant);
                    assert!(t.outages.is_empty(), "{transport}: {:?}", t.outages);
                    assert_eq!(t.rejected_messages, 0, "{transport}");
                    let b = &t.bytes_per_agent_per_s;
                    assert!(
                        b.sensors > 1000.0 && b.estimate > 100.0 && b.control > 10.0,
                        "{transport}: {b:?}"
                    );
                    if e.mode == "decentralized" {
                        // About one summary per tick per agent (plus empty ones before a
                        // user's start and the start-up pings).
                        let summary = e.summary_bytes_per_agent_per_s.expect("decentralized");
                        assert!(
                            b.belief > 0.8 * summary && b.belief < 1.5 * summary + 100.0,
                            "{transport}: {b:?}, summaries {summary} B/s"
                        );
                    } else {
                        assert_eq!(b.belief, 0.0);
                    }
                }
                (t, _) => panic!("{transport}: transport block {t:?}"),
            }
        }
        dirs.push((transport, dir));
    }
    let csv = |d: &Path| std::fs::read(d.join("errors.csv")).expect("errors.csv written");
    let (_, reference) = &dirs[0];
    let text = String::from_utf8(csv(reference)).expect("UTF-8");
    assert!(text.contains(",decentralized,") && text.contains(",individual,"));
    for (transport, d) in &dirs[1..] {
        assert!(
            csv(reference) == csv(d),
            "errors.csv over {transport} differs from the in-process runner's"
        );
        assert_eq!(
            comparable_summary(reference),
            comparable_summary(d),
            "summary.json over {transport}"
        );
    }
    for (_, d) in dirs {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn loss_and_delay_are_the_same_in_process_and_over_a_transport() {
    let sc = Scenario::load(Path::new("scenarios/small.toml")).expect("valid");
    let program = program();
    let mut csvs = Vec::new();
    for transport in [TransportChoice::InProcess, TransportChoice::Iceoryx2] {
        let dir = out_dir(&format!("loss-{transport}"));
        let opts = RunOptions {
            runs: 1,
            seed: 11,
            out: dir.clone(),
            jobs: 1,
            variants: vec![Variant::PdrMap],
            modes: vec![Mode::Decentralized],
        };
        let mut exec = Exec {
            program: Some(program.clone()),
            ..Exec::with_transport(transport)
        };
        exec.perturb.loss = 0.3;
        exec.perturb.delay_ms = 400.0; // one extra tick of 0.5 s
        let report = run_with(&sc, &opts, &exec, &|| {}).unwrap_or_else(|e| panic!("{transport}: {e:#}"));
        assert_eq!(report.summary.exec.delay_ticks, 1);
        let e = &report.summary.results[0];
        assert!(e.summaries_lost > 0, "{transport}: nothing lost");
        csvs.push((
            e.summaries_lost,
            std::fs::read(dir.join("errors.csv")).expect("written"),
        ));
        let _ = std::fs::remove_dir_all(dir);
    }
    assert_eq!(csvs[0].0, csvs[1].0, "the same summaries are lost");
    assert!(
        csvs[0].1 == csvs[1].1,
        "errors.csv with --loss/--delay-ms differs over iceoryx2"
    );
}

/// `--zenoh-agents clients`: the agents are zenoh clients of the world's session, which routes every
/// message between them; the results are the in-process runner's.
#[test]
fn zenoh_clients_through_the_worlds_router_give_the_in_process_errors() {
    let sc = Scenario::load(Path::new("scenarios/small.toml")).expect("valid");
    let mut csvs = Vec::new();
    for (transport, agents) in [
        (TransportChoice::InProcess, ZenohAgents::Auto),
        (TransportChoice::Zenoh, ZenohAgents::Clients),
    ] {
        let dir = out_dir(&format!("clients-{transport}"));
        let opts = RunOptions {
            runs: 1,
            seed: 13,
            out: dir.clone(),
            jobs: 1,
            variants: vec![Variant::PdrMap],
            modes: vec![Mode::Decentralized],
        };
        let exec = Exec {
            program: Some(program()),
            zenoh_agents: agents,
            ..Exec::with_transport(transport)
        };
        let report = run_with(&sc, &opts, &exec, &|| {}).unwrap_or_else(|e| panic!("{transport}: {e:#}"));
        assert_eq!(report.summary.results.len(), 1);
        csvs.push(std::fs::read(dir.join("errors.csv")).expect("written"));
        let _ = std::fs::remove_dir_all(dir);
    }
    assert!(
        csvs[0] == csvs[1],
        "errors.csv over zenoh clients differs from in-process"
    );
}

/// `--realtime`: free-running agent processes paced by the wall clock, no barrier. The run
/// must complete with (almost) every estimate back, report its latencies, and stay as accurate
/// as the lockstep run of the same seed (the agents fuse slightly older summaries).
#[test]
fn free_running_runs_report_latency_and_keep_their_accuracy() {
    let sc = Scenario::load(Path::new("scenarios/small.toml")).expect("valid");
    let program = program();
    let opts = |dir: &Path| RunOptions {
        runs: 1,
        seed: 5,
        out: dir.to_path_buf(),
        jobs: 1,
        variants: vec![Variant::PdrMap],
        modes: vec![Mode::Individual, Mode::Decentralized],
    };
    let dir = out_dir("lockstep-reference");
    let lockstep = run_with(&sc, &opts(&dir), &Exec::default(), &|| {}).expect("in-process run");
    let _ = std::fs::remove_dir_all(&dir);
    for transport in [TransportChoice::Iceoryx2, TransportChoice::Zenoh] {
        let dir = out_dir(&format!("realtime-{transport}"));
        let exec = Exec {
            program: Some(program.clone()),
            realtime: Some(10.0),
            ..Exec::with_transport(transport)
        };
        let report = run_with(&sc, &opts(&dir), &exec, &|| {}).unwrap_or_else(|e| panic!("{transport}: {e:#}"));
        assert_eq!(report.summary.exec.realtime_speedup, Some(10.0));
        for (e, reference) in report.summary.results.iter().zip(&lockstep.summary.results) {
            let what = format!("{transport} {} {}", e.mode, e.variant);
            let t = e.transport.as_ref().expect("over a transport");
            let f = t.free_running.as_ref().expect("free-running block");
            assert_eq!(f.speedup, 10.0);
            assert!(f.estimates_expected > 100, "{what}: {f:?}");
            assert!(f.estimates_missing * 20 <= f.estimates_expected, "{what}: {f:?}");
            assert_eq!(e.samples, f.estimates_expected - f.estimates_missing, "{what}");
            let est = f.estimate_latency_ms.expect("estimate latency");
            let s2e = f.sensor_to_estimate_ms.expect("sensor→estimate latency");
            // Loopback and one 500-particle step: milliseconds at most, even on a loaded machine.
            assert!(est.p50 > 0.0 && est.p50 < 50.0, "{what}: {est:?}");
            assert!(s2e.p50 >= est.p50 && s2e.p50 < 100.0, "{what}: {s2e:?}");
            match e.mode {
                "decentralized" => {
                    let s = f.summary_latency_ms.expect("summary latency");
                    assert!(s.samples > 100 && s.p50 > 0.0 && s.p50 < 50.0, "{what}: {s:?}");
                }
                _ => assert!(f.summary_latency_ms.is_none(), "{what}"),
            }
            assert_eq!((e.mode, e.variant), (reference.mode, reference.variant));
            assert!(
                e.p50_m <= 1.5 * reference.p50_m + 0.5,
                "{what}: median {:.2} m free-running, {:.2} m in lockstep",
                e.p50_m,
                reference.p50_m
            );
        }
        let _ = std::fs::remove_dir_all(dir);
    }
}
