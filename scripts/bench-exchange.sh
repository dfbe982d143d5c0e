#!/usr/bin/env bash
# The exchange's cost against a previous revision, side by side in one run (issue 12's targets;
# machines here differ from session to session by 2-3x, so only the ratios mean much):
# - bytes per meeting, strict CMC@1 and strict mAP of 20-minute in-process runs: 4 x 25 and
#   8 x 50, R_c 1.5 and 10 m, seeds 1-3, Swarm-ReID comm both, unlimited link capacity (the
#   base has no capacity limit); two runs at a time;
# - wall seconds and peak RSS of the 20-minute 8 x 50 run (10 m, seed 1), one run at a time,
#   base and head interleaved, median of 3;
# - the cost of scale (head only): 4 x 25 and 8 x 50 in the default 30 x 20 m arena, 16 x 100
#   in a 40 x 40 m arena, wall seconds and peak RSS, one run each.
# Usage: scripts/bench-exchange.sh BASE_REV   (e.g. the main this branch started from)
# HEAD_PRECISION=q4 runs the head with that `--precision` (default: the config's, i8);
# PARTS="bytes" (or any of "bytes speed scale", the default) runs only those parts.
# The base is built in a git worktree under target/bench-base-src, sharing target/ for the
# dependencies; its binary is copied aside before the current tree is built. Not part of the
# test command: it takes 20-40 minutes. Results: target/bench-exchange/{runs.json,summary.md}.
set -euo pipefail
cd "$(dirname "$0")/.."
base_rev=${1:?usage: scripts/bench-exchange.sh BASE_REV}
root=$(pwd)
out=$root/target/bench-exchange
mkdir -p "$out/base" "$out/head"

if [ -z "${SKIP_BUILD:-}" ]; then # SKIP_BUILD=1: reuse the binaries of the last run
    src=$root/target/bench-base-src
    if [ ! -d "$src" ]; then git worktree add --detach "$src" "$base_rev" >/dev/null; fi
    git -C "$src" checkout --quiet --detach "$base_rev"
    cargo clean --release -p swarm-reid-sim -p swarm-reid-core -p swarm-reid-proto >/dev/null 2>&1 # (as below)
    (cd "$src" && CARGO_TARGET_DIR=$root/target cargo build --release -p swarm-reid-sim >/dev/null 2>&1)
    cp "$root/target/release/swarm-sim" "$out/base/swarm-sim"
    # The worktree's crates have the same unit names as ours and their fingerprints name the
    # same relative paths, so cargo would take them for fresh: rebuild our three crates.
    cargo clean --release -p swarm-reid-sim -p swarm-reid-core -p swarm-reid-proto >/dev/null 2>&1
    cargo build --release -p swarm-reid-sim >/dev/null 2>&1
    cp target/release/swarm-sim "$out/head/swarm-sim"
    if cmp -s "$out/base/swarm-sim" "$out/head/swarm-sim"; then echo "the head's swarm-sim is the base's: not rebuilt" >&2; exit 1; fi
fi
printf '[world]\narena_w_m = 40.0\narena_h_m = 40.0\n' >"$out/arena40.toml"

python3 - "$out" "${HEAD_PRECISION:-}" "${PARTS:-bytes speed scale}" <<'PY'
import json, statistics, subprocess, sys, time
from concurrent.futures import ThreadPoolExecutor
out, precision, parts = sys.argv[1], sys.argv[2], sys.argv[3].split()

def run(which, robots, people, radius, seed, extra=()):
    # Peak RSS from the kernel (GNU time's %M, in kB); the base has no --capacity flag (and no
    # capacity limit).
    args = [f"{out}/{which}/swarm-sim", "run", "--inprocess", "--json", "--robots", str(robots),
            "--people", str(people), "--radius", str(radius), "--seed", str(seed), *extra]
    if which == "head":
        args += ["--capacity", "unlimited"] + (["--precision", precision] if precision else [])
    t0 = time.monotonic()
    p = subprocess.run(["/usr/bin/time", "-f", "%M", *args], capture_output=True, text=True)
    wall = time.monotonic() - t0
    if p.returncode != 0:
        sys.exit(f"{which} {args}: {p.stderr}")
    r = json.loads(p.stdout)
    return {"which": which, "robots": robots, "people": people, "radius": radius, "seed": seed,
            "strict_cmc1": r["strict_cmc1"], "strict_map": r["strict_map"], "cmc1": r["cmc1"], "map": r["map"],
            "bytes_per_meeting": r["bytes_per_meeting"], "bytes_total": r["bytes_total"],
            "meetings": r["meetings"], "wall": wall, "rss_mb": int(p.stderr.strip().splitlines()[-1]) / 1024}

jobs = [(w, ro, pe, ra, s) for (ro, pe) in [(4, 25), (8, 50)] for ra in [1.5, 10] for s in [1, 2, 3]
        for w in ["base", "head"]]
grid, speed, scale = [], [], []
if "bytes" in parts:
    with ThreadPoolExecutor(2) as ex:
        grid = list(ex.map(lambda j: run(*j), jobs))
if "speed" in parts:
    for _ in range(3):
        for w in ["base", "head"]:
            speed.append(run(w, 8, 50, 10, 1))
if "scale" in parts:
    scale = [run("head", 4, 25, 10, 1), run("head", 8, 50, 10, 1),
             run("head", 16, 100, 10, 1, ("--config", f"{out}/arena40.toml"))]
json.dump({"grid": grid, "speed": speed, "scale": scale}, open(f"{out}/runs.json", "w"), indent=1)

lines = [f"head precision: {precision or 'default'}"]
if grid:
    lines += ["", "| scenario | R_c | bytes/meeting base | head | ratio | strict CMC@1 base / head | strict mAP base / head |",
              "|---|---|---|---|---|---|---|"]
for (ro, pe) in ([(4, 25), (8, 50)] if grid else []):
    for ra in [1.5, 10]:
        sel = lambda w: [g for g in grid if g["which"] == w and g["robots"] == ro and g["radius"] == ra]
        m = lambda w, k: statistics.mean(g[k] for g in sel(w))
        lines.append(f"| {ro} x {pe} | {ra} m | {m('base','bytes_per_meeting'):.0f} | {m('head','bytes_per_meeting'):.0f} | "
                     f"1/{m('base','bytes_per_meeting') / max(m('head','bytes_per_meeting'), 1):.1f} | "
                     f"{m('base','strict_cmc1'):.3f} / {m('head','strict_cmc1'):.3f} | {m('base','strict_map'):.3f} / {m('head','strict_map'):.3f} |")
med = lambda w, k: statistics.median(s[k] for s in speed if s["which"] == w)
if speed:
    lines += ["", f"8 x 50, 20 min, 10 m, seed 1 (median of 3): base {med('base','wall'):.1f} s / {med('base','rss_mb'):.0f} MiB, "
              f"head {med('head','wall'):.1f} s / {med('head','rss_mb'):.0f} MiB: {med('base','wall') / med('head','wall'):.2f}x faster"]
if scale:
    lines += ["", "| scale (head) | wall s | peak RSS MiB | bytes/meeting |", "|---|---|---|---|"]
for s, name in zip(scale, ["4 x 25", "8 x 50", "16 x 100 (40 x 40 m)"]):
    lines.append(f"| {name} | {s['wall']:.1f} | {s['rss_mb']:.0f} | {s['bytes_per_meeting']:.0f} |")
text = "\n".join(lines) + "\n"
open(f"{out}/summary.md", "w").write(text)
print(text)
PY
