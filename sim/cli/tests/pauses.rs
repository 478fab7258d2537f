//! Processes that stop running for a while (`kill -STOP`, then `kill -CONT`), as a laptop's
//! suspend or a debugger would stop them: the world for 12 s over zenoh (past its 10 s link
//! lease, so every agent loses its links to the world) and for 35 s over iceoryx2 (past the old
//! 30 s world timeout), an agent for 11 s over zenoh. Each run completes with every agent to the
//! end; where only the world paused, `errors.csv` is byte-identical to the same seed in process.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

mod common;
use common::{coloc_sim, scratch_dir};

/// 960 simulated s, four users: about 10 s of wall time on this machine, long enough to pause
/// in the middle.
const SCENARIO: &str = "scenarios/long-walk.toml";

fn run_args(c: &mut Command, transport: &str, out: &Path) {
    c.args(["run", SCENARIO, "--runs", "1", "--transport", transport])
        .args(["--modes", "decentralized", "--variants", "pdr-map", "--out"])
        .arg(out);
}

/// The same run in process: the reference `errors.csv`.
fn reference() -> &'static (Vec<u8>, serde_json::Value) {
    static REF: OnceLock<(Vec<u8>, serde_json::Value)> = OnceLock::new();
    REF.get_or_init(|| {
        let dir = scratch_dir("coloc-pause-ref");
        let mut c = coloc_sim();
        run_args(&mut c, "in-process", &dir);
        let out = c.output().expect("runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let got = read_outputs(&dir);
        let _ = std::fs::remove_dir_all(&dir);
        got
    })
}

fn read_outputs(dir: &Path) -> (Vec<u8>, serde_json::Value) {
    let csv = std::fs::read(dir.join("errors.csv")).expect("errors.csv");
    let summary = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).expect("summary")).expect("JSON");
    (csv, summary)
}

/// (parent pid, CPU time in clock ticks) of process `pid`, from `/proc/PID/stat`.
fn stat(pid: u32) -> Option<(u32, u64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name may hold spaces: the fields after it start past the last ')'.
    let f: Vec<&str> = s.rsplit_once(')')?.1.split_whitespace().collect();
    let ppid = f.get(1)?.parse().ok()?;
    let cpu = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some((ppid, cpu))
}

/// The agent processes of world `world` (its children), once there are `n` and each has used
/// `cpu_ticks` of CPU: past start-up, well into the ticks.
fn agents_at_work(world: u32, n: usize, cpu_ticks: u64) -> Vec<u32> {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let kids: Vec<(u32, u64)> = std::fs::read_dir("/proc")
            .expect("/proc")
            .flatten()
            .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
            .filter_map(|pid| stat(pid).filter(|s| s.0 == world).map(|s| (pid, s.1)))
            .collect();
        if kids.len() >= n && kids.iter().all(|k| k.1 >= cpu_ticks) {
            let mut pids: Vec<u32> = kids.into_iter().map(|k| k.0).collect();
            pids.sort();
            return pids;
        }
        assert!(
            Instant::now() < deadline,
            "the world's {n} agents never got to work: {kids:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .expect("kill");
    assert!(ok.success(), "kill {sig} {pid}");
}

/// Runs the scenario over `transport` (with `extra` arguments), stops the world (`pause_world`)
/// or its first agent for `pause`, and returns the outputs and the world's stderr once it
/// finished; asserts the run completed: exit 0, no agent lost or timed out, every estimate
/// scored.
fn paused_run(
    name: &str,
    transport: &str,
    extra: &[&str],
    pause_world: bool,
    pause: Duration,
) -> (Vec<u8>, serde_json::Value, String) {
    let (_, ref_summary) = reference();
    let dir = scratch_dir(name);
    let out_dir: PathBuf = dir.join("out");
    let mut c = coloc_sim();
    run_args(&mut c, transport, &out_dir);
    c.args(extra);
    let child: Child = c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("spawns");
    let world = child.id();
    let agents = agents_at_work(world, 4, 50);
    let target = if pause_world { world } else { agents[0] };
    signal(target, "-STOP");
    std::thread::sleep(pause);
    signal(target, "-CONT");
    let out = child.wait_with_output().expect("the run ends");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "the paused run failed ({}):\n{stderr}",
        out.status
    );
    let (csv, summary) = read_outputs(&out_dir);
    let r = &summary["results"][0];
    let t = &r["transport"];
    assert_eq!(t["barrier_timeouts"], 0, "{t}\n{stderr}");
    assert_eq!(t["outages"].as_array().map(Vec::len), Some(0), "{t}\n{stderr}");
    assert_eq!(
        r["samples"], ref_summary["results"][0]["samples"],
        "every estimate scored\n{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    (csv, summary, stderr)
}

#[test]
fn a_world_paused_past_the_zenoh_lease_is_waited_for_and_changes_nothing() {
    let (csv, summary, stderr) = paused_run("coloc-pause-world-zenoh", "zenoh", &[], true, Duration::from_secs(12));
    assert!(
        csv == reference().0,
        "errors.csv differs from the in-process run\n{stderr}"
    );
    eprintln!(
        "world paused 12 s over zenoh: batches resent {}\n{stderr}",
        summary["results"][0]["transport"]["batches_resent"]
    );
}

#[test]
fn a_world_paused_35_s_over_iceoryx2_is_waited_for_and_changes_nothing() {
    let (csv, _, stderr) = paused_run("coloc-pause-world-iox", "iceoryx2", &[], true, Duration::from_secs(35));
    assert!(
        csv == reference().0,
        "errors.csv differs from the in-process run\n{stderr}"
    );
}

#[test]
fn an_agent_paused_past_the_zenoh_lease_rejoins_its_run() {
    // The world's barrier counts the pause: the default 15 s leaves 4 s after it, and an agent
    // stopped holding an unanswered batch loses its answer with its link, waits 2 s before it
    // asks again and must first reconnect. A loaded 2-core CI machine did not always fit that
    // in 4 s (CI of 7cb23c0: marked lost); what is tested here is the rejoining, so the world
    // is given time for it.
    let (csv, summary, stderr) = paused_run(
        "coloc-pause-agent-zenoh",
        "zenoh",
        &["--barrier-timeout-s", "40"],
        false,
        Duration::from_secs(11),
    );
    // Its peers may have stepped without its summaries meanwhile: the same estimates are not
    // promised, only that every one of them was made and scored.
    eprintln!(
        "agent paused 11 s over zenoh: batches resent {}, peers marked lost {}, errors.csv {}\n{stderr}",
        summary["results"][0]["transport"]["batches_resent"],
        summary["results"][0]["transport"]["peers_marked_lost"],
        if csv == reference().0 {
            "identical to in-process"
        } else {
            "differs from in-process"
        }
    );
}
