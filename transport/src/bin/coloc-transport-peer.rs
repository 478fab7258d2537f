//! Helper process for the cross-process conformance tests and the round-trip benchmark.
//!
//! Prints `READY` on stdout once its ports are declared and matched, `DONE` when finished.

use std::io::Write;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use coloc_transport::{
    BackendConfig, BackendKind, IceoryxOptions, MAX_DEPTH, Qos, Topic, ZenohOptions, open, recv_timeout,
    wait_for_subscribers,
};

const USAGE: &str = "\
usage: coloc-transport-peer MODE --backend iceoryx2|zenoh --out TOPIC [options]
  MODE = echo     subscribe to --in TOPIC and send every message back on --out TOPIC;
                  a zero-length message ends it
  MODE = publish  send --count messages (0 = until killed) every --interval-us on --out TOPIC;
                  message i starts with i as u64 LE, padded to --size bytes
options: --in TOPIC (echo), --max-agents N (iceoryx2), --listen EP, --connect EP,
         --zenoh-config FILE (zenoh), --count N, --size BYTES, --interval-us US,
         --idle-ms MS (echo: give up after this long without a message, default 20000)";

type Error = Box<dyn std::error::Error>;

#[derive(Debug)]
struct Args {
    mode: String,
    backend: BackendKind,
    input: Option<Topic>,
    output: Topic,
    max_agents: usize,
    listen: Vec<String>,
    connect: Vec<String>,
    zenoh_config: Option<std::path::PathBuf>,
    count: u64,
    size: usize,
    interval_us: u64,
    idle_ms: u64,
}

fn parse(mut it: impl Iterator<Item = String>) -> Result<Args, Error> {
    let mode = it.next().ok_or("missing MODE (echo or publish)")?;
    let (mut backend, mut output) = (None, None);
    let mut a = Args {
        mode,
        backend: BackendKind::Mem,
        input: None,
        output: Topic::new("-")?,
        max_agents: 4,
        listen: vec![],
        connect: vec![],
        zenoh_config: None,
        count: 0,
        size: 64,
        interval_us: 1000,
        idle_ms: 20_000,
    };
    while let Some(flag) = it.next() {
        let value = it.next().ok_or_else(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--backend" => backend = Some(value.parse::<BackendKind>()?),
            "--in" => a.input = Some(Topic::new(value)?),
            "--out" => output = Some(Topic::new(value)?),
            "--max-agents" => a.max_agents = value.parse()?,
            "--listen" => a.listen.push(value),
            "--connect" => a.connect.push(value),
            "--zenoh-config" => a.zenoh_config = Some(value.into()),
            "--count" => a.count = value.parse()?,
            "--size" => a.size = value.parse()?,
            "--interval-us" => a.interval_us = value.parse()?,
            "--idle-ms" => a.idle_ms = value.parse()?,
            other => return Err(format!("unknown option {other}").into()),
        }
    }
    a.backend = backend.ok_or("missing --backend")?;
    a.output = output.ok_or("missing --out")?;
    Ok(a)
}

fn say(line: &str) -> Result<(), Error> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}")?;
    out.flush()?;
    Ok(())
}

fn run(args: &Args) -> Result<(), Error> {
    let config = match args.backend {
        BackendKind::Mem => return Err("the mem backend cannot cross processes".into()),
        BackendKind::Iceoryx2 => BackendConfig::Iceoryx2(IceoryxOptions::new(args.max_agents)),
        BackendKind::Zenoh => BackendConfig::Zenoh(ZenohOptions {
            listen: args.listen.clone(),
            connect: args.connect.clone(),
            config_file: args.zenoh_config.clone(),
            ..ZenohOptions::default()
        }),
    };
    let transport = open(&config)?;
    let mut publisher = transport.publisher(&args.output, Qos::Reliable)?;
    let subscriber = match (args.mode.as_str(), &args.input) {
        ("echo", Some(t)) => Some(transport.subscriber(t, MAX_DEPTH)?),
        ("echo", None) => return Err("echo needs --in TOPIC".into()),
        ("publish", _) => None,
        (other, _) => return Err(format!("unknown mode {other} (echo or publish)").into()),
    };
    if !wait_for_subscribers(publisher.as_ref(), Duration::from_secs(10))? {
        return Err(format!("nobody subscribed to {}", args.output).into());
    }
    say("READY")?;
    if let Some(mut sub) = subscriber {
        while let Some(msg) = recv_timeout(sub.as_mut(), Duration::from_millis(args.idle_ms))? {
            if msg.is_empty() {
                break;
            }
            publisher.send(&msg)?;
        }
    } else {
        let mut buf = vec![0u8; args.size.max(8)];
        let start = Instant::now();
        let mut i = 0u64;
        while args.count == 0 || i < args.count {
            buf[..8].copy_from_slice(&i.to_le_bytes());
            publisher.send(&buf)?;
            i += 1;
            let next = start + Duration::from_micros(args.interval_us * i);
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
    }
    say("DONE")
}

fn main() -> ExitCode {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    if argv.is_empty() || argv.iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    match parse(argv.into_iter()).and_then(|a| run(&a)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let mut msg = e.to_string();
            let mut source = e.source();
            while let Some(s) = source {
                msg.push_str(&format!(": {s}"));
                source = s.source();
            }
            eprintln!("coloc-transport-peer: {msg}\n{USAGE}");
            ExitCode::from(2)
        }
    }
}
