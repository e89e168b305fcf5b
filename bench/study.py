"""The fixed-time Monte Carlo at full size: 1000 initial poses, 30 s, 100 Hz, three controllers.

Times ``adp_service.study.run_fixed_time`` (the batch control step over all
samples, chunks over both cores) and, as the in-run baseline, the scalar
``simulate_sampled`` loop on a subset of the same samples, extrapolated to
1000.  Prints median and spread over ``--repeat`` runs, the ratio, and the
target (under 30 s).

    python bench/study.py [--repeat 3] [--samples 1000] [--check]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import warnings

from adp_service.core import LAW_NAMES, Limits, get_scenario, make_law, simulate_sampled
from adp_service.study import run_fixed_time, sample_initial_poses


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--baseline-samples", type=int, default=20)
    ap.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    sc = get_scenario("paper-exp")
    times = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        run_fixed_time(sc, a.samples, 1.0, math.pi / 2, "sampled", 100.0, True, 0, 30.0, LAW_NAMES)
        times.append(time.perf_counter() - t0)
    x0 = sample_initial_poses(sc, a.baseline_samples, 1.0, math.pi / 2, 0)
    t0 = time.perf_counter()
    for name in LAW_NAMES:
        law = make_law(name, sc.adp, sc.bc)
        for p in x0:
            simulate_sampled(
                law, sc.make_reference(), p, 30.0, 100.0, R=sc.adp.R, Q=sc.adp.Q, limits=Limits()
            )
    scalar = (time.perf_counter() - t0) * a.samples / a.baseline_samples
    med = statistics.median(times)
    ok = med < 30.0
    print(
        f"fixed-time study, paper-exp, {a.samples} initial poses x 3 controllers, "
        "30 s at 100 Hz, saturated"
    )
    print(
        f"  batch (run_fixed_time)   median {med:6.2f} s   "
        f"range {min(times):.2f}-{max(times):.2f} s over {a.repeat} runs"
    )
    print(
        f"  scalar loop (baseline)   {scalar:6.2f} s   "
        f"(measured on {a.baseline_samples} samples, scaled)"
    )
    print(f"  scalar / batch           x{scalar / med:.1f}")
    print(f"  {'PASS' if ok else 'MISS'}  under 30 s")
    return 1 if a.check and not ok else 0


if __name__ == "__main__":
    sys.exit(main())
