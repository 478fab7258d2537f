//! `coloc-sim feed SITE LOG…`: GetSensorData logfiles played as live phones over zenoh, one
//! field agent (`coloc-agent --site SITE --id U`) per file: each user's batches on the site's
//! tick grid (the rule of `run` and `eval getsensordata`), sent in real time or `--speed` times
//! faster on `coloc/RUN/U/sensors`, stamped as a phone would: Unix time, ns (the log's first
//! tick is the moment the feed starts), plus the user's `--clock-offset-s`. The `POSI` points are
//! published as they are passed on `coloc/RUN/U/truth` (JSON); the agents' estimates are
//! collected as they come and scored against them when the logs end.

use anyhow::{Context, Result, bail};
use coloc_agent::Site;
use coloc_datasets::eval::getsensordata::{UserLog, estimate_at, load_logs, tick_grid};
use coloc_datasets::eval::p50_p90;
use coloc_filter::dist_m;
use coloc_proto::{Message, MessagePublisher, MessageSubscriber, Origin, Sensors, Status, Stream, Truth, check_run};
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{MAX_DEPTH, ZenohOptions, wait_for_subscribers};
use coloc_types::{P2, SensorBatch};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The options of `coloc-sim feed`.
#[derive(clap::Args, Debug)]
pub struct FeedArgs {
    /// The site file the agents run with.
    site: PathBuf,
    /// One logfile per user, `PATH` or `USER=PATH` (bare paths are users 1, 2, …).
    #[arg(value_name = "LOG", required = true)]
    logs: Vec<String>,
    /// Replay speed: 1 is real time.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// The topic namespace (default: the site's name, the agents' default too).
    #[arg(long)]
    run: Option<String>,
    /// zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447 when nothing is given).
    #[arg(long)]
    zenoh_listen: Vec<String>,
    /// zenoh endpoint to connect to (repeatable).
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// A zenoh JSON5 config file (TLS, authentication; `coloc-sim certs` writes one per
    /// identity); keys it sets win over the defaults.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// How long to wait for every user's agent to subscribe before starting.
    #[arg(long, default_value_t = 60.0)]
    wait_agents_s: f64,
    /// `USER=SECONDS`: that user's phone clock runs this far ahead of the others (repeatable; a
    /// phone whose clock is off, for trying the agents' clock-offset handling).
    #[arg(long, value_name = "USER=SECONDS")]
    clock_offset_s: Vec<String>,
    /// The Unix time, s, at which the logs' time 0 plays (default: when the feed starts).
    /// Feeders of one recording given the same value play in step; one started later joins
    /// the recording where it is then (a phone switched on late).
    #[arg(long)]
    log_zero_unix_s: Option<f64>,
    /// The site's message key (`coloc-sim key FILE`; the agents' `--key-file`): batches are
    /// tagged with it, and the truth is sent binary instead of JSON.
    #[arg(long)]
    key_file: Option<PathBuf>,
}

/// The `--clock-offset-s` values, ns per user.
fn clock_offsets(given: &[String]) -> Result<Vec<(u32, i64)>> {
    given
        .iter()
        .map(|g| {
            let parsed = g
                .split_once('=')
                .and_then(|(u, s)| Some((u.parse::<u32>().ok()?, s.parse::<f64>().ok()?)));
            match parsed {
                Some((u, s)) if s.is_finite() && s.abs() < 1e6 => Ok((u, (s * 1e9).round() as i64)),
                _ => bail!("--clock-offset-s {g:?}: expected USER=SECONDS, e.g. 2=30"),
            }
        })
        .collect()
}

/// `t_ns` of the log on a phone clock that reads `epoch_ns` at the log's time 0.
fn on_phone(epoch_ns: i128, t_ns: u64) -> u64 {
    u64::try_from(epoch_ns + i128::from(t_ns)).unwrap_or(0)
}

/// `batch` with every stamp on the phone clock.
fn stamped(mut b: SensorBatch, epoch_ns: i128) -> SensorBatch {
    b.stamp_ns = on_phone(epoch_ns, b.stamp_ns);
    b.accel
        .iter_mut()
        .for_each(|s| s.stamp_ns = on_phone(epoch_ns, s.stamp_ns));
    b.mag
        .iter_mut()
        .for_each(|s| s.stamp_ns = on_phone(epoch_ns, s.stamp_ns));
    b.rfid
        .iter_mut()
        .for_each(|s| s.stamp_ns = on_phone(epoch_ns, s.stamp_ns));
    b.ranges
        .iter_mut()
        .for_each(|s| s.stamp_ns = on_phone(epoch_ns, s.stamp_ns));
    b
}

