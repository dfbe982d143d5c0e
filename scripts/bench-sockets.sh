#!/usr/bin/env bash
# The socket-mode benchmark of issue 4: 20-minute runs over real daemons on this machine,
# 4 robots / 25 people (target <= 60 s wall) and 8 robots / 50 people (target <= 120 s), with
# the lockstep step latency and each daemon's peak RSS (target <= 100 MB). Not part of the test
# command: it takes about a minute and a half and wants an otherwise idle machine.
#
# With BASE_REV (scripts/bench-sockets.sh BASE_REV, issue 12's ratio): the 8 x 50 run at that
# revision and at this tree, one run at a time, interleaved, PAIRS pairs (default 3), medians
# and their ratio. The base's daemon and swarm-sim are built in a git worktree under
# target/bench-base-src (sharing target/ for the dependencies) and copied side by side (a
# socket run starts the daemon found next to swarm-sim) before this tree is rebuilt. About
# 15-25 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
base_rev=${1:-}
root=$(pwd)
ours="-p swarm-reid-sim -p swarm-reid-core -p swarm-reid-proto -p swarm-reid-daemon"
if [ -n "$base_rev" ]; then
    out=$root/target/bench-sockets
    mkdir -p "$out/base" "$out/head"
    src=$root/target/bench-base-src
    if [ ! -d "$src" ]; then git worktree add --detach "$src" "$base_rev" >/dev/null; fi
    git -C "$src" checkout --quiet --detach "$base_rev"
    # The worktree's crates have the same unit names and relative paths as ours: cargo would
    # take one tree's build for the other's, so both are rebuilt from clean.
    cargo clean --release $ours >/dev/null 2>&1
    (cd "$src" && CARGO_TARGET_DIR=$root/target cargo build --release -p swarm-reid-daemon -p swarm-reid-sim >/dev/null 2>&1)
    cp "$root/target/release/swarm-sim" "$root/target/release/swarm-reid-daemon" "$out/base/"
    cargo clean --release $ours >/dev/null 2>&1
fi
cargo build --release --locked -p swarm-reid-daemon -p swarm-reid-sim
if [ -n "$base_rev" ]; then
    cp target/release/swarm-sim target/release/swarm-reid-daemon "$out/head/"
    if cmp -s "$out/base/swarm-reid-daemon" "$out/head/swarm-reid-daemon"; then
        echo "the head's daemon is the base's: not rebuilt" >&2
        exit 1
    fi
    python3 - "$out" "${PAIRS:-3}" <<'PY'
import json, statistics, subprocess, sys
out, pairs = sys.argv[1], int(sys.argv[2])
res = {"base": [], "head": []}
for _ in range(pairs):
    for which in ["base", "head"]:
        p = subprocess.run([f"{out}/{which}/swarm-sim", "run", "--robots", "8", "--people", "50", "--json"],
                           capture_output=True, text=True)
        if p.returncode != 0:
            sys.exit(f"{which}: {p.stderr[-2000:]}")
        r = json.loads(p.stdout)
        rss = r["sockets"]["daemon_peak_rss_mb"]
        res[which].append((r["wall_secs"], min(rss), max(rss)))
        print(f"{which}: {r['wall_secs']:.1f} s, daemons {min(rss):.0f}-{max(rss):.0f} MB", flush=True)
med = {w: statistics.median(x[0] for x in v) for w, v in res.items()}
print(f"8 x 50 over sockets, median of {pairs}: base {med['base']:.1f} s, head {med['head']:.1f} s: "
      f"{med['base'] / med['head']:.2f}x; daemons base {min(x[1] for x in res['base']):.0f}-"
      f"{max(x[2] for x in res['base']):.0f} MB, head {min(x[1] for x in res['head']):.0f}-"
      f"{max(x[2] for x in res['head']):.0f} MB")
PY
    exit 0
fi
for scenario in "4 25 60" "8 50 120"; do
    set -- $scenario
    out=$(./target/release/swarm-sim run --robots "$1" --people "$2" --json 2>/dev/null)
    python3 - "$1" "$2" "$3" "$out" <<'PY'
import json, sys
robots, people, target = sys.argv[1], sys.argv[2], float(sys.argv[3])
r = json.loads(sys.argv[4])
s = r["sockets"]
rss = s["daemon_peak_rss_mb"]
ok = lambda b: "ok" if b else "MISSED"
print(f"{robots} robots / {people} people, {r['duration_secs']:.0f} s simulated: "
      f"{r['wall_secs']:.1f} s wall (target <= {target:.0f} s: {ok(r['wall_secs'] <= target)}); "
      f"step p50 {s['step_p50_ms']:.2f} ms, p99 {s['step_p99_ms']:.2f} ms; "
      f"daemon peak RSS {min(rss):.0f}-{max(rss):.0f} MB (target <= 100: {ok(max(rss) <= 100)}); "
      f"CMC@1 {r['cmc1']:.3f}, mAP {r['map']:.3f}, dead {s['dead']}")
PY
done
