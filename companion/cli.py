"""The ``companion`` command: parses the arguments and hands each subcommand to the part that does it.

Only the standard library is imported here, so that ``companion run`` can install its stop handlers
before anything slow is loaded (companion.service.stopping). The experiments (``simulate``, ``paper``,
``bench``, ``demo``) may use the bundled SITL; the service and the estimators never import it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from companion import __version__
from companion.config_tables import ConfigError


def _cmd_simulate(args: argparse.Namespace) -> int:
    from companion.experiments.simulate import list_scenarios, simulate

    if args.list:
        return list_scenarios()
    return simulate(args.scenario, args.seed, args.duration, args.json)


def _cmd_paper(args: argparse.Namespace) -> int:
    from companion.experiments import paper

    seeds = 3 if args.quick else args.seeds
    if seeds < 1:
        raise ConfigError("--seeds: must be at least 1")
    if args.duration is not None and args.duration <= 1.0:
        raise ConfigError("--duration: must exceed the 1 s start of the RMSE window")
    duration = args.duration if args.duration is not None else 15.0
    if args.real_vehicle_duration is not None and args.real_vehicle_duration < 30.0:
        raise ConfigError("--real-vehicle-duration: at least 30 s (take-off, then the settling before it is scored)")
    settings = paper.PaperSettings(seeds=seeds, cutoff_hz=args.cutoff, duration_s=duration,
                                   window_s=(1.0, duration), first_seed=args.first_seed,
                                   real_vehicle_duration_s=args.real_vehicle_duration)
    jobs = args.jobs if args.jobs is not None else paper.default_jobs()
    where = f"the Dask cluster at {args.scheduler}" if args.scheduler else f"{jobs} process(es)"
    print(f"companion paper: {seeds} seeds x ({', '.join(settings.estimators)}); stage 1 identification "
          f"then cases 1-3, closed loop; {where}", file=sys.stderr)
    result = paper.run_monte_carlo(settings, jobs=jobs, scheduler=args.scheduler)
    paper.print_tables(result)
    cmd = "companion paper " + " ".join(args.argv)
    print(f"Command: {cmd.strip()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(paper.to_jsonable({**result, "command": cmd.strip()}), fh, indent=1)
        print(f"JSON written to {args.json}")
    return 0


def _cmd_batch(args: argparse.Namespace) -> int:
    try:
        from companion.fleet.engine import print_progress, run_batch
    except ImportError as exc:
        print(f"companion batch: {exc.name} is not installed (pip install \".[fleet]\")", file=sys.stderr)
        return 2
    from companion.fleet.flight import BatchSettings
    from companion.fleet.table import write_report
    from companion.service.config import load_config

    configs = [("", args.config, "--config")] if args.config else []
    for spec in args.vehicle_config:
        vehicle, sep, path = spec.partition("=")
        if not sep or not vehicle:
            print(f"companion batch: --vehicle-config {spec!r}: VEHICLE=FILE", file=sys.stderr)
            return 2
        configs.append((vehicle, path, f"--vehicle-config {spec}"))
    texts = {}
    for vehicle, path, flag in configs:
        try:
            load_config(path)  # refused now, with its reason, rather than on every worker
            texts[vehicle] = Path(path).read_text()
        except (OSError, ConfigError) as exc:
            print(f"companion batch: {flag}: {exc}", file=sys.stderr)
            return 2
    text = texts.pop("", "")
    settings = BatchSettings(config_text=text, review=not args.no_review, vehicle_configs=tuple(texts.items()),
                             calibrate=not args.no_calibrate)
    where = args.scheduler or f"a local cluster of {args.workers} worker process(es)"
    print(f"companion batch: {', '.join(args.logs)} -> {args.out}, on {where}", file=sys.stderr, flush=True)
    try:
        res = run_batch(args.logs, args.out, settings, workers=args.workers, scheduler=args.scheduler,
                        progress=print_progress,
                        announce=lambda url, n: print(f"companion batch: {n} worker(s) up; the Dask dashboard is at "
                                                      f"{url}", file=sys.stderr, flush=True))
    except (FileNotFoundError, OSError) as exc:
        print(f"companion batch: {exc}", file=sys.stderr)
        return 2
    paths = write_report(res.rows, res.failed, args.out)
    for f, err in res.failed:
        print(f"companion batch: FAILED {f}: {err}", file=sys.stderr)
    print(f"{len(res.rows)} flights in the table, {len(res.failed)} failed; {res.skipped} done or failed before "
          f"(not run again); "
          f"{res.seconds:.1f} s; {', '.join(str(p) for p in paths.values())}")
    return 1 if res.failed else 0


def _cmd_kernel(args: argparse.Namespace) -> int:
    from companion.estimation.ukf_kernel_api import KERNEL, cache_dir

    print(f"companion kernel: cache {cache_dir()}; building or loading the filter's compiled kernel ...",
          file=sys.stderr, flush=True)
    KERNEL.load()
    print(f"filter kernel: {KERNEL.describe()}")
    return 0 if KERNEL.function is not None and KERNEL.how != "jit" else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from companion.experiments import bench

    try:
        import filterpy  # noqa: F401

        with_filterpy = True
    except ImportError:
        with_filterpy = False
        print("companion bench: filterpy is not installed (pip install '.[bench]'); timing ours only",
              file=sys.stderr)
    res = bench.run_bench(duration_s=args.duration, with_filterpy=with_filterpy)
    bench.print_bench(res)
    cmd = "companion bench " + " ".join(args.argv)
    print(f"Command: {cmd.strip()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({**res, "command": cmd.strip()}, fh, indent=1)
        print(f"JSON written to {args.json}")
    return 0


def _load_service_config(args):
    from companion.service.config import load_service_config

    return load_service_config(args.config, connect=args.connect, airframe=getattr(args, "airframe", None),
                               estimator=getattr(args, "estimator", None), foxglove=getattr(args, "foxglove", None))


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.service.stopping import StopSignals

    signals = StopSignals().install()  # first: a stop during the imports below is a clean stop
    from companion.link.transport import parse_url
    from companion.service.run import run_service

    cfg, text = _load_service_config(args)
    for url in args.out:
        parse_url(url)
    return run_service(cfg, args.log_dir, tuple(args.out), text, signals)


def _cmd_config(args: argparse.Namespace) -> int:
    from companion.service.config import DEFAULT_CONFIG_TOML, load_config

    if args.print_default:
        print(DEFAULT_CONFIG_TOML, end="")
        return 0
    if args.check:
        cfg = load_config(args.check)
        print(f"{args.check}: valid (link {cfg.link.connect}, estimator {cfg.estimator.name})")
        return 0
    print("companion config: give --print-default or --check FILE", file=sys.stderr)
    return 2


def _cmd_log(args: argparse.Namespace) -> int:
    if args.action == "recover":
        from companion.logs.recovery import recover

        out = recover(args.file, args.out)
        print(f"recovered {out['messages']} messages on {out['channels']} channels into {out['path']}"
              + (f" (stopped at: {out['stopped']})" if out["stopped"] else ""))
        return 0
    from companion.logs.info import print_info

    print_info(args.file)
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from companion.importers import ImportError_, import_log

    try:
        res = import_log(args.log, args.out, progress=True)
    except ImportError_ as exc:
        print(f"companion import: {exc}", file=sys.stderr)
        return 2
    print(res.summary())
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from companion.analysis.replay import replay
    from companion.logs.reader import LogError

    cfg, text = _load_service_config(args)
    try:
        res = replay(args.log, args.out, cfg, text, smooth=args.smooth, foxglove=args.foxglove or "",
                     speed=args.speed)
    except (OSError, LogError) as exc:
        print(f"companion replay: {exc}", file=sys.stderr)
        return 2
    print(f"replayed {res['frames']} frames in {res['elapsed_s']:.1f} s into {res['out']}; "
          f"rejections {res['rejections'] or 'none'}"
          + (f"; {res['smoothed']} smoothed wind estimates on /wind/smoothed" if args.smooth else ""))
    if res["truncated"]:
        print(f"companion replay: the log was never finished, replayed up to its last complete record: "
              f"{res['truncated']}", file=sys.stderr)
    return 0


def _cmd_review(args: argparse.Namespace) -> int:
    from companion.analysis.review import review
    from companion.logs.reader import LogError

    if args.foxglove:
        return _stream_review(args)
    if not args.out:
        print("companion review: give --out DIR (the report), or --foxglove HOST:PORT (a live debrief)",
              file=sys.stderr)
        return 2
    try:
        s = review(args.logs, args.out, args.truth)
    except (ValueError, OSError, LogError) as exc:
        print(f"companion review: {exc}", file=sys.stderr)
        return 2
    w = s["wind"]
    print(f"report: {Path(args.out) / 'report.html'}; figures: {Path(args.out) / 'summary.json'}")
    print(f"  {s['duration_s']:.1f} s; mean wind {w['mean_speed_horizontal_mps']:.2f} m/s from "
          f"{w['mean_direction_from_deg']:.0f} deg; valid {100 * w['valid_share']:.1f}% of the time")
    if "truth" in s:
        print("  RMSE of the streamed WIND_COV, N E D: "
              + " ".join(f"{x:.3f}" for x in s["truth"]["streamed_wind_cov"]["rmse"]) + " m/s")
    return 0


def _stream_review(args: argparse.Namespace) -> int:
    """``companion review --foxglove``: the log's records to Foxglove's panels at the log's pace."""
    from companion.logs.live import LiveView, parse_listen, stream_log, wait_for_client

    try:
        host, port = parse_listen(args.foxglove)
        for path in args.logs:
            Path(path).stat()
    except (ValueError, OSError) as exc:
        print(f"companion review: {exc}", file=sys.stderr)
        return 2
    view = LiveView(host, port)
    try:
        wait_for_client(view, say=lambda text: print(f"companion review: {text}", file=sys.stderr))
        sent = stream_log(args.logs, view, args.speed)
    except KeyboardInterrupt:
        return 0
    finally:
        view.close()
    print(f"companion review: {sent} records streamed")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from numpy.linalg import LinAlgError

    from companion.analysis import calibrate as cal
    from companion.logs.reader import LogError

    cfg, _ = _load_service_config(args)
    if args.reference_wind:
        return _calibrate_reference(args, cfg)
    if args.fleet and args.method != "wind":
        print("companion calibrate: --fleet calibrates in wind (--method wind)", file=sys.stderr)
        return 2
    try:
        if args.fleet:
            from companion.analysis.calibrate_fleet import calibrate_fleet, fleet_report_lines

            fleet = calibrate_fleet(args.logs, cfg.airframe, cfg.estimator.ukf_config().noise, args.attitude,
                                    args.wind_knot_s, cfg.link)
            for line in fleet_report_lines(fleet):
                print(line)
            result, airframe, data = fleet.result, fleet.airframe, fleet.data
            kept = [f.path for f in fleet.kept]
        else:
            result, airframe, data = cal.calibrate(args.logs, cfg.airframe, cfg.estimator.ukf_config().noise,
                                                   attitude=args.attitude, method=args.method,
                                                   knot_s=args.wind_knot_s, link=cfg.link)
            kept = args.logs
    except (ValueError, OSError, LogError, LinAlgError) as exc:
        print(f"companion calibrate: {exc}", file=sys.stderr)
        return 2
    source = ", ".join(Path(p).name for p in kept)
    if args.method == "wind":
        lines = cal.wind_report_lines(result, data)
        text = cal.wind_airframe_toml(airframe, result, source, rpm=data.rpm_k0_n_s2 > 0)
    else:
        lines, text = cal.report_lines(result, data), cal.airframe_toml(airframe, result, source)
    lag = cal.gps_lag_lines(getattr(data, "gps_lag", None), cfg.link)
    lines += lag
    text += "".join(f"# {line.strip()}\n" for line in lag)
    for line in lines + cal.identified_lines(airframe):
        print(line)
    cal.write_airframe(args.out, text)
    print(f"airframe written to {args.out}: fly with `companion run --airframe {args.out}`")
    return 0


