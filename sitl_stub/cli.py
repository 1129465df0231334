"""The ``sitl-stub`` command: the bundled SITL on a MAVLink link, or offline.

    sitl-stub --connect URL [--scenario NAME | --config FILE] [--seed N] [--duration S] [--speed X]
              [--truth FILE.mcap] [--sysid S] [--fault KIND[:key=value,...]]...

URLs as pymavlink's mavutil spells them (udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT,
tcpin:HOST:PORT), or a serial device /dev/ttyX:BAUD. Without --connect, --save FILE.npz flies the
scenario offline and keeps the truth and sensor arrays.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys

import numpy as np

from companion.config_tables import ConfigError


def parse_fault(text: str):
    """``drop_stream:message=GPS_RAW_INT,start_s=5,duration_s=2`` -> Fault."""
    from sitl_stub.scenario import fault_from_table

    kind, _, rest = text.partition(":")
    table: dict = {"kind": kind}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"--fault {text}: expected key=value, got {item!r}")
        try:
            table[key] = float(value)
        except ValueError:
            table[key] = value
    return fault_from_table(table, f"--fault {text}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sitl-stub", description="Bundled SE(3) quadrotor SITL speaking MAVLink.")
    parser.add_argument("--connect", metavar="URL", help="MAVLink link (udpout:, udpin:, tcp:, tcpin:, /dev/ttyX:BAUD)")
    parser.add_argument("--scenario", default="case3", help="shipped scenario name or TOML path (default case3)")
    parser.add_argument("--config", help="scenario TOML file (same as --scenario PATH)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, help="seconds of vehicle time (default: the scenario's; 0 = forever)")
    parser.add_argument("--speed", type=float, default=1.0, help="vehicle time per wall time (default 1, realtime)")
    parser.add_argument("--truth", metavar="FILE.mcap", help="write ground truth here (never on the link)")
    parser.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                        help="speak as this autopilot does (default px4)")
    parser.add_argument("--outputs", choices=("pwm", "dshot", "dronecan"),
                        help="the motor outputs' encoding, whatever the release's default (px4 main: dshot)")
    parser.add_argument("--esc-telemetry", choices=("on", "off"), default=None,
                        help="the ESCs report their speed (PX4 ESC_STATUS, ArduPilot ESC_TELEMETRY_1_TO_4); "
                             "default: on for px4 main and ardupilot 4.6")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="a parameter of the vehicle's set changed or added (repeatable)")
    parser.add_argument("--firmware", default=None,
                        help="its release: px4 1.14 (default; boot-time GPS, PWM) or main (UTC GPS, DShot); "
                             "ardupilot 4.5 (no HIGHRES_IMU: RAW_IMU) or 4.6 (default)")
    parser.add_argument("--gps-stamp", choices=("sample", "firmware"), default="firmware",
                        help="GPS_RAW_INT's time: as the firmware stamps it (default: PX4 its publish time and "
                             "ArduPilot the fix's arrival, the receiver's latency in it; PX4 main's UTC the "
                             "receiver's time of the fix), or the fix's sample time (the contract)")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND[:k=v,...]",
                        help="inject a fault (drop_stream, gps_fix_loss, reboot, corrupt, duplicate, reorder)")
    parser.add_argument("--list", action="store_true", help="list the shipped scenarios and exit")
    parser.add_argument("--save", metavar="FILE.npz", help="fly offline and save truth and sensor arrays")
    args = parser.parse_args(argv)

    from sitl_stub.scenario import load_scenario, shipped_scenarios

    try:
        if args.list:
            for name in shipped_scenarios():
                print(f"{name:18s} {load_scenario(name).description}")
            return 0
        if not 1 <= args.sysid <= 255:
            raise ConfigError("--sysid: must be 1..255")
        if args.speed <= 0 or not math.isfinite(args.speed):
            raise ConfigError("--speed: must be a positive number")
        scenario = load_scenario(args.config or args.scenario)
        faults = tuple(parse_fault(f) for f in args.fault)
        duration = scenario.duration_s if args.duration is None else (math.inf if args.duration == 0 else args.duration)
        if args.connect:
            return _run_link(args, scenario, faults, duration)
        from sitl_stub.simulation import fly

        rec = fly(scenario.copy(duration_s=duration), args.seed)
    except ConfigError as exc:
        print(f"sitl-stub: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.save:
        fields = {k: v for k, v in vars(rec).items() if isinstance(v, np.ndarray)}
        np.savez_compressed(args.save, **fields, dt_s=rec.dt_s, seed=rec.seed)
        print(f"sitl-stub: {scenario.name} flown offline, {len(rec.t_s)} steps, saved to {args.save}")
    else:
        print(f"sitl-stub: {scenario.name} flown offline, {len(rec.t_s)} steps (--connect URL to fly on a link, "
              "--save FILE.npz to keep the data)")
    return 0


def _run_link(args, scenario, faults, duration) -> int:
    from sitl_stub.mavlink_vehicle import SITL_PROFILES, SitlVehicle, open_link

    try:
        link = open_link(args.connect, args.sysid)
    except Exception as exc:  # pymavlink raises plain Exceptions for bad URLs and busy ports
        print(f"sitl-stub: cannot open {args.connect}: {exc}", file=sys.stderr)
        return 2
    firmware = args.firmware or ("1.14" if args.autopilot == "px4" else "4.6")
    profile = SITL_PROFILES.get((args.autopilot, firmware))
    if profile is None:
        known = ", ".join(f"{a} {f}" for a, f in SITL_PROFILES)
        print(f"sitl-stub: --autopilot {args.autopilot} --firmware {firmware}: not a profile ({known})",
              file=sys.stderr)
        return 2
    from dataclasses import replace

    if args.outputs:
        profile = replace(profile, motor_encoding=args.outputs)
    if args.esc_telemetry:
        profile = replace(profile, esc_telemetry=args.esc_telemetry == "on")
    profile = replace(profile, gps_stamp_arrival=args.gps_stamp == "firmware")
    try:
        overrides = {k: float(v) for k, _, v in (p.partition("=") for p in args.param)}
    except ValueError:
        print(f"sitl-stub: --param NAME=VALUE with a number, got {args.param}", file=sys.stderr)
        return 2
    vehicle = SitlVehicle(scenario, args.seed, link, args.sysid, args.truth, faults, profile, overrides)

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    print(f"sitl-stub: {scenario.name} on {args.connect} as system {args.sysid}, speed {args.speed:g}x"
          + (f", truth to {args.truth}" if args.truth else ""), file=sys.stderr, flush=True)
    try:
        stats = vehicle.run(duration, args.speed)
    except KeyboardInterrupt:
        stats = vehicle.stats
        if vehicle.truth:
            vehicle.truth.close()
    sent = ", ".join(f"{k} {v}" for k, v in sorted(stats.sent.items()))
    print(f"sitl-stub: done; sent {sent}; {stats.late_steps} late steps (max lag {stats.max_lag_s * 1e3:.1f} ms)",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
