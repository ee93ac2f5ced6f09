"""The simulator service: the sensor stream of one seeded scenario world.

It builds ``gravnav.scenario.world.build_world(config, seed)`` (truth field, INS,
gravimeter: ALGORITHM.md §2), answers ``gravnav/<run>/run_info`` with the run
description (the resolved config travels in it, so the other services need only
the run id), declares its liveliness token once ready, waits for ``start`` on the
control key (or starts at once with ``--autostart``), and publishes per raw epoch
``truth``, ``ins`` and ``gravity`` with the same ``t_ns``, then ``end_of_stream``
(the protocol of ``services/run_context.py``; publishing is
``services.stream_source.publish_stream``, shared with the replayer).

Command line::

    python -m services.simulator --run RUN --preset paper-sim --seed 0 \\
        --matchers ins,tercom --mode client --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Iterator

from messages import keys
from services.common import ServiceRuntime, add_zenoh_args, log_event, setup_logging, zenoh_config_from_args
from services.scenario_args import add_scenario_args, scenario_from_args

#: Raw times are carried as integer nanoseconds; see :func:`time_ns`.
NS_PER_S = 1_000_000_000


def time_ns(t_s: float) -> int:
    """Run time [s] to integer [ns] (exact for the whole-second epochs of the presets)."""
    return int(round(float(t_s) * NS_PER_S))


def world_epochs(world) -> Iterator[tuple[dict, dict, dict]]:
    """``(truth, ins, gravity)`` payload fields of every raw epoch of ``world``, in time order."""
    traj, ins, z = world.trajectory, world.ins, world.z
    for i in range(len(ins.t)):
        t_ns = time_ns(ins.t[i])
        yield (
            {"t_ns": t_ns, "position": traj.p[i], "velocity": traj.v[i]},
            {"t_ns": t_ns, "position": ins.p_ins[i], "velocity": ins.v_ins[i], "covariance": ins.P_ins[i]},
            {"t_ns": t_ns, "anomaly_mgal": float(z[i])},
        )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gravnav serve simulator", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="example:\n  gravnav serve simulator --run demo --preset strong --autostart")
    p.add_argument("--run", required=True, help="run id (one key chunk)")
    add_scenario_args(p)
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument("--matchers", default="", help="comma-separated matcher labels taking part (for the run description)")
    p.add_argument("--realtime", type=float, default=0.0, metavar="X",
                   help="pace at X times real time (default 0: as fast as the slowest subscriber takes it)")
    p.add_argument("--autostart", action="store_true", help="start at once instead of waiting for `start`")
    p.add_argument("--id", dest="instance", default=None, help="instance id (default simulator-<pid>-<hex>)")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def serve_world(rt: ServiceRuntime, run: str, config, seed: int, matchers: list[str], *, realtime: float = 0.0,
                autostart: bool = False, log: logging.Logger) -> int:
    """Be the source of ``run``: the world of ``(config, seed)`` on the bus (the module docstring's steps).

    ``config`` is resolved first (``resolve_cruise``: a cruise's interval, duration and
    map region come from its track), so every service of the run sees the same
    resolved scenario in the run description. Shared with the replayer's cruise mode.
    """
    from gravnav.scenario.world import build_world, resolve_cruise
    from services.run_context import make_run_info, serve_run_info
    from services.stream_source import ControlListener, declare_stream_publishers, publish_stream, wait_for_start

    config = resolve_cruise(config)
    pubs = declare_stream_publishers(rt, run)
    info = make_run_info(rt.stamper, config, seed, matchers)
    serve_run_info(rt, run, info)  # answered at once: map, matchers and evaluator start in parallel
    world = build_world(config, seed)
    log_event(log, "world_built", scenario=config.name, seed=seed, epochs=len(world.ins.t))
    status_pub = rt.publisher(keys.status(run, rt.service))
    listener = ControlListener(rt, run)
    if autostart:
        rt.announce()
    elif not wait_for_start(rt, run, listener=listener):
        return 0
    eos = publish_stream(rt, run, info, world_epochs(world), realtime=realtime, log=log, publishers=pubs)
    status_pub.put(rt.status_message("done", {"scenario": config.name, "seed": seed, **eos}))
    log_event(log, "stream_done", **eos)
    listener.wait_shutdown_or_stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level.upper())
    log = logging.getLogger("gravnav.services.simulator")
    try:
        config = scenario_from_args(args)
    except ValueError as exc:
        print(f"gravnav serve simulator: error: {exc}", file=sys.stderr)
        return 2
    matchers = [m for m in args.matchers.split(",") if m]
    with ServiceRuntime("simulator", config=zenoh_config_from_args(args), instance=args.instance, run_id=args.run,
                        logger=log, announce=False) as rt:
        return serve_world(rt, args.run, config, args.seed, matchers, realtime=args.realtime,
                           autostart=args.autostart, log=log)


if __name__ == "__main__":
    sys.exit(main())
