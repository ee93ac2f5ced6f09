"""Service foundation on real zenoh sessions over the loopback (services/runtime/, services/router.py).

Multicast scouting off, explicit tcp/127.0.0.1 endpoints on ports picked at run
time; every wait is bounded.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from messages import keys
from messages.codec import decode, encode
from messages.examples import EXAMPLES
from messages.types import GravitySample, ServiceStatus
from services.runtime.liveliness import alive_services, wait_for_liveliness
from services.runtime.service import ServiceRuntime
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config

ROOT = Path(__file__).resolve().parents[1]
RUN = "loopback"
N = 500


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def samples(n: int, publisher: str = "sim-test") -> list[GravitySample]:
    base = EXAMPLES["gravity"]
    return [
        dataclasses.replace(base, publisher=publisher, seq=i, t_ns=i * 1_000_000_000, anomaly_mgal=-12.375 + 0.5 * i)
        for i in range(n)
    ]


class Collector:
    """Thread-safe sink that signals when ``n`` messages arrived."""

    def __init__(self, n: int):
        self.n = n
        self.items: list = []
        self._lock = threading.Lock()
        self.done = threading.Event()

    def __call__(self, msg) -> None:
        with self._lock:
            self.items.append(msg)
            if len(self.items) >= self.n:
                self.done.set()


def wait_until(pred, timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


@pytest.fixture
def peer_pair():
    """Two runtimes in peer mode: A listens on a fresh loopback port, B connects to it."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    a = ServiceRuntime("listener", config=zenoh_config("peer", listen=[ep]), run_id=RUN, handle_signals=False)
    b = ServiceRuntime("connector", config=zenoh_config("peer", connect=[ep]), run_id=RUN, handle_signals=False)
    with a, b:
        assert wait_for_liveliness(b, ["listener", "connector"], 5.0)
        yield a, b


# ------------------------------------------------------------------ config and arguments
def test_zenoh_config_is_loopback_and_quiet_by_default():
    conf = zenoh_config("peer")
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    conf = zenoh_config("client", connect=["tcp/127.0.0.1:7999"], multicast=True)
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("connect/endpoints") == '["tcp/127.0.0.1:7999"]'
    assert conf.get_json("scouting/multicast/enabled") == "true"
    with pytest.raises(ValueError, match="mode"):
        zenoh_config("broker")
    with pytest.raises(ValueError, match="connect"):
        zenoh_config("peer", connect=["127.0.0.1:7447"])


def test_a_router_without_scouting_opens_without_waiting_for_it():
    """Multicast off, a router has nothing to scout for: it must not wait zenoh's scouting delay to open."""
    assert zenoh_config("router", listen=["tcp/127.0.0.1:0"]).get_json("scouting/delay") == "0"
    assert zenoh_config("router", listen=["tcp/127.0.0.1:0"], multicast=True).get_json("scouting/delay") != "0"
    assert zenoh_config("peer").get_json("scouting/delay") != "0"  # peers are left as zenoh has them
    session = zenoh.open(zenoh_config("router", listen=["tcp/127.0.0.1:0"]))
    try:
        assert session.info.zid() is not None  # it opens and works
    finally:
        session.close()


def test_a_client_told_to_wait_opens_once_its_router_listens():
    """``connect_wait_s``: a client started before its router opens as soon as the router listens, and works;
    without it a client with no router fails at once (zenoh's default); a bad wait names itself."""
    from services.runtime.supervision import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    conf = zenoh_config("client", connect=[endpoint], connect_wait_s=5.0)
    assert conf.get_json("connect/timeout_ms") == "5000"
    assert '"period_init_ms":20' in conf.get_json("connect/retry").replace(" ", "")
    with pytest.raises(ValueError, match="connect wait"):
        zenoh_config("client", connect=[endpoint], connect_wait_s=-1.0)
    t0 = time.monotonic()
    with pytest.raises(Exception):  # nobody listens and nobody waits
        zenoh.open(zenoh_config("client", connect=[endpoint])).close()
    assert time.monotonic() - t0 < 3.0
    router: list = []
    starter = threading.Timer(0.6, lambda: router.append(zenoh.open(zenoh_config("router", listen=[endpoint]))))
    starter.start()
    t0 = time.monotonic()
    client = zenoh.open(conf)
    opened_s = time.monotonic() - t0
    starter.join()
    try:
        got = threading.Event()
        sub = client.declare_subscriber("gravnav/test/wait", lambda sample: got.set())
        deadline = time.monotonic() + 5.0
        while not got.is_set() and time.monotonic() < deadline:
            router[0].put("gravnav/test/wait", b"x")
            got.wait(0.05)
        sub.undeclare()
        assert got.is_set()  # connected through the router that came later
        assert 0.5 <= opened_s < 4.0, opened_s  # it waited for the router, not for its whole wait
    finally:
        client.close()
        router[0].close()
    args = add_zenoh_args(argparse.ArgumentParser()).parse_args(["--connect-wait", "2.5"])
    assert args.connect_wait == 2.5


