//! The socket mode: N real `swarm-reid-daemon` processes, each its own zenoh peer, behind the
//! same [`Fleet`] trait as the in-process swarm; the world (this process, also a zenoh peer) is
//! the time master.
//!
//! Per step the world publishes each live robot its `Step` (pose, observations, who is live)
//! and waits for every live robot's `Ack`; a robot that does not ack within the time-out, or
//! whose liveliness token disappears, is marked dead and the run goes on without it. Snapshots
//! are fetched with a zenoh query (a dead robot's from its snapshot file). The daemons run the
//! exchange among themselves; see the daemon's `runtime` module for the step protocol.
//!
//! Everything stays on loopback: the world listens on `tcp/127.0.0.1:0` with multicast off, and
//! every daemon gets its own loopback port and dials the world and every robot below it: the
//! harness builds the full mesh itself (see `start`).

use super::{Fleet, Identified, MeetingRecord, RobotStep, close_meetings};
use crate::run_config::{RunConfig, node_config};
use anyhow::Context;
use std::collections::{BTreeMap, BTreeSet};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use swarm_reid_core::Traffic;
use swarm_reid_core::{GallerySnapshot, Pose, RobotId, SimTime};
use swarm_reid_proto::{self as wire, Message, convert, keys};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

/// How the socket mode runs.
#[derive(Clone, Debug)]
pub struct SocketOptions {
    /// The daemon program.
    pub daemon: PathBuf,
    /// Per-robot configs, logs and snapshots go here.
    pub run_dir: PathBuf,
    /// Pace simulated time to the wall clock.
    pub realtime: bool,
    /// The asynchronous swarm (`Some(K)`): the world publishes each step when its time comes on
    /// a clock K times the wall clock and waits for no one; the daemons run free on a clock of
    /// the same rate (`source.kind = "world-async"`). `None`: lockstep.
    pub time_scale: Option<f64>,
    /// A robot silent this long after a step is dead.
    pub ack_timeout: Duration,
    /// Wall-clock period of each daemon's snapshot writes.
    pub snapshot_every_secs: f64,
    /// zenoh's own JSON5 config (TLS, user/password, access control) for the world and every
    /// daemon; the harness still sets mode, endpoints, scouting and gossip.
    pub zenoh_config: Option<PathBuf>,
    /// The link protocol of every endpoint: `tcp`, `tls` or `quic`, always on 127.0.0.1.
    pub scheme: String,
    /// Start a zenoh router (`swarm-reid-daemon router`) and connect the world and every daemon
    /// to it alone, instead of the full mesh of direct links (N routes, not N(N-1)/2 links).
    pub router: bool,
    /// Drive daemons that are already running (a compose or Kubernetes swarm): connect to these
    /// zenoh endpoints (a router) instead of spawning, and wait for robots `0..N` to show up.
    /// Their configs must match the run's (method, dim, gate seed and radio, gallery).
    pub attach: Option<Vec<String>>,
}

impl SocketOptions {
    /// Plain TCP, no zenoh file, 10 s ack time-out, snapshots every 5 s.
    pub fn new(daemon: PathBuf, run_dir: PathBuf) -> SocketOptions {
        SocketOptions {
            daemon,
            run_dir,
            realtime: false,
            time_scale: None,
            router: false,
            ack_timeout: Duration::from_secs(10),
            snapshot_every_secs: 5.0,
            zenoh_config: None,
            scheme: "tcp".into(),
            attach: None,
        }
    }
}

impl SocketOptions {
    /// The daemon next to this program (both are built into the same target folder).
    pub fn default_daemon() -> PathBuf {
        let exe = std::env::current_exe().unwrap_or_default();
        let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
        // Test binaries live one level down, in deps/.
        [dir.join("swarm-reid-daemon"), dir.join("../swarm-reid-daemon")]
            .into_iter()
            .find(|p| p.exists())
            .unwrap_or_else(|| dir.join("swarm-reid-daemon"))
    }
}

/// What the socket mode adds to a run's report (all of it timing or process facts, not
/// deterministic).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SocketStats {
    pub metrics_urls: Vec<String>,
    /// Robots dead at the end of the run.
    pub dead: Vec<u32>,
    /// Robots marked dead that came back within the run, once per return.
    #[serde(default)]
    pub readmitted: Vec<u32>,
    /// Wall time of one lockstep step (publish to the last ack), milliseconds.
    pub step_p50_ms: f64,
    pub step_p99_ms: f64,
    /// Peak resident memory of each daemon (VmHWM), MB.
    pub daemon_peak_rss_mb: Vec<f64>,
    /// People frames of acknowledged steps that never arrived (dropped under congestion), and
    /// frames that did not decode.
    #[serde(default)]
    pub people_frames_missing: u64,
    #[serde(default)]
    pub people_frames_malformed: u64,
    /// The asynchronous swarm's clock rate (`None`: lockstep).
    #[serde(default)]
    pub time_scale: Option<f64>,
    /// Asynchronous swarm: how long after the world sent a step its acknowledgement came, wall
    /// milliseconds, over every robot's acknowledgements: a daemon's lag behind the world.
    #[serde(default)]
    pub ack_lag_p50_ms: f64,
    #[serde(default)]
    pub ack_lag_p99_ms: f64,
    #[serde(default)]
    pub ack_lag_max_ms: f64,
    /// Asynchronous swarm: how late the world itself published its steps against their due
    /// time (simulated time / K on the wall clock), p99, wall ms.
    #[serde(default)]
    pub world_late_p99_ms: f64,
    /// Asynchronous swarm: acknowledgements of the last step still missing when the world stopped
    /// waiting for them.
    #[serde(default)]
    pub unfinished: Vec<u32>,
}

