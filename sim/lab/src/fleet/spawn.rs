//! Starting and stopping the agents: the world's transport, one handle per agent (a process
//! or a thread), and the guard that never lets an agent outlive its world.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use coloc_agent::{AgentSpec, Clock, NodeError, NodeOptions, NodeReport};
use coloc_proto::MessageKey;
use coloc_transport::iceoryx2::IceoryxTransport;
use coloc_transport::mem::MemTransport;
use coloc_transport::zenoh::ZenohTransport;
use coloc_transport::{IceoryxOptions, Transport, ZenohMode, ZenohOptions, loopback_endpoint};

use crate::error::LabError;
use crate::exec::{Exec, TransportChoice};

/// The world's own transport (kept concrete for iceoryx2's cleanup).
pub(super) enum WorldTransport {
    Mem(MemTransport),
    Iceoryx2(IceoryxTransport),
    Zenoh(ZenohTransport, String),
}

impl WorldTransport {
    /// The world's transport for `max_agents` agents; over zenoh a router when the agents are
    /// its clients (`zenoh_clients`), else a peer.
    pub(super) fn open(choice: TransportChoice, max_agents: usize, zenoh_clients: bool) -> Result<Self, LabError> {
        let open = |source| LabError::Open { choice, source };
        Ok(match choice {
            TransportChoice::InProcess => return Err(LabError::NoTransport),
            TransportChoice::Mem => WorldTransport::Mem(MemTransport::new()),
            TransportChoice::Iceoryx2 => WorldTransport::Iceoryx2(
                IceoryxTransport::new(&IceoryxOptions {
                    max_agents,
                    node_name: Some(format!("coloc-world-{}", std::process::id())),
                })
                .map_err(open)?,
            ),
            TransportChoice::Zenoh => {
                let port = std::net::TcpListener::bind("127.0.0.1:0")
                    .and_then(|l| l.local_addr())
                    .map_err(LabError::FreePort)?
                    .port();
                let ep = loopback_endpoint(port);
                let z = ZenohTransport::new(&ZenohOptions {
                    mode: zenoh_clients.then_some(ZenohMode::Router),
                    ..ZenohOptions::endpoints(&[&ep], &[])
                })
                .map_err(open)?;
                WorldTransport::Zenoh(z, ep)
            }
        })
    }

    pub(super) fn as_dyn(&self) -> &dyn Transport {
        match self {
            WorldTransport::Mem(m) => m,
            WorldTransport::Iceoryx2(i) => i,
            WorldTransport::Zenoh(z, _) => z,
        }
    }
}

/// One agent: a process, or a thread over `mem`.
pub(super) enum Handle {
    Process(Child),
    Thread(std::thread::JoinHandle<Result<NodeReport, NodeError>>),
}

impl Handle {
    /// Whether it still runs (a thread or process that ended is reaped).
    pub(super) fn alive(&mut self) -> bool {
        match self {
            Handle::Process(c) => matches!(c.try_wait(), Ok(None)),
            Handle::Thread(t) => !t.is_finished(),
        }
    }

    pub(super) fn status(&mut self) -> String {
        match self {
            Handle::Process(c) => match c.try_wait() {
                Ok(Some(s)) => s.to_string(),
                Ok(None) => "still running".into(),
                Err(e) => e.to_string(),
            },
            Handle::Thread(t) if t.is_finished() => "thread ended".into(),
            Handle::Thread(_) => "thread running".into(),
        }
    }

