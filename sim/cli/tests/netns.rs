//! The field chain across hosts, on one machine: a router namespace and three agent namespaces,
//! each joined to the router's by a veth pair, with addresses from 198.51.100.0/24 (TEST-NET-2,
//! RFC 5737: a documentation range that exists only inside these namespaces). The site's agents
//! are zenoh clients of `coloc-sim router`, over TLS with client certificates, passwords and the
//! site's access control, all as `coloc-sim certs` writes them. The same chain on loopback is
//! the yardstick. Needs root and iproute2; says it was skipped elsewhere.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{coloc_sim, exported_small, finished_ok, number_after, row, run_ok};

/// The router's port inside the namespaces (on loopback: a free one).
const ROUTER_PORT: u16 = 7447;

/// Runs `ip ARGS`; its stderr on failure.
fn ip(args: &[&str]) -> Result<String, String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// The namespaces and their veth pairs; dropping it kills what runs inside and deletes them,
/// also when a test fails.
struct Namespaces {
    /// The router's namespace first, then agent 1's, 2's, 3's.
    names: Vec<String>,
}

impl Namespaces {
    /// The router's address on the link to agent namespace `k` (1-based), and the agent's.
    fn link_addrs(k: usize) -> (String, String) {
        let base = 4 * (k - 1);
        (format!("198.51.100.{}", base + 1), format!("198.51.100.{}", base + 2))
    }

    fn create(prefix: &str) -> Result<Self, String> {
        let mut ns = Namespaces { names: Vec::new() };
        for role in ["r", "a1", "a2", "a3"] {
            let name = format!("{prefix}{role}");
            ip(&["netns", "add", &name])?;
            ns.names.push(name.clone());
            ip(&["-n", &name, "link", "set", "lo", "up"])?;
        }
        let router = ns.names[0].clone();
        for k in 1..=3 {
            // Made inside the namespaces: neither end ever exists in the host's.
            let (r_if, a_if) = (format!("{prefix}r{k}"), format!("{prefix}a{k}"));
            let agent = ns.names[k].clone();
            ip(&[
                "link", "add", &r_if, "netns", &router, "type", "veth", "peer", "name", &a_if, "netns", &agent,
            ])?;
            let (r_addr, a_addr) = Self::link_addrs(k);
            for (n, dev, addr) in [(&router, &r_if, r_addr), (&agent, &a_if, a_addr)] {
                ip(&["-n", n, "addr", "add", &format!("{addr}/30"), "dev", dev])?;
                ip(&["-n", n, "link", "set", dev, "up"])?;
            }
        }
        Ok(ns)
    }

