//! The deployment files, checked with the real tools: `promtool check config`, `kubectl
//! kustomize`, `systemd-analyze verify`, `docker-compose config`; the compose file and the
//! Grafana dashboard against what the daemon exports. The test set-up (scripts/test.sh) installs the tools.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test

use std::path::PathBuf;
use std::process::Command;

fn deploy() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy"))
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e} (scripts/test.sh installs it)"));
    assert!(
        out.status.success(),
        "{cmd:?}:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A YAML file as JSON (PyYAML: the one YAML parser the test set-up can count on).
fn yaml(path: &std::path::Path) -> serde_json::Value {
    let text = run(Command::new("python3").args([
        "-c",
        "import json, sys, yaml; print(json.dumps(list(yaml.safe_load_all(open(sys.argv[1])))))",
        path.to_str().unwrap(),
    ]));
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_prometheus_config_passes_promtool() {
    run(Command::new("promtool").arg("check").arg("config").arg(deploy().join("compose/prometheus.yml")));
}

#[test]
fn the_kubernetes_manifests_render_with_kustomize() {
    let out = run(Command::new("kubectl").arg("kustomize").arg(deploy().join("k8s")));
    for kind in ["kind: StatefulSet", "kind: Deployment", "kind: Service", "kind: ConfigMap", "kind: Namespace"] {
        assert!(out.contains(kind), "{kind} missing");
    }
    assert!(out.contains("prometheus.io/scrape: \"true\""));
    assert!(out.contains("apps.kubernetes.io/pod-index"), "robot ids from the ordinal");
    assert!(out.contains("volumeClaimTemplates"));
    let job = yaml(&deploy().join("k8s/experiment-job.yaml"));
    let spec = &job[0]["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    let n = spec["completions"].as_u64().unwrap();
    let args = spec["template"]["spec"]["containers"][0]["args"][0].as_str().unwrap();
    assert!(args.contains(&format!("/{n}\"")), "the shard count is the completion count: {args}");
}

#[test]
fn the_systemd_unit_verifies() {
    // verify checks that ExecStart exists: point it at the daemon these tests were built with.
    let unit = std::fs::read_to_string(deploy().join("systemd/swarm-reid-daemon.service")).unwrap();
    let daemon = swarm_reid_e2e::daemon();
    let dir = swarm_reid_e2e::scratch("systemd");
    let path = dir.join("swarm-reid-daemon.service");
    std::fs::write(&path, unit.replace("/usr/local/bin/swarm-reid-daemon", daemon.to_str().unwrap())).unwrap();
    let out = Command::new("systemd-analyze").arg("verify").arg(&path).output().unwrap();
    let complaints = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !complaints.contains("swarm-reid-daemon.service"), "{complaints}");
}

#[test]
fn the_compose_swarm_is_consistent() {
    compose_swarm("compose.yaml", "prometheus.yml", "tcp/router:7447", &|name, _| format!("{name}:9464"));
}

/// The podman swarm that `deploy/smoke.sh` starts: the same swarm on the host's loopback, each
/// robot's metrics on a port of its own.
#[test]
fn the_podman_swarm_is_consistent_and_stays_on_loopback() {
    compose_swarm("podman.yaml", "prometheus-host.yml", "tcp/127.0.0.1:7447", &|_, env| {
        env["SWARM_REID_METRICS_LISTEN"].as_str().unwrap().to_string()
    });
    let doc = yaml(&deploy().join("compose/podman.yaml"));
    for (name, s) in doc[0]["services"].as_object().unwrap() {
        assert_eq!(s["network_mode"], "host", "{name}");
        let env = s["environment"].as_object().map(|e| e.values().filter_map(|v| v.as_str()).collect::<Vec<_>>());
        let args: Vec<&str> = s["command"].as_array().into_iter().flatten().filter_map(|v| v.as_str()).collect();
        for text in env.unwrap_or_default().into_iter().chain(args) {
            assert!(!text.contains("0.0.0.0"), "{name} listens beyond loopback: {text}");
        }
    }
}

/// A compose file's robots are 0..N, connect to `connect`, are all driven by the world, and are
/// all scraped by the Prometheus config `prom` (a robot's target from its name and environment).
fn compose_swarm(file: &str, prom: &str, connect: &str, target_of: &dyn Fn(&str, &serde_json::Value) -> String) {
    // Debian's docker-compose validates the file without a container daemon.
    run(Command::new("docker-compose").arg("-f").arg(deploy().join("compose").join(file)).args(["config", "-q"]));
    run(Command::new("promtool").arg("check").arg("config").arg(deploy().join("compose").join(prom)));
    let doc = yaml(&deploy().join("compose").join(file));
    let services = doc[0]["services"].as_object().unwrap();
    let robots: Vec<(&String, &serde_json::Value)> = services.iter().filter(|(k, _)| k.starts_with("robot-")).collect();
    assert!(robots.len() >= 2);
    let mut ids: Vec<u64> = robots
        .iter()
        .map(|(_, s)| s["environment"]["SWARM_REID_ROBOT_ID"].as_str().unwrap().parse().unwrap())
        .collect();
    ids.sort();
    assert_eq!(ids, (0..robots.len() as u64).collect::<Vec<_>>(), "{file}: robot ids 0..N, one per service");
    for (name, s) in &robots {
        assert_eq!(s["environment"]["SWARM_REID_ZENOH__CONNECT"], format!("[\"{connect}\"]"), "{file} {name}");
    }
    let router: Vec<&str> =
        services["router"]["entrypoint"].as_array().unwrap().iter().filter_map(|v| v.as_str()).collect();
    assert_eq!(router.last(), Some(&"router"), "{file}: the router is the daemon in router mode");
    let world = services["world"]["command"].as_array().unwrap();
    let n = world.iter().position(|a| a == "--robots").map(|i| world[i + 1].as_str().unwrap().to_string());
    assert_eq!(n, Some(robots.len().to_string()), "{file}: the world drives every robot service");
    assert!(world.iter().any(|a| a == "--attach"));
    let prom = yaml(&deploy().join("compose").join(prom));
    let mut targets: Vec<String> = prom[0]["scrape_configs"][0]["static_configs"][0]["targets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap().to_string())
        .collect();
    targets.sort();
    let mut want: Vec<String> = robots.iter().map(|(k, s)| target_of(k, &s["environment"])).collect();
    want.sort();
    want.dedup();
    assert_eq!(want.len(), robots.len(), "{file}: one metrics address per robot");
    assert_eq!(targets, want, "{file}: Prometheus scrapes every robot");
}

#[test]
fn the_grafana_dashboard_names_only_exported_metrics() {
    let text = std::fs::read_to_string(deploy().join("grafana/dashboards/swarm-reid.json")).unwrap();
    let dash: serde_json::Value = serde_json::from_str(&text).unwrap();
    use swarm_reid_daemon::metrics::{Metrics, ResultLabel};
    let m = Metrics::new("swarm-reid");
    // Labelled families appear on a page once used: use each once.
    m.message("in", "beacon", "ok", 1);
    m.merged_samples.get_or_create(&ResultLabel { result: "taken" }).inc();
    m.snapshot_writes.get_or_create(&ResultLabel { result: "ok" }).inc();
    let page = m.render_classic();
    // Every family, from its TYPE line (a labelled family has no sample before its first
    // use), with a histogram's series.
    let mut exported = std::collections::BTreeSet::new();
    for line in page.lines().filter_map(|l| l.strip_prefix("# TYPE ")) {
        let (name, kind) = line.split_once(' ').unwrap();
        exported.insert(name.to_string());
        if kind == "histogram" {
            for suffix in ["_bucket", "_sum", "_count"] {
                exported.insert(format!("{name}{suffix}"));
            }
        }
    }
    let mut named = 0;
    for panel in dash["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap();
            let mut rest = expr;
            while let Some(i) = rest.find("swarmreid_") {
                let name: String = rest[i..].chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
                assert!(exported.contains(&name), "{name} (panel {:?}) is not exported", panel["title"]);
                named += 1;
                rest = &rest[i + name.len()..];
            }
        }
    }
    assert!(named >= 10, "{named}");
    for needed in ["swarmreid_gallery_classes", "swarmreid_peers_in_range", "swarmreid_exchange_bytes_total"] {
        assert!(text.contains(needed), "{needed} has no panel");
    }
}
