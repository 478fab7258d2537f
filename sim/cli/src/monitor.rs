//! `coloc-sim monitor SITE`: watches a site's agents over zenoh. Every message on every topic of
//! every user the site lists (sensors, belief, estimate, status, control, truth) is recorded to
//! an MCAP file (`--record`; one channel per topic and encoding, JSON channels with their JSON
//! Schema, binary ones as `coloc-envelope`); estimates are scored against the truth a feeder
//! publishes; a live page on 127.0.0.1 (`--http`) draws the floor, the anchors, each agent's
//! estimate with its 90 % disk, trail and health, and the truth, refreshed four times a second.
//! Runs until SIGINT / SIGTERM or `--duration-s`, then prints the scores.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use coloc_agent::Site;
use coloc_datasets::eval::getsensordata::estimate_at;
use coloc_datasets::eval::p50_p90;
use coloc_filter::dist_m;
use coloc_proto::{JSON_SCHEMAS, Message, Stream, Truth, check_run, decode, looks_like_json, topic};
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{MAX_DEPTH, Subscriber, Transport, ZenohOptions, wait_any};
use coloc_types::P2;
use serde::Serialize;

/// The options of `coloc-sim monitor`.
#[derive(clap::Args, Debug)]
pub struct MonitorArgs {
    /// The site file the agents run with (its users are the agents watched).
    site: PathBuf,
    /// The topic namespace (default: the site's name).
    #[arg(long)]
    run: Option<String>,
    /// zenoh endpoint to connect to (repeatable).
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// zenoh endpoint to listen on (repeatable).
    #[arg(long)]
    zenoh_listen: Vec<String>,
    /// A zenoh JSON5 config file (TLS, authentication; `coloc-sim certs` writes one per
    /// identity); keys it sets win over the defaults.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Record every message to this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Serve the live page on this loopback port (0: any free port).
    #[arg(long)]
    http_port: Option<u16>,
    /// Stop after this many seconds (default: at SIGINT / SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// The site's message key (the agents' `--key-file`): only messages tagged with it count.
    #[arg(long)]
    key_file: Option<PathBuf>,
}

const TRAIL: usize = 120;

/// What the page shows of one agent.
#[derive(Debug, Default, Serialize)]
struct AgentView {
    id: u32,
    position_m: Option<P2>,
    radius90_m: Option<f64>,
    heading_rad: Option<f64>,
    trail_m: Vec<P2>,
    truth_m: Option<P2>,
    truth_trail_m: Vec<P2>,
    estimates: u64,
    ess_fraction: Option<f64>,
    peers_alive: usize,
    peers_fused: usize,
    rejected: u64,
    p50_m: Option<f64>,
    left: bool,
}

impl AgentView {
    fn new(id: u32) -> Self {
        AgentView {
            id,
            ..AgentView::default()
        }
    }
}

/// What the page shows.
#[derive(Debug, Default, Serialize)]
struct View {
    site: String,
    bounds_m: [f64; 4],
    walls_m: Vec<[P2; 2]>,
    anchors_m: Vec<P2>,
    agents: Vec<AgentView>,
    messages: u64,
    rejected: u64,
}

/// One user's track and truth, for the scores.
#[derive(Debug, Default)]
struct Scoring {
    track: Vec<(u64, P2)>,
    truth: Vec<(u64, P2)>,
}

impl Scoring {
    fn errors_m(&mut self) -> Vec<f64> {
        self.track.sort_by_key(|e| e.0);
        self.truth
            .iter()
            .filter_map(|&(t, p)| estimate_at(&self.track, t).map(|e| dist_m(e, p)))
            .collect()
    }
}

/// The MCAP recording: one channel per topic and encoding.
struct Recorder {
    writer: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: BTreeMap<(String, bool), u16>,
    written: u64,
}

impl Recorder {
    fn create(path: &PathBuf) -> Result<Self> {
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let opts = mcap::WriteOptions::new().compression(None).profile("coloc");
        let writer = mcap::Writer::with_options(std::io::BufWriter::new(file), opts)
            .with_context(|| format!("starting the MCAP file {}", path.display()))?;
        Ok(Recorder {
            writer,
            channels: BTreeMap::new(),
            written: 0,
        })
    }