    /// `coloc-sim ARGS` inside namespace `i` (0: the router's).
    fn coloc_sim(&self, i: usize) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[i], env!("CARGO_BIN_EXE_coloc-sim")]);
        c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
        c.env_remove("RUST_BACKTRACE");
        c
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        for name in &self.names {
            for pid in ip(&["netns", "pids", name]).unwrap_or_default().split_whitespace() {
                let _ = Command::new("kill").args(["-KILL", pid]).status();
            }
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// Children killed when dropped (a failing test leaves none behind).
#[derive(Default)]
struct Procs(Vec<Child>);

impl Procs {
    fn spawn(&mut self, cmd: &mut Command) -> u32 {
        let child = cmd.stdin(Stdio::null()).spawn().expect("spawns");
        let pid = child.id();
        self.0.push(child);
        pid
    }

    /// Panics if a child spawned at index `from` or later has already ended (a router or agent
    /// that died mid-run would otherwise show only as a worse accuracy).
    fn assert_running_since(&mut self, from: usize) {
        for c in &mut self.0[from..] {
            if let Ok(Some(status)) = c.try_wait() {
                panic!("process {} ended before the feeders did: {status}", c.id());
            }
        }
    }

    /// SIGTERM to every child still running, then reaps them all.
    fn stop(&mut self) {
        for c in &mut self.0 {
            if c.try_wait().ok().flatten().is_none() {
                let _ = Command::new("kill").args(["-TERM", &c.id().to_string()]).status();
            }
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
    }
}

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Where each party runs and whose certificate it holds.
#[derive(Clone, Copy)]
struct Chain<'a> {
    site: &'a Path,
    logs: &'a Path,
    certs: &'a Path,
    run: &'a str,
    speed: &'a str,
    /// `None`: every process on the host's loopback.
    ns: Option<&'a Namespaces>,
    port: u16,
}

impl Chain<'_> {
    fn cmd(&self, i: usize) -> Command {
        match self.ns {
            Some(ns) => ns.coloc_sim(i),
            None => coloc_sim(),
        }
    }

    /// The router endpoint agent namespace `k` dials.
    fn router_ep(&self, k: usize) -> String {
        let host = match self.ns {
            Some(_) => Namespaces::link_addrs(k).0,
            None => "127.0.0.1".to_string(),
        };
        format!("tls/{host}:{}", self.port)
    }

    fn config(&self, identity: &str) -> PathBuf {
        self.certs.join(format!("{identity}.json5"))
    }

    fn router(&self, procs: &mut Procs) -> u32 {
        let eps: Vec<String> = match self.ns {
            Some(_) => (1..=3).map(|k| self.router_ep(k)).collect(),
            None => vec![self.router_ep(1)],
        };
        let mut c = self.cmd(0);
        c.arg("router");
        for ep in &eps {
            c.args(["--zenoh-listen", ep]);
        }
        let pid = procs.spawn(c.arg("--zenoh-config").arg(self.config("router")).stdout(Stdio::null()));
        std::thread::sleep(Duration::from_millis(700));
        pid
    }

    /// Field agent `id` in namespace `k`, holding `identity`'s certificate.
    fn agent(&self, k: usize, id: u32, config: &Path) -> Command {
        let mut c = self.cmd(k);
        c.args(["agent", "--site"])
            .arg(self.site)
            .args(["--id", &id.to_string(), "--transport", "zenoh"])
            .args(["--zenoh-connect", &self.router_ep(k), "--run", self.run])
            .arg("--zenoh-config")
            .arg(config);
        c
    }

    /// User `u`'s feeder in namespace `k`, playing from `zero_s`.
    fn feeder(&self, k: usize, u: u32, zero_s: f64) -> Command {
        let mut c = self.cmd(k);
        c.arg("feed")
            .arg(self.site)
            .arg(format!(
                "{u}={}",
                self.logs.join(format!("run0-seed7-user{u}.txt")).display()
            ))
            .args(["--speed", self.speed, "--run", self.run, "--wait-agents-s", "20"])
            .args(["--zenoh-connect", &self.router_ep(k)])
            .args(["--log-zero-unix-s", &format!("{zero_s:.3}")])
            .arg("--zenoh-config")
            .arg(self.config(&u.to_string()))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        c
    }
}

fn unix_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("after 1970")
        .as_secs_f64()
}

/// The `coloc-sim` processes that listen on TCP, as `ss -ltnp` shows them (in namespace `ns`,
/// else the host's).
fn listeners(ns: Option<&str>) -> Vec<String> {
    let out = match ns {
        Some(n) => Command::new("ip").args(["netns", "exec", n, "ss", "-ltnpH"]).output(),
        None => Command::new("ss").arg("-ltnpH").output(),
    }
    .expect("ss runs");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains("\"coloc-sim\""))
        .map(str::to_string)
        .collect()
}

/// The local address:port column of an `ss -ltnH` line.
fn local_addr(line: &str) -> &str {
    line.split_whitespace().nth(3).unwrap_or("")
}

fn wildcard(addr: &str) -> bool {
    addr.starts_with("0.0.0.0:") || addr.starts_with("[::]:") || addr.starts_with("*:")
}

/// The three agents and feeders through the router; returns each feeder's stdout. `during`
/// runs while they play.
fn localize(chain: &Chain, procs: &mut Procs, during: impl FnOnce(&[u32])) -> Vec<String> {
    let first = procs.0.len();
    chain.router(procs);
    let zero_s = unix_s() + 3.0;
    let agents: Vec<u32> = (1..=3)
        .map(|u| {
            procs.spawn(
                chain
                    .agent(u as usize, u, &chain.config(&u.to_string()))
                    .stderr(Stdio::null()),
            )
        })
        .collect();
    let feeders: Vec<Child> = (1..=3)
        .map(|u| chain.feeder(u as usize, u, zero_s).spawn().expect("feeder"))
        .collect();
    during(&agents);
    let out = feeders.into_iter().map(finished_ok).collect();
    procs.assert_running_since(first);
    procs.stop();
    out
}

