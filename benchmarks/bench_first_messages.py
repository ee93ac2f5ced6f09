"""Delivery time of the first large messages from one session to another (issue 14, the paced latency).

zenoh 1.x sends payloads over ~3 KB between sessions of one host through a shared-memory
pool; measured on the 2-core machine (zenoh 1.10), the first two such messages from one
session to another then took 10-20 ms, the paced bench's first two samples (4 KB) 20-40 ms
late at every matcher. The services turn that off (``services/runtime/zenoh_config.py``).
This benchmark shows it on any machine, with the services' own session config:

three processes on the loopback (a router, a subscriber and a publisher, clients of the
router, multicast scouting off), the publisher sending two 200-byte messages every 8 ms
and a ``--size`` message (default 4 000 bytes, a sample's size) every 30th time, once with
the services' config (``tcp``) and once with zenoh's shared memory left on (``shm``); per
mode the latency [ms] of each large message (publish -> subscriber callback, one host's
clock), the first two against the median of the rest.

Run: ``python -m benchmarks.bench_first_messages [--size BYTES] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import struct
import subprocess
import sys
import time

#: Large messages sent per mode [-] (one every 30 small pairs, 8 ms apart: ~2.4 s).
LARGE_MESSAGES = 10
#: Time the subscriber and router stay up [s].
LIFETIME_S = 6.0


def _config(role: str, endpoint: str, shm: bool):
    from services.runtime.zenoh_config import zenoh_config

    if role == "router":
        conf = zenoh_config("router", listen=[endpoint])
    else:
        conf = zenoh_config("client", connect=[endpoint], connect_wait_s=5.0)
    if shm:  # zenoh's own default
        conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "true")
    return conf


def _role(role: str, endpoint: str, shm: bool, size: int) -> None:
    import zenoh

    with zenoh.open(_config(role, endpoint, shm)) as session:
        if role == "router":
            time.sleep(LIFETIME_S + 1.0)
        elif role == "subscriber":
            got: list[tuple[int, float]] = []

            def on_sample(sample) -> None:
                data = sample.payload.to_bytes()
                i, t0 = struct.unpack("qq", data[:16])
                got.append((i, (time.time_ns() - t0) / 1e6))

            sub = session.declare_subscriber("bench/first/large", on_sample)
            time.sleep(LIFETIME_S)
            sub.undeclare()
            print(json.dumps([ms for _, ms in sorted(got)]), flush=True)
        else:
            small = session.declare_publisher("bench/first/small")
            large = session.declare_publisher("bench/first/large")
            time.sleep(1.0)  # the subscriber's declaration reaches this session
            for i in range(30 * LARGE_MESSAGES):
                small.put(struct.pack("qq", i, time.time_ns()) + b"x" * 184)
                small.put(struct.pack("qq", i, time.time_ns()) + b"x" * 184)
                if i % 30 == 0:
                    large.put(struct.pack("qq", i, time.time_ns()) + b"x" * (size - 16))
                time.sleep(0.008)
            time.sleep(0.3)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_mode(shm: bool, size: int) -> dict:
    """Latencies [ms] of the large messages with the services' config (``shm`` False) or zenoh's default."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cmd = [sys.executable, "-m", "benchmarks.bench_first_messages", "--endpoint", endpoint, "--size", str(size)]
    cmd += ["--shm"] if shm else []
    router = subprocess.Popen([*cmd, "--role", "router"])
    try:
        time.sleep(0.5)
        sub = subprocess.Popen([*cmd, "--role", "subscriber"], stdout=subprocess.PIPE, text=True)
        time.sleep(0.3)
        subprocess.run([*cmd, "--role", "publisher"], check=True)
        out, _ = sub.communicate(timeout=LIFETIME_S + 10)
    finally:
        router.terminate()
        router.wait(5)
    ms = json.loads(out.strip().splitlines()[-1])
    return {"latency_ms": [round(x, 3) for x in ms], "first_two_ms": [round(x, 3) for x in ms[:2]],
            "later_median_ms": round(statistics.median(ms[2:]), 3) if len(ms) > 2 else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4000, help="size of the large messages [bytes] (default 4000)")
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--role", choices=("router", "subscriber", "publisher"), help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--shm", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        _role(args.role, args.endpoint, args.shm, args.size)
        return 0
    out = {"size_bytes": args.size}
    for mode, shm in (("tcp", False), ("shm", True)):
        out[mode] = r = one_mode(shm, args.size)
        print(f"{mode}: first two {r['first_two_ms']} ms, the later {len(r['latency_ms']) - 2} median "
              f"{r['later_median_ms']} ms", flush=True)
    from benchmarks.figures import write_figures

    write_figures(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