def test_zenoh_args_match_the_examples_block(tmp_path):
    parser = add_zenoh_args(argparse.ArgumentParser())
    args = parser.parse_args([])
    assert (args.mode, args.connect, args.listen, args.zenoh_config, args.multicast_scouting) == ("peer", [], [], None, False)
    args = parser.parse_args(
        ["--mode", "client", "-e", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--multicast-scouting", "--config", "z.json5"]
    )
    assert args.mode == "client" and args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert args.multicast_scouting is True and args.zenoh_config == "z.json5"
    assert parser.parse_args(["--no-multicast-scouting"]).multicast_scouting is False
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "broker"])
    # A json5 file is read, the explicit arguments win over it.
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"] }, /* c */ }')
    conf = zenoh_config("peer", listen=["tcp/127.0.0.1:0"], config_file=f)
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("connect/endpoints") == '["tcp/127.0.0.1:9"]'
    assert conf.get_json("scouting/multicast/enabled") == "false"


# ------------------------------------------------------------------ two peers
def test_two_peers_exchange_500_messages_in_order(peer_pair):
    a, b = peer_pair
    key = keys.sensor_gravity(RUN)
    got = Collector(N)
    b.subscribe(key, got, expected=GravitySample)
    pub = a.publisher(key)
    sent = samples(N)
    # B's subscriber declaration reaches A asynchronously: wait for A to know it.
    assert pub.wait_for_subscribers(5.0)
    t0 = time.perf_counter()
    for m in sent:
        pub.put(m)
    assert got.done.wait(8.0), f"only {len(got.items)} of {N} arrived"
    elapsed = time.perf_counter() - t0
    assert got.items == sent  # all, in order, decoded equal
    assert [m.seq for m in got.items] == list(range(N))
    cb = b.counters
    assert cb["received"] == N and cb["dropped_malformed"] == 0 and cb["gaps"] == 0
    assert a.counters["published"] == N
    assert b.tracker.stats("gravity", "sim-test").next_expected == N
    print(f"500 messages peer->peer in {elapsed * 1e3:.0f} ms")


def test_malformed_payload_is_counted_and_subscriber_survives(peer_pair):
    a, b = peer_pair
    key = keys.sensor_gravity(RUN)
    got = Collector(3)
    b.subscribe(key, got, expected=GravitySample)
    pub = a.publisher(key)
    assert pub.wait_for_subscribers(5.0)
    s = samples(3)
    pub.put(s[0])
    pub.put(b"\x00garbage")
    pub.put(encode(EXAMPLES["ins"]))  # valid message, but not the expected kind: malformed here too
    pub.put(s[1])
    pub.put(s[2])
    assert got.done.wait(5.0)
    assert wait_until(lambda: b.counters["received"] == 5, 2.0)
    assert got.items == s
    c = b.counters
    assert c["dropped_malformed"] == 2 and c["gaps"] == 0 and c["handler_errors"] == 0
    # A handler that raises is counted, not propagated into zenoh, and the next sample still arrives.
    boom = Collector(2)

    def flaky(msg):
        boom(msg)
        if msg.seq == 0:
            raise RuntimeError("handler bug")

    key2 = keys.sensor_ins(RUN)
    b.subscribe(key2, flaky)
    pub2 = a.publisher(key2)
    assert pub2.wait_for_subscribers(5.0)
    ins = EXAMPLES["ins"]
    pub2.put(dataclasses.replace(ins, seq=0))
    pub2.put(dataclasses.replace(ins, seq=2))  # seq 1 missing: one gap
    assert boom.done.wait(5.0)
    c = b.counters
    assert c["handler_errors"] == 1 and c["gaps"] == 1 and c["dropped_malformed"] == 2


