"""deploy/: the zenoh configs parse in zenoh 1.x and keep multicast off; the systemd units are complete.

Sessions are opened only on the loopback: the files' own endpoints are replaced
by ``tcp/127.0.0.1:<free port>`` (the explicit arguments win over a config file),
and the multi-host placeholder addresses (TEST-NET-1, 192.0.2.0/24) are only parsed.
"""

from __future__ import annotations

import argparse
import configparser
import importlib
import ipaddress
import json
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from services.cli import SERVICES
from services.runtime.liveliness import alive_services
from services.runtime.service import ServiceRuntime
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config, zenoh_config_from_args

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
SYSTEMD_DIR = ROOT / "deploy" / "systemd"
CONFIGS = sorted(ZENOH_DIR.glob("*.json5"))
UNITS = sorted(SYSTEMD_DIR.glob("*.service"))
TEST_NET_1 = ipaddress.ip_network("192.0.2.0/24")
#: zenoh's switch that sends payloads over ~3 KB between sessions of one host through shared memory.
SHM_OPTIMIZATION = "transport/shared_memory/transport_optimization/enabled"
#: The mode each config file is for.
MODE_OF = {"router": "router", "router-lan": "router", "peer": "peer", "client": "client"}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoints(conf: zenoh.Config, what: str) -> list[str]:
    """``connect`` / ``listen`` endpoints of a config (a per-mode table flattened)."""
    value = json.loads(conf.get_json(f"{what}/endpoints"))
    if isinstance(value, dict):
        return [ep for eps in value.values() for ep in eps]
    return list(value)