def _calibrate_reference(args: argparse.Namespace, cfg) -> int:
    from numpy.linalg import LinAlgError

    from companion.analysis import calibrate_reference as cr
    from companion.analysis.calibrate import write_airframe
    from companion.analysis.reference_wind import ReferenceError_
    from companion.logs.reader import LogError

    if args.fleet:
        print("companion calibrate: --reference-wind calibrates one flight (not --fleet)", file=sys.stderr)
        return 2
    try:
        result, data, notes = cr.calibrate_against_reference(args.logs, cfg.airframe, cfg.link, args.reference_wind,
                                                             cr.parse_window(args.window), args.block_s)
    except (ValueError, OSError, LogError, LinAlgError, ReferenceError_) as exc:
        print(f"companion calibrate: {exc}", file=sys.stderr)
        return 2
    from companion.analysis.calibrate import identified_lines

    for line in cr.reference_report_lines(result, data, notes, args.reference_wind) + identified_lines(result.airframe):
        print(line)
    source = ", ".join(Path(p).name for p in args.logs)
    write_airframe(args.out, cr.reference_airframe_toml(result, source, args.reference_wind))
    print(f"airframe written to {args.out}: fly with `companion run --airframe {args.out}`")
    return 0


def _cmd_setup(args: argparse.Namespace) -> int:
    from companion.service.setup import parameters_of_log, setup_from_parameters, write_setup

    try:
        if args.log:
            autopilot, params = parameters_of_log(args.log)
            source = args.log
        else:
            import asyncio

            from companion.link.parameters import ParameterError, fetch_parameters
            from companion.link.profiles import profile_for

            try:
                _, heartbeat_autopilot, params = asyncio.run(fetch_parameters(args.connect, args.timeout))
            except ParameterError as exc:
                print(f"companion setup: {exc}", file=sys.stderr)
                return 2
            autopilot = profile_for("auto", heartbeat_autopilot).name
            source = args.connect
        result = setup_from_parameters(params, autopilot, mass_kg=args.mass_kg)
    except (ValueError, OSError) as exc:
        print(f"companion setup: {exc}", file=sys.stderr)
        return 2
    print(f"{len(params)} parameters of a {result.autopilot} vehicle from {source}")
    for note in result.notes:
        print(f"  {note}")
    for warning in result.warnings:
        print(f"  change on the vehicle: {warning}")
    write_setup(args.out, result.toml(source))
    print(f"configuration written to {args.out}: `companion config --check {args.out}`, then "
          f"`companion run --config {args.out}`")
    return 0