/// What the daemons' people frames said, as they arrive (a zenoh callback fills it).
#[derive(Debug, Default)]
struct PeopleLog {
    frames: BTreeMap<u32, u64>,
    identities: Vec<Identified>,
    malformed: u64,
}

impl PeopleLog {
    fn take(&mut self, bytes: &[u8]) {
        let Ok(Message::People(f)) = wire::decode(bytes) else {
            self.malformed += 1;
            return;
        };
        *self.frames.entry(f.robot).or_default() += 1;
        for p in &f.people {
            if let wire::PersonDecision::Accepted { swarm_id, .. } = p.decision {
                let swarm_id = convert::key_from_wire(swarm_id);
                self.identities.push(Identified { robot: f.robot, observation: p.observation, swarm_id });
            }
        }
    }
}

struct Robot {
    id: u32,
    /// None when attached to a daemon this harness did not start.
    child: Option<Child>,
    metrics_url: String,
    alive: bool,
    traffic: wire::Traffic,
    last_snapshot: Option<GallerySnapshot>,
    peak_rss_mb: f64,
}

/// N daemons over zenoh.
pub struct SocketFleet {
    rt: tokio::runtime::Runtime,
    session: zenoh::Session,
    /// Each robot's step publisher, declared at its first step (a put on a key string matches
    /// the key against zenoh's routing tables every time).
    step_pubs: BTreeMap<u32, zenoh::pubsub::Publisher<'static>>,
    /// The robots' acknowledgements, as they arrive. Unbounded, filled by a callback: zenoh's
    /// receive task never waits for this process. (A bounded queue that filled while the world
    /// was blocked publishing to a daemon, itself blocked publishing its acknowledgement to the
    /// world, deadlocked the asynchronous swarm at K = 80.)
    acks: tokio::sync::mpsc::UnboundedReceiver<zenoh::sample::Sample>,
    _acks: zenoh::pubsub::Subscriber<()>,
    alive: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    _people: zenoh::pubsub::Subscriber<()>,
    people: Arc<Mutex<PeopleLog>>,
    /// Per robot, the steps it acknowledged (each published one people frame first).
    acked: BTreeMap<u32, u64>,
    people_missing: u64,
    readmitted: Vec<u32>,
    robots: Vec<Robot>,
    opts: SocketOptions,
    step: u64,
    open: BTreeMap<(u32, u32), f64>,
    step_ms: Vec<f64>,
    /// Asynchronous swarm: when each step went out, until every live robot has acknowledged it;
    /// the acknowledgements' lag and the world's own lateness.
    due: BTreeMap<u64, (std::time::Instant, BTreeSet<u32>)>,
    lag_ms: Vec<f64>,
    world_late_ms: Vec<f64>,
    unfinished: Vec<u32>,
    started: std::time::Instant,
    dim: usize,
    locator: String,
    endpoints: Vec<String>,
    /// The run's [`super::reach_m`].
    reach: Option<f64>,
    /// The router this harness started (`SocketOptions::router`).
    router: Option<Child>,
}

impl std::fmt::Debug for SocketFleet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SocketFleet").field("robots", &self.robots.len()).field("step", &self.step).finish()
    }
}

/// How one daemon joins the others.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mesh {
    /// Its own endpoint.
    pub listen: String,
    /// The peers it dials besides the seed.
    pub connect: Vec<String>,
    /// Learn the other peers from the seed (zenoh gossip) instead.
    pub gossip: bool,
    /// A zenoh client of the seed (a router), which routes everything: no link of its own.
    pub client: bool,
}

impl Mesh {
    /// Any port, the other peers found through the seed's gossip.
    pub fn gossip(scheme: &str) -> Mesh {
        Mesh { listen: format!("{scheme}/127.0.0.1:0"), connect: Vec::new(), gossip: true, client: false }
    }
}