    /// Kills a process (a thread cannot be killed: it leaves once the world's ports are gone).
    pub(super) fn kill(&mut self) {
        if let Handle::Process(c) = self {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The agents of one run; kills and reaps every process still running when dropped.
pub(super) struct Fleet {
    pub(super) handles: Vec<Option<Handle>>,
    pub(super) spec_dir: Option<PathBuf>,
}

impl Fleet {
    /// Waits up to `timeout` (clock time) for every handle to end; kills the processes that did
    /// not.
    pub(super) fn finish(&mut self, timeout: Duration, clock: &dyn Clock) {
        let deadline = clock.now() + timeout;
        loop {
            let running = self
                .handles
                .iter_mut()
                .flatten()
                .map(|h| h.alive())
                .filter(|a| *a)
                .count();
            if running == 0 || clock.now() >= deadline {
                break;
            }
            std::thread::sleep(clock.real_wait(Duration::from_millis(5)));
        }
        for h in self.handles.iter_mut() {
            match h.take() {
                Some(Handle::Process(mut c)) => {
                    let _ = c.kill();
                    let _ = c.wait();
                }
                Some(Handle::Thread(t)) if t.is_finished() => {
                    // Its error, if any, was printed by the thread itself.
                    let _ = t.join();
                }
                // A thread still running leaves by itself once the world's ports are gone.
                Some(Handle::Thread(_)) | None => {}
            }
        }
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for h in self.handles.iter_mut().flatten() {
            h.kill();
        }
        if let Some(d) = &self.spec_dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// Starts agents for one run.
pub(super) struct Spawner<'a> {
    pub(super) exec: &'a Exec,
    pub(super) run_id: &'a str,
    pub(super) wt: &'a WorldTransport,
    pub(super) n: usize,
    pub(super) key: &'a MessageKey,
    /// The run's key in a 0600 file, for agent processes.
    pub(super) key_file: Option<&'a Path>,
}

/// Incarnation ids of agent threads: a restarted thread shares its predecessor's process id.
static THREADS: AtomicU32 = AtomicU32::new(1);

impl Spawner<'_> {
    fn node_options(&self, rejoin: bool) -> NodeOptions {
        NodeOptions {
            peer_timeout: self.exec.peer_timeout,
            startup_timeout: self.exec.startup_timeout,
            rejoin,
            lockstep: self.exec.realtime.is_none(),
            incarnation: THREADS.fetch_add(1, Ordering::Relaxed),
            key: self.key.clone(),
            ..NodeOptions::lockstep(self.run_id)
        }
    }

    fn agent_args(&self, c: &mut Command, spec: &Path, rejoin: bool) {
        c.arg("--spec").arg(spec).arg("--run").arg(self.run_id);
        if self.exec.realtime.is_none() {
            c.arg("--lockstep");
        }
        match self.wt {
            WorldTransport::Iceoryx2(_) => {
                c.args(["--transport", "iceoryx2", "--max-agents"])
                    .arg(self.n.to_string());
            }
            WorldTransport::Zenoh(_, ep) => {
                c.args(["--transport", "zenoh", "--zenoh-connect"]).arg(ep);
                if self.exec.zenoh_agents.clients(self.n) {
                    c.args(["--zenoh-mode", "client"]);
                }
            }
            WorldTransport::Mem(_) => {}
        }
        c.arg("--peer-timeout-s")
            .arg(self.exec.peer_timeout.as_secs_f64().to_string())
            .arg("--startup-timeout-s")
            .arg(self.exec.startup_timeout.as_secs_f64().to_string());
        if rejoin {
            c.arg("--rejoin");
        }
        if let Some(k) = self.key_file {
            c.arg("--key-file").arg(k);
        }
        c.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::inherit());
    }

    /// Starts the agent of `spec`: a thread over `mem`, else a process reading `spec_path`.
    pub(super) fn spawn(&self, spec: &AgentSpec, spec_path: Option<&Path>, rejoin: bool) -> Result<Handle, LabError> {
        if let WorldTransport::Mem(bus) = self.wt {
            let (bus, spec) = (bus.clone(), spec.clone());
            let opts = self.node_options(rejoin);
            let clock: Arc<dyn Clock> = Arc::clone(&self.exec.clock);
            let body = self.exec.agent_thread;
            let t = std::thread::Builder::new()
                .name(format!("agent-{}", spec.user.0))
                .spawn(move || {
                    let r = body(&spec, &bus, &opts, clock.as_ref());
                    if let Err(e) = &r {
                        eprintln!("coloc-agent {} (thread): error: {e}", spec.user.0);
                    }
                    r
                })
                .map_err(LabError::Thread)?;
            return Ok(Handle::Thread(t));
        }
        let program = self.exec.program.as_ref().ok_or(LabError::Unprepared)?;
        let path = spec_path.ok_or(LabError::Unprepared)?;
        let mut c = program.command();
        self.agent_args(&mut c, path, rejoin);
        let child = c.spawn().map_err(|source| LabError::Spawn {
            program: program.path.clone(),
            source,
        })?;
        Ok(Handle::Process(child))
    }
}
