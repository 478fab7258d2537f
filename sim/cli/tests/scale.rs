//! `coloc-sim scale` as a user runs it: a small sweep, in-process and over iceoryx2 processes.

mod common;
use common::{coloc_sim, run_ok, scratch_dir};

/// `tests/scenarios/small.toml` with a crowd of one group of four added, and local cooperation:
/// each agent fuses the 3 peers it reads strongest.
fn crowd_scenario(dir: &std::path::Path) -> std::path::PathBuf {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let small = std::fs::read_to_string(format!("{root}/tests/scenarios/small.toml"))
        .expect("small.toml")
        .replacen("[filter]\n", "[filter]\npeer_max_fused = 3\n", 1);
    assert!(
        small.contains("peer_max_fused = 3"),
        "small.toml has a [filter] section"
    );
    let path = dir.join("crowd.toml");
    let crowd = "\n[crowd]\nusers = 4\ngroup_size = 4\nlegs = 4\nmin_leg_m = 3.0\nseed = 7\n";
    std::fs::write(&path, small + crowd).expect("written");
    path
}

/// `coloc-sim scale SCENARIO ARGS… --out OUT`; its stdout.
fn sweep(scenario: &std::path::Path, args: &[&str], out: &std::path::Path) -> String {
    run_ok(coloc_sim().arg("scale").arg(scenario).args(args).arg("--out").arg(out)).0
}

#[test]
fn a_sweep_writes_a_row_per_point_and_a_plot_per_figure() {
    let dir = scratch_dir("coloc-cli-scale");
    let scenario = crowd_scenario(&dir);
    let out = dir.join("out");
    let stdout = sweep(
        &scenario,
        &[
            "--users",
            "16,4,8",
            "--transports",
            "in-process,iceoryx2",
            "--duration-s",
            "30",
        ],
        &out,
    );
    assert!(
        stdout.contains("[12/12] 16 users, iceoryx2, decentralized pdr-map:"),
        "progress per point: {stdout}"
    );
    let csv = std::fs::read_to_string(out.join("scale.csv")).expect("scale.csv");
    let header: Vec<&str> = csv.lines().next().expect("header").split(',').collect();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 12, "3 sizes × 2 transports × 2 modes: {csv}");
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let get = |users: &str, transport: &str, mode: &str, name: &str| -> f64 {
        let r = rows
            .iter()
            .find(|r| r[0] == users && r[1] == transport && r[2] == mode)
            .unwrap_or_else(|| panic!("row {users} {transport} {mode}: {csv}"));
        r[col(name)]
            .parse()
            .unwrap_or_else(|_| panic!("{name} of {users} {transport} {mode}: {csv}"))
    };
    for users in ["4", "8", "16"] {
        for transport in ["in-process", "iceoryx2"] {
            for mode in ["individual", "decentralized"] {
                let p50 = get(users, transport, mode, "p50_m");
                assert!(p50 > 0.0 && p50 < 10.0, "{users} {transport} {mode}: {p50}");
                assert!(get(users, transport, mode, "cpu_ms_per_agent_per_tick") > 0.0);
                assert!(get(users, transport, mode, "resident_mb_per_agent") > 0.0);
            }
            // Lockstep: the transport does not change the result, local cooperation included
            // (in-process, the group hands an agent only the peers it wants; an agent process
            // receives every peer's summaries and fuses those of the peers it wants).
            assert_eq!(
                get(users, "in-process", "decentralized", "p90_m"),
                get(users, "iceoryx2", "decentralized", "p90_m")
            );
        }
        // An agent process takes every peer's summaries at 2 Hz (it subscribes to every listed
        // peer: locality is in what it fuses), measured by the agents themselves; an
        // individual agent takes none.
        let n: f64 = users.parse().expect("a number");
        let received = get(users, "iceoryx2", "decentralized", "summaries_received_per_agent_per_s");
        assert!(
            (received - 2.0 * (n - 1.0)).abs() <= 0.05 * (n - 1.0),
            "{users} users: {received} summaries a second"
        );
        assert_eq!(
            get(users, "iceoryx2", "individual", "summaries_received_per_agent_per_s"),
            0.0
        );
    }
    for figure in ["wall", "cpu", "memory", "sent", "received", "p50", "p90", "coverage90"] {
        let svg = std::fs::read_to_string(out.join(format!("scale-{figure}.svg"))).expect(figure);
        assert!(
            svg.starts_with("<svg") && svg.contains("decentralized pdr-map"),
            "{figure}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Free-running zenoh clients through the world's router (`--realtime --zenoh-agents clients`): every
/// estimate back, latencies in the CSV and a plot of them, and an agent that knows its peers'
/// tags subscribes only to the peers it fuses (3 of 15, plus those it stopped wanting within
/// the last 5 s), not to all 15 (30 summaries a second).
#[test]
fn a_free_running_sweep_of_zenoh_clients_follows_only_the_peers_wanted() {
    let dir = scratch_dir("coloc-cli-scale-clients");
    let scenario = crowd_scenario(&dir);
    let out = dir.join("out");
    let stdout = sweep(
        &scenario,
        &[
            "--users",
            "16",
            "--transports",
            "zenoh",
            "--modes",
            "decentralized",
            "--realtime",
            "--zenoh-agents",
            "clients",
            "--duration-s",
            "20",
        ],
        &out,
    );
    assert!(
        stdout.contains("16 users, zenoh-clients, decentralized pdr-map:"),
        "{stdout}"
    );
    assert!(stdout.contains("free-running: "), "{stdout}");
    let csv = std::fs::read_to_string(out.join("scale.csv")).expect("scale.csv");
    let header: Vec<&str> = csv.lines().next().expect("header").split(',').collect();
    let row: Vec<&str> = csv.lines().nth(1).expect("a row").split(',').collect();
    let get = |name: &str| -> f64 {
        let i = header.iter().position(|h| *h == name).expect(name);
        row[i].parse().unwrap_or_else(|_| panic!("{name}: {csv}"))
    };
    assert!(get("estimates_expected") > 400.0, "{csv}");
    assert!(get("estimates_missing") <= 0.05 * get("estimates_expected"), "{csv}");
    assert!(get("sensor_to_estimate_p99_ms") > 0.0, "{csv}");
    let received = get("summaries_received_per_agent_per_s");
    assert!(
        received > 0.5 && received < 15.0,
        "{received} summaries a second: {csv}"
    );
    let svg = std::fs::read_to_string(out.join("scale-latency.svg")).expect("latency plot");
    assert!(svg.contains("decentralized pdr-map (zenoh-clients)"), "{svg}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_scenario_without_a_crowd_is_one_line_and_exit_code_2() {
    let out = coloc_sim()
        .args(["scale", "tests/scenarios/small.toml", "--users", "4,8"])
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("small.toml") && err.contains("no [crowd] section"),
        "{err}"
    );
}
