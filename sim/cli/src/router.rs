//! `coloc-sim router`: a site's zenoh router, for sites whose agents are clients (`[zenoh] mode
//! = "client"`): it listens where it is told, forwards between the agents, feeders and the
//! monitor, and, with the config `coloc-sim certs` writes for the `router` identity, checks
//! their client certificates, passwords and the site's access control at its ingress. Runs
//! until SIGINT / SIGTERM.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{ZenohMode, ZenohOptions};

/// The options of `coloc-sim router`.
#[derive(clap::Args, Debug)]
pub struct RouterArgs {
    /// An endpoint to listen on, e.g. `tls/198.51.100.1:7447` (repeatable; at least one).
    #[arg(long, required = true)]
    zenoh_listen: Vec<String>,
    /// Another router to connect to (repeatable).
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// Its zenoh JSON5 config (`coloc-sim certs` writes `router.json5`).
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

pub fn router(args: RouterArgs) -> Result<()> {
    let stop = crate::stop_on_signals()?;
    if args.zenoh_listen.iter().any(String::is_empty) {
        bail!("--zenoh-listen must not be empty");
    }
    let started = Instant::now();
    let t = ZenohTransport::new(&ZenohOptions {
        mode: Some(ZenohMode::Router),
        listen: args.zenoh_listen.clone(),
        connect: args.zenoh_connect.clone(),
        config_file: args.zenoh_config.clone(),
        ..ZenohOptions::default()
    })
    .context("opening the router's zenoh session")?;
    println!(
        "coloc-sim router {}: listening on {}",
        t.zid(),
        args.zenoh_listen.join(", ")
    );
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(t);
    println!(
        "coloc-sim router: stopped after {:.0} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
