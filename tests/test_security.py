"""Security configuration of the bus (deploy/security/): ACL + user/password, mutual TLS,
and "nothing listens beyond the configured endpoints".

Every session is real zenoh on 127.0.0.1 with explicit endpoints. The config files of
deploy/security/ carry ``@PLACEHOLDER@``s; each test substitutes them into a tmp copy.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from messages import keys
from messages.codec import decode, encode
from messages.sequence import Stamper
from messages.types import ServiceStatus

REPO = Path(__file__).resolve().parents[1]
SECURITY = REPO / "deploy" / "security"
USERS = SECURITY / "users.txt"
RUN = "acl-run"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def substituted(src: Path, dst: Path, **values: str) -> Path:
    """Copy ``src`` to ``dst`` with every ``@NAME@`` replaced by ``values[NAME]``."""
    text = src.read_text()
    for name, value in values.items():
        text = text.replace(f"@{name}@", value)
    assert "@" not in "".join(line.split("//")[0] for line in text.splitlines()), f"unsubstituted placeholder in {dst}"
    dst.write_text(text)
    return dst


def passwords() -> dict[str, str]:
    return dict(line.split(":", 1) for line in USERS.read_text().splitlines() if line and not line.startswith("#"))


def client_config(endpoint: str, user: str | None = None, password: str | None = None, *,
                  timeout_ms: int | None = 3000) -> zenoh.Config:
    """A client config for ``endpoint``; ``timeout_ms`` None keeps zenoh's default (one attempt)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf


def open_as(endpoint: str, user: str) -> zenoh.Session:
    return zenoh.open(client_config(endpoint, user, passwords()[user]))