/// The mean over the three users of their median error.
fn mean_p50(outs: &[String]) -> f64 {
    let p50s: Vec<f64> = (1..=3)
        .map(|u| row(&outs[u - 1], &format!("user {u} "))[3].parse().expect("p50"))
        .collect();
    p50s.iter().sum::<f64>() / 3.0
}

/// An agent that must be refused: it exits 1 within the client's 10 s wait (killed at 20 s if
/// not), saying it got no link to the router.
fn assert_refused(mut cmd: Command, what: &str) {
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("agent runs");
    let t0 = Instant::now();
    while child.try_wait().expect("agent").is_none() {
        if t0.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what}: the agent still runs after 20 s (it was let in)");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = child.wait_with_output().expect("agent");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{what}: {err}");
    assert!(err.contains("no link to its routers"), "{what}: {err}");
}

/// Two configs the router must refuse: another authority's certificate for user 3 with the
/// site's own password for user 3 (refused for the certificate alone), and user 2's config
/// without its password.
fn refused_configs(dir: &Path, across: &Chain, foreign: &Path) -> (PathBuf, PathBuf) {
    let password_line = |path: &Path| {
        let text = std::fs::read_to_string(path).expect("config");
        let line = text
            .lines()
            .find(|l| l.contains("usrpwd"))
            .expect("a password line")
            .to_string();
        (text, line)
    };
    let (foreign_text, foreign_line) = password_line(&foreign.join("3.json5"));
    let (_, site_line) = password_line(&across.config("3"));
    let foreign_ca = dir.join("foreign-ca.json5");
    std::fs::write(&foreign_ca, foreign_text.replace(&foreign_line, &site_line)).expect("config");
    let (text, line) = password_line(&across.config("2"));
    let no_password = dir.join("no-password.json5");
    std::fs::write(&no_password, text.replace(&format!("{line}\n"), "")).expect("config");
    (foreign_ca, no_password)
}

/// User 2's certificate running as agent 1: its summaries, estimates and presence are dropped
/// at the router; as agent 2 it is fused. Meanwhile, the two refused configs are tried (not
/// during the scored run, which they would slow down).
fn spoofed_agent_is_heard_by_nobody(across: &Chain, procs: &mut Procs, foreign_ca: &Path, no_password: &Path) {
    across.router(procs);
    let zero_s = unix_s() + 3.0;
    for (k, id) in [(1, 1), (2, 2)] {
        procs.spawn(across.agent(k, id, &across.config("2")).stderr(Stdio::null()));
    }
    procs.spawn(across.agent(3, 3, &across.config("3")).stderr(Stdio::null()));
    let feeders: Vec<Child> = (1..=3)
        .map(|u| across.feeder(u as usize, u, zero_s).spawn().expect("feeder"))
        .collect();
    assert_refused(across.agent(3, 3, foreign_ca), "a certificate of another authority");
    assert_refused(across.agent(2, 2, no_password), "no password");
    let outs: Vec<String> = feeders.into_iter().map(finished_ok).collect();
    procs.stop();
    assert!(outs[0].contains("user 1 status: none received"), "{}", outs[0]);
    for (u, other) in [(2, 3), (3, 2)] {
        let status = row(&outs[u - 1], &format!("user {u} status:")).join(" ");
        assert!(!status.contains("peer 1 "), "the spoofed agent 1 was heard: {status}");
        // "… peer 3 110 summaries 55 fused clock …"
        let heard = status.split(&format!("peer {other} ")).nth(1).unwrap_or("");
        assert!(number_after(heard, "summaries ").unwrap_or(0.0) > 0.0, "{status}");
    }
}

