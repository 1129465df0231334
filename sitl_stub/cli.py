"""The ``sitl-stub`` command.

Today it flies scenarios offline (``--list``, ``--scenario``, ``--save``). The MAVLink front end
(``--connect``) is the subject of its own issue and refuses to start until it exists.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from companion.config_tables import ConfigError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sitl-stub", description="Bundled SE(3) quadrotor SITL.")
    parser.add_argument("--list", action="store_true", help="list the shipped scenarios")
    parser.add_argument("--scenario", default="case3", help="shipped scenario name or TOML path")
    parser.add_argument("--config", help="scenario TOML file (same as --scenario PATH)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, help="override the scenario's duration, s")
    parser.add_argument("--save", metavar="FILE.npz", help="fly offline and save truth and sensors")
    parser.add_argument("--connect", metavar="URL", help="MAVLink link (not available yet)")
    args = parser.parse_args(argv)

    from sitl_stub.scenario import load_scenario, shipped_scenarios
    from sitl_stub.simulation import fly

    try:
        if args.list:
            for name in shipped_scenarios():
                print(f"{name:18s} {load_scenario(name).description}")
            return 0
        if args.connect:
            print("sitl-stub: the MAVLink front end is not implemented yet; use --save to fly "
                  "offline", file=sys.stderr)
            return 2
        scenario = load_scenario(args.config or args.scenario)
        if args.duration is not None:
            scenario = scenario.copy(duration_s=args.duration)
        rec = fly(scenario, args.seed)
    except ConfigError as exc:
        print(f"sitl-stub: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.save:
        fields = {k: v for k, v in vars(rec).items() if isinstance(v, np.ndarray)}
        np.savez_compressed(args.save, **fields, dt_s=rec.dt_s, seed=rec.seed)
        print(f"sitl-stub: {scenario.name} flown offline, {len(rec.t_s)} steps, saved to {args.save}")
    else:
        print(f"sitl-stub: {scenario.name} flown offline, {len(rec.t_s)} steps (use --save FILE.npz "
              "to keep the data)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