/// One user's phone: its log, ports and the estimates received.
struct Phone {
    log: UserLog,
    sensors: MessagePublisher,
    truth: MessagePublisher,
    estimates: MessageSubscriber,
    status: MessageSubscriber,
    /// The agent's last status.
    last_status: Option<Status>,
    /// When its status first said a peer's readings were fused, s after the logs' time 0 (wall).
    first_fused: Vec<(u32, f64)>,
    /// The wall time of the logs' time 0, Unix ns.
    zero_ns: i128,
    /// The phone clock at the log's time 0, ns (set when the feed starts).
    epoch_ns: i128,
    offset_ns: i64,
    /// Estimates on the log's clock.
    track: Vec<(u64, P2)>,
    /// Peer readings the agent fused against a summary, summed over its estimates.
    peer_updates: u64,
}

impl Phone {
    /// Sends the batch of the tick `(prev_ns, now_ns]` (log time) and the truth passed in it.
    fn play(&mut self, tick: u64, prev_ns: u64, now_ns: u64) -> Result<()> {
        if let Some(batch) = self.log.batch_at(prev_ns, now_ns) {
            let msg = Message::Sensors(Sensors {
                tick,
                active: true,
                batch: stamped(batch, self.epoch_ns),
            });
            self.sensors.send(&msg, wall_ns())?;
        }
        for &(t_ns, position_m) in self.log.truth.iter().filter(|(t, _)| (prev_ns..now_ns).contains(t)) {
            let truth = Truth {
                user: self.log.user,
                stamp_ns: on_phone(self.epoch_ns, t_ns),
                position_m,
            };
            self.truth.send(&Message::Truth(truth), wall_ns())?;
        }
        Ok(())
    }

    fn drain(&mut self) -> Result<()> {
        while let Some((_, m)) = self.estimates.try_recv()? {
            if let Message::Estimate(e) = m {
                let log_ns = i128::from(e.estimate.stamp_ns) - self.epoch_ns;
                self.track
                    .push((u64::try_from(log_ns).unwrap_or(0), e.estimate.position_m));
                self.peer_updates += u64::from(e.peer_updates);
            }
        }
        while let Some((_, m)) = self.status.try_recv()? {
            if let Message::Status(s) = m {
                let at_s = (i128::from(wall_ns()) - self.zero_ns) as f64 * 1e-9;
                for p in s.peers.iter().filter(|p| p.fused > 0) {
                    if !self.first_fused.iter().any(|(u, _)| *u == p.agent.0) {
                        self.first_fused.push((p.agent.0, at_s));
                    }
                }
                self.last_status = Some(s);
            }
        }
        Ok(())
    }
}

