//! `coloc-sim certs SITE.toml --out DIR`: a site's certificate authority and one certificate
//! per user (common name: the user's id; the agent and the feeder of one phone share it) and one
//! for the monitor (`monitor`), plus a zenoh config per identity that turns on TLS with client
//! certificates (`transport/link/tls`, `enable_mtls`). When the site's `[zenoh] mode` is
//! `"client"`, there is a `router` identity too (`coloc-sim router`), and the others' configs
//! say `mode: "client"`. `--passwords` adds zenoh user/password authentication.
//!
//! ```text
//! DIR/ca.pem            the authority's certificate (every device trusts it)
//! DIR/ca.key            its key: keep it off the devices
//! DIR/<name>.pem, .key  the identity's certificate and key (keys are written 0600)
//! DIR/<name>.json5      its zenoh config (absolute paths to the files it needs, and the
//!                       site's access control: see [`access_control`]); 0600 with a password
//! DIR/passwords.txt     with --passwords: `name:password` per identity (0600), the
//!                       dictionary the listeners check (the router's, or every peer's)
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use coloc_agent::Site;
use coloc_transport::ZenohMode;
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
    /// The topic namespace the access control is written for (default: the site's name, the
    /// agents' default too).
    #[arg(long)]
    run: Option<String>,
    /// Write the configs without access control rules.
    #[arg(long)]
    no_acl: bool,
    /// Also authenticate every identity by a user name and a random password (zenoh
    /// `transport/auth/usrpwd`).
    #[arg(long)]
    passwords: bool,
}

/// The monitor's identity.
pub const MONITOR: &str = "monitor";
/// The site router's identity (sites whose agents are clients).
pub const ROUTER: &str = "router";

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