@pytest.fixture
def acl_router(tmp_path):
    """An in-process router running deploy/security/router-acl.json5 on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = substituted(SECURITY / "router-acl.json5", tmp_path / "router-acl.json5", LISTEN=endpoint, DICTIONARY=str(USERS))
    with zenoh.open(zenoh.Config.from_file(str(conf))):
        yield endpoint


# ------------------------------------------------------------------ ACL + user/password
def test_acl_matcher_never_receives_truth_and_may_only_publish_its_fix(acl_router):
    ep = acl_router
    got: dict[str, Counter] = {"evaluator": Counter(), "recorder": Counter(), "matcher": Counter()}
    sessions = []
    try:
        sim, ev, rec, mat = (open_as(ep, u) for u in ("simulator", "evaluator", "recorder", "matcher-tercom"))
        sessions += [sim, ev, rec, mat]
        for k in (keys.truth(RUN), keys.sensor_all(RUN), f"gravnav/{RUN}/fix/*"):
            ev.declare_subscriber(k, lambda s: got["evaluator"].update([str(s.key_expr)]))
        rec.declare_subscriber(f"gravnav/{RUN}/**", lambda s: got["recorder"].update([str(s.key_expr)]))
        # The matcher tries to read truth (exact key and a wildcard that covers it).
        mat.declare_subscriber(keys.truth(RUN), lambda s: got["matcher"].update([str(s.key_expr)]))
        mat.declare_subscriber(f"gravnav/{RUN}/**", lambda s: got["matcher"].update([str(s.key_expr)]))
        mat.declare_subscriber(keys.sensor_all(RUN), lambda s: got["matcher"].update(["sensor-sub:" + str(s.key_expr)]))
        time.sleep(0.3)  # declarations reach the router
        n = 20
        for _ in range(n):
            sim.put(keys.truth(RUN), b"truth")
            sim.put(keys.sensor_ins(RUN), b"ins")
            mat.put(keys.fix(RUN, "tercom"), b"fix")              # its own fix key: allowed
            mat.put(keys.fix(RUN, "ins"), b"forged fix")          # another matcher's key: denied
            mat.put(keys.sensor_gravity(RUN), b"forged sensor")   # a sensor key: denied
        truth_k, ins_k = keys.truth(RUN), keys.sensor_ins(RUN)
        assert wait_until(lambda: got["evaluator"][truth_k] == n and got["evaluator"][keys.fix(RUN, "tercom")] == n
                          and got["recorder"][truth_k] == n, 5.0), got
        time.sleep(0.3)  # bounded extra wait for anything that should not come
        print(f"\nevaluator: {dict(got['evaluator'])}\nrecorder: {dict(got['recorder'])}\nmatcher: {dict(got['matcher'])}")
        assert got["matcher"][truth_k] == 0, "the matcher received truth"
        # The matcher's own puts on sensor/gravity reach its own local subscriber only
        # (no router involved); simulator sensors reach it through the router.
        assert got["matcher"]["sensor-sub:" + ins_k] == n
        assert got["evaluator"][ins_k] == n
        assert got["evaluator"][keys.sensor_gravity(RUN)] == 0, "a matcher's sensor put got through"
        assert got["evaluator"][keys.fix(RUN, "ins")] == 0, "a matcher published another matcher's fix"
        assert got["recorder"][keys.sensor_gravity(RUN)] == 0
    finally:
        for s in sessions:
            s.close()


def test_acl_a_service_speaks_only_under_its_own_name(acl_router):
    """Status, progress and liveliness keys carry the service name: the matcher-tercom user may write its own and no
    other service's (issue 14, item 4)."""
    ep = acl_router
    got: Counter = Counter()
    tokens: Counter = Counter()
    with open_as(ep, "launcher") as watcher, open_as(ep, "matcher-tercom") as mat, open_as(ep, "evaluator") as ev:
        watcher.declare_subscriber(keys.status_all(RUN), lambda s: got.update([str(s.key_expr)]))
        watcher.declare_subscriber(keys.progress_all(RUN), lambda s: got.update([str(s.key_expr)]))
        watcher.liveliness().declare_subscriber(keys.alive_all(), lambda s: tokens.update([str(s.key_expr)]))
        time.sleep(0.3)  # declarations reach the router
        n = 10
        for _ in range(n):
            mat.put(keys.status(RUN, "matcher-tercom"), b"own status")             # allowed
            mat.put(keys.progress(RUN, "matcher-tercom", "t-1"), b"own progress")  # allowed
            mat.put(keys.status(RUN, "evaluator"), b"forged status")               # denied
            mat.put(keys.status(RUN, "matcher-ins"), b"forged status")             # denied
            mat.put(keys.progress(RUN, "recorder", "r-1"), b"forged progress")     # denied
            ev.put(keys.status(RUN, "evaluator"), b"its status")                   # allowed
        own = mat.liveliness().declare_token(keys.alive("matcher-tercom", "t-1"))
        forged = [mat.liveliness().declare_token(keys.alive(svc, "x-1")) for svc in ("evaluator", "matcher-ins", "launcher")]
        assert wait_until(lambda: got[keys.status(RUN, "matcher-tercom")] == n and got[keys.status(RUN, "evaluator")] == n
                          and tokens[keys.alive("matcher-tercom", "t-1")] == 1, 5.0), (got, tokens)
        time.sleep(0.3)  # bounded extra wait for anything that should not come
        print(f"\nwatcher got {dict(got)}; tokens {dict(tokens)}")
        assert got[keys.progress(RUN, "matcher-tercom", "t-1")] == n
        assert got[keys.status(RUN, "evaluator")] == n, "a forged evaluator status got through"  # the evaluator's own only
        assert got[keys.status(RUN, "matcher-ins")] == 0 and got[keys.progress(RUN, "recorder", "r-1")] == 0
        assert set(tokens) == {keys.alive("matcher-tercom", "t-1")}, tokens
        for t in (own, *forged):
            t.undeclare()


