#!/usr/bin/env bash
# The swarm at scale (issue 14, item 1): 8, 16, 32 and 64 daemons on this machine, 60 simulated
# seconds each, in three shapes:
# - the default arena (30 x 20 m, 100 people), every daemon linked to every other (mesh);
# - the same behind a router (the daemons zenoh clients of `swarm-reid-daemon router`);
# - the arena grown with the swarm at the default density (4 robots and 25 people per 30 x 20 m),
#   behind the router: what a bigger swarm covers.
# Wall time (real-time ratio = simulated / wall, start-up included), lockstep step p50 / p99, and
# each daemon's peak RSS. Not part of the test command: about 10 minutes; an idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p swarm-reid-daemon -p swarm-reid-sim
out=${OUT:-target/bench-scale}
mkdir -p "$out"
echo "| robots | shape | wall s (60 s simulated) | real-time ratio | step p50 / p99 ms | daemon RSS MB | meetings |"
echo "|---|---|---|---|---|---|---|"
for n in 8 16 32 64; do
    scale=$(python3 -c "import math; print(math.sqrt($n / 4))")
    printf '[world]\narena_w_m = %s\narena_h_m = %s\n' \
        "$(python3 -c "print(30 * $scale)")" "$(python3 -c "print(20 * $scale)")" > "$out/arena-$n.toml"
    for shape in mesh router density; do
        case $shape in
            mesh) args=(--people 100 --topology mesh) ;;
            router) args=(--people 100 --topology router) ;;
            density) args=(--people $((25 * n / 4)) --topology router --config "$out/arena-$n.toml") ;;
        esac
        ./target/release/swarm-sim run --robots "$n" --duration 60 "${args[@]}" --json 2>/dev/null > "$out/$n-$shape.json"
        python3 - "$n" "$shape" "$out/$n-$shape.json" <<'PY'
import json, sys
n, shape, path = sys.argv[1:]
r = json.load(open(path)); s = r["sockets"]; rss = s["daemon_peak_rss_mb"]
label = {"mesh": "30 x 20 m, 100 people, mesh", "router": "30 x 20 m, 100 people, router",
         "density": "arena grown with the swarm, router"}[shape]
print(f"| {n} | {label} | {r['wall_secs']:.1f} | {r['duration_secs'] / r['wall_secs']:.2f}x "
      f"| {s['step_p50_ms']:.0f} / {s['step_p99_ms']:.0f} | {min(rss):.0f}-{max(rss):.0f} | {r['meetings']} |"
      + (f" dead {s['dead']}" if s['dead'] else ""))
PY
    done
done
