//! `coloc-sim certs SITE.toml --out DIR`: a site's certificate authority and one certificate
//! per user (common name: the user's id; the agent and the feeder of one phone share it) and one
//! for the monitor (`monitor`), plus a zenoh config per identity that turns on TLS with client
//! certificates (`transport/link/tls`, `enable_mtls`) and listens on TLS only.
//!
//! ```text
//! DIR/ca.pem            the authority's certificate (every device trusts it)
//! DIR/ca.key            its key: keep it off the devices
//! DIR/<name>.pem, .key  the identity's certificate and key (keys are written 0600)
//! DIR/<name>.json5      its zenoh config (absolute paths to the three files it needs)
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use coloc_agent::Site;
use coloc_transport::certs::{Pem, SiteCa, loopback_hosts};

/// The options of `coloc-sim certs`.
#[derive(clap::Args, Debug)]
pub struct CertsArgs {
    /// The site file whose users get certificates.
    site: PathBuf,
    /// Where the files go (created; existing files are kept unless --force).
    #[arg(long)]
    out: PathBuf,
    /// A host the devices dial each other by (IP or DNS name; repeatable). Default: localhost,
    /// 127.0.0.1 and ::1, for processes on one machine.
    #[arg(long)]
    host: Vec<String>,
    /// Overwrite existing certificates and keys.
    #[arg(long)]
    force: bool,
}

/// The monitor's identity.
pub const MONITOR: &str = "monitor";

fn write_file(path: &Path, text: &str, secret: bool, force: bool) -> Result<()> {
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true);
    if force {
        opts.create(true).truncate(true);
    } else {
        opts.create_new(true);
    }
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let mut f = opts.open(path).with_context(|| {
        if path.exists() && !force {
            format!("{} exists (--force overwrites it)", path.display())
        } else {
            format!("writing {}", path.display())
        }
    })?;
    f.write_all(text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The zenoh config of one identity: TLS with client certificates both ways, listening on
/// `listen` (TLS only).
pub fn tls_config(dir: &Path, name: &str, listen: Option<&str>) -> String {
    let file = |f: String| serde_json::Value::from(dir.join(f).display().to_string()).to_string();
    let (cert, key, ca) = (
        file(format!("{name}.pem")),
        file(format!("{name}.key")),
        file("ca.pem".into()),
    );
    let listen = listen.map_or(String::new(), |ep| format!("  listen: {{ endpoints: [{ep:?}] }},\n"));
    format!(
        "// coloc-sim certs: identity `{name}`, TLS with client certificates.\n{{\n{listen}  transport: {{ link: {{ tls: {{\n    root_ca_certificate: {ca},\n    listen_certificate: {cert}, listen_private_key: {key},\n    connect_certificate: {cert}, connect_private_key: {key},\n    enable_mtls: true,\n  }} }} }},\n}}\n"
    )
}

/// Writes `name`'s zenoh config (listening on `listen` when given) to `dir/<name>.json5`.
pub fn write_tls_config(dir: &Path, name: &str, listen: Option<&str>, force: bool) -> Result<PathBuf> {
    let path = dir.join(format!("{name}.json5"));
    write_file(&path, &tls_config(dir, name, listen), false, force)?;
    Ok(path)
}

/// Writes the authority and `names`' certificates under `dir`, made absolute. Returns the
/// absolute directory.
pub fn write_site_certs(site: &str, names: &[String], dir: &Path, hosts: &[String], force: bool) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let dir = std::fs::canonicalize(dir).with_context(|| format!("resolving {}", dir.display()))?;
    let ca = SiteCa::new(site)?;
    let write_pem = |name: &str, pem: &Pem| -> Result<()> {
        write_file(&dir.join(format!("{name}.pem")), &pem.cert, false, force)?;
        write_file(&dir.join(format!("{name}.key")), &pem.key, true, force)
    };
    write_pem("ca", ca.pem())?;
    for name in names {
        write_pem(name, &ca.issue(name, hosts)?)?;
    }
    Ok(dir)
}

/// Every identity of a site: its users' ids and the monitor.
pub fn identities(site: &Site) -> Vec<String> {
    let mut names: Vec<String> = site.users.iter().map(|u| u.id.0.to_string()).collect();
    names.push(MONITOR.to_string());
    names
}

pub fn certs(args: CertsArgs) -> Result<()> {
    let site = Site::load(&args.site)?;
    if args.host.iter().any(String::is_empty) {
        bail!("--host must not be empty");
    }
    let hosts = if args.host.is_empty() {
        loopback_hosts()
    } else {
        args.host.clone()
    };
    let names = identities(&site);
    let dir = write_site_certs(&site.name, &names, &args.out, &hosts, args.force)?;
    for name in &names {
        write_tls_config(&dir, name, None, args.force)?;
    }
    println!(
        "wrote the authority of site {} and {} identities ({}) to {}, valid for {}",
        site.name,
        names.len(),
        names.join(", "),
        dir.display(),
        hosts.join(", ")
    );
    Ok(())
}
