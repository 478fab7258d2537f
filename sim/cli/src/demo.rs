//! `coloc-sim demo`: the field chain on loopback in one command. It writes a scenario's logs
//! and site file (`run --export-logs`), starts the monitor (the session every other one
//! connects to: zenoh peers with one well-known listener instead of a router), one field agent
//! and one feeder per user, all playing the recording in step, prints where the live page is,
//! and at the end stops the agents with SIGTERM and prints the feeders' and the monitor's scores.
//! The links are TLS with client certificates and the site's access control (a fresh authority
//! under `OUT/certs`, as `coloc-sim certs` makes it) unless `--plain-tcp`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use coloc_transport::certs::loopback_hosts;

/// The options of `coloc-sim demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// The scenario whose users become the field's phones.
    #[arg(long, default_value = "scenarios/paper-replica.toml")]
    scenario: PathBuf,
    /// How many of its users (agents and feeders) take part.
    #[arg(long, default_value_t = 3)]
    agents: u32,
    /// Replay speed.
    #[arg(long, default_value_t = 2.0)]
    speed: f64,
    /// The live page's port on 127.0.0.1.
    #[arg(long, default_value_t = 8470)]
    http_port: u16,
    /// The zenoh port on 127.0.0.1 the monitor listens on.
    #[arg(long, default_value_t = 7470)]
    zenoh_port: u16,
    /// The last agent and its feeder start this many seconds after the others (a phone
    /// switched on late; it joins the recording where it is then).
    #[arg(long, default_value_t = 0.0)]
    late_s: f64,
    /// Where the logs, the recording and the outputs go.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Plain TCP links instead of TLS with client certificates (the default: a fresh site
    /// authority and certificates under OUT/certs, as `coloc-sim certs` makes them).
    #[arg(long)]
    plain_tcp: bool,
}

/// The demo's topic namespace.
const RUN: &str = "demo";

/// How the demo's processes link: the monitor's endpoint and each identity's zenoh config.
struct Links {
    endpoint: String,
    /// `None`: plain TCP, no config file.
    certs: Option<PathBuf>,
}

impl Links {
    fn new(args: &DemoArgs, site: &Path) -> Result<Self> {
        if args.plain_tcp {
            return Ok(Links {
                endpoint: format!("tcp/127.0.0.1:{}", args.zenoh_port),
                certs: None,
            });
        }
        let site = coloc_agent::Site::load(site)?;
        let names = crate::certs::identities(&site);
        let dir = args.out.join("certs");
        let _ = std::fs::remove_dir_all(&dir);
        let dir = crate::certs::write_site_certs(&site.name, &names, &dir, &loopback_hosts(), false)?;
        let acl = crate::certs::access_control(RUN, &crate::certs::user_names(&site), false);
        for name in &names {
            // Agents and feeders listen on TLS too: gossip makes them dial each other.
            let extra = crate::certs::IdentityConfig {
                listen: (name != crate::certs::MONITOR).then_some("tls/127.0.0.1:0"),
                acl: Some(&acl),
                ..Default::default()
            };
            crate::certs::write_tls_config(&dir, name, &extra, false)?;
        }
        Ok(Links {
            endpoint: format!("tls/127.0.0.1:{}", args.zenoh_port),
            certs: Some(dir),
        })
    }

    /// `--zenoh-config` for identity `name`, when linking over TLS.
    fn config_args(&self, name: &str) -> Vec<std::ffi::OsString> {
        match &self.certs {
            Some(dir) => vec!["--zenoh-config".into(), dir.join(format!("{name}.json5")).into()],
            None => Vec::new(),
        }
    }
}

fn me() -> Result<Command> {
    Ok(Command::new(
        std::env::current_exe().context("finding the coloc-sim executable")?,
    ))
}

