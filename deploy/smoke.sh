#!/usr/bin/env bash
# The container swarm, started for real with podman: router, 4 robot daemons, the world attached
# to them, and Prometheus scraping every daemon; then checked from outside the containers and
# stopped. Outside the test command (it needs root and takes about 3 minutes once the binaries
# are built):
#   sudo deploy/smoke.sh
# What it does:
# 1. installs what it needs: Debian's podman, buildah and runc; podman-compose 1.2.0 from PyPI
#    into target/podman-compose (Debian's 1.0.3 adds a network to host-network services, which
#    podman refuses);
# 2. builds swarm-reid-daemon and swarm-sim (the test build, target/debug) and the images
#    (deploy/podman/image.sh: no registry);
# 3. starts deploy/compose/podman.yaml as project swarm-reid-smoke, with podman's settings in
#    deploy/podman/containers.conf (runc, cgroupfs, host network, no default ulimits);
# 4. waits for the world's run (600 simulated seconds, as fast as the swarm goes) and checks, through
#    Prometheus's HTTP API on 127.0.0.1:9090, that every scrape target is up and
#    swarmreid_gallery_classes is above 0 on every daemon; prints the world's scores;
# 5. stops and removes the project's containers and volumes, whatever happened.
# Exit status 0 only if every check passed.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
project=swarm-reid-smoke
compose_file=deploy/compose/podman.yaml
export CONTAINERS_CONF=$root/deploy/podman/containers.conf
started=$(date +%s)
say() { echo "smoke [$(( $(date +%s) - started ))s]: $*"; }
fail() { say "FAILED: $*"; exit 1; }

[ "$(id -u)" = 0 ] || fail "run as root (rootful podman)"
need=()
for p in podman buildah runc; do command -v "$p" >/dev/null || need+=("$p"); done
if [ ${#need[@]} -gt 0 ]; then
    say "installing ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
compose=$root/target/podman-compose/bin/podman-compose
if [ ! -x "$compose" ]; then
    say "installing podman-compose 1.2.0 into target/podman-compose"
    python3 -m venv target/podman-compose
    target/podman-compose/bin/pip install -q podman-compose==1.2.0
fi
command -v prometheus >/dev/null || {
    say "installing prometheus"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus >/dev/null
}
for port in 7447 9090 9464 9465 9466 9467; do
    if ss -Hltn "sport = :$port" | grep -q .; then fail "port $port on this machine is taken"; fi
done

say "building the binaries (test build)"
cargo build -q -p swarm-reid-daemon -p swarm-reid-sim --bins
say "building the images"
deploy/podman/image.sh target/debug

down() {
    say "stopping the project's containers"
    "$compose" -p "$project" -f "$compose_file" down -v -t 10 >/dev/null 2>&1 || true
}
trap down EXIT
"$compose" -p "$project" -f "$compose_file" down -v -t 5 >/dev/null 2>&1 || true
say "starting router, robots, world and Prometheus"
"$compose" -p "$project" -f "$compose_file" up -d >target/smoke-up.log 2>&1 || { cat target/smoke-up.log; fail "compose up"; }
world=${project}_world_1

say "waiting for the world's run"
code=$(timeout 600 podman wait "$world") || fail "the world did not finish within 600 s"
podman logs "$world" >target/smoke-world.log 2>&1 || true
[ "$code" = 0 ] || { tail -20 target/smoke-world.log; fail "the world exited with $code"; }

# Prometheus scrapes every 5 s: one more scrape after the run, then ask it.
sleep 6
query() { curl -fsS --get "http://127.0.0.1:9090/api/v1/$1" ${2:+--data-urlencode "query=$2"}; }
targets=$(query targets) || fail "Prometheus does not answer"
classes=$(query query swarmreid_gallery_classes) || fail "Prometheus does not answer the query"
python3 - "$targets" "$classes" <<'PY' || fail "a check failed (above)"
import json, sys
targets = json.loads(sys.argv[1])["data"]["activeTargets"]
classes = json.loads(sys.argv[2])["data"]["result"]
ok = True
print("scrape targets:")
for t in sorted(targets, key=lambda t: t["scrapeUrl"]):
    print(f"  {t['scrapeUrl']}: {t['health']}")
    ok &= t["health"] == "up"
if len(targets) != 4:
    print(f"  expected 4 targets, found {len(targets)}"); ok = False
print("swarmreid_gallery_classes:")
for r in sorted(classes, key=lambda r: r["metric"]["instance"]):
    n = float(r["value"][1])
    print(f"  {r['metric']['instance']}: {n:g}")
    ok &= n > 0
if len(classes) != 4:
    print(f"  expected 4 daemons, found {len(classes)}"); ok = False
sys.exit(0 if ok else 1)
PY
say "the world's report:"
grep -v '^{' target/smoke-world.log | tail -25
say "passed"