    fn write(&mut self, key: &str, stream: Stream, bytes: &[u8], log_ns: u64) -> Result<()> {
        let json = looks_like_json(bytes);
        let id = match self.channels.get(&(key.to_string(), json)) {
            Some(&id) => id,
            None => {
                let schema = JSON_SCHEMAS.iter().find(|(name, _)| *name == stream.name());
                let schema_id = match (json, schema) {
                    (true, Some((name, text))) => {
                        self.writer
                            .add_schema(&format!("coloc.{name}"), "jsonschema", text.as_bytes())?
                    }
                    _ => 0,
                };
                let encoding = if json { "json" } else { "coloc-envelope" };
                let id = self.writer.add_channel(schema_id, key, encoding, &BTreeMap::new())?;
                self.channels.insert((key.to_string(), json), id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: u32::try_from(self.written).unwrap_or(u32::MAX),
            log_time: log_ns,
            publish_time: log_ns,
        };
        self.writer.write_to_known_channel(&header, bytes)?;
        self.written += 1;
        Ok(())
    }
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Serves the page and its state on `listener` until `stop`.
fn serve(listener: TcpListener, view: Arc<Mutex<View>>, stop: Arc<AtomicBool>) {
    let _ = listener.set_nonblocking(true);
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let _ = answer(stream, &view);
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

fn answer(mut stream: TcpStream, view: &Mutex<View>) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(2)))?;
    let mut request = String::new();
    BufReader::new(&stream).read_line(&mut request)?;
    let path = request.split_whitespace().nth(1).unwrap_or("/");
    let (kind, body) = match path {
        "/state.json" => {
            let v = view.lock().unwrap_or_else(|e| e.into_inner());
            ("application/json", serde_json::to_string(&*v).unwrap_or_default())
        }
        "/" | "/index.html" => ("text/html; charset=utf-8", include_str!("monitor.html").to_string()),
        _ => {
            stream.write_all(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")?;
            return Ok(());
        }
    };
    write!(
        stream,
        "HTTP/1.1 200 OK\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
}

/// One subscription: the user, the stream, the bus subscriber.
struct Watch {
    user: u32,
    stream: Stream,
    key: String,
    sub: Box<dyn Subscriber>,
}

fn push_trail(trail: &mut Vec<P2>, p: P2) {
    if trail.len() == TRAIL {
        trail.remove(0);
    }
    trail.push(p);
}

/// Folds one decoded message into the page's view and the scores.
fn take(view: &mut View, scores: &mut BTreeMap<u32, Scoring>, user: u32, msg: Message) {
    let Some(a) = view.agents.iter_mut().find(|a| a.id == user) else {
        return;
    };
    match msg {
        Message::Estimate(e) => {
            let est = e.estimate;
            a.position_m = Some(est.position_m);
            a.radius90_m = est.credible90_m.is_finite().then_some(est.credible90_m);
            a.heading_rad = est.heading_rad;
            a.estimates += 1;
            a.left = false;
            push_trail(&mut a.trail_m, est.position_m);
            scores
                .entry(user)
                .or_default()
                .track
                .push((est.stamp_ns, est.position_m));
        }
        Message::Truth(Truth {
            stamp_ns, position_m, ..
        }) => {
            a.truth_m = Some(position_m);
            push_trail(&mut a.truth_trail_m, position_m);
            scores.entry(user).or_default().truth.push((stamp_ns, position_m));
        }
        Message::Status(s) => {
            a.ess_fraction = Some(s.filter.ess_fraction);
            a.peers_alive = s.peers.iter().filter(|p| p.alive).count();
            a.peers_fused = s.peers.iter().filter(|p| p.fused > 0).count();
            a.rejected = s.rejected.values().sum();
        }
        Message::Control(coloc_proto::Control::Bye { .. }) => a.left = true,
        _ => {}
    }
}

pub fn monitor(args: MonitorArgs) -> Result<()> {
    let site = Site::load(&args.site)?;
    if site.users.is_empty() {
        bail!(
            "{} lists no [[users]]: there are no agents to watch",
            args.site.display()
        );
    }
    let run = args.run.clone().unwrap_or_else(|| site.name.clone());
    check_run(&run).with_context(|| format!("--run {run:?}"))?;
    let map = site.floor_map().context("building the site's floor map")?;
    let key = coloc_proto::MessageKey::from_file(args.key_file.as_deref()).context("--key-file")?;
    let t = ZenohTransport::new(&ZenohOptions {
        listen: args.zenoh_listen.clone(),
        connect: args.zenoh_connect.clone(),
        config_file: args.zenoh_config.clone(),
        ..ZenohOptions::default()
    })
    .context("opening zenoh")?;
    let mut watches = Vec::new();
    for u in &site.users {
        for stream in Stream::ALL {
            let tp = topic(&run, coloc_proto::Origin::Agent(u.id), stream)?;
            watches.push(Watch {
                user: u.id.0,
                stream,
                key: tp.key().to_string(),
                sub: t.subscriber(&tp, MAX_DEPTH)?,
            });
        }
    }
    let view = Arc::new(Mutex::new(View {
        site: site.name.clone(),
        bounds_m: map.bounds_m(),
        walls_m: site.walls_m(),
        anchors_m: site.anchors.iter().map(|a| a.position_m).collect(),
        agents: site.users.iter().map(|u| AgentView::new(u.id.0)).collect(),
        ..View::default()
    }));
    let stop = crate::stop_on_signals()?;
    let server = match args.http_port {
        Some(port) => {
            let listener =
                TcpListener::bind(("127.0.0.1", port)).with_context(|| format!("listening on 127.0.0.1:{port}"))?;
            let addr = listener.local_addr()?;
            println!("live page: http://{addr}/");
            let (v, s) = (Arc::clone(&view), Arc::clone(&stop));
            Some(std::thread::spawn(move || serve(listener, v, s)))
        }
        None => None,
    };
    let mut recorder = args.record.as_ref().map(Recorder::create).transpose()?;
    println!(
        "watching {} agents of run {run}{}",
        site.users.len(),
        args.record
            .as_ref()
            .map_or(String::new(), |p| format!("; recording to {}", p.display()))
    );
    let until = match args.duration_s {
        Some(s) => Some(Instant::now() + Duration::try_from_secs_f64(s).context("--duration-s")?),
        None => None,
    };
    let mut scores: BTreeMap<u32, Scoring> = BTreeMap::new();
    while !stop.load(Ordering::Relaxed) && until.is_none_or(|u| Instant::now() < u) {
        let subs: Vec<&dyn Subscriber> = watches.iter().map(|w| w.sub.as_ref()).collect();
        wait_any(&subs, Duration::from_millis(100))?;
        for w in &mut watches {
            while let Some(bytes) = w.sub.try_recv()? {
                if let Some(r) = recorder.as_mut() {
                    r.write(&w.key, w.stream, &bytes, wall_ns())?;
                }
                let mut v = view.lock().unwrap_or_else(|e| e.into_inner());
                v.messages += 1;
                match decode(&bytes, &key) {
                    Ok((_, msg)) => take(&mut v, &mut scores, w.user, msg),
                    Err(_) => v.rejected += 1,
                }
                // The running p50 once a second, with the agent's status, not on every estimate.
                if let Some(a) = v.agents.iter_mut().find(|a| a.id == w.user)
                    && w.stream == Stream::Status
                {
                    let s = scores.entry(w.user).or_default();
                    a.p50_m = Some(p50_p90(&s.errors_m()).0).filter(|p| p.is_finite());
                }
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    if let Some(r) = recorder.take() {
        let written = r.written;
        let mut w = r.writer;
        w.finish().context("finishing the MCAP file")?;
        println!("recorded {written} messages");
    }
    if let Some(s) = server {
        let _ = s.join();
    }
    print_scores(&view.lock().unwrap_or_else(|e| e.into_inner()), &mut scores);
    Ok(())
}

fn print_scores(view: &View, scores: &mut BTreeMap<u32, Scoring>) {
    println!(
        "{:<8} {:>9} {:>8} {:>8} {:>7}",
        "agent", "estimates", "p50 [m]", "p90 [m]", "scored"
    );
    let mut all = Vec::new();
    for a in &view.agents {
        let errs = scores.entry(a.id).or_default().errors_m();
        let (p50, p90) = p50_p90(&errs);
        println!(
            "{:<8} {:>9} {:>8.2} {:>8.2} {:>7}",
            a.id,
            a.estimates,
            p50,
            p90,
            errs.len()
        );
        all.extend(errs);
    }
    let (p50, p90) = p50_p90(&all);
    println!("{:<8} {:>9} {:>8.2} {:>8.2} {:>7}", "all", "", p50, p90, all.len());
}
