"""`companion bench` of this tree and of an earlier commit, alternately in one run, on this machine.

    python bench/compare_refs.py --ref 66e075e --rounds 5

The earlier commit is checked out in a temporary git worktree and run from there (its own code, the
same Python and libraries). Rounds alternate old, new, old, new, ... so that a load that comes and goes
falls on both; the figure is the median over rounds of each run's step median. Used for issue 13's "step
median within 10% of before" (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("ukf", "paper-ukf", "paper-ekf")


def bench_once(tree: Path, duration_s: float) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as out:
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run([sys.executable, "-m", "companion", "bench", "--duration", f"{duration_s:g}", "--json",
                        out.name], cwd=tree, env=env, check=True, capture_output=True, text=True)
        return json.loads(Path(out.name).read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", required=True, help="the earlier commit (anything git rev-parse takes)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=15.0, help="the recorded flight's length, s")
    args = ap.parse_args()
    sha = subprocess.run(["git", "rev-parse", "--short", args.ref], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(old), sha], cwd=ROOT, check=True)
        try:
            runs: dict[str, list[dict]] = {"old": [], "new": []}
            for r in range(args.rounds):
                for name, tree in (("old", old), ("new", ROOT)):
                    runs[name].append(bench_once(tree, args.duration))
                    print(f"round {r + 1}/{args.rounds} {name}: ukf step median "
                          f"{runs[name][-1]['ukf']['step_us']['median']:.1f} us", file=sys.stderr)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, check=False)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    m = runs["new"][0]["machine"]
    print(f"companion bench, {m['flight']}; {m['arch']}, {m['cores']} cores, Python {m['python']}, numpy "
          f"{m['numpy']}; {args.rounds} rounds alternating, median over rounds of each run's median")
    print(f"  {'estimator':10s} {'old ' + sha:>14s} {'new ' + head + ('+' if dirty else ''):>14s} {'new/old':>8s}")
    for est in ESTIMATORS:
        o = float(np.median([r[est]["step_us"]["median"] for r in runs["old"]]))
        n = float(np.median([r[est]["step_us"]["median"] for r in runs["new"]]))
        print(f"  {est:10s} {o:11.1f} us {n:11.1f} us {n / o:8.3f}")
    print(f"command: python bench/compare_refs.py --ref {args.ref} --rounds {args.rounds} --duration {args.duration:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