def test_acl_wrong_password_and_unknown_user_are_refused(acl_router):
    ep = acl_router
    for user, password in (("matcher-tercom", "wrong-password"), ("intruder", "x"), (None, None)):
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            s = zenoh.open(client_config(ep, user, password, timeout_ms=None))
            s.close()
        dt = time.monotonic() - t0
        print(f"\nuser {user!r}: refused after {dt * 1e3:.0f} ms")
        assert dt < 5.0
    # The right password still works on the same router.
    with open_as(ep, "matcher-tercom") as s:
        assert s.info.zid() is not None


# ------------------------------------------------------------------ mutual TLS
@pytest.fixture
def test_certs(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    out = tmp_path / "certs"
    subprocess.run(["bash", str(SECURITY / "make-test-certs.sh"), str(out)], check=True, capture_output=True, timeout=60)
    for name in ("ca.pem", "router.pem", "router-key.pem", "client.pem", "client-key.pem"):
        assert (out / name).is_file(), name
    # Without an output folder the script refuses (it never writes into the repository by default).
    bare = subprocess.run(["bash", str(SECURITY / "make-test-certs.sh")], capture_output=True, text=True, timeout=10)
    assert bare.returncode == 2 and "usage" in bare.stderr
    return out


def test_mtls_router_and_client_exchange_and_certless_client_is_refused(tmp_path, test_certs):
    port = free_port()
    rconf = substituted(SECURITY / "tls" / "router-tls.json5", tmp_path / "router-tls.json5",
                        LISTEN=f"tls/127.0.0.1:{port}", CERTS=str(test_certs))
    cconf = substituted(SECURITY / "tls" / "client-tls.json5", tmp_path / "client-tls.json5",
                        CONNECT=f"tls/localhost:{port}", CERTS=str(test_certs))
    got: list[bytes] = []
    with zenoh.open(zenoh.Config.from_file(str(rconf))) as router:
        router.declare_subscriber(f"gravnav/{RUN}/**", lambda s: got.append(s.payload.to_bytes()))
        t0 = time.monotonic()
        with zenoh.open(zenoh.Config.from_file(str(cconf))) as client:
            open_s = time.monotonic() - t0
            pub = client.declare_publisher(keys.sensor_ins(RUN))
            assert wait_until(lambda: (pub.put(b"over-tls"), bool(got))[1], 5.0, step_s=0.1)
        print(f"\nmTLS client opened in {open_s * 1e3:.0f} ms, router received {len(got)} message(s)")
        assert got[0] == b"over-tls"

        # No client certificate (it trusts the CA, but presents nothing): refused.
        bare = client_config(f"tls/localhost:{port}", timeout_ms=None)
        bare.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(test_certs / "ca.pem")))
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(bare).close()
        print(f"certificate-less client refused after {(time.monotonic() - t0) * 1e3:.0f} ms")

        # Plain TCP to the TLS port: refused as well.
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(f"tcp/127.0.0.1:{port}", timeout_ms=None)).close()


# ------------------------------------------------------------------ listening sockets
def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _decode_addr(hexaddr: str) -> str:
    ip_hex, port_hex = hexaddr.split(":")
    raw = bytes.fromhex(ip_hex)
    if len(raw) == 4:
        ip = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # /proc/net/tcp6 stores four little-endian 32-bit words
        ip = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
    return f"{ip}:{int(port_hex, 16)}"