def test_status_message_reflects_counters(peer_pair):
    a, b = peer_pair
    key = keys.sensor_gravity(RUN)
    raw_seen = Collector(2)
    b.subscribe(key, lambda data, k: raw_seen((decode(data), k)), raw=True)
    pub = a.publisher(key)
    assert pub.wait_for_subscribers(5.0)
    pub.put(samples(1)[0])
    pub.put(b"\xc1")  # never-used msgpack byte: the raw handler's decode fails
    pub.put(samples(1)[0])
    assert raw_seen.done.wait(5.0)
    assert wait_until(lambda: b.counters["dropped_malformed"] == 1, 2.0)
    assert raw_seen.items[0][1] == key
    st = b.status_message("running", {"note": "x"})
    assert isinstance(st, ServiceStatus)
    assert (st.service, st.state, st.run_id, st.publisher, st.seq) == ("connector", "running", RUN, b.instance, 0)
    assert (st.received, st.dropped_malformed, st.published) == (3, 1, 0)
    assert st.detail["note"] == "x" and st.detail["instance"] == b.instance
    assert b.status_message("done").seq == 1
    assert decode(encode(st)) == st


def test_wait_for_liveliness_times_out_for_absent_service(peer_pair):
    a, b = peer_pair
    t0 = time.monotonic()
    assert not wait_for_liveliness(a, ["listener", "no-such-service"], 0.5)
    assert time.monotonic() - t0 < 2.5
    seen = alive_services(a.session)
    assert not a.publisher(keys.metrics(RUN)).wait_for_subscribers(0.2)  # nobody subscribes to it
    assert seen["listener"] == {a.instance} and seen["connector"] == {b.instance}


def test_closing_undeclares_the_token():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with ServiceRuntime("watcher", config=zenoh_config("peer", listen=[ep]), handle_signals=False) as w:
        with ServiceRuntime("ephemeral", config=zenoh_config("peer", connect=[ep]), handle_signals=False) as e:
            assert wait_for_liveliness(w, ["ephemeral"], 5.0)
            e.subscribe(keys.control(RUN), lambda m: None)
        assert e.session is None
        assert wait_until(lambda: "ephemeral" not in alive_services(w.session, 0.5), 5.0)


def test_signal_sets_stop_requested_and_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with ServiceRuntime("sigtest", config=zenoh_config("peer")) as rt:
        assert not rt.stop_requested.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert rt.wait_stop(2.0)
        assert rt.last_signal == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before


# ------------------------------------------------------------------ router subprocess
def test_router_subprocess_clients_and_clean_sigterm():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.router", "--listen", ep],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Wait for the router to listen (bounded), then connect two clients.
        assert wait_until(lambda: _can_connect(port) or proc.poll() is not None, 8.0)
        assert proc.poll() is None, proc.communicate()[1]
        c1 = ServiceRuntime("client-a", config=zenoh_config("client", connect=[ep]), run_id=RUN, handle_signals=False)
        c2 = ServiceRuntime("client-b", config=zenoh_config("client", connect=[ep]), run_id=RUN, handle_signals=False)
        with c1, c2:
            assert wait_for_liveliness(c1, ["router", "client-a", "client-b"], 5.0)
            key = keys.sensor_gravity(RUN)
            got = Collector(50)
            c2.subscribe(key, got, expected=GravitySample)
            pub = c1.publisher(key)
            assert pub.wait_for_subscribers(5.0)
            sent = samples(50, publisher=c1.instance)
            for m in sent:
                pub.put(m)
            assert got.done.wait(5.0)
            assert got.items == sent and c2.counters["gaps"] == 0
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5.0)
        dt = time.monotonic() - t0
        assert proc.returncode == 0, err
        assert dt < 5.0
        assert "event=ready" in err and "event=session_closed" in err
        print(f"router exited {dt * 1e3:.0f} ms after SIGTERM")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5.0)


def _can_connect(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False