def host_of(endpoint: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    proto, addr = endpoint.split("/", 1)
    host = addr.rsplit(":", 1)[0].strip("[]")
    return ipaddress.ip_address(host)


# ------------------------------------------------------------------ zenoh configs
def test_the_expected_configs_exist():
    assert {p.stem for p in CONFIGS} == set(MODE_OF)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_parses_with_multicast_off_and_explicit_addresses(path):
    conf = zenoh.Config.from_file(str(path))  # zenoh rejects unknown keys and bad types
    assert json.loads(conf.get_json("mode")) == MODE_OF[path.stem]
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json(SHM_OPTIMIZATION) == "false"  # as the command-line default (services.runtime.zenoh_config)
    eps = endpoints(conf, "listen") + endpoints(conf, "connect")
    for ep in eps:
        assert ep.startswith("tcp/"), ep
        host = host_of(ep)
        # loopback for one host, or a documentation placeholder; never a wildcard address
        assert host.is_loopback or host in TEST_NET_1, ep
        assert not host.is_unspecified, ep
    if MODE_OF[path.stem] == "client":
        assert endpoints(conf, "listen") == []
        assert endpoints(conf, "connect"), "a client needs a router to connect to"
    else:
        assert endpoints(conf, "listen"), "a router or peer listens on an explicit endpoint"


def test_one_host_router_listens_on_loopback_7447_and_lan_router_on_a_placeholder():
    assert endpoints(zenoh.Config.from_file(str(ZENOH_DIR / "router.json5")), "listen") == ["tcp/127.0.0.1:7447"]
    (lan,) = endpoints(zenoh.Config.from_file(str(ZENOH_DIR / "router-lan.json5")), "listen")
    assert host_of(lan) in TEST_NET_1 and lan.endswith(":7447")
    text = (ZENOH_DIR / "router-lan.json5").read_text()
    assert "PLACEHOLDER" in text and "TEST-NET-1" in text


def test_command_line_sessions_send_samples_over_tcp_not_shared_memory(tmp_path):
    # measured: through zenoh's shared memory the first two 4-KB messages from one session to another took
    # 10-20 ms (its pool's setup), the paced bench's first two samples 20-40 ms late at every matcher
    assert zenoh.Config().get_json(SHM_OPTIMIZATION) == "true"  # zenoh's own default
    for mode in ("peer", "client", "router"):
        assert zenoh_config(mode, connect=["tcp/127.0.0.1:7447"]).get_json(SHM_OPTIMIZATION) == "false"
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    # a config file of the user's keeps what it says (here: zenoh's default)
    assert zenoh_config("client", config_file=own).get_json(SHM_OPTIMIZATION) == "true"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_service_command_lines_accept_the_config(path):
    # the zenoh block every service parses (services.runtime.zenoh_config.add_zenoh_args) ...
    args = add_zenoh_args(argparse.ArgumentParser(), default_mode=MODE_OF[path.stem]).parse_args(["--config", str(path)])
    conf = zenoh_config_from_args(args)
    assert isinstance(conf, zenoh.Config)
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert endpoints(conf, "connect") == endpoints(zenoh.Config.from_file(str(path)), "connect")
    # ... and the router's own parser, with the long option name too
    from services.router import build_parser

    args = build_parser().parse_args(["--zenoh-config", str(path), "--mode", MODE_OF[path.stem]])
    assert isinstance(zenoh_config_from_args(args), zenoh.Config)


def test_sessions_open_from_the_files_on_loopback():
    """router.json5 + client.json5 + peer.json5 on a free loopback port carry a message."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = ServiceRuntime("router", config=zenoh_config("router", listen=[ep], config_file=ZENOH_DIR / "router.json5"),
                            handle_signals=False)
    client = ServiceRuntime("client", config=zenoh_config("client", connect=[ep], config_file=ZENOH_DIR / "client.json5"),
                            handle_signals=False)
    peer = ServiceRuntime("peer", config=zenoh_config("peer", connect=[ep], config_file=ZENOH_DIR / "peer.json5"),
                          handle_signals=False)
    got = []
    with router, client, peer:
        assert endpoints(zenoh_config("peer", connect=[ep], config_file=ZENOH_DIR / "peer.json5"), "listen") == ["tcp/127.0.0.1:0"]
        deadline = time.monotonic() + 5.0
        while set(alive_services(client.session, 0.5)) != {"router", "client", "peer"} and time.monotonic() < deadline:
            time.sleep(0.05)
        assert set(alive_services(client.session, 0.5)) == {"router", "client", "peer"}
        sub = client.session.declare_subscriber("gravnav/deploy-test/ping", lambda s: got.append(s.payload.to_bytes()))
        pub = peer.session.declare_publisher("gravnav/deploy-test/ping")
        deadline = time.monotonic() + 5.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        pub.put(b"hello")
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
        pub.undeclare()
        sub.undeclare()
    assert got == [b"hello"]


def test_router_process_runs_from_the_config_file():
    """``python -m services.router --config deploy/zenoh/router.json5`` (loopback port override)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.router", "--config", str(ZENOH_DIR / "router.json5"), "--listen", ep],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        # client.json5 waits up to 10 s for its router: the router process may not listen yet
        probe = zenoh_config("client", connect=[ep], config_file=ZENOH_DIR / "client.json5")
        with ServiceRuntime("probe", config=probe, handle_signals=False) as rt:
            deadline = time.monotonic() + 10.0
            while "router" not in alive_services(rt.session, 0.5) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "router" in alive_services(rt.session, 0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        proc.stderr.close()


# ------------------------------------------------------------------ systemd units
def read_unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",), comment_prefixes=("#", ";"))
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read(path, encoding="utf-8")
    return parser


def env_example() -> dict[str, str]:
    out = {}
    for line in (SYSTEMD_DIR / "gravnav.env.example").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), line
            out[key] = value
    return out


def test_the_expected_units_exist():
    assert {p.name for p in UNITS} == {
        "gravnav-router.service", "gravnav-map@.service", "gravnav-matcher@.service",
        "gravnav-simulator.service", "gravnav-recorder.service", "gravnav-evaluator.service",
    }
    assert {"GRAVNAV_ROUTER", "GRAVNAV_RUN", "GRAVNAV_DATA"} <= set(env_example())


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_unit_is_complete_and_hardened(path):
    unit = read_unit(path)
    assert {"Unit", "Service", "Install"} <= set(unit.sections())
    svc = unit["Service"]
    for key, value in {
        "KillSignal": "SIGTERM", "Restart": "on-failure", "TimeoutStopSec": "10", "User": "gravnav",
        "EnvironmentFile": "/etc/gravnav/gravnav.env", "NoNewPrivileges": "yes", "ProtectSystem": "strict",
    }.items():
        assert svc.get(key) == value, f"{path.name}: {key}"
    rw = svc.get("ReadWritePaths", "").split()
    assert "/var/lib/gravnav" in rw and "/var/cache/gravnav" in rw
    argv = shlex.split(svc["ExecStart"])
    assert argv[:2] == ["/opt/gravnav/.venv/bin/gravnav", "serve"]
    name = path.name.removeprefix("gravnav-").split("@")[0].removesuffix(".service")
    assert argv[2] == name and name in SERVICES
    if name == "router":
        assert "--listen" in argv and "${GRAVNAV_LISTEN}" in argv
    else:
        assert argv[argv.index("--mode") + 1] == "client"
        assert argv[argv.index("--connect") + 1] == "${GRAVNAV_ROUTER}"
    if path.name.endswith("@.service"):
        assert "%i" in argv
    # every ${VAR} the unit uses is set in the example environment file
    used = set(re.findall(r"\$\{(\w+)\}", path.read_text()))
    assert used <= set(env_example()), f"{path.name}: {sorted(used - set(env_example()))} not in gravnav.env.example"


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_unit_command_line_is_accepted_by_the_service(path):
    """ExecStart with the example environment substituted parses with the service's own parser."""
    env = env_example()
    instance = {"map": "paper-sim", "matcher": "tercom"}
    svc = read_unit(path)["Service"]
    name = shlex.split(svc["ExecStart"])[2]
    line = re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], svc["ExecStart"]).replace("%i", instance.get(name, ""))
    argv = shlex.split(line)[3:]
    module = importlib.import_module(f"services.{name}")
    args = module.build_parser().parse_args(argv)
    assert isinstance(zenoh_config_from_args(args), zenoh.Config)
    if name != "router":
        assert args.connect == [env["GRAVNAV_ROUTER"]]
