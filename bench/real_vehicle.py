"""companion paper's real-vehicle row on its own (issue 14, acceptance 2): one calibration flight in wind and
`companion calibrate`, then the SITL real vehicle's flights through the live service, scored against the
truth; the same units as `companion paper`, without the paper's rows.

    python bench/real_vehicle.py [--seeds 20] [--jobs 2]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.experiments import real_vehicle as rv  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    t0 = time.perf_counter()
    airframe, lines = rv.calibrated_airframe()
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        units = list(pool.map(rv.run_unit, range(args.seeds), [airframe] * args.seeds))
    print(f"# {platform.machine()}, Python {platform.python_version()}")
    rv.print_block(rv.pool([u["sums"] for u in units]), args.seeds, print)
    for line in lines:
        print(f"    {line}")
    print(f"Measured in {time.perf_counter() - t0:.0f} s. Command: python bench/real_vehicle.py --seeds {args.seeds} "
          f"--jobs {args.jobs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