/// The config file of robot `r` for this run: the run's method, gallery, node, radio gate and
/// seed, and zenoh on loopback with `seed_locator` as the seed peer.
pub fn daemon_config(
    cfg: &RunConfig,
    r: u32,
    seed_locator: &str,
    mesh: &Mesh,
    snapshots: &Path,
    opts: &SocketOptions,
) -> anyhow::Result<String> {
    let mut t = toml::Table::new();
    fn v<T: serde::Serialize>(x: &T) -> anyhow::Result<toml::Value> {
        Ok(toml::Value::try_from(x)?)
    }
    t.insert("robot_id".into(), toml::Value::Integer(i64::from(r)));
    t.insert("method".into(), toml::Value::String(cfg.method.as_str().into()));
    t.insert("dim".into(), toml::Value::Integer(cfg.world.dim as i64));
    t.insert("log".into(), toml::Value::String("warn".into()));
    t.insert("metrics_listen".into(), toml::Value::String("127.0.0.1:0".into()));
    t.insert("snapshot_dir".into(), toml::Value::String(snapshots.display().to_string()));
    t.insert("snapshot_every_secs".into(), toml::Value::Float(opts.snapshot_every_secs));
    t.insert("node".into(), v(&node_config(cfg))?);
    let mut gate = toml::Table::new();
    gate.insert("enabled".into(), toml::Value::Boolean(true));
    gate.insert("seed".into(), toml::Value::Integer(cfg.seed as i64));
    gate.insert("radio".into(), v(&cfg.radio)?);
    t.insert("gate".into(), toml::Value::Table(gate));
    let mut z = toml::Table::new();
    if let Some(file) = &opts.zenoh_config {
        z.insert("config_file".into(), toml::Value::String(file.display().to_string()));
    }
    z.insert("listen".into(), toml::Value::from(vec![mesh.listen.clone()]));
    let mut connect = vec![seed_locator.to_string()];
    connect.extend(mesh.connect.iter().cloned());
    z.insert("connect".into(), toml::Value::from(connect));
    z.insert("multicast".into(), toml::Value::Boolean(false));
    z.insert("gossip".into(), toml::Value::Boolean(mesh.gossip));
    if mesh.client {
        z.insert("mode".into(), toml::Value::String("client".into()));
    }
    t.insert("zenoh".into(), toml::Value::Table(z));
    if let Some(k) = opts.time_scale {
        // Free-running on the world's clock rate, a beacon every world step as in lockstep.
        let mut source = toml::Table::new();
        source.insert("kind".into(), toml::Value::String("world-async".into()));
        source.insert("time_scale".into(), toml::Value::Float(k));
        source.insert("beacon_every_secs".into(), toml::Value::Float(cfg.world.dt_secs));
        t.insert("source".into(), toml::Value::Table(source));
    }
    t.insert("gallery".into(), v(&cfg.gallery)?);
    t.insert("baseline".into(), v(&cfg.baseline)?);
    t.insert("exchange".into(), v(&cfg.exchange)?);
    Ok(toml::to_string(&t)?)
}

/// Start the run's zenoh router on a free loopback port (retried like [`spawn_daemon`]); its
/// process and endpoint.
fn spawn_router(opts: &SocketOptions) -> anyhow::Result<(Child, String)> {
    let log_path = opts.run_dir.join("router.log");
    let mut attempt = 0;
    loop {
        attempt += 1;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let endpoint = format!("{}/127.0.0.1:{port}", opts.scheme);
        let mut cmd = Command::new(&opts.daemon);
        cmd.args(["router", "--listen", &endpoint, "--exit-with-parent", &std::process::id().to_string()]);
        if let Some(file) = &opts.zenoh_config {
            cmd.arg("--set").arg(format!("zenoh.config_file = {:?}", file.display().to_string()));
        }
        let log = std::fs::File::create(&log_path)?;
        let mut child = super::zenoh_threads::for_child(&mut cmd)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start {} router", opts.daemon.display()))?;
        super::cleanup::register(child.id());
        let out = child.stdout.take().context("router stdout")?;
        let mut line = String::new();
        std::io::BufReader::new(out).read_line(&mut line)?;
        if line.contains("\"router\"") {
            return Ok((child, endpoint));
        }
        let _ = child.kill();
        let _ = child.wait();
        super::cleanup::unregister(child.id());
        let said = std::fs::read_to_string(&log_path).unwrap_or_default();
        if attempt < 5 && said.contains("Address already in use") {
            continue;
        }
        anyhow::bail!("the router did not start; see {}", log_path.display());
    }
}

/// Start robot `r`'s daemon, listening on a free loopback port and dialling `below` (the robots
/// before it); its process, its ready line and its endpoint.
///
/// A port found free can be taken before the daemon binds it: by the ephemeral source port of
/// one of the many connections the robots before it open (seen at 64 robots). So the port is
/// picked just before the start, and a start that fails on an address in use is tried again on
/// another port, up to 5 times.
fn spawn_daemon(
    cfg: &RunConfig,
    r: u32,
    seed_locator: &str,
    below: &[String],
    snapshots: &Path,
    opts: &SocketOptions,
) -> anyhow::Result<(Child, wire::contract::Ready, String)> {
    let file = opts.run_dir.join(format!("robot-{r}.toml"));
    let log_path = opts.run_dir.join(format!("robot-{r}.log"));
    let mut attempt = 0;
    loop {
        attempt += 1;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let endpoint = format!("{}/127.0.0.1:{port}", opts.scheme);
        let mesh = Mesh { listen: endpoint.clone(), connect: below.to_vec(), gossip: false, client: opts.router };
        std::fs::write(&file, daemon_config(cfg, r, seed_locator, &mesh, snapshots, opts)?)?;
        let log = std::fs::File::create(&log_path)?;
        let mut child = super::zenoh_threads::for_child(&mut Command::new(&opts.daemon))
            .arg("--config")
            .arg(&file)
            // Stop when this process dies, however it dies (see `cleanup`).
            .arg("--exit-with-parent")
            .arg(std::process::id().to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start {}", opts.daemon.display()))?;
        super::cleanup::register(child.id());
        // The first stdout line says where the daemon is; it comes within seconds.
        let out = child.stdout.take().context("daemon stdout")?;
        let mut line = String::new();
        std::io::BufReader::new(out).read_line(&mut line)?;
        match wire::contract::Ready::from_line(&line) {
            Ok(ready) => return Ok((child, ready, endpoint)),
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                super::cleanup::unregister(child.id());
                let said = std::fs::read_to_string(&log_path).unwrap_or_default();
                if attempt < 5 && said.contains("Address already in use") {
                    eprintln!("robot {r}: port {port} was taken before it started; trying another");
                    continue;
                }
                anyhow::bail!("robot {r} did not start ({e}); see {}", log_path.display());
            }
        }
    }
}

