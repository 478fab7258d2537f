//! The remote side of the cross-process tests: a `coloc-transport-peer` process and the lines it
//! prints (`READY`, `DONE`).

// Each test binary uses some of these helpers.
#![allow(dead_code, clippy::unwrap_used)]

use std::ffi::OsStr;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub struct Peer {
    pub child: Child,
    lines: mpsc::Receiver<String>,
}

impl Peer {
    /// Starts `coloc-transport-peer ARGS`; its stderr is kept for [`Peer::finish`] when
    /// `capture_stderr`, shown with the test's otherwise.
    pub fn spawn<I, S>(args: I, capture_stderr: bool) -> Self
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        let mut child = Command::new(env!("CARGO_BIN_EXE_coloc-transport-peer"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(if capture_stderr {
                Stdio::piped()
            } else {
                Stdio::inherit()
            })
            .spawn()
            .expect("spawn peer");
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Self { child, lines }
    }

    /// Waits up to 20 s for the peer to print `line`.
    pub fn expect(&mut self, line: &str) {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l == line => return,
                Ok(_) => continue,
                Err(_) => panic!("peer did not print {line} (status {:?})", self.child.try_wait()),
            }
        }
    }

    /// The first line the peer prints within `within`.
    pub fn first_line(&self, within: Duration) -> Option<String> {
        self.lines.recv_timeout(within).ok()
    }

    /// Its exit status and captured stderr, once it has exited (panics after `within`).
    pub fn finish(mut self, within: Duration) -> (ExitStatus, String) {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait().unwrap() {
                let mut err = String::new();
                if let Some(mut e) = self.child.stderr.take() {
                    std::io::Read::read_to_string(&mut e, &mut err).unwrap();
                }
                return (status, err);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("peer still running after {within:?}");
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