def _cmd_signing(args: argparse.Namespace) -> int:
    from companion.link import signing

    key = signing.new_key(args.passphrase)
    try:
        signing.write_key(args.out, key)
    except FileExistsError:
        print(f"companion signing: {args.out} exists; not overwritten", file=sys.stderr)
        return 2
    print(f"wrote a {signing.KEY_BYTES}-byte MAVLink signing key to {args.out} (mode 0600)")
    print(f"  service: [link] signing_key_file = \"{Path(args.out).resolve()}\"")
    print("  autopilot: send it with SETUP_SIGNING (docs/reliability.md, Signing); with --passphrase, MAVProxy's")
    print("  `signing setup PASSPHRASE` derives the same key")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from companion.experiments.demo import run_demo

    return run_demo(args.scenario, args.speed, args.out, args.seed, args.duration)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Live 3D wind estimation for multirotors from IMU, GPS and motor outputs.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="fly a SITL scenario with the controller on truth and summarise it")
    sim.add_argument("--scenario", default="case3", help="shipped scenario name or a scenario TOML path")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--duration", type=float, help="override the scenario's duration, s")
    sim.add_argument("--json", metavar="FILE", help="also write the summary as JSON")
    sim.add_argument("--list", action="store_true", help="list the shipped scenarios and exit")
    sim.set_defaults(func=_cmd_simulate)

    pap = sub.add_parser("paper", help="reproduce the paper's experiments and print Tables II-IV beside ours")
    pap.add_argument("--seeds", type=int, default=20, help="Monte Carlo seeds (default 20)")
    pap.add_argument("--quick", action="store_true", help="3 seeds")
    pap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    pap.add_argument("--jobs", type=int, help="processes to spread seeds over (default: CPU count)")
    pap.add_argument("--scheduler", metavar="ADDRESS", help="run the units on this Dask cluster (tcp://HOST:8786; "
                                                            "pip install \".[fleet]\") instead")
    pap.add_argument("--cutoff", type=float, default=1.0,
                     help="Butterworth post-filter cut-off, Hz (default 1)")
    pap.add_argument("--first-seed", type=int, default=0, help=argparse.SUPPRESS)
    pap.add_argument("--duration", type=float, help=argparse.SUPPRESS)  # shortened flights, for tests
    pap.add_argument("--real-vehicle-duration", type=float, help=argparse.SUPPRESS)  # the same, the real vehicle's
    pap.set_defaults(func=_cmd_paper)

    ben = sub.add_parser("bench", help="time one filter step of each estimator, and filterpy's UKF")
    ben.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ben.add_argument("--duration", type=float, default=15.0, help="length of the recorded flight, s")
    ben.set_defaults(func=_cmd_bench)

    bat = sub.add_parser("batch", help="import, replay, review and summarise many flights at once on Dask, "
                                       "into a fleet table and page")
    bat.add_argument("logs", nargs="+", metavar="LOG_OR_DIR",
                     help="service MCAP logs, PX4 ULogs, ArduPilot .bin or .tlog files, or folders of them")
    bat.add_argument("--out", required=True, metavar="DIR", help="where the flights and the fleet report go")
    bat.add_argument("--config", metavar="FILE", help="the service config every flight is replayed with")
    bat.add_argument("--vehicle-config", action="append", default=[], metavar="VEHICLE=FILE",
                     help="the config of one vehicle's flights (a flight's vehicle: the folder its log is in); "
                          "repeatable")
    bat.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    bat.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:8786; "
                                                            "its workers must see the logs and DIR at the same paths")
    bat.add_argument("--no-review", action="store_true", help="no review report per flight (faster)")
    bat.add_argument("--no-calibrate", action="store_true",
                     help="no calibration of each flight on its own (its thrust scale, drag and residual; faster)")
    bat.set_defaults(func=_cmd_batch)

    ker = sub.add_parser("kernel", help="build (once per machine) or load the filter's compiled kernel, and say "
                                        "which runs; exit code 1 where only the JIT or the numpy steps can")
    ker.set_defaults(func=_cmd_kernel)

    run = sub.add_parser("run", help="run the wind service on a MAVLink link (the daemon)")
    run.add_argument("--config", metavar="FILE", help="service TOML (see `companion config --print-default`)")
    run.add_argument("--connect", metavar="URL", help="udpin:, udpout:, tcp:, tcpin: or /dev/ttyX:BAUD")
    run.add_argument("--log-dir", metavar="DIR", help="where MCAP logs go (overrides [logging] dir)")
    run.add_argument("--estimator", default=None, help="estimator name (ukf)")
    run.add_argument("--airframe", metavar="FILE", help="airframe TOML (from `companion calibrate`); overrides "
                                                        "the config's [airframe]")
    run.add_argument("--out", action="append", default=[], metavar="URL",
                     help="also send everything the service sends here (a ground station); repeatable")
    run.add_argument("--foxglove", metavar="HOST:PORT", help="serve the log's channels live over the Foxglove "
                     "WebSocket (overrides [foxglove] listen; 127.0.0.1:8765 for this machine only)")
    run.set_defaults(func=_cmd_run)

    stp = sub.add_parser("setup", help="write the link and motor settings from the autopilot's parameters "
                                       "(read only), and name the vehicle settings to change")
    src = stp.add_mutually_exclusive_group(required=True)
    src.add_argument("--connect", metavar="URL", help="the autopilot's link (as for run)")
    src.add_argument("--log", metavar="FLIGHT.mcap", help="an imported log's parameters (companion import)")
    stp.add_argument("--out", required=True, metavar="FILE", help="the configuration to write (TOML)")
    stp.add_argument("--timeout", type=float, default=60.0, help="seconds to read the parameters in (default 60)")
    stp.add_argument("--mass-kg", type=float, metavar="KG",
                     help="the vehicle's take-off mass: the rotors' full thrust is derived from it and the "
                          "autopilot's hover thrust (MPC_THR_HOVER, MOT_THST_HOVER)")
    stp.set_defaults(func=_cmd_setup)

    cfg = sub.add_parser("config", help="print the default configuration, or check a file")
    cfg.add_argument("--print-default", action="store_true")
    cfg.add_argument("--check", metavar="FILE")
    cfg.set_defaults(func=_cmd_config)

    log = sub.add_parser("log", help="inspect or recover an MCAP log")
    log.add_argument("action", choices=("info", "recover"))
    log.add_argument("file")
    log.add_argument("--out", help="recover: where the repaired file goes (default FILE.recovered.mcap)")
    log.set_defaults(func=_cmd_log)

    imp = sub.add_parser("import", help="a PX4 ULog, ArduPilot DataFlash .bin or MAVLink .tlog into the service's log "
                                        "layout (frames as the autopilot streams them, its wind, its parameters)")
    imp.add_argument("log", metavar="LOG", help="a .ulg, .bin or .tlog file")
    imp.add_argument("--out", required=True, metavar="FLIGHT.mcap")
    imp.set_defaults(func=_cmd_import)

    rep = sub.add_parser("replay", help="re-run the estimator on a log's raw frames, into a new log")
    rep.add_argument("log", metavar="LOG.mcap")
    rep.add_argument("--config", metavar="FILE", help="the service config to replay with")
    rep.add_argument("--estimator", default=None, help="estimator name (ukf)")
    rep.add_argument("--airframe", metavar="FILE", help="airframe TOML; overrides the config's [airframe]")
    rep.add_argument("--out", required=True, metavar="NEW.mcap")
    rep.add_argument("--smooth", action="store_true",
                     help="add the fixed-interval smoothed wind (ukf-smoothed) on /wind/smoothed")
    rep.add_argument("--foxglove", metavar="HOST:PORT", help="serve the replay live over the Foxglove WebSocket, "
                     "from the first client on, at the log's pace (--speed)")
    rep.add_argument("--speed", type=float, default=1.0, help="with --foxglove: times the log's pace (0: as fast "
                     "as it goes; default 1)")
    rep.set_defaults(func=_cmd_replay, connect=None)

    rev = sub.add_parser("review", help="write an HTML report and summary.json from a service log")
    rev.add_argument("logs", nargs="+", metavar="LOG.mcap", help="one flight's log file(s), in order")
    rev.add_argument("--truth", metavar="TRUTH.mcap", help="a SITL truth file: adds errors, RMSE and NEES")
    rev.add_argument("--out", metavar="DIR", help="where the report goes (required unless --foxglove)")
    rev.add_argument("--foxglove", metavar="HOST:PORT", help="stream the log to Foxglove's panels instead, over its "
                     "WebSocket, from the first client on, at the log's pace (--speed)")
    rev.add_argument("--speed", type=float, default=1.0, help="with --foxglove: times the log's pace (0: as fast "
                     "as it goes; default 1)")
    rev.set_defaults(func=_cmd_review)

    cal = sub.add_parser("calibrate", help="identify the drag, the thrust curve and scale and the accelerometer offset "
                                           "from a flight in wind (or Delta1 and Delta2 from a windless one)")
    cal.add_argument("logs", nargs="+", metavar="LOG.mcap", help="one flight's service log file(s), in order; with "
                                                                 "--fleet, many flights of one vehicle")
    cal.add_argument("--fleet", action="store_true",
                     help="one airframe from many flights of one vehicle: each flight fitted on its own first, "
                          "its figures printed, the outliers left out of the joint fit")
    cal.add_argument("--out", default="airframe.toml", metavar="FILE", help="where the airframe TOML goes")
    cal.add_argument("--config", metavar="FILE", help="service config whose [airframe] is the prior")
    cal.add_argument("--airframe", metavar="FILE", help="airframe TOML to use as the prior (overrides --config)")
    cal.add_argument("--attitude", choices=("autopilot", "ins"), default="autopilot",
                     help="attitude for the fit: the autopilot's ATTITUDE_QUATERNION (default, if logged) or the INS's")
    cal.add_argument("--method", choices=("wind", "still-air"), default="wind",
                     help="wind (default): any flight, the wind fitted with the airframe; still-air: a windless "
                          "flight, with Delta1 and Delta2")
    cal.add_argument("--wind-knot-s", type=float, default=30.0, metavar="S",
                     help="the fitted wind may change this often (method wind; default 30 s)")
    cal.add_argument("--reference-wind", metavar="FILE.csv",
                     help="a wind reference beside the flight (a mast, a tower, a handheld anemometer: columns "
                          "t_boot_s, wind_n, wind_e, wind_d, m/s NED velocity of the air): the drag, the thrust and "
                          "the accelerometer offset fitted with the wind known")
    cal.add_argument("--window", metavar="T0:T1",
                     help="with --reference-wind: the part of the flight to calibrate on, seconds of the vehicle clock")
    cal.add_argument("--block-s", type=float, default=10.0, metavar="S",
                     help="with --reference-wind: the block means the fit compares (default 10 s)")
    cal.set_defaults(func=_cmd_calibrate, connect=None)

    sig = sub.add_parser("signing", help="make a MAVLink 2 signing key file")
    sig.add_argument("action", choices=("keygen",))
    sig.add_argument("--out", required=True, metavar="FILE", help="where the key goes (created with mode 0600)")
    sig.add_argument("--passphrase", help="derive the key as SHA-256(passphrase), as MAVProxy does (default: random)")
    sig.set_defaults(func=_cmd_signing)

    demo = sub.add_parser("demo", help="fly the SITL with the service on loopback and compare with truth")
    demo.add_argument("--scenario", default="case3")
    demo.add_argument("--speed", type=float, default=2.0)
    demo.add_argument("--out", default="demo-out", metavar="DIR", help="logs and truth go here")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--duration", type=float, help="vehicle seconds (default: the scenario's)")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv[1:]
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"companion: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