/// One line of an agent's last status: its peers (summaries, clock offset) and its refusals.
fn status_line(st: &Status) -> String {
    let peers: Vec<String> = st
        .peers
        .iter()
        .map(|p| {
            let offset = p.clock_offset_s.map_or("?".to_string(), |o| format!("{o:+.1} s"));
            let alive = if p.alive { "" } else { ", gone" };
            format!(
                "peer {} {} summaries {} fused clock {offset}{alive}",
                p.agent.0, p.summaries, p.fused
            )
        })
        .collect();
    format!(
        "{} batches, ess {:.2}, {} recoveries; {}; refused {:?}",
        st.inputs.batches,
        st.filter.ess_fraction,
        st.filter.recoveries,
        peers.join("; "),
        st.rejected
    )
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

pub fn feed(args: FeedArgs) -> Result<()> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed must be a positive number, got {}", args.speed);
    }
    let site = Site::load(&args.site)?;
    let mut messages = Vec::new();
    let logs = load_logs(&site, &args.logs, &mut messages)?;
    for m in &messages {
        eprintln!("note: {m}");
    }
    let run = args.run.clone().unwrap_or_else(|| site.name.clone());
    check_run(&run).with_context(|| format!("--run {run:?}"))?;
    let listen = if args.zenoh_listen.is_empty() && args.zenoh_connect.is_empty() && args.zenoh_config.is_none() {
        vec!["tcp/127.0.0.1:7447".to_string()]
    } else {
        args.zenoh_listen.clone()
    };
    let t = ZenohTransport::new(&ZenohOptions {
        listen: listen.clone(),
        connect: args.zenoh_connect.clone(),
        config_file: args.zenoh_config.clone(),
        ..ZenohOptions::default()
    })
    .context("opening zenoh")?;
    let grid = tick_grid(&site, &logs);
    let offsets = clock_offsets(&args.clock_offset_s)?;
    for (u, _) in &offsets {
        if !logs.iter().any(|l| l.user.0 == *u) {
            bail!("--clock-offset-s: no logfile is user {u}");
        }
    }
    let key = coloc_proto::MessageKey::from_file(args.key_file.as_deref()).context("--key-file")?;
    let mut phones = Vec::new();
    for log in logs {
        let me = Origin::Agent(log.user);
        let truth = MessagePublisher::open(&t, &run, me, Stream::Truth, Origin::World, &key)?;
        phones.push(Phone {
            sensors: MessagePublisher::open(&t, &run, me, Stream::Sensors, Origin::World, &key)?,
            // JSON carries no tag: a keyed site's truth goes binary.
            truth: if key.is_secret() {
                truth
            } else {
                truth.json(log.user, &site.frame_id())
            },
            estimates: MessageSubscriber::open(&t, &run, me, Stream::Estimate, MAX_DEPTH, &key)?,
            status: MessageSubscriber::open(&t, &run, me, Stream::Status, MAX_DEPTH, &key)?,
            last_status: None,
            first_fused: Vec::new(),
            zero_ns: 0,
            epoch_ns: 0,
            offset_ns: offsets.iter().find(|(u, _)| *u == log.user.0).map_or(0, |o| o.1),
            track: Vec::new(),
            peer_updates: 0,
            log,
        });
    }
    println!(
        "feeding {} logfiles of run {run} ({} ticks of {} s at {}x; listening on {listen:?}); waiting for the agents",
        phones.len(),
        grid.len(),
        site.tick_s,
        args.speed
    );
    let wait = Duration::try_from_secs_f64(args.wait_agents_s).context("--wait-agents-s")?;
    for p in &phones {
        if !wait_for_subscribers(p.sensors.inner(), wait)? {
            bail!(
                "no agent subscribed to user {}'s sensors within {} s (start `coloc-agent --site {} --id {} --transport zenoh --zenoh-connect …`)",
                p.log.user.0,
                args.wait_agents_s,
                args.site.display(),
                p.log.user.0
            );
        }
    }
    let started = Instant::now();
    let start_ns = i128::from(wall_ns());
    let zero_ns = match args.log_zero_unix_s {
        Some(s) if s.is_finite() && s > 0.0 => (s * 1e9).round() as i128,
        Some(s) => bail!("--log-zero-unix-s must be a positive Unix time, got {s}"),
        None => start_ns,
    };
    for p in &mut phones {
        p.epoch_ns = zero_ns + i128::from(p.offset_ns);
        p.zero_ns = zero_ns;
    }
    // Wall ns after the start at which the tick ending at log time `t_ns` is due.
    let due_ns = |t_ns: u64| zero_ns + (t_ns as f64 / args.speed) as i128 - start_ns;
    let skipped = grid.iter().take_while(|g| due_ns(g.1) < 0).count();
    if skipped > 0 {
        println!(
            "joining the recording at {:.1} s (log time; {skipped} ticks already played)",
            grid[skipped - 1].1 as f64 * 1e-9
        );
    }
    for (k, &(prev_ns, now_ns)) in grid.iter().enumerate().skip(skipped) {
        let due = Duration::from_nanos(u64::try_from(due_ns(now_ns)).unwrap_or(0));
        if let Some(sleep) = due.checked_sub(started.elapsed()) {
            std::thread::sleep(sleep);
        }
        for p in &mut phones {
            p.play(k as u64 + 1, prev_ns, now_ns)?;
            p.drain()?;
        }
    }
    // The last batches' estimates.
    let tail = Instant::now() + Duration::from_secs(2);
    while Instant::now() < tail {
        for p in &mut phones {
            p.drain()?;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    report(&mut phones);
    println!("{:.1} s wall", started.elapsed().as_secs_f64());
    Ok(())
}

/// The scores per user and pooled, and each agent's last status.
fn report(phones: &mut [Phone]) {
    println!(
        "{:<10} {:>9} {:>8} {:>8} {:>8} {:>12}",
        "user", "estimates", "p50 [m]", "p90 [m]", "scored", "peer updates"
    );
    let mut all = Vec::new();
    for p in phones.iter_mut() {
        p.track.sort_by_key(|e| e.0);
        let errs: Vec<f64> = p
            .log
            .truth
            .iter()
            .filter_map(|&(t_ns, truth)| estimate_at(&p.track, t_ns).map(|e| dist_m(e, truth)))
            .collect();
        let (p50, p90) = p50_p90(&errs);
        println!(
            "{:<10} {:>9} {:>8.2} {:>8.2} {:>8} {:>12}",
            p.log.label(),
            p.track.len(),
            p50,
            p90,
            errs.len(),
            p.peer_updates
        );
        all.extend(errs);
    }
    let (p50, p90) = p50_p90(&all);
    println!("{:<10} {:>9} {:>8.2} {:>8.2} {:>8}", "all", "", p50, p90, all.len());
    for p in phones.iter() {
        match &p.last_status {
            Some(st) => {
                let first: Vec<String> = p
                    .first_fused
                    .iter()
                    .map(|(u, t)| format!("peer {u} at {t:.1} s"))
                    .collect();
                println!("{} status: {}", p.log.label(), status_line(st));
                println!(
                    "{} first fused (wall s after the logs' time 0): {}",
                    p.log.label(),
                    first.join(", ")
                );
            }
            None => println!("{} status: none received", p.log.label()),
        }
    }
}
