//! Helper process for the cross-process conformance tests and the round-trip benchmark.
//!
//! ```text
//! coloc-transport-peer MODE --backend iceoryx2|zenoh --run RUN [options]
//!   MODE = echo     subscribe to RUN/<--agent>/<--in-stream>, send every message back on
//!                   RUN/<--agent>/<--out-stream>; a zero-length message ends it
//!   MODE = publish  send --count messages (0 = until killed) every --interval-us on
//!                   RUN/<--agent>/<--out-stream>; message i starts with i as u64 LE, padded
//!                   to --size bytes
//! options: --max-agents N (iceoryx2), --listen EP, --connect EP, --zenoh-config FILE (zenoh),
//!          --idle-ms MS (echo: give up after this long without a message, default 20000)
//! ```
//! Prints `READY` on stdout once its ports are declared and matched, `DONE` when finished.

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use coloc_transport::iceoryx2::IceoryxOptions;
use coloc_transport::zenoh::ZenohOptions;
use coloc_transport::{BackendConfig, BackendKind, Stream, Topic, open, recv_timeout, wait_for_subscribers};

#[derive(Debug)]
struct Args {
    mode: String,
    backend: BackendKind,
    run: String,
    agent: String,
    in_stream: Stream,
    out_stream: Stream,
    max_agents: usize,
    listen: Vec<String>,
    connect: Vec<String>,
    zenoh_config: Option<std::path::PathBuf>,
    count: u64,
    size: usize,
    interval_us: u64,
    idle_ms: u64,
}

fn stream(s: &str) -> Result<Stream> {
    Stream::ALL
        .into_iter()
        .find(|k| k.name() == s)
        .with_context(|| format!("unknown stream {s:?}"))
}

fn parse() -> Result<Args> {
    let mut it = std::env::args().skip(1);
    let mode = it.next().context("missing MODE (echo or publish)")?;
    let mut a = Args {
        mode,
        backend: BackendKind::Iceoryx2,
        run: "peer".into(),
        agent: "1".into(),
        in_stream: Stream::Belief,
        out_stream: Stream::Estimate,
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
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--backend" => a.backend = value.parse()?,
            "--run" => a.run = value,
            "--agent" => a.agent = value,
            "--in-stream" => a.in_stream = stream(&value)?,
            "--out-stream" => a.out_stream = stream(&value)?,
            "--max-agents" => a.max_agents = value.parse()?,
            "--listen" => a.listen.push(value),
            "--connect" => a.connect.push(value),
            "--zenoh-config" => a.zenoh_config = Some(value.into()),
            "--count" => a.count = value.parse()?,
            "--size" => a.size = value.parse()?,
            "--interval-us" => a.interval_us = value.parse()?,
            "--idle-ms" => a.idle_ms = value.parse()?,
            other => bail!("unknown option {other}"),
        }
    }
    Ok(a)
}

fn say(line: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}")?;
    out.flush()?;
    Ok(())
}

fn main() -> Result<()> {
    let args = parse()?;
    let config = match args.backend {
        BackendKind::Mem => bail!("the mem backend cannot cross processes"),
        BackendKind::Iceoryx2 => BackendConfig::Iceoryx2(IceoryxOptions::new(args.max_agents)),
        BackendKind::Zenoh => BackendConfig::Zenoh(ZenohOptions {
            listen: args.listen.clone(),
            connect: args.connect.clone(),
            config_file: args.zenoh_config.clone(),
        }),
    };
    let transport = open(&config).context("opening transport")?;
    let out_topic = Topic::agent(&args.run, &args.agent, args.out_stream)?;
    let mut publisher = transport.publisher(&out_topic)?;
    match args.mode.as_str() {
        "echo" => {
            let in_topic = Topic::agent(&args.run, &args.agent, args.in_stream)?;
            let mut sub = transport.subscriber(&in_topic, coloc_transport::MAX_DEPTH)?;
            if !wait_for_subscribers(publisher.as_ref(), Duration::from_secs(10))? {
                bail!("nobody subscribed to {out_topic}");
            }
            say("READY")?;
            while let Some(msg) = recv_timeout(sub.as_mut(), Duration::from_millis(args.idle_ms))? {
                if msg.is_empty() {
                    break;
                }
                publisher.send(&msg)?;
            }
        }
        "publish" => {
            if !wait_for_subscribers(publisher.as_ref(), Duration::from_secs(10))? {
                bail!("nobody subscribed to {out_topic}");
            }
            say("READY")?;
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
        other => bail!("unknown mode {other} (echo or publish)"),
    }
    say("DONE")?;
    Ok(())
}
