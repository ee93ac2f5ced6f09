"""What a bench run starts: its plan (:class:`BenchPlan`), made from the command line and checked up front.

:func:`simulated_plan`, :func:`cruise_plan` and :func:`replay_plan` resolve the
scenario (or read the recording) before any process starts, so a bad preset,
override, matcher label or file fails with one line naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from messages import keys
from services.files.mcap_format import McapSessionError
from services.files.sessions import recorded_run_info
from services.runtime.scenario_args import cruise_config, overrides_from
from services.runtime.supervision import RestartPolicy

#: Services every run needs besides its matchers.
CORE_SERVICES = ("map", "evaluator", "recorder")
#: zenoh lease of the bench's sessions [s]: a consumer stalled this long (a busy host, a stopped process) keeps its
#: session, and the source waits for it on credit instead of the link being dropped and the epochs lost.
BENCH_LEASE_S = 60.0


class BenchError(RuntimeError):
    """A bench run could not start or finish (the message says which service and why)."""


@dataclass
class BenchPlan:
    """What one bench run starts.

    Parameters
    ----------
    run_id : str
        Run id (key chunk).
    out : Path
        Run folder.
    source : list of str
        Argument list of the source service after ``-m`` (simulator or replayer).
    map_args : list of str
        Arguments of the map service.
    labels : list of str
        Matcher labels (one built-in matcher process each).
    external : dict
        Label -> command template of a matcher started from an external command;
        ``{connect}``, ``{run}``, ``{label}`` and ``{python}`` are substituted.
    router : str or None
        Endpoint of an existing router; None starts one (see ``router_listen``).
    router_listen : str or None
        Endpoint the started router listens on; default a free port on 127.0.0.1.
    remote : list of str
        Labels of matchers started elsewhere (another host) that join the run:
        not started here, but waited for and evaluated.
    wrap : dict
        Child name (``router``, ``map``, ``simulator``, ``evaluator``, ``recorder``,
        ``matcher-<label>``) -> argv prefix to run it under, e.g. ``["ip", "netns",
        "exec", "hostB"]`` to put one matcher in another network namespace.
    foxglove : bool
        Start the recorder with ``--foxglove``: the session file also gets the
        Foxglove JSON channels (positions, fixes, the map as a grid).
    checkpoints : bool
        Start the matchers with ``--checkpoint-dir <out>/checkpoints``: a matcher
        restarted after a crash goes on from its last checkpoint (default True).
    zenoh_configs : Path or None
        A folder of zenoh json5 files, one per child (e.g. credentials of an ACL
        router, ``deploy/security/``): child ``NAME`` (``map``, ``simulator``,
        ``matcher-tercom``, ...) is started with ``--config NAME.json5``, else
        ``<service>.json5`` (``matcher.json5``), else ``client.json5`` (not for the
        router: ``router.json5`` only), when the file exists; the launcher's own session uses ``launcher.json5`` (else
        ``client.json5``). The bench's ``--mode``/``--connect``/``--listen`` still
        override what the files say.
    lease_s : float or None
        zenoh lease of every session of the run [s] (``--lease``; default
        :data:`BENCH_LEASE_S`); None keeps zenoh's 10 s.
    restart_policy : RestartPolicy
        How often a child that dies is restarted with its own command line
        (``services.runtime.supervision``); past that it is recorded as failed.
    fork_services : bool
        Start the services (not a ``wrap``-ped or external child) as forks of one
        warmed-up fork server (``services.runtime.forked_start``) rather than fresh
        interpreters; a forked child is restarted the same way (its command line's module and arguments), a
        fresh interpreter when no fork server can be had.
    """

    run_id: str
    out: Path
    source: list[str]
    map_args: list[str]
    labels: list[str]
    external: dict[str, str] = field(default_factory=dict)
    router: str | None = None
    timeout_s: float = 900.0
    log_level: str = "INFO"
    router_listen: str | None = None
    wrap: dict[str, list[str]] = field(default_factory=dict)
    remote: list[str] = field(default_factory=list)
    scenario: object = None  # the resolved ScenarioConfig when known (progress display)
    on_started: object = None  # optional callable(bench) run right after `start` is sent (fault-injection tests)
    foxglove: bool = False
    checkpoints: bool = True
    zenoh_configs: Path | None = None
    lease_s: float | None = BENCH_LEASE_S
    restart_policy: RestartPolicy = field(default_factory=RestartPolicy)
    fork_services: bool = True

    @property
    def realtime(self) -> float:
        """The source's pace (its ``--realtime``; 0: unpaced)."""
        return float(self.source[self.source.index("--realtime") + 1]) if "--realtime" in self.source else 0.0

    def zenoh_config_file(self, child: str, service: str | None = None) -> Path | None:
        """The file of :attr:`zenoh_configs` for ``child`` (then ``service``, then ``client``), or None."""
        if self.zenoh_configs is None:
            return None
        stems = (child, service or child) + (() if (service or child) == "router" else ("client",))
        for stem in dict.fromkeys(stems):
            path = Path(self.zenoh_configs) / f"{stem}.json5"
            if path.is_file():
                return path
        return None


#: The matchers of the default bench (issue: ``make bench``).
DEFAULT_BENCH_MATCHERS = ("ins", "tercom", "iccp", "sitan", "pf", "pc-mapf-gm", "mpf")


def one_line(text: str) -> str:
    """The first line of ``text`` (an error message shown on one line)."""
    return str(text).strip().splitlines()[0] if str(text).strip() else ""


def check_file(path, field: str, what: str) -> Path:
    """``path`` as a readable, non-empty regular file, else BenchError naming ``field``.

    A bare file name (no directory part) is looked up on the data path
    (``gravnav.data_path.find_data_file``), as the readers do.
    """
    from gravnav.data_path import find_data_file

    p = Path(path)
    if len(p.parts) == 1 and not p.is_absolute() and not p.exists():
        try:
            p = find_data_file(p.name)
        except FileNotFoundError:
            raise BenchError(f"{field}: {what} {p.name!r} is in none of the data folders (`gravnav data where` lists "
                             f"them, `gravnav data fetch` downloads the catalogued files)") from None
    if p.is_dir():
        raise BenchError(f"{field}: {str(p)!r} is a directory, not a {what}")
    if not p.exists():
        raise BenchError(f"{field}: {what} {str(p)!r} does not exist")
    if not p.is_file():
        raise BenchError(f"{field}: {str(p)!r} is not a regular file")
    try:
        with open(p, "rb") as fh:
            head = fh.read(1)
    except OSError as exc:
        raise BenchError(f"{field}: {what} {str(p)!r} cannot be read ({exc.strerror or exc})") from None
    if not head:
        raise BenchError(f"{field}: {what} {str(p)!r} is empty")
    return p


def check_options(*, seed: int = 0, realtime: float = 0.0, timeout_s: float = 900.0, log_level: str = "INFO",
                  router: str | None = None, remote: list[str] | None = None, external: dict | None = None) -> None:
    """Refuse, with one line naming the option, every argument of a bench run that cannot work (BenchError)."""
    import logging
    import math

    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BenchError(f"--seed: must be an integer >= 0 (numpy SeedSequence entropy), got {seed!r}")
    if not (isinstance(realtime, (int, float)) and math.isfinite(realtime) and realtime >= 0):
        raise BenchError(f"--realtime: must be a finite factor >= 0 (0 = unpaced), got {realtime!r}")
    if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
        raise BenchError(f"--timeout: must be a finite time > 0 [s], got {timeout_s!r}")
    if not isinstance(logging.getLevelName(str(log_level).upper()), int):
        raise BenchError(f"--log-level: unknown level {log_level!r} (DEBUG, INFO, WARNING, ERROR, CRITICAL)")
    if router is not None and ("/" not in router or not router.split("/", 1)[1]):
        raise BenchError(f"--router: an endpoint looks like proto/address, e.g. tcp/127.0.0.1:7447, got {router!r}")
    for field, labels in (("--remote", remote or []), ("--external", list(external or {}))):
        for label in labels:
            try:
                keys.check_chunk(label, "label")
            except ValueError as exc:
                raise BenchError(f"{field}: {exc}") from None


def check_scenario_files(scenario) -> None:
    """The map file (and track file) a resolved scenario reads exist and can be read (BenchError)."""
    if scenario.map.source != "synthetic":
        check_file(scenario.map.source, "map.source", "grid file")
    if scenario.trajectory.kind == "track" and scenario.trajectory.track:
        check_file(scenario.trajectory.track, "trajectory.track", "track file")


def _scenario(load) -> object:
    """``load()`` resolved (``resolve_cruise``) with its file checks; a config error as one-line BenchError."""
    from gravnav.scenario.world import resolve_cruise

    try:
        raw = load()
        check_scenario_files(raw)
        scenario = resolve_cruise(raw)
    except BenchError:
        raise
    except (ValueError, OSError) as exc:  # ConfigError is a ValueError, and names its field
        raise BenchError(one_line(exc)) from None
    check_scenario_files(scenario)
    return scenario


def _checked_run(labels: list[str], run_id: str | None, overrides: list[str] | None) -> tuple[str, list[str]]:
    """Refuse unknown matcher labels; the run id (new if None) and the ``--set`` arguments of the source."""
    from gravnav.experiment.results import new_run_id
    from gravnav.matchers.registry import available

    unknown = [m for m in labels if m not in available()]
    if unknown:
        raise BenchError(f"--matchers: unknown matcher(s) {', '.join(unknown)}; available: {', '.join(available())}")
    try:
        run_id = keys.check_chunk(run_id or new_run_id(), "run id")
        keys.run_info(run_id)
    except ValueError as exc:
        raise BenchError(f"--run-id: {exc}") from None
    return run_id, [a for item in overrides or [] for a in ("--set", item)]


def simulated_plan(preset: str, *, out: Path, seed: int = 0, matchers: list[str] | None = None,
                   overrides: list[str] | None = None, realtime: float = 0.0, external: dict[str, str] | None = None,
                   router: str | None = None, run_id: str | None = None, timeout_s: float = 900.0,
                   log_level: str = "INFO", remote: list[str] | None = None) -> BenchPlan:
    """The plan of a simulated bench run of scenario ``preset`` with ``seed``.

    The scenario is resolved here first, so a bad preset or override fails before
    any process starts, with the field named.
    """
    from gravnav.scenario.config import load_scenario

    check_options(seed=seed, realtime=realtime, timeout_s=timeout_s, log_level=log_level, router=router,
                  remote=remote, external=external)
    scenario = _scenario(lambda: load_scenario(preset, overrides_from(overrides)))
    labels = list(matchers) if matchers is not None else list(DEFAULT_BENCH_MATCHERS)
    run_id, sets = _checked_run(labels, run_id, overrides)
    source = ["services.simulator", "--preset", preset, *sets, "--seed", str(seed), "--matchers",
              ",".join(labels + list(external or {}) + list(remote or [])), "--realtime", str(realtime)]
    return BenchPlan(run_id=run_id, out=Path(out), source=source, map_args=["--from-run", run_id], labels=labels,
                     external=dict(external or {}), router=router, timeout_s=timeout_s, log_level=log_level,
                     remote=list(remote or []), scenario=scenario)


def expected_samples(plan: BenchPlan) -> int:
    """Matching samples the run will have (for the progress display; 0 when unknown)."""
    cfg = plan.scenario
    if cfg is None or cfg.sampling.match_interval_s == "auto":
        return 0
    return int(cfg.trajectory.duration_h * 3600.0 / cfg.sampling.match_interval_s) + 1


def cruise_plan(track: str, *, out: Path, grid: str | None = None, preset: str = "cruise", seed: int = 0,
                matchers: list[str] | None = None, overrides: list[str] | None = None, realtime: float = 0.0,
                external: dict[str, str] | None = None, router: str | None = None, run_id: str | None = None,
                timeout_s: float = 900.0, log_level: str = "INFO", remote: list[str] | None = None) -> BenchPlan:
    """The plan of a bench on a real cruise: the replayer is the source (track truth, measured gravity)."""
    check_options(seed=seed, realtime=realtime, timeout_s=timeout_s, log_level=log_level, router=router,
                  remote=remote, external=external)
    check_file(track, "--track", "track file")
    if grid is not None:
        check_file(grid, "--map", "grid file")
    scenario = _scenario(lambda: cruise_config(preset, track, grid, list(overrides or [])))
    labels = list(matchers) if matchers is not None else list(scenario.experiment.matchers)
    run_id, sets = _checked_run(labels, run_id, overrides)
    source = ["services.replayer", "--track", str(track), *(["--map", str(grid)] if grid else []), "--preset", preset,
              *sets, "--seed", str(seed), "--matchers", ",".join(labels + list(external or {}) + list(remote or [])),
              "--realtime", str(realtime)]
    return BenchPlan(run_id=run_id, out=Path(out), source=source, map_args=["--from-run", run_id], labels=labels,
                     external=dict(external or {}), router=router, timeout_s=timeout_s, log_level=log_level,
                     remote=list(remote or []), scenario=scenario)


def replay_plan(mcap_path: Path, *, out: Path, matchers: list[str] | None = None, realtime: float = 0.0,
                run_id: str | None = None, timeout_s: float = 900.0, log_level: str = "INFO") -> BenchPlan:
    """The plan of re-running the recorded matchers (or ``matchers``) on a recorded sensor stream."""
    from gravnav.experiment.results import new_run_id
    from gravnav.matchers.registry import available

    check_options(realtime=realtime, timeout_s=timeout_s, log_level=log_level)
    if not Path(mcap_path).is_file():
        raise BenchError(f"no such recording: {mcap_path}")
    try:
        info = recorded_run_info(mcap_path)
    except McapSessionError as exc:
        raise BenchError(str(exc)) from None
    labels = list(matchers) if matchers else [m for m in info.matchers if m in available()]
    if not labels:
        raise BenchError(f"{mcap_path}: none of the recorded matchers {list(info.matchers)} is registered here")
    try:
        run_id = keys.check_chunk(run_id or new_run_id(), "run id")
    except ValueError as exc:
        raise BenchError(f"--run-id: {exc}") from None
    source = ["services.replayer", "--mcap", str(mcap_path), "--realtime", str(realtime)]
    return BenchPlan(run_id=run_id, out=Path(out), source=source, map_args=["--from-run", run_id], labels=labels,
                     timeout_s=timeout_s, log_level=log_level)
