//! zenoh links that refuse who they should, across processes on loopback: TLS with client
//! certificates from a site's authority (`coloc_transport::certs`), and user/password
//! authentication. The remote side is the crate's `coloc-transport-peer` binary.

// Test code: helpers outside #[test] functions unwrap too.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

mod common;
use common::Peer;

use coloc_transport::certs::{SiteCa, loopback_hosts};
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{MAX_DEPTH, Qos, Topic, Transport, ZenohOptions, recv_timeout, wait_for_subscribers};

fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("coloc-tls-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes `<cn>.pem` / `<cn>.key` issued by `ca` and returns the TLS section for them.
fn tls_section(dir: &Path, ca: &SiteCa, ca_file: &Path, cn: &str) -> String {
    let leaf = ca.issue(cn, &loopback_hosts()).unwrap();
    let (cert, key) = (dir.join(format!("{cn}.pem")), dir.join(format!("{cn}.key")));
    std::fs::write(&cert, leaf.cert).unwrap();
    std::fs::write(&key, leaf.key).unwrap();
    format!(
        "tls: {{ root_ca_certificate: {ca:?}, listen_certificate: {cert:?}, listen_private_key: {key:?}, \
         connect_certificate: {cert:?}, connect_private_key: {key:?}, enable_mtls: true }}",
        ca = ca_file.display().to_string(),
        cert = cert.display().to_string(),
        key = key.display().to_string(),
    )
}

fn write_config(dir: &Path, name: &str, listen: &str, link: &str, auth: &str) -> PathBuf {
    let path = dir.join(format!("{name}.json5"));
    std::fs::write(
        &path,
        format!(
            "{{ listen: {{ endpoints: [{listen:?}] }},\n  transport: {{ link: {{ {link} }}, auth: {{ {auth} }} }} }}\n"
        ),
    )
    .unwrap();
    path
}

/// An echo peer: `--in` → `--out`, connected to `connect` with `config`, stderr captured.
fn echo(config: &Path, connect: &str, input: &Topic, output: &Topic) -> Peer {
    let mut args: Vec<std::ffi::OsString> = ["echo", "--backend", "zenoh", "--connect", connect, "--zenoh-config"]
        .map(Into::into)
        .to_vec();
    args.push(config.into());
    args.extend(["--in", input.key(), "--out", output.key()].map(Into::into));
    Peer::spawn(args, true)
}

/// The parent: listens on `tls/127.0.0.1:PORT` (or `tcp/…` with `proto`) with `config`.
fn parent(config: &Path) -> ZenohTransport {
    ZenohTransport::new(&ZenohOptions {
        config_file: Some(config.to_path_buf()),
        ..Default::default()
    })
    .unwrap()
}

fn topics(run: &str) -> (Topic, Topic) {
    (
        Topic::new(format!("{run}/1/belief")).unwrap(),
        Topic::new(format!("{run}/1/estimate")).unwrap(),
    )
}

/// One message out and back through `peer`, which must have said READY.
fn echo_through(t: &ZenohTransport, to_peer: &Topic, from_peer: &Topic, peer: Peer) {
    let mut sub = t.subscriber(from_peer, MAX_DEPTH).unwrap();
    let mut publisher = t.publisher(to_peer, Qos::Reliable).unwrap();
    assert_eq!(peer.first_line(Duration::from_secs(20)).as_deref(), Some("READY"));
    assert!(wait_for_subscribers(publisher.as_ref(), Duration::from_secs(10)).unwrap());
    publisher.send(b"where am I").unwrap();
    let back = recv_timeout(sub.as_mut(), Duration::from_secs(10)).unwrap();
    assert_eq!(back.as_deref(), Some(&b"where am I"[..]));
    publisher.send(&[]).unwrap();
    let (status, err) = peer.finish(Duration::from_secs(20));
    assert!(status.success(), "peer: {status}: {err}");
}

/// A peer that must not get a link: it never says READY (nobody it can reach subscribes) and
/// gives up after its 10 s wait; the parent never counts it.
fn refused(t: &ZenohTransport, to_peer: &Topic, from_peer: &Topic, peer: Peer) {
    let _sub = t.subscriber(from_peer, MAX_DEPTH).unwrap();
    let _publisher = t.publisher(to_peer, Qos::Reliable).unwrap();
    assert_eq!(
        peer.first_line(Duration::from_secs(20)),
        None,
        "a refused peer said READY"
    );
    let (status, err) = peer.finish(Duration::from_secs(20));
    assert!(
        !status.success() && err.contains("nobody subscribed"),
        "{status}: {err}"
    );
    assert_eq!(t.peers(), 0);
}

#[test]
fn tls_with_client_certificates_links_the_site_and_refuses_another_authority() {
    let dir = scratch("mtls");
    let site = SiteCa::new("lab").unwrap();
    let ca_file = dir.join("ca.pem");
    std::fs::write(&ca_file, &site.pem().cert).unwrap();
    let port = free_port();
    let ep = format!("tls/127.0.0.1:{port}");
    let parent_cfg = write_config(&dir, "parent", &ep, &tls_section(&dir, &site, &ca_file, "0"), "");
    let t = parent(&parent_cfg);

    // Another authority's certificate, trusting the site's CA: the parent rejects it.
    let other = SiteCa::new("elsewhere").unwrap();
    let other_dir = dir.join("other");
    std::fs::create_dir_all(&other_dir).unwrap();
    let foreign = write_config(
        &other_dir,
        "foreign",
        "tls/127.0.0.1:0",
        &tls_section(&other_dir, &other, &ca_file, "9"),
        "",
    );
    let (to_peer, from_peer) = topics("tls-foreign");
    refused(&t, &to_peer, &from_peer, echo(&foreign, &ep, &to_peer, &from_peer));

    // A certificate of the site: the link comes up and carries messages both ways.
    let member = write_config(
        &dir,
        "member",
        "tls/127.0.0.1:0",
        &tls_section(&dir, &site, &ca_file, "1"),
        "",
    );
    let (to_peer, from_peer) = topics("tls-member");
    echo_through(&t, &to_peer, &from_peer, echo(&member, &ep, &to_peer, &from_peer));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn user_password_authentication_refuses_a_peer_without_credentials() {
    let dir = scratch("usrpwd");
    let dictionary = dir.join("users.txt");
    std::fs::write(&dictionary, "monitor:m0n\nalice:s3cret\n").unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let auth = format!(
        "usrpwd: {{ user: \"monitor\", password: \"m0n\", dictionary_file: {:?} }}",
        dictionary.display().to_string()
    );
    let t = parent(&write_config(&dir, "parent", &ep, "", &auth));

    let anonymous = write_config(&dir, "anonymous", "tcp/127.0.0.1:0", "", "");
    let (to_peer, from_peer) = topics("usrpwd-anonymous");
    refused(&t, &to_peer, &from_peer, echo(&anonymous, &ep, &to_peer, &from_peer));

    let wrong = write_config(
        &dir,
        "wrong",
        "tcp/127.0.0.1:0",
        "",
        "usrpwd: { user: \"alice\", password: \"guess\" }",
    );
    let (to_peer, from_peer) = topics("usrpwd-wrong");
    refused(&t, &to_peer, &from_peer, echo(&wrong, &ep, &to_peer, &from_peer));

    let alice = write_config(
        &dir,
        "alice",
        "tcp/127.0.0.1:0",
        "",
        &format!(
            "usrpwd: {{ user: \"alice\", password: \"s3cret\", dictionary_file: {:?} }}",
            dictionary.display().to_string()
        ),
    );
    let (to_peer, from_peer) = topics("usrpwd-alice");
    echo_through(&t, &to_peer, &from_peer, echo(&alice, &ep, &to_peer, &from_peer));
    std::fs::remove_dir_all(&dir).unwrap();
}
