"""The zenoh block of every service's command line and the session config it builds.

:func:`add_zenoh_args` adds the options of the zenoh-python examples (``--mode``,
``--connect``, ``--listen``, ``--config``, multicast scouting off by default);
:func:`zenoh_config` turns them into a ``zenoh.Config``. Network defaults stay on
the loopback: a peer or router given no ``--listen`` (and no config file) listens
on ``tcp/127.0.0.1:0`` / ``tcp/127.0.0.1:7447`` instead of zenoh's all-interfaces default.
Without a config file, payloads go over TCP even between sessions of one host
(zenoh's shared-memory transport optimization off): through shared memory the
first two messages over ~3 KB from one session to another took 10-20 ms
(measured), and a matching sample is 4 KB. The files in ``deploy/zenoh`` say the same.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Iterable

import zenoh

MODES = ("peer", "client", "router")
#: Listen endpoint used when none is given, by mode (loopback only).
DEFAULT_LISTEN = {"peer": "tcp/127.0.0.1:0", "router": "tcp/127.0.0.1:7447"}


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_mode: str = "peer") -> argparse.ArgumentParser:
    """Add the zenoh block (as in the zenoh-python examples) to ``parser``.

    ``--mode {peer,client,router}``, ``--connect ENDPOINT`` (repeatable), ``--listen
    ENDPOINT`` (repeatable), ``--config FILE`` (json5 zenoh config), and
    ``--multicast-scouting`` / ``--no-multicast-scouting`` (off by default).
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", "-m", choices=MODES, default=default_mode, help=f"zenoh session mode (default {default_mode})")
    group.add_argument(
        "--connect", "-e", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)"
    )
    group.add_argument(
        "--listen", "-l", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)"
    )
    group.add_argument("--config", "--zenoh-config", "-c", dest="zenoh_config", metavar="FILE", default=None, help="zenoh json5 config file")
    group.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        default=False,
        help="disable multicast scouting (the default)",
    )
    group.add_argument(
        "--multicast-scouting", dest="multicast_scouting", action="store_true", help="enable zenoh multicast scouting"
    )
    group.add_argument("--connect-wait", type=float, default=None, metavar="S",
                       help="wait up to S seconds for the --connect endpoints to answer, retrying every 20-200 ms "
                            "(default: fail at once when none answers; the bench starts its services beside its "
                            "router with 30 s)")
    group.add_argument("--lease", type=float, default=None, metavar="S",
                       help="zenoh lease [s]: the others consider this session gone after this long without news "
                            "(default zenoh's 10 s; the bench uses 60 s so a stalled consumer keeps its session)")
    return parser


def zenoh_config(
    mode: str = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | os.PathLike | None = None,
    multicast: bool = False,
    lease_s: float | None = None,
    connect_wait_s: float | None = None,
) -> zenoh.Config:
    """A zenoh config: ``config_file`` (if any) overridden by the explicit arguments.

    Parameters
    ----------
    mode : str
        "peer", "client" or "router".
    connect, listen : iterable of str
        Endpoints (``tcp/HOST:PORT`` ...). With no ``listen`` and no config file, a
        peer listens on ``tcp/127.0.0.1:0`` and a router on ``tcp/127.0.0.1:7447``.
    config_file : path, optional
        json5 zenoh configuration file.
    multicast : bool
        Enable multicast scouting (off by default). Off, a router does not wait for
        scouting when it opens (``scouting/delay`` 0).
    lease_s : float, optional
        The lease this session announces [s] (``transport/link/tx/lease``); default zenoh's (10 s).
    connect_wait_s : float, optional
        Wait this long for the ``connect`` endpoints when the session opens [s], retrying
        every 20 ms, backing off to 200 ms (``connect/timeout_ms``, ``connect/retry``); default
        zenoh's (a client fails at once when no endpoint answers). A service started beside
        its router then opens as soon as the router listens.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
    connect, listen = list(connect), list(listen)
    for name, eps in (("connect", connect), ("listen", listen)):
        for ep in eps:
            if not isinstance(ep, str) or "/" not in ep:
                raise ValueError(f"{name} endpoint must look like proto/address, got {ep!r}")
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif config_file is None and mode in DEFAULT_LISTEN:
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN[mode]]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if config_file is None:  # a config file keeps zenoh's own default (on)
        # zenoh moves payloads over ~3 KB (a matching sample is 4 KB) through shared memory between local
        # sessions; the first two such messages from one session to another then took 10-20 ms (the pool's
        # setup, measured: peer to peer and through a router alike), the paced run's first two samples
        # 20-40 ms late at every matcher. Over loopback TCP a 4 KB message takes ~0.3 ms.
        conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
    if mode == "router" and not multicast:
        # nothing to scout for: without this a router's open waits zenoh's scouting delay
        # (500 ms: measured 501-502 ms against 1-2 ms) before the router reports ready
        conf.insert_json5("scouting/delay", "0")
    if connect_wait_s is not None:
        if not (connect_wait_s > 0 and connect_wait_s < 86_400):
            raise ValueError(f"connect wait must be > 0 s (and under a day), got {connect_wait_s!r}")
        conf.insert_json5("connect/timeout_ms", json.dumps(int(round(connect_wait_s * 1000))))
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 20, "period_max_ms": 200,
                                                       "period_increase_factor": 2}))
    if lease_s is not None:
        if not (lease_s > 0 and lease_s < 86_400):
            raise ValueError(f"lease must be > 0 s (and under a day), got {lease_s!r}")
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(round(lease_s * 1000))))
    return conf


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """:func:`zenoh_config` from the attributes set by :func:`add_zenoh_args`."""
    return zenoh_config(args.mode, args.connect, args.listen, args.zenoh_config, args.multicast_scouting,
                        getattr(args, "lease", None), getattr(args, "connect_wait", None))
