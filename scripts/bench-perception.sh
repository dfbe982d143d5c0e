#!/usr/bin/env bash
# The perception benchmark of issue 5: the full model set (YOLO11n-pose, OSNet x0_25 with random
# weights; installs torch into models/cache on first use, several GB and minutes), then the
# per-stage breakdown with each model also timed bare in the same run. Not part of the test
# command: it wants the full set and an otherwise idle machine.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 models/fetch.py full >/dev/null
cargo bench --locked -p swarm-reid-daemon --bench perception