/// The access control every identity's session enforces on what it receives (zenoh checks
/// each message against the certificate common name of the link it came on; denied by
/// default): user `U` may publish (and declare liveliness tokens) only under `coloc/RUN/U/**`;
/// every identity of the site, the monitor included, may subscribe under `coloc/RUN/**`; the
/// monitor publishes nothing. What a session sends is not restricted: its peers judge it.
/// With `router`, what arrives from the router (which applied these rules to each sender at its
/// own ingress) is taken as it comes: a client hears everybody through the router's link.
pub fn access_control(run: &str, users: &[String], router: bool) -> serde_json::Value {
    use serde_json::json;
    let mut everyone: Vec<String> = users.to_vec();
    everyone.push(MONITOR.to_string());
    let mut rules = vec![
        json!({ "id": "send", "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                "reply", "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
                "flows": ["egress"], "permission": "allow", "key_exprs": ["**"] }),
        json!({ "id": "subscribe", "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
                "flows": ["ingress"], "permission": "allow", "key_exprs": [format!("coloc/{run}/**")] }),
    ];
    let mut subjects = vec![
        json!({ "id": "anyone" }),
        json!({ "id": "site", "cert_common_names": everyone }),
    ];
    let mut policies = vec![
        json!({ "rules": ["send"], "subjects": ["anyone"] }),
        json!({ "rules": ["subscribe"], "subjects": ["site"] }),
    ];
    if router {
        rules.push(
            json!({ "id": "relay", "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                "reply", "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
                "flows": ["ingress"], "permission": "allow", "key_exprs": [format!("coloc/{run}/**")] }),
        );
        subjects.push(json!({ "id": "router", "cert_common_names": [ROUTER] }));
        policies.push(json!({ "rules": ["relay"], "subjects": ["router"] }));
    }
    for u in users {
        rules.push(
            json!({ "id": format!("publish-{u}"), "messages": ["put", "delete", "liveliness_token"],
                           "flows": ["ingress"], "permission": "allow", "key_exprs": [format!("coloc/{run}/{u}/**")] }),
        );
        subjects.push(json!({ "id": format!("user-{u}"), "cert_common_names": [u] }));
        policies.push(json!({ "rules": [format!("publish-{u}")], "subjects": [format!("user-{u}")] }));
    }
    json!({ "enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies })
}

/// What an identity's zenoh config holds besides its TLS files.
#[derive(Debug, Default)]
pub struct IdentityConfig<'a> {
    /// The session's mode (`None`: peer, zenoh's default here).
    pub mode: Option<ZenohMode>,
    /// Listen on this endpoint (TLS only).
    pub listen: Option<&'a str>,
    /// The site's access control.
    pub acl: Option<&'a serde_json::Value>,
    /// User/password authentication: this identity's password, and the dictionary to check
    /// others against when it listens.
    pub password: Option<&'a str>,
    pub dictionary: Option<&'a Path>,
}

/// The zenoh config of identity `name` (its certificate and key and the authority's under
/// `dir`): TLS with client certificates both ways, and what `extra` says.
pub fn tls_config(dir: &Path, name: &str, extra: &IdentityConfig) -> String {
    let quoted = |p: &Path| serde_json::Value::from(p.display().to_string()).to_string();
    let file = |f: String| quoted(&dir.join(f));
    let (cert, key, ca) = (
        file(format!("{name}.pem")),
        file(format!("{name}.key")),
        file("ca.pem".into()),
    );
    let mode = extra
        .mode
        .map_or(String::new(), |m| format!("  mode: {:?},\n", m.as_str()));
    let listen = extra
        .listen
        .map_or(String::new(), |ep| format!("  listen: {{ endpoints: [{ep:?}] }},\n"));
    let auth = extra.password.map_or(String::new(), |pw| {
        let dictionary = extra
            .dictionary
            .map_or(String::new(), |d| format!(", dictionary_file: {}", quoted(d)));
        format!("    auth: {{ usrpwd: {{ user: {name:?}, password: {pw:?}{dictionary} }} }},\n")
    });
    let acl = extra.acl.map_or(String::new(), |a| format!("  access_control: {a},\n"));
    format!(
        "// coloc-sim certs: identity `{name}`, TLS with client certificates.\n{{\n{mode}{listen}  transport: {{\n{auth}    link: {{ tls: {{\n    root_ca_certificate: {ca},\n    listen_certificate: {cert}, listen_private_key: {key},\n    connect_certificate: {cert}, connect_private_key: {key},\n    enable_mtls: true,\n  }} }} }},\n{acl}}}\n"
    )
}

/// Writes `name`'s zenoh config to `dir/<name>.json5` (0600 when it holds a password).
pub fn write_tls_config(dir: &Path, name: &str, extra: &IdentityConfig, force: bool) -> Result<PathBuf> {
    let path = dir.join(format!("{name}.json5"));
    write_file(&path, &tls_config(dir, name, extra), extra.password.is_some(), force)?;
    Ok(path)
}

/// A random password: 128 bits from the system's generator, as hex.
fn random_password() -> Result<String> {
    let bytes = coloc_proto::random_bytes::<16>().context("drawing a password")?;
    Ok(coloc_proto::hex(&bytes))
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

/// A site's users' ids.
pub fn user_names(site: &Site) -> Vec<String> {
    site.users.iter().map(|u| u.id.0.to_string()).collect()
}

/// Whether the site's agents are clients of a router.
pub fn has_router(site: &Site) -> bool {
    site.zenoh.mode == Some(ZenohMode::Client)
}

/// Every identity of a site: its users' ids, the monitor, and the router if it has one.
pub fn identities(site: &Site) -> Vec<String> {
    let mut names = user_names(site);
    names.push(MONITOR.to_string());
    if has_router(site) {
        names.push(ROUTER.to_string());
    }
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
    let run = args.run.clone().unwrap_or_else(|| site.name.clone());
    coloc_proto::check_run(&run).with_context(|| format!("--run {run:?}"))?;
    let router = has_router(&site);
    let acl = (!args.no_acl).then(|| access_control(&run, &user_names(&site), router));
    let dir = write_site_certs(&site.name, &names, &args.out, &hosts, args.force)?;
    let passwords = if args.passwords {
        let pws = names.iter().map(|_| random_password()).collect::<Result<Vec<_>>>()?;
        let text: String = names.iter().zip(&pws).map(|(n, p)| format!("{n}:{p}\n")).collect();
        write_file(&dir.join("passwords.txt"), &text, true, args.force)?;
        Some(pws)
    } else {
        None
    };
    let dictionary = dir.join("passwords.txt");
    for (k, name) in names.iter().enumerate() {
        let is_router = name == ROUTER;
        let mode = router.then_some(if is_router {
            ZenohMode::Router
        } else {
            ZenohMode::Client
        });
        // Listeners check the others' passwords: the router, or in peer mode everyone.
        let listens = is_router || !router;
        let extra = IdentityConfig {
            mode,
            acl: acl.as_ref(),
            password: passwords.as_ref().map(|p| p[k].as_str()),
            dictionary: (passwords.is_some() && listens).then_some(dictionary.as_path()),
            ..IdentityConfig::default()
        };
        write_tls_config(&dir, name, &extra, args.force)?;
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
