#!/usr/bin/env bash
# The core's speed against a previous revision, measured side by side in one run (machines
# here differ from session to session by 2-3x, so only the ratios mean much):
# - `swarm-sim replay` samples/s on the --demo stream and on the oracle stream
#   (sim-harness/tests/data/oracle/stream), median of 15 runs each, interleaved (a run is
#   a second or less, and the same binary's runs here vary by up to 1.5x);
# - criterion's gallery/observe_* and merge/* medians (core/benches/core.rs);
# - the 20-minute in-process run of 8 robots and 50 people (comm both, 10 m), wall seconds,
#   median of 3.
# Usage: scripts/bench-core.sh BASE_REV   (e.g. the main this branch started from)
# The base is built in a git worktree under target/bench-base-src, sharing target/ for the
# dependencies; its binaries are copied aside before the current tree is built. Not part of
# the test command: it takes 10-20 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
base_rev=${1:?usage: scripts/bench-core.sh BASE_REV}
root=$(pwd)
out=$root/target/bench-core
mkdir -p "$out/base" "$out/head"

bench_exe() { # the criterion binary cargo built last
    cargo bench -p swarm-reid-core --bench core --no-run --message-format=json 2>/dev/null |
        python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("target", {}).get("name") == "core" and m.get("executable"):
        print(m["executable"])'
}

src=$root/target/bench-base-src
if [ ! -d "$src" ]; then git worktree add --detach "$src" "$base_rev" >/dev/null; fi
git -C "$src" checkout --quiet --detach "$base_rev"
cargo clean --release -p swarm-reid-sim -p swarm-reid-core -p swarm-reid-proto >/dev/null 2>&1 # (as below)
(cd "$src" && CARGO_TARGET_DIR=$root/target cargo build --release -p swarm-reid-sim >/dev/null 2>&1)
cp "$root/target/release/swarm-sim" "$out/base/swarm-sim"
(cd "$src" && CARGO_TARGET_DIR=$root/target bench_exe | tail -1 | xargs -I{} cp {} "$out/base/core-bench")
# The worktree's crates have the same unit names as ours and their fingerprints name the same
# relative paths, so cargo would take the base's build for ours (a "head" that was the base):
# rebuild our crates.
cargo clean --release -p swarm-reid-sim -p swarm-reid-core -p swarm-reid-proto >/dev/null 2>&1
cargo build --release -p swarm-reid-sim >/dev/null 2>&1
cp target/release/swarm-sim "$out/head/swarm-sim"
if cmp -s "$out/base/swarm-sim" "$out/head/swarm-sim"; then echo "the head's swarm-sim is the base's: not rebuilt" >&2; exit 1; fi
bench_exe | tail -1 | xargs -I{} cp {} "$out/head/core-bench"

stream=sim-harness/tests/data/oracle/stream
python3 - "$out" "$stream" <<'PY'
import json, re, statistics, subprocess, sys
out, stream = sys.argv[1], sys.argv[2]
def sps(which, args):
    r = subprocess.run([f"{out}/{which}/swarm-sim", "replay", "--json", *args], capture_output=True, text=True, check=True)
    return json.loads(r.stdout)["samples_per_sec"]
def wall(which):
    r = subprocess.run([f"{out}/{which}/swarm-sim", "run", "--inprocess", "--robots", "8", "--people", "50", "--json"],
                       capture_output=True, text=True, check=True)
    return json.loads(r.stdout)["wall_secs"]
def criterion(which):
    r = subprocess.run([f"{out}/{which}/core-bench", "--bench", "--warm-up-time", "2", "--measurement-time", "5",
                        "gallery/observe|merge/offer"], capture_output=True, text=True)
    res, name = {}, None
    for line in (r.stdout + r.stderr).splitlines():
        m = re.match(r"^(gallery/\S+|merge/\S+)\s*$", line.strip()) or re.match(r"^(gallery/\S+|merge/\S+)\s+time:", line.strip())
        if m:
            name = m.group(1)
        t = re.search(r"time:\s+\[\S+ \S+ (\S+) (\S+)", line)
        if t and name:
            v, unit = float(t.group(1)), t.group(2)
            res[name] = v * {"ns": 1e-3, "µs": 1.0, "us": 1.0, "ms": 1e3, "s": 1e6}[unit]
            name = None
    return res
rows = []
for label, args in [("replay --demo (samples/s)", ["--demo"]), ("replay oracle stream (samples/s)", ["--stream", stream])]:
    b, h = [], []
    for _ in range(15):
        b.append(sps("base", args)); h.append(sps("head", args))
    rows.append((label, statistics.median(b), statistics.median(h), statistics.median(h) / statistics.median(b)))
cb, ch = criterion("base"), criterion("head")
for k in sorted(set(cb) & set(ch)):
    rows.append((f"{k} (us)", cb[k], ch[k], cb[k] / ch[k]))
b, h = [], []
for _ in range(3):
    b.append(wall("base")); h.append(wall("head"))
rows.append(("run --inprocess 8 robots x 50 people, 20 min (wall s)", statistics.median(b), statistics.median(h),
             statistics.median(b) / statistics.median(h)))
print("| what | base | head | speed-up |\n|---|---|---|---|")
for label, b, h, r in rows:
    print(f"| {label} | {b:,.1f} | {h:,.1f} | {r:.2f}x |")
PY
