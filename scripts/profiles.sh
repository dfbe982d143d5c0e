#!/usr/bin/env bash
# The default profile against the reference profile, in one run (README, "Bootstrapping and
# coverage"): the oracle stream (same-camera matches kept, as the reference's protocol), the
# world without communication (4 robots, 25 people, 20 minutes, seeds 1-3), and a five-minute
# run. Takes about a minute after the build.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p swarm-reid-sim >/dev/null 2>&1
sim=./target/release/swarm-sim
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
printf '[gallery]\nprofile = "reference"\n' > "$dir/reference.toml"
printf '' > "$dir/default.toml"
python3 - "$sim" "$dir" <<'PY'
import json, statistics, subprocess, sys
sim, d = sys.argv[1], sys.argv[2]
def run(args):
    return json.loads(subprocess.run([sim, *args, "--json"], capture_output=True, text=True, check=True).stdout)
keys = ["cmc1", "map", "strict_cmc1", "strict_map", "classes", "purity"]
print("| | profile | CMC@1 | mAP | strict CMC@1 | strict mAP | classes | purity |\n|---|---|---|---|---|---|---|---|")
for profile in ["reference", "default"]:
    r = run(["replay", "--stream", "sim-harness/tests/data/oracle/stream", "--same-camera", "keep",
             "--config", f"{d}/{profile}.toml"])
    print(f"| oracle stream | {profile} | " + " | ".join(f"{r[k]:.3f}" if k != "classes" else str(r[k]) for k in keys) + " |")
for profile in ["reference", "default"]:
    rs = [run(["run", "--inprocess", "--comm", "none", "--seed", str(s), "--config", f"{d}/{profile}.toml"]) for s in (1, 2, 3)]
    m = {k: statistics.mean(r[k] for r in rs) for k in keys}
    print(f"| world, comm none, 3 seeds | {profile} | " + " | ".join(f"{m[k]:.3f}" if k != "classes" else f"{m[k]:.1f}" for k in keys) + " |")
for profile in ["reference", "default"]:
    r = run(["run", "--inprocess", "--comm", "none", "--duration", "300", "--config", f"{d}/{profile}.toml"])
    print(f"| world, 5 minutes, seed 1 | {profile} | " + " | ".join(f"{r[k]:.3f}" if k != "classes" else f"{r[k]:.1f}" for k in keys) + " |")
PY