def bound_sockets(pids: dict[str, int]) -> list[tuple[str, str, str]]:
    """(owner, proto, local address) of every TCP socket in LISTEN and every bound UDP socket of ``pids``."""
    owner_of = {inode: name for name, pid in pids.items() for inode in _socket_inodes(pid)}
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        path = Path(f"/proc/net/{proto}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if inode in owner_of and (state == "0A" if proto.startswith("tcp") else True):
                found.append((owner_of[inode], proto, _decode_addr(local)))
    return found


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net")
def test_router_and_peer_listen_only_on_loopback(tmp_path):
    # The one-host bench's router as deployed: no arguments (default tcp/127.0.0.1:7447);
    # if 7447 is taken on this machine, the same router on an explicit free port.
    router_args = [] if _port_free(7447) else ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    endpoint = "tcp/127.0.0.1:7447" if not router_args else router_args[1]
    port = int(endpoint.rsplit(":", 1)[1])
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    try:
        logs["router"] = open(tmp_path / "router.log", "wb")
        procs["router"] = subprocess.Popen([sys.executable, "-m", "services.router", *router_args], cwd=REPO,
                                           stdout=logs["router"], stderr=subprocess.STDOUT)
        assert wait_until(lambda: not _port_free(port), 10.0), "router did not listen"
        # A peer service with its default listen (tcp/127.0.0.1:0).
        logs["map"] = open(tmp_path / "map.log", "wb")
        procs["map"] = subprocess.Popen([sys.executable, "-m", "services.map", "--preset", "flat", "--mode", "peer",
                                         "--connect", endpoint], cwd=REPO, stdout=logs["map"], stderr=subprocess.STDOUT)
        with zenoh.open(client_config(endpoint)) as s:
            def peer_alive():
                return any("/map/" in str(r.ok.key_expr) for r in s.liveliness().get("gravnav/alive/**", timeout=1.0) if r.ok)
            assert wait_until(peer_alive, 15.0, step_s=0.2), (tmp_path / "map.log").read_text()[-2000:]
        for name, p in procs.items():
            assert p.poll() is None, f"{name} exited: {(tmp_path / f'{name}.log').read_text()[-2000:]}"
        found = bound_sockets({n: p.pid for n, p in procs.items()})
        print("\nbound sockets:", found)
        listening = [f for f in found if f[1].startswith("tcp")]
        assert {"router", "map"} <= {f[0] for f in listening}, found
        assert ("router", "tcp", f"127.0.0.1:{port}") in listening
        bad = [f for f in found if not f[2].startswith("127.0.0.1:")]
        assert not bad, f"sockets bound beyond the loopback: {bad}"
        assert not [f for f in found if f[1].startswith("udp")], "multicast scouting is off: no UDP socket expected"
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        for fh in logs.values():
            fh.close()


def test_tls_and_the_acl_together_in_one_router(tmp_path, test_certs):
    """The ACL router file with the mutual-TLS link block added: a certificate *and* a password are needed, and
    the ACL still keeps truth from a matcher."""
    port = free_port()
    rconf = zenoh.Config.from_file(str(substituted(SECURITY / "router-acl.json5", tmp_path / "router-acl.json5",
                                                   LISTEN=f"tls/127.0.0.1:{port}", DICTIONARY=str(USERS))))
    rconf.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate": str(test_certs / "ca.pem"), "listen_private_key": str(test_certs / "router-key.pem"),
        "listen_certificate": str(test_certs / "router.pem"), "enable_mtls": True, "verify_name_on_connect": True}))
    client_tls = {"root_ca_certificate": str(test_certs / "ca.pem"),
                  "connect_private_key": str(test_certs / "client-key.pem"),
                  "connect_certificate": str(test_certs / "client.pem"), "enable_mtls": True,
                  "verify_name_on_connect": True}

    def tls_client(user: str | None, password: str | None, *, cert: bool = True) -> zenoh.Config:
        conf = client_config(f"tls/localhost:{port}", user, password, timeout_ms=None)
        tls = client_tls if cert else {"root_ca_certificate": client_tls["root_ca_certificate"]}
        conf.insert_json5("transport/link/tls", json.dumps(tls))
        return conf

    pw = passwords()
    got: Counter = Counter()
    with zenoh.open(rconf):
        with zenoh.open(tls_client("simulator", pw["simulator"])) as sim, \
                zenoh.open(tls_client("evaluator", pw["evaluator"])) as ev, \
                zenoh.open(tls_client("matcher-tercom", pw["matcher-tercom"])) as mat:
            ev.declare_subscriber(keys.truth(RUN), lambda smp: got.update(["evaluator truth"]))
            mat.declare_subscriber(keys.truth(RUN), lambda smp: got.update(["matcher truth"]))
            mat.declare_subscriber(keys.sensor_ins(RUN), lambda smp: got.update(["matcher ins"]))
            time.sleep(0.3)
            for _ in range(10):
                sim.put(keys.truth(RUN), b"truth")
                sim.put(keys.sensor_ins(RUN), b"ins")
            assert wait_until(lambda: got["evaluator truth"] == 10 and got["matcher ins"] == 10, 5.0), got
            time.sleep(0.3)
        refused = []
        for what, conf in (("right password, no client certificate", tls_client("matcher-tercom", pw["matcher-tercom"], cert=False)),
                           ("certificate, wrong password", tls_client("matcher-tercom", "wrong-password")),
                           ("certificate, no user", tls_client(None, None))):
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf).close()
            refused.append(what)
    print(f"\nTLS + ACL: {dict(got)}; refused: {refused}")
    assert got["matcher truth"] == 0


