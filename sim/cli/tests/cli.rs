//! The `coloc-sim` binary as a user runs it.

use std::process::Command;

mod common;
use common::{coloc_sim, exported_small, finished_ok, number_after, row, run_ok, scratch_dir, small_run};

#[test]
fn broken_scenario_is_one_line_and_exit_code_2() {
    let out = coloc_sim()
        .args(["run", "tests/invalid_scenarios/route_through_wall.toml"])
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.lines().count(), 1, "one line, no backtrace: {err}");
    assert!(
        err.starts_with("error: tests/invalid_scenarios/route_through_wall.toml:"),
        "{err}"
    );
    assert!(err.contains("key `users[0].route_m[1]`"), "{err}");
}

#[test]
fn missing_file_is_a_clear_error() {
    let out = coloc_sim()
        .args(["run", "no/such/scenario.toml"])
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no/such/scenario.toml") && err.contains("cannot read"),
        "{err}"
    );
}

#[test]
fn run_writes_every_output_and_no_progress_bar_when_piped() {
    let dir = std::env::temp_dir().join(format!("coloc-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (stdout, stderr) = run_ok(
        coloc_sim()
            .args(["run", "tests/scenarios/small.toml", "--runs", "1", "--out"])
            .arg(&dir),
    );
    for v in ["rss", "pdr-raw", "pdr", "pdr-map"] {
        assert!(
            stdout
                .lines()
                .any(|l| l.starts_with("individual") && l.split_whitespace().nth(1) == Some(v)),
            "table row {v}: {stdout}"
        );
    }
    assert!(stderr.is_empty(), "nothing on stderr when piped: {stderr}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("summary.json")).expect("summary")).expect("JSON");
    assert_eq!(summary["scenario"], "small");
    assert_eq!(
        summary["results"].as_array().map(Vec::len),
        Some(12),
        "4 variants × 3 modes"
    );
    assert!(summary["timing"]["realtime_factor"].as_f64().is_some_and(|f| f > 0.0));
    let csv = std::fs::read_to_string(dir.join("errors.csv")).expect("csv");
    assert!(csv.starts_with("run,mode,user,variant,t_s,true_x_m,true_y_m,est_x_m,est_y_m,error_m,credible90_m\n"));
    for f in ["cdf-rss.svg", "cdf-pdr-map.svg", "map.svg"] {
        let svg = std::fs::read_to_string(dir.join(f)).expect("svg");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Settings that switch cooperation off are warned about, and an `--out` that cannot be
/// written is an error before the simulation, not after it (a path below a plain file: root
/// cannot write there either).
#[test]
fn an_unwritable_out_fails_first_and_cooperation_off_is_warned() {
    let dir = scratch_dir("coloc-cli-unwritable");
    let file = dir.join("a-file");
    std::fs::write(&file, "").expect("file");
    let out = small_run("in-process")
        .args(["--loss", "0.999999", "--delay-ms", "1e9", "--out"])
        .arg(file.join("out"))
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("warning: --delay-ms 1000000000: every summary arrives"),
        "{err}"
    );
    assert!(err.contains("warning: --loss 0.999999:"), "{err}");
    assert!(err.contains("a-file/out"), "{err}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!stdout.contains("individual"), "the simulation ran first: {stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run that loses an agent for good (killed at 20 s of 60, no restart: a quarter of its
/// estimates) says it is incomplete and exits 3, its outputs written; a threshold that allows it
/// makes it exit 0.
#[test]
fn a_run_that_lost_an_agent_for_good_is_incomplete_and_exits_3() {
    let dir = scratch_dir("coloc-cli-incomplete");
    let run = |max_missing: &str| {
        small_run("iceoryx2")
            .args(["--modes", "decentralized", "--variants", "pdr-map", "--kill", "2@20"])
            .args(["--max-missing", max_missing, "--out"])
            .arg(&dir)
            .output()
            .expect("runs")
    };
    let out = run("0.05");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("INCOMPLETE: run 0 decentralized pdr-map:") && stdout.contains("1 agents lost for good"),
        "{stdout}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("summary.json")).expect("summary")).expect("JSON");
    assert_eq!(summary["incomplete"][0]["agents_lost"], 1, "{summary}");
    let tolerated = run("0.5");
    assert!(
        tolerated.status.success(),
        "{}",
        String::from_utf8_lossy(&tolerated.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Under `ulimit -n 300`, 12 agents over iceoryx2 (612 descriptors a process) are refused before
/// anything starts, naming the limit and the value needed.
#[cfg(target_os = "linux")]
#[test]
fn too_few_file_descriptors_for_iceoryx2_are_named_before_the_run() {
    let out = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -n 300 && exec {} run scenarios/dense-group.toml --runs 1 --transport iceoryx2 --out /nonexistent",
            env!("CARGO_BIN_EXE_coloc-sim")
        ))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .output()
        .expect("sh runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("iceoryx2 with 12 agents needs about 612 open files") && err.contains("`ulimit -n` is 300"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "{}", String::from_utf8_lossy(&out.stdout));
}

/// With a 4 MB /dev/shm (a tmpfs in a mount namespace of the test's own), 3 agents over iceoryx2
/// (about 10 MB) are refused before anything starts, naming both sizes. Skipped, saying so,
/// where the test may not make a mount namespace (not root).
#[cfg(target_os = "linux")]
#[test]
fn too_little_shared_memory_for_iceoryx2_is_named_before_the_run() {
    if !Command::new("unshare")
        .args(["-m", "true"])
        .status()
        .is_ok_and(|s| s.success())
    {
        eprintln!("skipped: this process may not make a mount namespace (`unshare -m` failed)");
        return;
    }
    let out = Command::new("unshare")
        .args(["-m", "sh", "-c"])
        .arg(format!(
            "mount -t tmpfs -o size=2m tmpfs /dev/shm && exec {} run tests/scenarios/small.toml --runs 1 \
             --transport iceoryx2 --out /nonexistent",
            env!("CARGO_BIN_EXE_coloc-sim")
        ))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .output()
        .expect("unshare runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("iceoryx2 with 3 agents needs about 4 MB of shared memory")
            && err.contains("but 2 MB is free in /dev/shm"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "{}", String::from_utf8_lossy(&out.stdout));
}

#[test]
fn export_logs_writes_one_readable_logfile_per_user_and_run() {
    let dir = std::env::temp_dir().join(format!("coloc-cli-export-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let logs = dir.join("logs");
    let mut cmd = coloc_sim();
    cmd.args(["run", "tests/scenarios/small.toml", "--runs", "2", "--seed", "4"])
        .args([
            "--variants",
            "rss",
            "--modes",
            "individual",
            "--transport",
            "in-process",
        ])
        .arg("--export-logs")
        .arg(&logs)
        .arg("--out")
        .arg(dir.join("out"));
    let (stdout, _) = run_ok(&mut cmd);
    assert!(stdout.contains("wrote 6 GetSensorData logfiles"), "{stdout}");
    for (run, seed) in [(0, 4), (1, 5)] {
        for user in [1, 2, 3] {
            let path = logs.join(format!("run{run}-seed{seed}-user{user}.txt"));
            let log = coloc_datasets::getsensordata::read_logfile(&path).expect("reads back");
            assert!(
                !log.accel.is_empty() && !log.mag.is_empty() && !log.rfid.is_empty(),
                "{path:?}"
            );
            assert!(!log.posi.is_empty(), "{path:?}: the true track");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrate_reports_the_fit_beside_the_truth() {
    let (s, _) = run_ok(coloc_sim().args(["calibrate", "tests/scenarios/small.toml"]));
    assert!(s.contains("fitted P0 =") && s.contains("world   P0 ="), "{s}");
}

/// `run --export-logs` then `eval getsensordata` on those logs: the same filters on the same
/// samples with the same seeds must score the same medians as `run` (the done-when of the
/// real-data issue asks for 5 %; the pipelines share every rule, so they agree to rounding).
#[test]
fn eval_getsensordata_on_exported_logs_scores_like_run() {
    let dir = std::env::temp_dir().join(format!("coloc-gsd-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (logs, run_out, eval_out) = (dir.join("logs"), dir.join("run"), dir.join("eval"));
    run_ok(coloc_sim().args([
        "run",
        "tests/scenarios/small.toml",
        "--runs",
        "1",
        "--seed",
        "7",
        "--transport",
        "in-process",
        "--modes",
        "individual,decentralized",
        "--export-logs",
        logs.to_str().expect("utf-8"),
        "--out",
        run_out.to_str().expect("utf-8"),
    ]));
    let log = |u: u32| format!("{u}={}", logs.join(format!("run0-seed7-user{u}.txt")).display());
    let site = logs.join("site.toml");
    let (stdout, stderr) = run_ok(
        coloc_sim()
            .args(["eval", "getsensordata"])
            .arg(&site)
            .args([log(1), log(2), log(3)])
            .args(["--runs", "1", "--seed", "7", "--out"])
            .arg(&eval_out),
    );
    assert!(stdout.contains("decentralized pdr-map"), "{stdout}");
    // User 1's first POSI line is at t = 0, before any tick ends; users 2 and 3's at their
    // starts.
    assert_eq!(
        stderr.matches("before the user's first estimate not scored").count(),
        3,
        "{stderr}"
    );
    let json = |p: std::path::PathBuf| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).expect("JSON")
    };
    let (run, eval) = (json(run_out.join("summary.json")), json(eval_out.join("summary.json")));
    let results = run["results"].as_array().expect("results");
    assert_eq!(results.len(), 8, "4 variants × 2 modes");
    for r in results {
        let method = format!(
            "{} {}",
            r["mode"].as_str().expect("mode"),
            r["variant"].as_str().expect("variant")
        );
        let row = eval["rows"]
            .as_array()
            .expect("rows")
            .iter()
            .find(|e| e["walk"] == "all" && e["method"] == method.as_str())
            .unwrap_or_else(|| panic!("no eval row {method}"));
        assert_eq!(row["samples"], r["samples"], "{method}: the same points scored");
        for q in ["p50_m", "p90_m"] {
            let (a, b) = (r[q].as_f64().expect("run"), row[q].as_f64().expect("eval"));
            assert!(
                (a - b).abs() <= 1e-9 * a.abs().max(1.0),
                "{method} {q}: run {a}, eval {b}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_getsensordata_refuses_bad_input_in_one_line() {
    let dir = scratch_dir("coloc-gsd-bad");
    let site = dir.join("site.toml");
    std::fs::write(&site, "name = \"x\"\ntick_s = 0.5\nfloor = 3\n").expect("site");
    let log = dir.join("log.txt");
    std::fs::write(&log, "ACCE;0.1;0.1;0.0;0.0;9.8;3\nACCE;0.2;0.2;0.0\n").expect("log");
    let refusal = |args: &[&std::path::Path]| {
        let out = coloc_sim()
            .args(["eval", "getsensordata"])
            .args(args)
            .output()
            .expect("runs");
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(err.lines().count(), 1, "one line: {err}");
        err
    };
    let err = refusal(&[&site, &log]);
    assert!(err.contains("site.toml:3: invalid type"), "{err}");
    // The export writes a valid site.toml over the broken one: now the log is what is refused.
    run_ok(
        small_run("in-process")
            .args(["--modes", "individual", "--export-logs"])
            .arg(&dir)
            .args(["--out"])
            .arg(dir.join("run")),
    );
    let err = refusal(&[&site, &log]);
    assert!(err.contains("log.txt:2"), "the truncated ACCE line: {err}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    format!("tcp/127.0.0.1:{port}")
}

fn field_agent(site: &std::path::Path, user: u32, ep: &str, run: &str) -> std::process::Child {
    coloc_sim()
        .args(["agent", "--site"])
        .arg(site)
        .args(["--id", &user.to_string(), "--transport", "zenoh", "--zenoh-connect", ep])
        .args(["--run", run])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("agent")
}

/// `kill -TERM`: the agent says what it did and exits 0 within 2 s.
fn stop_field_agent(mut a: std::process::Child) {
    let sent = std::time::Instant::now();
    let kill = Command::new("kill")
        .args(["-TERM", &a.id().to_string()])
        .status()
        .expect("kill");
    assert!(kill.success());
    let status = a.wait().expect("agent ends");
    let took = sent.elapsed();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut a.stderr.take().expect("stderr"), &mut err).expect("stderr");
    assert!(
        status.success() && err.contains("coloc-agent: stopped;"),
        "{status}: {err}"
    );
    assert!(took < std::time::Duration::from_secs(2), "{took:?} after SIGTERM");
}

/// The two users' logs played by one feeder to two field agents over zenoh, user 2's phone
/// clock 30 s ahead: the agents report the offset, still fuse each other, and score close to
/// the lockstep run.
#[test]
fn feed_plays_exported_logs_to_field_agents_over_zenoh() {
    let dir = std::env::temp_dir().join(format!("coloc-feed-cli-{}", std::process::id()));
    let (logs, lockstep_p50) = exported_small(&dir);
    let ep = free_endpoint();
    let site = logs.join("site.toml");
    let log = |u: u32| format!("{u}={}", logs.join(format!("run0-seed7-user{u}.txt")).display());
    let feeder = coloc_sim()
        .arg("feed")
        .arg(&site)
        .args([log(1), log(2)])
        .args(["--speed", "4", "--zenoh-listen", &ep, "--run", "feedtest"])
        .args(["--clock-offset-s", "2=30"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("feeder");
    let agents: Vec<_> = (1..=2).map(|u| field_agent(&site, u, &ep, "feedtest")).collect();
    let stdout = finished_ok(feeder);
    agents.into_iter().for_each(stop_field_agent);
    for u in ["user 1", "user 2"] {
        let peer_updates: u64 = row(&stdout, u)[6].parse().expect("peer updates");
        assert!(peer_updates > 0, "{u} fused no peer reading: {stdout}");
    }
    // "user 1 status: … peer 2 N summaries M fused clock +30.0 s; …"
    for (u, sign) in [("user 1 status:", 1.0), ("user 2 status:", -1.0)] {
        let line = row(&stdout, u).join(" ");
        let offset = number_after(&line, "clock ").unwrap_or_else(|| panic!("{line}"));
        assert!((offset - sign * 30.0).abs() < 0.2, "{line}");
    }
    let pooled: f64 = row(&stdout, "all")[1].parse().expect("p50");
    assert!(
        (pooled / lockstep_p50 - 1.0).abs() <= 0.2,
        "free-running p50 {pooled} m, lockstep {lockstep_p50} m\n{stdout}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// One feeder and field agent per user, playing in step (`--log-zero-unix-s`); user 2's phone
/// and agent come 5 s late (10 s of the recording at ×2) and are fused by user 1 within 10 s.
#[test]
fn a_field_agent_that_starts_late_is_fused_within_10_s() {
    let dir = std::env::temp_dir().join(format!("coloc-feed-late-{}", std::process::id()));
    let (logs, _) = exported_small(&dir);
    let ep = free_endpoint();
    let site = logs.join("site.toml");
    let t0 = std::time::Instant::now();
    let now_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("after 1970")
        .as_secs_f64();
    let zero = format!("{:.3}", now_s + 2.0);
    let feeder = |u: u32, zenoh: [&str; 2]| {
        coloc_sim()
            .arg("feed")
            .arg(&site)
            .arg(format!(
                "{u}={}",
                logs.join(format!("run0-seed7-user{u}.txt")).display()
            ))
            .args(["--speed", "2", "--run", "late", "--log-zero-unix-s", &zero])
            .args(zenoh)
            .arg(if u == 1 {
                "--wait-agents-s=60"
            } else {
                "--wait-agents-s=30"
            })
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("feeder")
    };
    let first = feeder(1, ["--zenoh-listen", &ep]);
    let a1 = field_agent(&site, 1, &ep, "late");
    std::thread::sleep((t0 + std::time::Duration::from_secs(7)).saturating_duration_since(std::time::Instant::now()));
    let a2 = field_agent(&site, 2, &ep, "late");
    let second = feeder(2, ["--zenoh-connect", &ep]);
    let stdout = [first, second].map(finished_ok);
    [a1, a2].into_iter().for_each(stop_field_agent);
    assert!(stdout[1].contains("joining the recording at"), "{}", stdout[1]);
    // "user 1 first fused (wall s after the logs' time 0): peer 2 at 8.3 s"
    let line = row(&stdout[0], "user 1 first fused").join(" ");
    let at_s = number_after(&line, "peer 2 at ").unwrap_or_else(|| panic!("user 1 never fused the late agent: {line}"));
    assert!(
        at_s - 5.0 <= 10.0,
        "fused {at_s} s after the logs' time 0, started at 5 s: {line}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `coloc-sim monitor` beside a feeder and three field agents: its page's state shows all three
/// on the floor (and, when chromium is installed, the page itself says so in a headless
/// browser), and its MCAP recording holds every kind of message, each of which decodes.
#[test]
fn the_monitor_records_scores_and_shows_the_agents() {
    use std::io::{Read, Write};
    let dir = std::env::temp_dir().join(format!("coloc-monitor-cli-{}", std::process::id()));
    let (logs, _) = exported_small(&dir);
    let ep = free_endpoint();
    let http = free_endpoint().rsplit(':').next().expect("port").to_string();
    let site = logs.join("site.toml");
    let rec = dir.join("rec.mcap");
    let monitor = coloc_sim()
        .arg("monitor")
        .arg(&site)
        .args([
            "--run",
            "montest",
            "--zenoh-listen",
            &ep,
            "--http-port",
            &http,
            "--duration-s",
            "25",
        ])
        .arg("--record")
        .arg(&rec)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("monitor");
    std::thread::sleep(std::time::Duration::from_secs(1));
    let log = |u: u32| format!("{u}={}", logs.join(format!("run0-seed7-user{u}.txt")).display());
    let feeder = coloc_sim()
        .arg("feed")
        .arg(&site)
        .args([log(1), log(2), log(3)])
        .args(["--speed", "4", "--zenoh-connect", &ep, "--run", "montest"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("feeder");
    let agents: Vec<_> = (1..=3).map(|u| field_agent(&site, u, &ep, "montest")).collect();
    std::thread::sleep(std::time::Duration::from_secs(10));
    let mut conn = std::net::TcpStream::connect(format!("127.0.0.1:{http}")).expect("the page's server");
    conn.write_all(b"GET /state.json HTTP/1.1\r\nHost: x\r\n\r\n")
        .expect("request");
    let mut reply = String::new();
    conn.read_to_string(&mut reply).expect("reply");
    let body = reply.split("\r\n\r\n").nth(1).expect("a body");
    let state: serde_json::Value = serde_json::from_str(body).expect("state JSON");
    let on_floor = state["agents"]
        .as_array()
        .expect("agents")
        .iter()
        .filter(|a| a["position_m"].is_array() && a["truth_m"].is_array())
        .count();
    assert_eq!(on_floor, 3, "{body}");
    match Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=2000",
            "--dump-dom",
        ])
        .arg(format!("http://127.0.0.1:{http}/"))
        .output()
    {
        Ok(out) => {
            let dom = String::from_utf8_lossy(&out.stdout);
            assert!(dom.contains("3 of 3 agents on the floor"), "{dom}");
        }
        Err(e) => eprintln!("SKIPPED the headless-browser check: chromium not runnable ({e})"),
    }
    finished_ok(feeder);
    agents.into_iter().for_each(stop_field_agent);
    let stdout = finished_ok(monitor);
    let p50: f64 = row(&stdout, "all")[1].parse().expect("p50");
    assert!(p50.is_finite() && p50 < 5.0, "{stdout}");
    let bytes = std::fs::read(&rec).expect("the recording");
    let mut kinds = std::collections::BTreeSet::new();
    for m in mcap::MessageStream::new(&bytes).expect("MCAP") {
        let m = m.expect("a record");
        if let Err(e) = coloc_proto::decode(&m.data, &coloc_proto::MessageKey::public()) {
            panic!("{}: {e}", m.channel.topic);
        }
        kinds.insert(m.channel.topic.rsplit('/').next().expect("stream").to_string());
    }
    for k in ["sensors", "belief", "estimate", "status", "control", "truth"] {
        assert!(kinds.contains(k), "no {k} message recorded: {kinds:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `coloc-sim demo` on the small scenario: one command, the page's address printed, the three
/// users scored by their feeders, the recording written, and replayed exactly.
#[test]
fn the_demo_runs_the_field_chain_in_one_command() {
    let dir = std::env::temp_dir().join(format!("coloc-demo-cli-{}", std::process::id()));
    let port = |ep: String| ep.rsplit(':').next().expect("port").to_string();
    let (zenoh, http) = (port(free_endpoint()), port(free_endpoint()));
    let (stdout, _) = run_ok(
        coloc_sim()
            .args([
                "demo",
                "--scenario",
                "tests/scenarios/small.toml",
                "--agents",
                "3",
                "--speed",
                "4",
            ])
            .args(["--zenoh-port", &zenoh, "--http-port", &http, "--out"])
            .arg(&dir),
    );
    assert!(stdout.contains(&format!("open http://127.0.0.1:{http}/")), "{stdout}");
    assert!(stdout.contains("over TLS with client certificates"), "{stdout}");
    for u in ["user 1", "user 2", "user 3"] {
        let p50: f64 = row(&stdout, &format!("{u} "))[3].parse().expect("p50");
        assert!(p50.is_finite() && p50 < 5.0, "{stdout}");
    }
    let rec = dir.join("recording.mcap");
    let site = dir.join("logs").join("site.toml");
    // The recording, replayed into lockstep agents, gives every recorded estimate again.
    let (replayed, _) = run_ok(coloc_sim().arg("replay").arg(&rec).arg(&site));
    assert!(
        replayed.contains("every recorded estimate reproduced exactly"),
        "{replayed}"
    );
    for agent in ["1", "2", "3"] {
        let r = row(&replayed, agent);
        assert!(
            r[1].parse::<u32>().expect("estimates") > 50 && r[1] == r[3],
            "{replayed}"
        );
    }
    // With another seed than the agents had, it cannot: the check can fail.
    let other = coloc_sim()
        .arg("replay")
        .arg(&rec)
        .arg(&site)
        .args(["--seed", "2"])
        .output()
        .expect("replay");
    assert!(!other.status.success(), "{}", String::from_utf8_lossy(&other.stdout));
    assert!(String::from_utf8_lossy(&other.stderr).contains("did not reproduce"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `coloc-sim certs`: the authority, a certificate and a zenoh TLS config per user and for the
/// monitor, keys readable by their owner only, nothing overwritten without `--force`.
#[test]
fn certs_writes_a_site_authority_and_keeps_existing_keys() {
    let dir = std::env::temp_dir().join(format!("coloc-certs-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (logs, _) = exported_small(&dir.join("small"));
    let site = logs.join("site.toml");
    let out = dir.join("certs");
    let certs = |force: bool| {
        let mut c = coloc_sim();
        c.arg("certs").arg(&site).arg("--out").arg(&out);
        if force {
            c.arg("--force");
        }
        c.output().expect("coloc-sim certs")
    };
    let first = certs(false);
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    for name in ["ca", "1", "2", "3", "monitor"] {
        let pem = std::fs::read_to_string(out.join(format!("{name}.pem"))).expect("certificate");
        assert!(pem.starts_with("-----BEGIN CERTIFICATE-----"), "{name}: {pem}");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(out.join(format!("{name}.key")))
                .expect("key")
                .permissions()
                .mode();
            assert_eq!(mode & 0o077, 0, "{name}.key is readable by others: {mode:o}");
        }
    }
    let config = std::fs::read_to_string(out.join("2.json5")).expect("config");
    assert!(
        config.contains("enable_mtls: true") && config.contains("2.pem"),
        "{config}"
    );
    let ca = std::fs::read(out.join("ca.key")).expect("ca key");
    let again = certs(false);
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("exists (--force overwrites it)") && err.lines().count() == 1,
        "{err}"
    );
    assert_eq!(
        std::fs::read(out.join("ca.key")).expect("ca key"),
        ca,
        "a key was overwritten"
    );
    let forced = certs(true);
    assert!(forced.status.success(), "{}", String::from_utf8_lossy(&forced.stderr));
    assert_ne!(std::fs::read(out.join("ca.key")).expect("ca key"), ca);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The access control `coloc-sim certs` writes: a session holding user 2's certificate cannot
/// publish under user 1's key (the receiving session drops it at its ingress), and can under its
/// own. Two zenoh sessions over a real TLS link on loopback.
#[test]
fn the_site_acl_drops_a_summary_published_under_another_users_key() {
    use coloc_transport::zenoh::ZenohTransport;
    use coloc_transport::{MAX_DEPTH, Qos, Topic, Transport, ZenohOptions, recv_timeout, wait_for_subscribers};
    use std::time::Duration;
    let dir = std::env::temp_dir().join(format!("coloc-acl-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (logs, _) = exported_small(&dir.join("small"));
    let out = dir.join("certs");
    let run = format!("acl{}", std::process::id());
    run_ok(
        coloc_sim()
            .arg("certs")
            .arg(logs.join("site.toml"))
            .arg("--out")
            .arg(&out)
            .args(["--run", &run]),
    );
    let ep = free_endpoint().replace("tcp/", "tls/");
    let session = |name: &str, listen: &[&str], connect: &[&str]| {
        ZenohTransport::new(&ZenohOptions {
            config_file: Some(out.join(format!("{name}.json5"))),
            ..ZenohOptions::endpoints(listen, connect)
        })
        .expect("zenoh session")
    };
    let agent1 = session("1", &[&ep], &[]);
    let holder_of_2 = session("2", &["tls/127.0.0.1:0"], &[&ep]);
    assert_eq!(holder_of_2.wait_for_peers(1, Duration::from_secs(10)), 1, "no TLS link");
    let mut beliefs = agent1
        .subscriber(&Topic::pattern(format!("coloc/{run}/*/belief")).unwrap(), MAX_DEPTH)
        .unwrap();
    let send = |key: String, body: &[u8]| {
        let mut p = holder_of_2.publisher(&Topic::new(key).unwrap(), Qos::Reliable).unwrap();
        // The subscriber's declaration reaches the publisher either way: ACL filters puts.
        assert!(wait_for_subscribers(p.as_ref(), Duration::from_secs(10)).unwrap());
        for _ in 0..10 {
            p.send(body).unwrap();
        }
    };
    send(format!("coloc/{run}/1/belief"), b"spoofed");
    assert_eq!(
        recv_timeout(beliefs.as_mut(), Duration::from_secs(2)).unwrap(),
        None,
        "a summary published under another user's key was delivered"
    );
    send(format!("coloc/{run}/2/belief"), b"own");
    // Each message of the pattern subscriber comes with the key it was published under.
    assert!(coloc_transport::wait_any(&[beliefs.as_ref()], Duration::from_secs(10)).unwrap());
    assert_eq!(
        beliefs
            .try_recv_keyed()
            .unwrap()
            .map(|(key, body)| (key.to_string(), body)),
        Some((format!("coloc/{run}/2/belief"), b"own".to_vec()))
    );
    // The monitor reads everything and may publish nothing.
    let monitor = session("monitor", &["tls/127.0.0.1:0"], &[&ep]);
    assert!(monitor.wait_for_peers(1, Duration::from_secs(10)) >= 1, "no TLS link");
    let mut p = monitor
        .publisher(&Topic::new(format!("coloc/{run}/2/belief")).unwrap(), Qos::Reliable)
        .unwrap();
    assert!(wait_for_subscribers(p.as_ref(), Duration::from_secs(10)).unwrap());
    for _ in 0..10 {
        p.send(b"from the monitor").unwrap();
    }
    while let Some(m) = recv_timeout(beliefs.as_mut(), Duration::from_secs(2)).unwrap() {
        assert_eq!(m, b"own", "the monitor's put was delivered");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
