"""Which range filter serves best on the LIDAR-Lite v3's noise: RMS error per filter.

Ten samples per step (Açıkel & Gökçen), the emulator's noise model (σ 1.25 cm below 5 m, 5 cm
beyond) plus occasional wild returns (multipath, edges), over ranges from 0.5 to 12 m.
Prints JSON and a table; the default filter in robot/config.py is the one this favours.

    .venv/bin/python bench/filters.py [--steps N] [--outliers P]
"""

from __future__ import annotations

import argparse
import json
import random

from drivers.emulated.lidar_lite import lidar_noise_sd_m
from services.filters import SEED001_ALPHA, FilterName, make_filter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--outliers", type=float, default=0.01, help="share of wild returns")
    args = parser.parse_args()
    rng = random.Random(1)
    names: tuple[FilterName, ...] = ("median", "mean", "ema", "kalman")
    filters = {name: make_filter(name, window=args.samples, alpha=SEED001_ALPHA) for name in names}
    squared = dict.fromkeys(names, 0.0)
    worst = dict.fromkeys(names, 0.0)
    single = 0.0
    for _ in range(args.steps):
        truth = rng.uniform(0.5, 12.0)
        samples = []
        for _ in range(args.samples):
            value = truth + rng.gauss(0.0, lidar_noise_sd_m(truth))
            if rng.random() < args.outliers:
                value = truth * rng.uniform(0.3, 1.7)
            samples.append(value)
        single += (samples[-1] - truth) ** 2
        for name, f in filters.items():
            error = f.estimate(samples) - truth
            squared[name] += error * error
            worst[name] = max(worst[name], abs(error))
    rms = {name: (total / args.steps) ** 0.5 for name, total in squared.items()}
    result = {
        "steps": args.steps,
        "samples_per_step": args.samples,
        "outlier_share": args.outliers,
        "single_reading_rms_m": round((single / args.steps) ** 0.5, 5),
        "rms_m": {k: round(v, 5) for k, v in rms.items()},
        "worst_m": {k: round(v, 4) for k, v in worst.items()},
        "best": min(rms, key=lambda k: rms[k]),
    }
    print(json.dumps(result, indent=2))
    print(f"\n{'filter':<8} {'RMS cm':>8} {'worst cm':>9}")
    print(f"{'single':<8} {result['single_reading_rms_m'] * 100:8.2f}")
    for name in names:
        print(f"{name:<8} {rms[name] * 100:8.2f} {worst[name] * 100:9.1f}")


if __name__ == "__main__":
    main()