# ------------------------------------------------------------------ the bench through the ACL router
@pytest.mark.slow  # a whole (short) bench: ~15 s of the file's ~25 s
def test_bench_runs_through_the_acl_router_with_per_service_users(tmp_path):
    """The bench with the ACL router: each child, and the launcher, authenticates as its own user.

    The credentials come as one filled copy of ``client-acl.json5`` per child in a folder
    (``BenchPlan.zenoh_configs``, ``gravnav bench --zenoh-configs DIR``). Right after
    ``start`` a client with the matcher-tercom credentials forges the evaluator's
    ``done`` status, even under the real evaluator's publisher id (which the launcher's
    roster check alone could not tell apart), and an evaluator liveliness token: the
    router refuses them, and the run completes with every fix.
    """
    from services.bench_plan import simulated_plan
    from services.launcher import Bench

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rconf = substituted(SECURITY / "router-acl.json5", tmp_path / "router-acl.json5", LISTEN=endpoint, DICTIONARY=str(USERS))
    pw = passwords()
    configs = tmp_path / "zenoh-configs"
    configs.mkdir()
    for user in ("map", "simulator", "evaluator", "recorder", "matcher-ins", "matcher-tercom", "launcher"):
        substituted(SECURITY / "client-acl.json5", configs / f"{user}.json5", CONNECT=endpoint, USER=user,
                    PASSWORD=pw[user])
    plan = simulated_plan("strong", out=tmp_path / "run", overrides=["trajectory.duration_h=1.2"], matchers=["ins", "tercom"],
                          router=endpoint, timeout_s=120)
    plan.zenoh_configs = configs
    forged: dict = {}

    def forge_evaluator_done(bench) -> None:
        run = bench.plan.run_id
        with open_as(endpoint, "matcher-tercom") as s, open_as(endpoint, "launcher") as watcher:
            seen = []
            watcher.declare_subscriber(keys.status(run, "evaluator"), lambda smp: seen.append(decode(smp.payload.to_bytes())))
            real = [str(r.ok.key_expr).rsplit("/", 1)[1] for r in s.liveliness().get("gravnav/alive/evaluator/*", timeout=2.0)
                    if r.ok]
            forged["real_evaluator"] = real
            st = Stamper(run_id=run, publisher=real[0] if real else "evaluator-1-00000000")
            fake = st.make(ServiceStatus, service="evaluator", state="done", received=0, published=0, dropped_malformed=0,
                           gaps=0, detail={"results": "forged"})
            token = s.liveliness().declare_token(keys.alive("evaluator", "forged-1"))
            time.sleep(0.2)
            for _ in range(3):
                s.put(keys.status(run, "evaluator"), encode(fake))
            time.sleep(0.5)
            token.undeclare()
            forged["seen_by_launcher_user"] = sum(1 for m in seen if m.detail.get("results") == "forged")

    plan.on_started = forge_evaluator_done

    spied: Counter = Counter()
    log = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--config", str(rconf)], cwd=REPO,
                              stdout=log, stderr=subprocess.STDOUT)
    try:
        port = int(endpoint.rsplit(":", 1)[1])
        assert wait_until(lambda: not _port_free(port), 10.0), "ACL router did not listen"
        # A curious matcher: authenticated as matcher-tercom, it tries to read truth.
        with open_as(endpoint, "matcher-tercom") as spy:
            spy.declare_subscriber(keys.truth(plan.run_id), lambda s: spied.update(["truth"]))
            spy.declare_subscriber(keys.sensor_ins(plan.run_id), lambda s: spied.update(["ins"]))
            t0 = time.monotonic()
            results = Bench(plan).run()
            wall = time.monotonic() - t0
    finally:
        router.terminate()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(5)
        log.close()
    bus = results["bus"]
    # unpaced, the epochs travel in batches of 60 (messages/WIRE.md, Epoch batches)
    truth_at_evaluator = sum(s["received"] for s in bus["streams"] if s["kind"] == "truth_batch")
    fixes = {label: (m["fixes_published"], m["fixes_received"]) for label, m in bus["matchers"].items()}
    print(f"\nbench through the ACL router: {wall:.1f} s wall, truth at the evaluator {truth_at_evaluator}, "
          f"fixes (published, received) {fixes}, spying matcher got {dict(spied)}; forged evaluator status: {forged}, "
          f"refused by the launcher's roster: {results['bench']['refused_statuses']}")
    epochs = bus["end_of_stream"]["epochs"]
    assert epochs > 0 and truth_at_evaluator == math.ceil(epochs / 60)
    for label, (published, received) in fixes.items():
        assert published > 0 and received == published, (label, published, received)
    assert spied["ins"] == math.ceil(epochs / 60), spied  # the spy is a working matcher session ...
    assert spied["truth"] == 0, "a matcher user received truth"  # ... that never gets truth
    assert forged["real_evaluator"] and forged["seen_by_launcher_user"] == 0, forged  # the router dropped the forgery
    assert results["bench"]["refused_statuses"] == []  # nothing forged even reached the launcher
    assert all(code == 0 for code in results["bench"]["exit_codes"].values()), results["bench"]["exit_codes"]


