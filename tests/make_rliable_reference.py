"""Writes tests/data/rliable_poi.json: rliable's probability of improvement P(X > Y) (Agarwal et
al. 2021) and its stratified-bootstrap 95 % interval on made-up scores, the figures lffds's report
must reproduce.

rliable is not a dependency of lffds; to remake the data (from the repository root, a few seconds):

    pip install rliable "pandas<3"         # by hand; never in requirements.txt (arch 7.2 fails to
import beside pandas 3)
    python tests/make_rliable_reference.py

Each case: the runs' final scores of agents X and Y on one task (ties, unequal run counts, equal
samples, one agent above the other in every run), rliable's `metrics.probability_of_improvement` of
them, and the percentile interval of `library.get_interval_estimates` with X's and Y's runs
resampled independently (`StratifiedIndependentBootstrap`), REPS resamples from
`numpy.random.RandomState(0)`.
"""
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REPS = 50_000
CASES = {
    "four runs each": ([4.84, 5.96, 4.43, 2.73], [3.07, 3.25, 2.68, 2.95]),
    "overlapping": ([61.74, 47.90, 65.74, 38.03], [31.92, 17.43, 46.01, 37.60]),
    "ties": ([1.0, 2.0, 2.0, 3.0], [2.0, 2.0, 1.0, 4.0]),
    "five against three": ([0.3, 0.9, 0.5, 0.7, 0.1], [0.4, 0.6, 0.2]),
    "equal samples": ([1.5, 2.5, 3.5], [1.5, 2.5, 3.5]),
    "always above": ([10.0, 11.0, 12.0, 13.0], [1.0, 2.0, 3.0, 4.0]),
    "ten runs each": (list(np.round(np.random.default_rng(1).normal(1.0, 1.0, 10), 3)),
                      list(np.round(np.random.default_rng(2).normal(0.5, 1.0, 10), 3))),
}


def main():
    import rliable
    from rliable import library, metrics

    version = rliable.__version__ if hasattr(rliable, "__version__") else "1.2.0"
    out = {"rliable_version": version, "reps": REPS, "confidence": 0.95, "cases": {}}
    for name, (x, y) in CASES.items():
        scores = (np.array(x)[:, None], np.array(y)[:, None])  # (runs, one task)
        points, intervals = library.get_interval_estimates(
            {name: scores}, metrics.probability_of_improvement, reps=REPS,
            confidence_interval_size=0.95, random_state=np.random.RandomState(0))
        out["cases"][name] = {"x": x, "y": y, "point": float(points[name]),
                              "interval": [float(v) for v in np.ravel(intervals[name])]}
        print(f"{name}: P(X > Y) = {float(points[name]):.4f}, "
              f"95 % interval {np.ravel(intervals[name])}")
    path = ROOT / "tests" / "data" / "rliable_poi.json"
    path.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