fn peak_rss_mb(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

impl SocketFleet {
    /// Start the world's zenoh peer and the daemons; returns once every robot hears every other.
    #[allow(clippy::disallowed_methods)] // wall-clock timing of the steps is reported, never used
    pub fn start(cfg: &RunConfig, poses: &[Pose], opts: SocketOptions) -> anyhow::Result<SocketFleet> {
        anyhow::ensure!(
            opts.attach.is_some() || opts.daemon.exists(),
            "{}: no daemon program (build it: cargo build --release -p swarm-reid-daemon)",
            opts.daemon.display()
        );
        std::fs::create_dir_all(&opts.run_dir).with_context(|| format!("{}", opts.run_dir.display()))?;
        let snapshots = opts.run_dir.join("snapshots");
        // A run starts fresh: snapshots of an earlier run in this folder would be resumed.
        let _ = std::fs::remove_dir_all(&snapshots);
        // zenoh needs a multi-thread runtime; one worker is enough.
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
        // The daemons need the world's port to connect to. zenoh reports its own locators only
        // through an unstable API that leaves loopback out, so the world picks a free loopback
        // port itself (bound and released here; zenoh binds it a moment later).
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        anyhow::ensure!(
            ["tcp", "tls", "quic"].contains(&opts.scheme.as_str()),
            "scheme {:?}: tcp, tls or quic",
            opts.scheme
        );
        let locator = format!("{}/127.0.0.1:{port}", opts.scheme);
        let spawn = opts.attach.is_none();
        let router = if opts.router && spawn { Some(spawn_router(&opts)?) } else { None };
        let world_connect: Vec<String> = match (&opts.attach, &router) {
            (Some(a), _) => a.clone(),
            (None, Some((_, at))) => vec![at.clone()],
            (None, None) => Vec::new(),
        };
        let people_log = Arc::new(Mutex::new(PeopleLog::default()));
        let (session, acks, alive, people) = rt.block_on(async {
            let mut zc = match &opts.zenoh_config {
                Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
                None => zenoh::Config::default(),
            };
            let listen = format!(r#"["{locator}"]"#);
            let connect = serde_json::to_string(&world_connect)?;
            let mode = if router.is_some() { r#""client""# } else { r#""peer""# };
            for (k, v) in [
                ("mode", mode),
                ("listen/endpoints", listen.as_str()),
                ("connect/endpoints", connect.as_str()),
                ("scouting/multicast/enabled", "false"),
                ("scouting/gossip/enabled", "true"),
                ("scouting/gossip/autoconnect_strategy", wire::contract::ZENOH_AUTOCONNECT),
            ] {
                zc.insert_json5(k, v).map_err(|e| anyhow::anyhow!("zenoh config {k}: {e}"))?;
            }
            let session = zenoh::open(zc).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            let (ack_tx, acks) = tokio::sync::mpsc::unbounded_channel();
            let ack_sub = session
                .declare_subscriber(keys::ACK_ALL)
                .callback(move |s| {
                    let _ = ack_tx.send(s);
                })
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let acks = (acks, ack_sub);
            let alive = session
                .liveliness()
                .declare_subscriber(keys::ALIVE_ALL)
                .history(true)
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let log = people_log.clone();
            let people = session
                .declare_subscriber(keys::PEOPLE_ALL)
                .callback(move |s| {
                    if let Ok(mut log) = log.lock() {
                        log.take(&s.payload().to_bytes());
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            anyhow::Ok((session, acks, alive, people))
        })?;
        // The harness builds the full mesh itself: every daemon gets a port, and robot r dials
        // the world and every robot below r. (Gossip builds it too, but two peers that learn of
        // each other at once both dial, and with zenoh user/password authentication that
        // collision was seen to leave the pair unconnected for good.)
        let mut robots = Vec::new();
        let mut endpoints: Vec<String> = Vec::new();
        for r in (0..poses.len() as u32).filter(|_| !spawn) {
            robots.push(Robot {
                id: r,
                child: None,
                metrics_url: String::new(),
                alive: true,
                traffic: wire::Traffic::default(),
                last_snapshot: None,
                peak_rss_mb: 0.0,
            });
        }
        for r in (0..poses.len() as u32).filter(|_| spawn) {
            let (child, ready, endpoint) = match &router {
                // Behind a router, a daemon dials the router alone.
                Some((_, at)) => spawn_daemon(cfg, r, at, &[], &snapshots, &opts)?,
                None => spawn_daemon(cfg, r, &locator, &endpoints, &snapshots, &opts)?,
            };
            endpoints.push(endpoint);
            robots.push(Robot {
                id: r,
                child: Some(child),
                metrics_url: ready.metrics_url,
                alive: true,
                traffic: wire::Traffic::default(),
                last_snapshot: None,
                peak_rss_mb: 0.0,
            });
        }
        let mut fleet = SocketFleet {
            rt,
            session,
            step_pubs: BTreeMap::new(),
            acks: acks.0,
            _acks: acks.1,
            alive,
            _people: people,
            people: people_log,
            acked: BTreeMap::new(),
            people_missing: 0,
            readmitted: Vec::new(),
            robots,
            opts,
            step: 0,
            open: BTreeMap::new(),
            step_ms: Vec::new(),
            due: BTreeMap::new(),
            lag_ms: Vec::new(),
            world_late_ms: Vec::new(),
            unfinished: Vec::new(),
            started: std::time::Instant::now(),
            dim: cfg.world.dim,
            reach: super::reach_m(cfg),
            router: router.map(|(child, _)| child),
            locator,
            endpoints: if spawn { endpoints } else { Vec::new() },
        };
        fleet.wait_for_mesh(poses)?;
        fleet.started = std::time::Instant::now();
        Ok(fleet)
    }

    /// The world's zenoh endpoint, the seed every daemon connects to.
    pub fn locator(&self) -> &str {
        &self.locator
    }

    /// The daemons' zenoh endpoints, robot by robot (empty when attached).
    pub fn endpoints(&self) -> &[String] {
        &self.endpoints
    }

    pub fn metrics_urls(&self) -> Vec<String> {
        self.robots.iter().map(|r| r.metrics_url.clone()).collect()
    }

    fn live(&self) -> Vec<u32> {
        self.robots.iter().filter(|r| r.alive).map(|r| r.id).collect()
    }

    /// Every token seen, then probe rounds (step 0) until every robot hears every other.
    fn wait_for_mesh(&mut self, poses: &[Pose]) -> anyhow::Result<()> {
        let n = self.robots.len() as u32;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        self.rt.handle().clone().block_on(async {
            let mut seen = BTreeSet::new();
            while seen.len() < n as usize {
                let s = tokio::time::timeout_at(deadline, self.alive.recv_async())
                    .await
                    .map_err(|_| anyhow::anyhow!("daemons not all up after 60 s: {seen:?} of {n}"))?
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                if s.kind() == SampleKind::Put {
                    seen.extend(keys::robot_of(s.key_expr().as_str()));
                }
            }
            // Each daemon only waits for the peers it already sees (their liveliness tokens come
            // with the direct links), so rounds are quick while the mesh forms: wait
            // on the clock, not on a number of rounds, which a loaded machine runs through early.
            let mut last_missed = BTreeMap::new();
            while tokio::time::Instant::now() < deadline {
                let acks =
                    self.exchange_step(0, SimTime(0), poses, &mut BTreeMap::new(), Duration::from_secs(5)).await?;
                let complete = acks.len() == n as usize && acks.values().all(|a| a.peers_missed.is_empty());
                if complete {
                    return Ok(());
                }
                last_missed = acks.into_iter().map(|(r, a)| (r, a.peers_missed)).collect();
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            anyhow::bail!("the robots did not all hear each other within 60 s (robot: peers missed): {last_missed:?}")
        })
    }

    /// Publish step `k` to every live robot and collect the acks (`obs` is consumed).
    async fn exchange_step(
        &mut self,
        k: u64,
        now: SimTime,
        poses: &[Pose],
        obs: &mut BTreeMap<u32, Vec<swarm_reid_core::Observation>>,
        timeout: Duration,
    ) -> anyhow::Result<BTreeMap<u32, wire::Ack>> {
        let live = self.publish_step(k, now, poses, obs).await?;
        let mut waiting: BTreeSet<u32> = live.iter().copied().collect();
        let mut acks = BTreeMap::new();
        let deadline = tokio::time::Instant::now() + timeout;
        while !waiting.is_empty() {
            tokio::select! {
                s = self.acks.recv() => {
                    let s = s.context("the acknowledgement subscriber closed")?;
                    match wire::decode(&s.payload().to_bytes()) {
                        Ok(Message::Ack(a)) if a.step == k && waiting.remove(&a.robot) => {
                            acks.insert(a.robot, a);
                        }
                        Ok(_) => {} // a late ack of an earlier step
                        Err(e) => tracing::warn!(error = %e, "a malformed ack"),
                    }
                }
                s = self.alive.recv_async() => {
                    let s = s.map_err(|e| anyhow::anyhow!("{e}"))?;
                    let Some(r) = keys::robot_of(s.key_expr().as_str()) else { continue };
                    if s.kind() == SampleKind::Delete && waiting.remove(&r) {
                        self.mark_dead(r, "its liveliness token is gone");
                    } else if s.kind() == SampleKind::Put {
                        self.readmit(r);
                    }
                }
                _ = tokio::time::sleep_until(deadline) => {
                    for r in std::mem::take(&mut waiting) {
                        self.mark_dead(r, "no ack within the time-out");
                    }
                }
            }
        }
        Ok(acks)
    }

    /// Publish step `k` to every live robot (`obs` is consumed); the robots it went to. Each
    /// robot's `live` list names the live robots within the run's reach of it (all of them in
    /// the probe, step 0): the peers it beacons to and waits for.
    async fn publish_step(
        &mut self,
        k: u64,
        now: SimTime,
        poses: &[Pose],
        obs: &mut BTreeMap<u32, Vec<swarm_reid_core::Observation>>,
    ) -> anyhow::Result<Vec<u32>> {
        let live = self.live();
        let near = super::neighbours(poses, if k == 0 { None } else { self.reach });
        for &r in &live {
            let observations = obs.remove(&r).unwrap_or_default().iter().map(convert::observation_to_wire).collect();
            let heard: Vec<u32> =
                live.iter().copied().filter(|&p| p == r || near[r as usize].binary_search(&p).is_ok()).collect();
            let msg = Message::Step(wire::Step {
                step: k,
                now_us: now.0,
                pose: convert::pose_to_wire(poses[r as usize]),
                observations,
                live: heard,
            });
            let publisher = match self.step_pubs.entry(r) {
                std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::btree_map::Entry::Vacant(e) => e.insert(
                    self.session
                        .declare_publisher(keys::step(r))
                        .congestion_control(CongestionControl::Block)
                        .await
                        .map_err(|e| anyhow::anyhow!("step publisher of robot {r}: {e}"))?,
                ),
            };
            publisher.put(wire::encode(&msg)).await.map_err(|e| anyhow::anyhow!("step to robot {r}: {e}"))?;
        }
        Ok(live)
    }

    /// A robot marked dead whose liveliness token is back (restarted, or its link healed)
    /// takes part again from the next step, counted in [`SocketStats::readmitted`].
    fn readmit(&mut self, r: u32) {
        if let Some(robot) = self.robots.iter_mut().find(|x| x.id == r && !x.alive) {
            robot.alive = true;
            self.readmitted.push(r);
            eprintln!("robot {r} is back: it takes part again from the next step");
        }
    }

    fn mark_dead(&mut self, r: u32, why: &str) {
        if let Some(robot) = self.robots.iter_mut().find(|x| x.id == r && x.alive) {
            robot.alive = false;
            eprintln!("robot {r} is dead: {why}; the run goes on without it");
        }
        for (_, waiting) in self.due.values_mut() {
            waiting.remove(&r);
        }
        self.due.retain(|_, (_, waiting)| !waiting.is_empty());
    }

    /// A robot's acknowledgement: its steps, traffic and meetings (those ended go to `ended`).
    fn take_ack(&mut self, a: wire::Ack, ended: &mut Vec<MeetingRecord>) {
        let r = a.robot;
        *self.acked.entry(r).or_default() += 1;
        if let Some(robot) = self.robots.iter_mut().find(|x| x.id == r) {
            robot.traffic = a.traffic;
        }
        for ev in a.meetings {
            match ev {
                wire::MeetingEvent::Started { peer, at_us } if r < peer => {
                    self.open.insert((r, peer), SimTime(at_us).as_secs_f64());
                }
                wire::MeetingEvent::Ended { peer, at_us, .. } if r < peer => {
                    if let Some(started) = self.open.remove(&(r, peer)) {
                        ended.push(MeetingRecord { a: r, b: peer, started, ended: SimTime(at_us).as_secs_f64() });
                    }
                }
                _ => {}
            }
        }
    }

    /// Asynchronous swarm: publish step `k` when its time comes (simulated time / K after the
    /// start), taking acknowledgements and liveliness changes as they arrive until then. Waits
    /// for no robot.
    #[allow(clippy::disallowed_methods)] // the wall clock is this mode's time base
    fn step_async(
        &mut self,
        k: u64,
        now: SimTime,
        poses: &[Pose],
        obs: &mut BTreeMap<u32, Vec<swarm_reid_core::Observation>>,
        scale: f64,
    ) -> Vec<MeetingRecord> {
        let due = self.started + Duration::from_secs_f64(now.as_secs_f64() / scale);
        let ended = self.receive_until(due);
        self.world_late_ms.push(std::time::Instant::now().saturating_duration_since(due).as_secs_f64() * 1e3);
        match self.rt.handle().clone().block_on(self.publish_step(k, now, poses, obs)) {
            Ok(live) => {
                // The daemons' lag counts from when the step went out, not from when it was
                // due: a late world is measured on its own.
                self.due.insert(k, (std::time::Instant::now(), live.into_iter().collect()));
            }
            Err(e) => eprintln!("step {k}: {e:#}"),
        }
        ended
    }

    /// Asynchronous swarm: take acknowledgements and liveliness changes as they arrive, until
    /// `deadline` (at least what has already arrived); each acknowledgement's lag behind the
    /// sending of its step is recorded on arrival.
    #[allow(clippy::disallowed_methods)] // the lag is measured on the wall clock
    fn receive_until(&mut self, deadline: std::time::Instant) -> Vec<MeetingRecord> {
        let mut ended = Vec::new();
        let until = tokio::time::Instant::from_std(deadline);
        let rt = self.rt.handle().clone();
        loop {
            enum Got {
                Ack(zenoh::sample::Sample),
                Alive(zenoh::sample::Sample),
                Time,
            }
            let got = rt.block_on(async {
                tokio::select! {
                    biased;
                    s = self.acks.recv() => s.map_or(Got::Time, Got::Ack),
                    s = self.alive.recv_async() => s.map_or(Got::Time, Got::Alive),
                    _ = tokio::time::sleep_until(until) => Got::Time,
                }
            });
            match got {
                Got::Time => return ended,
                Got::Alive(s) => {
                    let Some(r) = keys::robot_of(s.key_expr().as_str()) else { continue };
                    if s.kind() == SampleKind::Delete {
                        self.mark_dead(r, "its liveliness token is gone");
                    } else {
                        self.readmit(r);
                    }
                }
                Got::Ack(s) => match wire::decode(&s.payload().to_bytes()) {
                    Ok(Message::Ack(a)) if a.step > 0 => {
                        if let Some((due, waiting)) = self.due.get_mut(&a.step)
                            && waiting.remove(&a.robot)
                        {
                            self.lag_ms
                                .push(std::time::Instant::now().saturating_duration_since(*due).as_secs_f64() * 1e3);
                            if waiting.is_empty() {
                                self.due.remove(&a.step);
                            }
                        }
                        self.take_ack(a, &mut ended);
                    }
                    Ok(_) => {} // a probe's
                    Err(e) => tracing::warn!(error = %e, "a malformed ack"),
                },
            }
        }
    }

    /// Every robot's snapshot: from the daemon if alive, else its last file on disk. The queries
    /// go out together and the replies are collected after, so that the N round trips overlap
    /// (the asynchronous swarm's world is held up by one, not by N).
    fn fetch_all(&mut self) -> Vec<GallerySnapshot> {
        let pending: Vec<Option<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>>> = self.rt.block_on(async {
            let mut pending = Vec::with_capacity(self.robots.len());
            for robot in &self.robots {
                let query = self.session.get(keys::snapshot(robot.id)).timeout(Duration::from_secs(30));
                pending.push(if robot.alive { query.await.ok() } else { None });
            }
            pending
        });
        pending.into_iter().enumerate().map(|(r, replies)| self.fetched(r, replies)).collect()
    }

    /// Robot `r`'s snapshot from the replies to its query (`None`: it is dead).
    fn fetched(
        &mut self,
        r: usize,
        replies: Option<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>>,
    ) -> GallerySnapshot {
        let robot = &self.robots[r];
        let empty = GallerySnapshot { robot: RobotId(robot.id), dim: self.dim, classes: Vec::new(), pending: 0 };
        let from_disk = || {
            let path = wire::contract::snapshot_path(&self.opts.run_dir.join("snapshots"), robot.id);
            std::fs::read(path).ok().and_then(|b| match wire::decode_snapshot(&b) {
                Ok(Message::Snapshot(s)) => Some(convert::state_from_wire(s).snapshot),
                _ => None,
            })
        };
        let Some(replies) = replies.filter(|_| robot.alive) else {
            return from_disk().or_else(|| robot.last_snapshot.clone()).unwrap_or(empty);
        };
        let got = self.rt.block_on(async {
            let reply = replies.recv_async().await.ok()?;
            let sample = reply.result().ok()?;
            match wire::decode(&sample.payload().to_bytes()) {
                Ok(Message::Snapshot(s)) => Some(convert::state_from_wire(s).snapshot),
                _ => None,
            }
        });
        match got {
            Some(s) => {
                self.robots[r].last_snapshot = Some(s.clone());
                s
            }
            None => {
                eprintln!("robot {} did not answer the snapshot query", self.robots[r].id);
                self.robots[r].last_snapshot.clone().unwrap_or(empty)
            }
        }
    }

    /// Stop every daemon (SIGTERM, then SIGKILL after a grace period) and report.
    pub fn shutdown(&mut self) -> SocketStats {
        for r in &mut self.robots {
            let Some(child) = &r.child else { continue };
            r.peak_rss_mb = peak_rss_mb(child.id()).unwrap_or(0.0);
            if let Some(pid) = rustix::process::Pid::from_raw(child.id() as i32) {
                let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
            }
        }
        for r in &mut self.robots {
            let Some(child) = r.child.as_mut() else { continue };
            let mut waited = Duration::ZERO;
            while waited < Duration::from_secs(10) {
                if let Ok(Some(_)) = child.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
                waited += Duration::from_millis(20);
            }
            if !matches!(child.try_wait(), Ok(Some(_))) {
                let _ = child.kill();
                let _ = child.wait();
            }
            super::cleanup::unregister(child.id());
        }
        if let Some(mut router) = self.router.take() {
            if let Some(pid) = rustix::process::Pid::from_raw(router.id() as i32) {
                let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
            }
            let mut waited = Duration::ZERO;
            while !matches!(router.try_wait(), Ok(Some(_))) && waited < Duration::from_secs(5) {
                std::thread::sleep(Duration::from_millis(20));
                waited += Duration::from_millis(20);
            }
            let _ = router.kill();
            let _ = router.wait();
            super::cleanup::unregister(router.id());
        }
        let sorted = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            v
        };
        let at = |v: &[f64], p: f64| if v.is_empty() { 0.0 } else { v[((v.len() - 1) as f64 * p).round() as usize] };
        let (ms, lag, late) = (sorted(&self.step_ms), sorted(&self.lag_ms), sorted(&self.world_late_ms));
        let pct = |p: f64| at(&ms, p);
        SocketStats {
            metrics_urls: self.metrics_urls(),
            dead: self.robots.iter().filter(|r| !r.alive).map(|r| r.id).collect(),
            readmitted: self.readmitted.clone(),
            step_p50_ms: pct(0.5),
            step_p99_ms: pct(0.99),
            daemon_peak_rss_mb: self.robots.iter().map(|r| r.peak_rss_mb).collect(),
            people_frames_missing: self.people_missing,
            people_frames_malformed: self.people.lock().map_or(0, |l| l.malformed),
            time_scale: self.opts.time_scale,
            ack_lag_p50_ms: at(&lag, 0.5),
            ack_lag_p99_ms: at(&lag, 0.99),
            ack_lag_max_ms: at(&lag, 1.0),
            world_late_p99_ms: at(&late, 0.99),
            unfinished: self.unfinished.clone(),
        }
    }

    /// The pid of robot `r`'s daemon, if this harness started it (for fault tests).
    pub fn pid(&self, r: usize) -> u32 {
        self.robots[r].child.as_ref().map_or(0, Child::id)
    }
}

impl Drop for SocketFleet {
    fn drop(&mut self) {
        // Never leave daemons behind, whatever happened to the run.
        for child in self.robots.iter_mut().filter_map(|r| r.child.as_mut()).chain(self.router.as_mut()) {
            if matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
                let _ = child.wait();
            }
            super::cleanup::unregister(child.id());
        }
    }
}

impl Fleet for SocketFleet {
    #[allow(clippy::disallowed_methods)] // wall-clock timing of the steps is reported, never used
    fn step(&mut self, now: SimTime, steps: Vec<RobotStep>) -> Vec<MeetingRecord> {
        self.step += 1;
        let k = self.step;
        if self.opts.realtime {
            let due = Duration::from_secs_f64(now.as_secs_f64());
            if let Some(wait) = due.checked_sub(self.started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let mut poses = vec![Pose::default(); self.robots.len()];
        let mut obs = BTreeMap::new();
        for s in steps {
            poses[s.robot.0 as usize] = s.pose;
            obs.insert(s.robot.0, s.observations);
        }
        if let Some(scale) = self.opts.time_scale {
            return self.step_async(k, now, &poses, &mut obs, scale);
        }
        let t0 = std::time::Instant::now();
        let timeout = self.opts.ack_timeout;
        let acks = self.rt.handle().clone().block_on(self.exchange_step(k, now, &poses, &mut obs, timeout));
        self.step_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let acks = match acks {
            Ok(a) => a,
            Err(e) => {
                eprintln!("step {k}: {e:#}");
                BTreeMap::new()
            }
        };
        let mut ended = Vec::new();
        for (_, a) in acks {
            self.take_ack(a, &mut ended);
        }
        ended
    }

    fn snapshots(&mut self) -> Vec<GallerySnapshot> {
        self.fetch_all()
    }

    #[allow(clippy::disallowed_methods)] // a bounded wall-clock wait for the last acknowledgements
    fn close(&mut self, now: SimTime) -> Vec<MeetingRecord> {
        let mut ended = Vec::new();
        if self.opts.time_scale.is_some() {
            // The world is done; the daemons finish what they were given (bounded), so that the
            // galleries scored hold every observation, as in lockstep.
            let deadline = std::time::Instant::now() + self.opts.ack_timeout;
            while !self.due.is_empty() && std::time::Instant::now() < deadline {
                ended.extend(self.receive_until((std::time::Instant::now() + Duration::from_millis(20)).min(deadline)));
            }
            let mut unfinished: BTreeSet<u32> = BTreeSet::new();
            for (_, waiting) in self.due.values() {
                unfinished.extend(waiting);
            }
            self.unfinished = unfinished.into_iter().collect();
        }
        ended.extend(close_meetings(&mut self.open, now));
        ended
    }

    #[allow(clippy::disallowed_methods)] // a bounded wall-clock wait for frames in flight
    fn identities(&mut self) -> Vec<Identified> {
        // Each acknowledged step's frame was queued before its ack; it arrives within moments
        // unless zenoh dropped it (people frames yield to the lockstep's messages).
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        loop {
            let (missing, log_done) = {
                let log = self.people.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                let missing: u64 =
                    self.acked.iter().map(|(r, n)| n.saturating_sub(log.frames.get(r).copied().unwrap_or(0))).sum();
                (missing, missing == 0)
            };
            if log_done || std::time::Instant::now() >= deadline {
                self.people_missing = missing;
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut log = self.people.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut v = std::mem::take(&mut log.identities);
        v.sort_unstable();
        v
    }

    fn traffic(&self) -> Traffic {
        let mut t = Traffic::default();
        for r in &self.robots {
            t.add(&r.traffic);
        }
        t
    }
}
