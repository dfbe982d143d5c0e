#!/usr/bin/env bash
# The asynchronous swarm against the lockstep one (issue 14, item 2): the default scenario with
# 8 robots (25 people, 20 minutes, R_c 10 m), over real daemons on this machine.
# 1. Lockstep and --async --time-scale 10, seeds 1-3: strict CMC@1 and strict mAP, paired by
#    seed (the world and the queries are the same for both; only the swarm's timing differs).
# 2. Seed 1 at K = 5, 10, 20, 40, 80, 160: how the difference grows with K, and where the
#    daemons fall behind the clock (a step acknowledged more than one world step, 0.2 s
#    simulated, after it was sent, at p99; or the world itself that late).
# Not part of the test command: about 15 minutes, and it wants an otherwise idle machine (a
# loaded one falls behind sooner). BIN=target/debug uses the test build instead of release.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${BIN:-target/release}
if [ "$bin" = target/release ]; then cargo build --release --locked -p swarm-reid-daemon -p swarm-reid-sim; fi
robots=${ROBOTS:-8}
out=${OUT:-target/async-sweep}
mkdir -p "$out"
run() { # name, extra args...
    local name=$1; shift
    "$bin/swarm-sim" run --robots "$robots" --json "$@" 2>/dev/null > "$out/$name.json"
}
# REPORT_ONLY=1: the tables from the runs already in $out.
if [ -z "${REPORT_ONLY:-}" ]; then
    for seed in 1 2 3; do
        run "lockstep-s$seed" --seed "$seed"
        run "async-k10-s$seed" --seed "$seed" --async --time-scale 10
    done
    for k in 5 20 40 80 160; do
        run "async-k$k-s1" --seed 1 --async --time-scale "$k"
    done
fi
python3 - "$out" <<'PY'
import json, sys, os
out = sys.argv[1]
load = lambda n: json.load(open(os.path.join(out, n + ".json")))
print("| seed | lockstep strict CMC@1 / mAP | async K=10 strict CMC@1 / mAP | difference CMC@1 / mAP |")
print("|---|---|---|---|")
d1, d2 = [], []
for seed in (1, 2, 3):
    a, b = load(f"lockstep-s{seed}"), load(f"async-k10-s{seed}")
    assert a["query_set"] == b["query_set"], "the same queries"
    d1.append(b["strict_cmc1"] - a["strict_cmc1"]); d2.append(b["strict_map"] - a["strict_map"])
    print(f"| {seed} | {a['strict_cmc1']:.3f} / {a['strict_map']:.3f} | {b['strict_cmc1']:.3f} / {b['strict_map']:.3f} "
          f"| {d1[-1]:+.3f} / {d2[-1]:+.3f} |")
print(f"| mean | | | {sum(d1)/3:+.3f} / {sum(d2)/3:+.3f} |")
print()
base = load("lockstep-s1")
step_ms = 200.0  # one world step, simulated
print("| K | wall s | strict CMC@1 / mAP | difference to lockstep | meetings | ack lag p50 / p99 / max, ms wall (x K = simulated) | world late p99, ms wall | daemons behind? |")
print("|---|---|---|---|---|---|---|---|")
print(f"| lockstep | {base['wall_secs']:.1f} | {base['strict_cmc1']:.3f} / {base['strict_map']:.3f} | | {base['meetings']} | | | |")
for k in (5, 10, 20, 40, 80, 160):
    r = load(f"async-k{k}-s1"); s = r["sockets"]
    # Behind: 1 % of the steps acknowledged more than one world step (simulated) after sent.
    behind = s["ack_lag_p99_ms"] * k > step_ms or s["unfinished"]
    print(f"| {k} | {r['wall_secs']:.1f} | {r['strict_cmc1']:.3f} / {r['strict_map']:.3f} "
          f"| {r['strict_cmc1'] - base['strict_cmc1']:+.3f} / {r['strict_map'] - base['strict_map']:+.3f} | {r['meetings']} "
          f"| {s['ack_lag_p50_ms']:.1f} / {s['ack_lag_p99_ms']:.1f} / {s['ack_lag_max_ms']:.1f} | {s['world_late_p99_ms']:.1f} "
          f"| {'yes' if behind else 'no'}{' (dead ' + str(s['dead']) + ')' if s['dead'] else ''} |")
PY