fn spawn(cmd: &mut Command, what: &str) -> Result<Child> {
    cmd.stdin(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {what}"))
}

/// The scenario's logs and site file, as `run --export-logs` writes them, under `--out`.
fn export_logs(args: &DemoArgs) -> Result<PathBuf> {
    let logs = args.out.join("logs");
    let _ = std::fs::remove_dir_all(&logs);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    println!("writing the logs of {} …", args.scenario.display());
    let status = me()?
        .arg("run")
        .arg(&args.scenario)
        .args(["--runs", "1", "--seed", "1", "--transport", "in-process"])
        .args(["--modes", "decentralized", "--variants", "pdr-map", "--export-logs"])
        .arg(&logs)
        .arg("--out")
        .arg(args.out.join("lockstep"))
        .stdout(Stdio::null())
        .status()
        .context("running the scenario")?;
    if !status.success() {
        bail!("coloc-sim run {} failed ({status})", args.scenario.display());
    }
    Ok(logs)
}

pub fn demo(args: DemoArgs) -> Result<()> {
    if args.agents == 0 {
        bail!("--agents must be at least 1");
    }
    if !(args.late_s.is_finite() && args.late_s >= 0.0) {
        bail!("--late-s must be a non-negative number of seconds, got {}", args.late_s);
    }
    let logs = export_logs(&args)?;
    let site = logs.join("site.toml");
    let links = Links::new(&args, &site)?;
    let ep = links.endpoint.clone();
    let run = RUN;
    let mut monitor = spawn(
        me()?
            .arg("monitor")
            .arg(&site)
            .args([
                "--run",
                run,
                "--zenoh-listen",
                &ep,
                "--http-port",
                &args.http_port.to_string(),
            ])
            .arg("--record")
            .arg(args.out.join("recording.mcap"))
            .args(links.config_args(crate::certs::MONITOR)),
        "the monitor",
    )?;
    std::thread::sleep(Duration::from_millis(500));
    if let Some(status) = monitor.try_wait().context("checking on the monitor")? {
        bail!(
            "the monitor exited at once ({status}): is 127.0.0.1:{} or :{} taken? (--zenoh-port, --http-port)",
            args.zenoh_port,
            args.http_port
        );
    }
    let zero_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .context("the clock is before 1970")?
        .as_secs_f64()
        + 3.0;
    let mut agents = Vec::new();
    let mut feeders = Vec::new();
    for u in 1..=args.agents {
        let logfile = logs.join(format!("run0-seed1-user{u}.txt"));
        if !logfile.exists() {
            bail!("{} has fewer than {} users", args.scenario.display(), args.agents);
        }
        if u == args.agents && args.late_s > 0.0 {
            let now_s = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .context("the clock is before 1970")?
                .as_secs_f64();
            std::thread::sleep(Duration::from_secs_f64((zero_s + args.late_s - now_s).max(0.0)));
            println!(
                "agent {u} starts now, {:.1} s after the recording's time 0",
                args.late_s
            );
        }
        agents.push(spawn(
            me()?
                .args(["agent", "--site"])
                .arg(&site)
                .args([
                    "--id",
                    &u.to_string(),
                    "--transport",
                    "zenoh",
                    "--zenoh-connect",
                    &ep,
                    "--run",
                    run,
                ])
                .args(links.config_args(&u.to_string()))
                .stderr(Stdio::null()),
            "an agent",
        )?);
        feeders.push(spawn(
            me()?
                .arg("feed")
                .arg(&site)
                .arg(format!("{u}={}", logfile.display()))
                .args(["--speed", &args.speed.to_string(), "--zenoh-connect", &ep, "--run", run])
                .args(["--log-zero-unix-s", &format!("{zero_s:.3}")])
                .args(links.config_args(&u.to_string()))
                .stdout(Stdio::piped()),
            "a feeder",
        )?);
    }
    println!(
        "{} agents and feeders on loopback over {}; open http://127.0.0.1:{}/ (recording to {})",
        args.agents,
        match &links.certs {
            Some(dir) => format!("TLS with client certificates ({})", dir.display()),
            None => "plain TCP".to_string(),
        },
        args.http_port,
        args.out.join("recording.mcap").display()
    );
    let mut scores = Vec::new();
    for f in feeders {
        let out = f.wait_with_output().context("waiting for a feeder")?;
        scores.push(String::from_utf8_lossy(&out.stdout).into_owned());
    }
    for a in agents.iter().chain(std::iter::once(&monitor)) {
        let _ = Command::new("kill").args(["-TERM", &a.id().to_string()]).status();
    }
    for mut a in agents {
        let _ = a.wait();
    }
    let _ = monitor.wait();
    for s in scores {
        for line in s.lines().filter(|l| l.starts_with("user ")) {
            println!("{line}");
        }
    }
    Ok(())
}