def test_per_child_zenoh_config_files_are_found_by_child_then_service_then_client(tmp_path):
    from services.bench_plan import BenchPlan

    for stem in ("matcher-tercom", "matcher", "client"):
        (tmp_path / f"{stem}.json5").write_text("{}")
    plan = BenchPlan(run_id="r", out=tmp_path / "out", source=["services.simulator"], map_args=[], labels=[],
                     zenoh_configs=tmp_path)
    assert plan.zenoh_config_file("matcher-tercom", "matcher").name == "matcher-tercom.json5"
    assert plan.zenoh_config_file("matcher-ins", "matcher").name == "matcher.json5"
    assert plan.zenoh_config_file("map", "map").name == "client.json5"
    assert plan.zenoh_config_file("launcher").name == "client.json5"
    assert plan.zenoh_config_file("router", "router") is None  # never a client file for the router
    (tmp_path / "router.json5").write_text("{}")
    assert plan.zenoh_config_file("router", "router").name == "router.json5"
    assert BenchPlan(run_id="r", out=tmp_path, source=[], map_args=[], labels=[]).zenoh_config_file("map") is None


def test_bench_refuses_a_zenoh_configs_path_that_is_not_a_folder(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "bench", "--zenoh-configs", str(tmp_path / "nope"),
                           "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "--zenoh-configs" in proc.stderr and "is not a folder" in proc.stderr and "Traceback" not in proc.stderr
