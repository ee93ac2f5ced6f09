"""The simulator service: the sensor stream of one seeded scenario world.

It builds ``gravnav.scenario.world.build_world(config, seed)`` (truth field, INS,
gravimeter: ALGORITHM.md §2), answers ``gravnav/<run>/run_info`` with the run
description (the resolved config travels in it, so the other services need only
the run id), declares its liveliness token once ready, waits for ``start`` on the
control key (or starts at once with ``--autostart``), and publishes per raw epoch
``truth``, ``ins`` and ``gravity`` with the same ``t_ns``, then ``end_of_stream``
(the protocol of ``services/runtime/run_context.py``; the source loop is
``services.runtime.world_source.serve_world``, shared with the replayer).

Command line::

    python -m services.simulator --run RUN --preset paper-sim --seed 0 \\
        --matchers ins,tercom --mode client --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import math
import sys

from services.runtime.epoch_batches import add_epoch_batch_arg, check_epoch_batch_arg
from services.runtime.logs import setup_logging
from services.runtime.scenario_args import add_scenario_args, scenario_from_args
from services.runtime.service import ServiceRuntime, exit_process
from services.runtime.world_source import serve_world
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config_from_args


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
    add_epoch_batch_arg(p)
    p.add_argument("--id", dest="instance", default=None, help="instance id (default simulator-<pid>-<hex>)")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.seed < 0:
        parser.error(f"--seed: must be >= 0 (numpy SeedSequence entropy), got {args.seed}")
    if not (math.isfinite(args.realtime) and args.realtime >= 0):
        parser.error(f"--realtime: must be a finite factor >= 0 (0 = unpaced), got {args.realtime}")
    check_epoch_batch_arg(parser, args)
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
                           autostart=args.autostart, log=log, epoch_batch=args.epoch_batch)


if __name__ == "__main__":
    exit_process(main())
