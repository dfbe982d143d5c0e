#!/usr/bin/env python3
"""Score a tracker's output against the truth with motmetrics (py-motmetrics, the MOTChallenge
metrics): `mot_eval.py GT HYP` with both files in MOTChallenge 2D format
(frame, id, x, y, w, h, conf, -1, -1, -1); prints one JSON object of the CLEAR-MOT and
identity metrics. Matches need IoU >= 0.5, as in MOTChallenge."""

import json
import sys

import numpy as np

# motmetrics 1.4.0, its latest release, still calls np.asfarray, which NumPy 2 removed; the
# same function under its NumPy 2 spelling, so that the test runs on either.
if not hasattr(np, "asfarray"):
    np.asfarray = lambda a, dtype=np.float64: np.asarray(a, dtype=dtype)

import motmetrics as mm  # noqa: E402  (after the shim)


def main() -> None:
    gt_file, hyp_file = sys.argv[1], sys.argv[2]
    gt = mm.io.loadtxt(gt_file, fmt="mot15-2D", min_confidence=1)
    hyp = mm.io.loadtxt(hyp_file, fmt="mot15-2D")
    acc = mm.utils.compare_to_groundtruth(gt, hyp, "iou", distth=0.5)
    metrics = ["idf1", "idp", "idr", "num_switches", "mota", "motp", "num_frames", "num_misses",
               "num_false_positives", "mostly_tracked", "num_unique_objects"]
    summary = mm.metrics.create().compute(acc, metrics=metrics, name="run")
    print(json.dumps({m: float(summary[m].iloc[0]) for m in metrics}))


if __name__ == "__main__":
    main()
