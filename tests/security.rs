//! A secured swarm over loopback: with zenoh user/password authentication a stranger cannot
//! join and its messages never reach a daemon; with the right credentials (and under the
//! deny-by-default access-control policy) the swarm computes what it computes unsecured. The
//! deploy/zenoh configs parse.
//!
//! Encrypted links are tested over QUIC (zenoh's QUIC link is quinn: TLS 1.3 inside), with
//! certificates made here by rcgen: under mutual TLS a stranger without a client certificate, or
//! with one from another CA, cannot join or inject, and one with the swarm CA's can. zenoh's `tls/`
//! link is not used: in zenoh 1.10.2 its reader and writer share one rustls connection through
//! an `UnsafeCell` (eclipse-zenoh/zenoh#2557, open), a data race that killed daemons here (SIGILL
//! in `rustls::Error::clone`, called from `ConnectionCommon::write` on zenoh's `tx-0` thread).

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test
#![allow(clippy::disallowed_methods)] // the stranger's wait is bounded in wall time

use std::path::{Path, PathBuf};
use std::time::Duration;
use swarm_reid_core::Pose;
use swarm_reid_e2e::{http_get, metric, options, scratch, short};
use swarm_reid_proto::keys;
use swarm_reid_sim::fleet::{Fleet, InProcessFleet};
use swarm_reid_sim::fleet::{SocketFleet, SocketOptions};
use swarm_reid_sim::swarm;
use swarm_reid_sim::world::World;

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Run a 2-robot swarm with `opts`; while it is up, a stranger with `stranger` (a JSON5 zenoh
/// config, endpoints added here) tries to join and inject. Returns (stranger's peers, robot 0's
/// count of refused messages, robot 0's count of links refused at the QUIC handshake); asserts
/// the run equals the in-process one.
fn secured_run(opts: SocketOptions, stranger: &str) -> (usize, f64, f64) {
    let cfg = short(2, 120.0);
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let poses: Vec<Pose> = world.robots.iter().map(|r| r.pose).collect();
    let mut fleet = SocketFleet::start(&cfg, &poses, opts).unwrap();
    let url = fleet.metrics_urls()[0].clone();
    // The stranger dials the world and every daemon directly.
    let mut dial = vec![fleet.locator().to_string()];
    dial.extend(fleet.endpoints().iter().cloned());
    let dial = serde_json::to_string(&dial).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let peers = rt.block_on(async {
        let mut zc = zenoh::Config::from_json5(stranger).unwrap();
        zc.insert_json5("mode", r#""peer""#).unwrap();
        // It only dials out (a TLS listener would need a certificate it does not have).
        zc.insert_json5("listen/endpoints", "[]").unwrap();
        zc.insert_json5("connect/endpoints", &dial).unwrap();
        zc.insert_json5("scouting/multicast/enabled", "false").unwrap();
        let s = zenoh::open(zc).await.unwrap();
        tokio::time::sleep(Duration::from_millis(1500)).await;
        // Malformed messages on robot 0's keys: counted if they ever arrived.
        for key in [keys::step(0), keys::exchange(0, 1), keys::beacon(1)] {
            let _ = s.put(key, vec![0xffu8; 16]).await;
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let peers = s.info().peers_zid().await.count();
        s.close().await.unwrap();
        peers
    });
    let mut over_sockets = swarm::drive(&cfg, &mut world, &mut fleet, &mut |_| {});
    let page = http_get(&url).unwrap();
    let galleries = fleet.snapshots();
    let stats = fleet.shutdown();
    assert!(stats.dead.is_empty(), "{stats:?}");
    let mut world = World::new(cfg.world.clone(), cfg.seed);
    let mut local = InProcessFleet::new(&cfg, poses);
    let mut in_process = swarm::drive(&cfg, &mut world, &mut local, &mut |_| {});
    assert_eq!(galleries, local.snapshots());
    over_sockets.wall_secs = 0.0;
    in_process.wall_secs = 0.0;
    assert_eq!(over_sockets, in_process, "the secured swarm works as before");
    (
        peers,
        metric(&page, "swarmreid_exchange_messages_total", "result=\"malformed\""),
        metric(&page, "swarmreid_links_refused_total", ""),
    )
}

/// A zenoh config for user `robot` with `password`, its dictionary written into `dir`.
fn usrpwd(dir: &Path, password: &str) -> String {
    let dict = write(dir, &format!("users-{password}.txt"), &format!("robot:{password}\n"));
    format!(
        r#"{{ transport: {{ auth: {{ usrpwd: {{ user: "robot", password: "{password}", dictionary_file: "{}" }} }} }} }}"#,
        dict.display()
    )
}

/// The swarm's options under user/password authentication, and its zenoh config.
fn swarm_with_password(dir: &Path, run: &str) -> (SocketOptions, String) {
    let conf = usrpwd(dir, "s3cret");
    let file = write(dir, "zenoh.json5", &conf);
    (SocketOptions { zenoh_config: Some(file), ..options(run) }, conf)
}

#[test]
fn a_stranger_with_the_wrong_password_cannot_join_or_inject() {
    let dir = scratch("usrpwd");
    let (opts, _) = swarm_with_password(&dir, "usrpwd-run");
    let wrong = usrpwd(&dir, "guess");
    let (peers, refused, _) = secured_run(opts, &wrong);
    assert_eq!(peers, 0, "the stranger joined");
    assert_eq!(refused, 0.0, "a stranger's message reached a daemon");
}

#[test]
fn a_stranger_with_the_right_password_is_heard_which_is_what_the_test_above_rules_out() {
    // The control: the same injection with the right password does reach robot 0 (and is
    // refused there as malformed), so the test above fails if authentication stops working.
    let dir = scratch("usrpwd-ok");
    let (opts, conf) = swarm_with_password(&dir, "usrpwd-ok-run");
    let (peers, refused, _) = secured_run(opts, &conf);
    assert!(peers >= 1);
    assert!(refused >= 1.0, "{refused}");
}

#[test]
fn under_the_access_control_policy_the_swarm_works_and_other_keys_are_dropped() {
    let policy =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/zenoh/access-control.json5")).unwrap();
    let dir = scratch("acl");
    let file = write(&dir, "zenoh.json5", &policy);
    let opts = SocketOptions { zenoh_config: Some(file.clone()), ..options("acl-run") };
    // The swarm under the policy equals the in-process one (asserted inside).
    let _ = secured_run(opts, "{}");
    // A session under the policy receives swarm/** but not another application's keys.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    rt.block_on(async {
        // A free port, found by binding port 0 and releasing it: another process may take it
        // before zenoh binds it, so a failed open tries another (at most five).
        let mut opened = Err("no port tried".to_string());
        for _ in 0..5 {
            let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
            let mut guarded = zenoh::Config::from_file(&file).unwrap();
            guarded.insert_json5("mode", r#""peer""#).unwrap();
            guarded.insert_json5("listen/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#)).unwrap();
            guarded.insert_json5("scouting/multicast/enabled", "false").unwrap();
            opened = zenoh::open(guarded).await.map(|g| (g, port)).map_err(|e| e.to_string());
            if opened.is_ok() {
                break;
            }
        }
        let (g, port) = opened.unwrap();
        let swarm_sub = g.declare_subscriber("swarm/**").await.unwrap();
        let other_sub = g.declare_subscriber("elsewhere/**").await.unwrap();
        let mut other = zenoh::Config::default();
        other.insert_json5("mode", r#""peer""#).unwrap();
        other.insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#).unwrap();
        other.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#)).unwrap();
        other.insert_json5("scouting/multicast/enabled", "false").unwrap();
        let o = zenoh::open(other).await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        for _ in 0..3 {
            o.put("elsewhere/data", "no").await.unwrap();
            o.put("swarm/9/beacon", "yes").await.unwrap();
        }
        let got = tokio::time::timeout(Duration::from_secs(2), swarm_sub.recv_async()).await;
        assert!(got.is_ok_and(|s| s.is_ok_and(|s| s.key_expr().as_str() == "swarm/9/beacon")));
        let leaked = tokio::time::timeout(Duration::from_millis(500), other_sub.recv_async()).await;
        assert!(leaked.is_err(), "a key outside swarm/** got through: {leaked:?}");
        o.close().await.unwrap();
        g.close().await.unwrap();
    });
}

/// A CA made here, and the PEM files of a certificate it signed for 127.0.0.1.
struct Issued {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
}

fn issue(dir: &Path, name: &str) -> Issued {
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(rcgen::DnType::CommonName, format!("{name} CA"));
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let mut params = rcgen::CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    params.distinguished_name.push(rcgen::DnType::CommonName, format!("{name} robot"));
    let key = rcgen::KeyPair::generate().unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    Issued {
        ca: write(dir, &format!("{name}-ca.pem"), &ca_cert.pem()),
        cert: write(dir, &format!("{name}.pem"), &cert.pem()),
        key: write(dir, &format!("{name}.key"), &key.serialize_pem()),
    }
}

/// deploy/zenoh/mtls.json5's settings, with these files.
fn mtls(trust: &Path, own: &Issued) -> String {
    format!(
        r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}", listen_private_key: "{k}", listen_certificate: "{c}",
            enable_mtls: true, connect_private_key: "{k}", connect_certificate: "{c}", verify_name_on_connect: true }} }} }} }}"#,
        trust.display(),
        k = own.key.display(),
        c = own.cert.display()
    )
}

