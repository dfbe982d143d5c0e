#!/usr/bin/env bash
# The socket-mode benchmark of issue 4: 20-minute runs over real daemons on this machine,
# 4 robots / 25 people (target <= 60 s wall) and 8 robots / 50 people (target <= 120 s), with
# the lockstep step latency and each daemon's peak RSS (target <= 100 MB). Not part of the test
# command: it takes about a minute and a half and wants an otherwise idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p swarm-reid-daemon -p swarm-reid-sim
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
