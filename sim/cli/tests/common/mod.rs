//! What the `coloc-sim` CLI tests share: the binary as a user runs it, the small scenario's
//! exported logs, and reading the feeders' tables.

// Each test binary uses some of these helpers.
#![allow(dead_code)]

use std::process::Command;

pub fn coloc_sim() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_coloc-sim"));
    // From the repository's root, as the README's commands are typed.
    c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    c.env_remove("RUST_BACKTRACE");
    c
}

/// `coloc-sim run tests/scenarios/small.toml --runs 1 --transport TRANSPORT`, to add to.
pub fn small_run(transport: &str) -> Command {
    let mut c = coloc_sim();
    c.args([
        "run",
        "tests/scenarios/small.toml",
        "--runs",
        "1",
        "--transport",
        transport,
    ]);
    c
}

/// A fresh, empty scratch folder `$TMPDIR/NAME-<pid>`.
pub fn scratch_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a scratch folder");
    dir
}

/// Runs `cmd`, asserts it succeeded (showing both streams if not); returns stdout and stderr.
pub fn run_ok(cmd: &mut Command) -> (String, String) {
    let out = cmd.output().expect("runs");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    (stdout, stderr)
}

/// `tests/scenarios/small.toml` decentralized in process, its logs exported under `dir`: the
/// logs' folder and the lockstep run's pooled p50.
pub fn exported_small(dir: &std::path::Path) -> (std::path::PathBuf, f64) {
    let _ = std::fs::remove_dir_all(dir);
    let (logs, run_out) = (dir.join("logs"), dir.join("run"));
    run_ok(
        small_run("in-process")
            .args(["--seed", "7", "--modes", "decentralized"])
            .args(["--variants", "pdr-map", "--export-logs"])
            .arg(&logs)
            .arg("--out")
            .arg(&run_out),
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_out.join("summary.json")).expect("summary")).expect("JSON");
    (logs, summary["results"][0]["p50_m"].as_f64().expect("p50"))
}

/// Waits for `child` and asserts it succeeded (showing both streams if not); returns stdout.
pub fn finished_ok(child: std::process::Child) -> String {
    let out = child.wait_with_output().expect("the process ends");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The number right after `marker` in `line` (up to the next space).
pub fn number_after(line: &str, marker: &str) -> Option<f64> {
    line.split(marker).nth(1)?.split(' ').next()?.parse().ok()
}

/// The whitespace-separated fields of the first line of `stdout` starting with `name`.
pub fn row(stdout: &str, name: &str) -> Vec<String> {
    let line = stdout
        .lines()
        .find(|l| l.starts_with(name))
        .unwrap_or_else(|| panic!("{name}: {stdout}"));
    line.split_whitespace().map(str::to_string).collect()
}