/// Across the namespaces, over TLS with client certificates and passwords: the three agents
/// localize as on loopback (mean median within 10 %); an agent certified by another authority
/// and one without its password get no link and say so; the router listens only on the links'
/// addresses and the agents on nothing; a process holding user 2's certificate that runs as
/// agent 1 is heard by nobody, while the same certificate as agent 2 is fused; namespaces, links
/// and processes are gone afterwards.
#[test]
fn the_field_chain_runs_across_network_namespaces_over_mtls() {
    let prefix = format!("c{}", std::process::id() % 10_000_000);
    let ns = match Namespaces::create(&prefix) {
        Ok(ns) => ns,
        Err(e) => {
            eprintln!("skipped: network namespaces cannot be made here (needs root and iproute2): {e}");
            return;
        }
    };
    let dir = std::env::temp_dir().join(format!("coloc-netns-{}", std::process::id()));
    let (logs, _) = exported_small(&dir);
    let site = logs.join("site.toml");
    let mut text = std::fs::read_to_string(&site).expect("site");
    text.push_str("\n[zenoh]\nmode = \"client\"\n");
    std::fs::write(&site, text).expect("site");
    let run = "netns";
    let certs = |out: &str| {
        let mut c = coloc_sim();
        c.arg("certs").arg(&site).arg("--out").arg(dir.join(out));
        c.args(["--run", run, "--passwords", "--host", "127.0.0.1"]);
        for k in 1..=3 {
            c.args(["--host", &Namespaces::link_addrs(k).0]);
        }
        run_ok(&mut c);
        dir.join(out)
    };
    let (site_certs, foreign) = (certs("certs"), certs("foreign"));
    let free_port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let on_host = Chain {
        site: &site,
        logs: &logs,
        certs: &site_certs,
        run,
        speed: "2",
        ns: None,
        port: free_port,
    };
    let across = Chain {
        ns: Some(&ns),
        port: ROUTER_PORT,
        ..on_host
    };
    let mut procs = Procs::default();

    let on_loopback = localize(&on_host, &mut procs, |agents| {
        std::thread::sleep(Duration::from_secs(4));
        let lines = listeners(None);
        for l in &lines {
            assert!(!wildcard(local_addr(l)), "a wildcard listener: {l}");
            for pid in agents {
                assert!(!l.contains(&format!("pid={pid},")), "a client agent listens: {l}");
            }
        }
    });

    let (foreign_ca, no_password) = refused_configs(&dir, &across, &foreign);
    let across_ns = localize(&across, &mut procs, |_| {
        std::thread::sleep(Duration::from_secs(4));
        let lines = listeners(Some(&ns.names[0]));
        assert!(!lines.is_empty(), "the router listens on nothing");
        for l in &lines {
            assert!(local_addr(l).starts_with("198.51.100."), "{l}");
        }
        for k in 1..=3 {
            assert_eq!(listeners(Some(&ns.names[k])), Vec::<String>::new(), "an agent listens");
        }
    });
    for (u, out) in across_ns.iter().enumerate() {
        let peer_updates: u64 = row(out, &format!("user {} ", u + 1))[6].parse().expect("peer updates");
        assert!(peer_updates > 0, "{out}");
    }
    let (lo, nsd) = (mean_p50(&on_loopback), mean_p50(&across_ns));
    eprintln!("mean p50 of the three users: {lo:.3} m on loopback, {nsd:.3} m across the namespaces");
    assert!(
        (nsd / lo - 1.0).abs() <= 0.10,
        "mean p50 across namespaces {nsd:.2} m, on loopback {lo:.2} m\n{}\n{}",
        on_loopback.join("\n"),
        across_ns.join("\n")
    );

    spoofed_agent_is_heard_by_nobody(&across, &mut procs, &foreign_ca, &no_password);

    let names = ns.names.clone();
    let pids: Vec<u32> = procs.0.iter().map(Child::id).collect();
    drop(procs);
    drop(ns);
    let left = ip(&["netns", "list"]).expect("ip netns list");
    for n in &names {
        assert!(!left.split_whitespace().any(|w| w == n), "namespace {n} left: {left}");
    }
    let links = ip(&["-o", "link"]).expect("ip link");
    assert!(!links.contains(&prefix), "a veth end left in the host: {links}");
    for pid in pids {
        assert!(!Path::new(&format!("/proc/{pid}")).exists(), "process {pid} left");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
