#!/usr/bin/env bash
# How far apart a person's classes lie, against different people's (README, "Bootstrapping and
# coverage"): replays the oracle stream with the default profile, dumps the final gallery, and
# measures for every pair of classes the distance of their nearest members (1 - the largest
# cosine between a member of one and a member of the other), split by whether the two classes
# carry the same label (majority identity). A rule that joins classes by distance can join a
# person's classes only if they lie closer than different people's. Needs numpy. Extra
# arguments go to `swarm-sim replay` (e.g. `--config FILE`).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p swarm-reid-sim >/dev/null 2>&1
stream=sim-harness/tests/data/oracle/stream
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
./target/release/swarm-sim replay --stream "$stream" --same-camera keep --dump "$dir" "$@" >/dev/null
python3 - "$stream" "$dir" <<'PY'
import sys
import numpy as np
stream, dump = sys.argv[1], sys.argv[2]
rows = np.load(f"{dump}/final_features.npy").astype(np.float64)
classes = np.load(f"{dump}/final_classes.npy")
ids = np.load(f"{stream}/gallery_ids.npy")[np.load(f"{dump}/final_index.npy")]
rows /= np.linalg.norm(rows, axis=1, keepdims=True)
keys = np.unique(classes)
label = {}
for c in keys:
    values, counts = np.unique(ids[classes == c], return_counts=True)
    label[c] = values[np.argmax(counts)]  # ties: the smallest id, as the evaluation breaks them
same, other = [], []
for i, a in enumerate(keys):
    for b in keys[i + 1:]:
        d = 1.0 - float((rows[classes == a] @ rows[classes == b].T).max())
        (same if label[a] == label[b] else other).append(d)
same, other = np.sort(same), np.sort(other)
print(f"{len(keys)} classes of {len(set(label.values()))} labels")
print(f"same label: {len(same)} pairs, nearest members {same.min():.3f} to {same.max():.3f} apart "
      f"(median {np.median(same):.3f})")
print(f"different labels: {len(other)} pairs, {int((other < same.min()).sum())} of them closer than "
      f"any same-label pair (the closest {other.min():.3f})")
for alpha in (0.10, 0.15, 0.20, 0.25, 0.30):
    print(f"  under {alpha:.2f}: {int((same < alpha).sum())} same-label pairs, "
          f"{int((other < alpha).sum())} different-label pairs")
PY