/// The swarm over QUIC under mutual TLS, with its CA; `stranger` gets the swarm CA's files and
/// writes the stranger's config.
fn quic_run(run: &str, stranger: impl FnOnce(&Path, &Issued) -> String) -> (usize, f64, f64) {
    let dir = scratch(run);
    let swarm_ca = issue(&dir, "swarm");
    let file = write(&dir, "zenoh.json5", &mtls(&swarm_ca.ca, &swarm_ca));
    let opts = SocketOptions { zenoh_config: Some(file), scheme: "quic".into(), ..options(&format!("{run}-run")) };
    let conf = stranger(&dir, &swarm_ca);
    secured_run(opts, &conf)
}

#[test]
fn under_mutual_tls_over_quic_a_stranger_without_a_client_certificate_cannot_join() {
    // It trusts the swarm's CA (so it would accept the robots), but has nothing to show.
    let (peers, refused, links) = quic_run("mtls-none", |_, swarm| {
        format!(r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}" }} }} }} }}"#, swarm.ca.display())
    });
    assert_eq!(peers, 0, "the stranger joined");
    assert_eq!(refused, 0.0, "a stranger's message reached a daemon");
    assert!(links >= 1.0, "robot 0 did not count the refused link: {links}");
}

#[test]
fn under_mutual_tls_over_quic_a_certificate_from_another_ca_cannot_join() {
    let (peers, refused, links) = quic_run("mtls-other", |dir, swarm| mtls(&swarm.ca, &issue(dir, "other")));
    assert_eq!(peers, 0, "the stranger joined");
    assert_eq!(refused, 0.0, "a stranger's message reached a daemon");
    assert!(links >= 1.0, "robot 0 did not count the refused link: {links}");
}

#[test]
fn under_mutual_tls_over_quic_the_swarm_works_and_a_certificate_of_its_ca_is_heard() {
    // The control of the two tests above, and the swarm over QUIC equals the in-process one
    // (asserted inside secured_run).
    let (peers, refused, links) = quic_run("mtls-ok", |_, swarm| mtls(&swarm.ca, swarm));
    assert!(peers >= 1);
    assert!(refused >= 1.0, "{refused}");
    assert_eq!(links, 0.0, "no link of the swarm's own CA is refused");
}

#[test]
fn the_deploy_zenoh_configs_parse() {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/zenoh"));
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if path.extension().is_some_and(|x| x == "json5") {
            zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(n >= 5, "{n} configs");
}
