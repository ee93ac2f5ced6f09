"""Malformed payloads injected onto the sensor and truth keys of a running bench.

A short bench (the ``strong`` scenario cut to 1.2 h; matchers ins, tercom, pf)
runs while an extra zenoh client on the bench's router publishes undecodable
payloads (random bytes, a valid message of the wrong kind for the key, a
truncated message) on ``gravnav/<run>/sensor/ins``, ``.../sensor/gravity``,
``.../sample`` (what the matchers read) and ``.../truth``. The services must drop and
count every one of them (the recorder all, the matchers those on ``sample``, the
evaluator those on ``truth``) and produce
exactly the fixes of a clean offline run.

Only *undecodable* payloads are injected: a well-formed message of the right
kind from a foreign publisher decodes and would be accepted (with its own
sequence stream); keeping such publishers off the bus is the job of zenoh
authentication and access control (ACL), not of the codec.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import zenoh

from gravnav.experiment.plan import load_experiment
from gravnav.experiment.runner import run_task
from messages import keys
from messages.codec import encode
from messages.examples import EXAMPLES
from services.runtime.zenoh_config import zenoh_config
from services.bench_plan import simulated_plan
from services.launcher import Bench

PRESET = "strong"
DURATION_H = 1.2
MATCHERS = ["ins", "tercom", "pf"]
SEED = 5
ROUNDS = 4  # each round puts the three kinds of garbage on each of the three keys
#: Sensor pacing [x real time]: 1.2 h streams in ~2.9 s, so the injection (~0.4 s, right after
#: ``start``) surely lands while every service is still consuming.
REALTIME = 1500.0


def garbage(wrong_kind) -> list[bytes]:
    """Three undecodable payloads for a key: random bytes, a foreign kind, a truncated message."""
    valid = encode(wrong_kind)
    return [os.urandom(37), valid, valid[: len(valid) // 2]]


@pytest.fixture(scope="module")
def injected_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("inject")
    injected = {"ins": 0, "gravity": 0, "sample": 0, "truth": 0}

    def inject(bench: Bench) -> None:
        run = bench.plan.run_id
        targets = {  # key -> a message of another kind (decodes, but not as what the key expects)
            "ins": (keys.sensor_ins(run), EXAMPLES["gravity"]),
            "gravity": (keys.sensor_gravity(run), EXAMPLES["ins"]),
            "sample": (keys.sample(run), EXAMPLES["gravity"]),
            "truth": (keys.truth(run), EXAMPLES["gravity"]),
        }
        with zenoh.open(zenoh_config("client", connect=[bench.endpoint])) as session:
            pubs = {name: session.declare_publisher(key) for name, (key, _) in targets.items()}
            for _ in range(ROUNDS):
                for name, (_, other) in targets.items():
                    for payload in garbage(other):
                        pubs[name].put(payload)
                        injected[name] += 1
                time.sleep(0.02)
            time.sleep(0.3)  # let the router forward before the session closes
            for p in pubs.values():
                p.undeclare()

    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=MATCHERS,
                          overrides=[f"trajectory.duration_h={DURATION_H}"], realtime=REALTIME, timeout_s=240)
    plan.on_started = inject
    results = Bench(plan).run()
    return out, results, injected


@pytest.fixture(scope="module")
def clean_offline():
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": DURATION_H}})
    run = exp.runs[0]
    return run_task(run.scenario, SEED, run.cases)


def test_services_drop_and_count_every_injected_payload(injected_run):
    _, results, injected = injected_run
    assert all(code == 0 for code in results["bench"]["exit_codes"].values()), results["bench"]["exit_codes"]
    bus = results["bus"]
    sensor = injected["sample"]  # the matchers read the source's samples, not the raw epochs
    seen = {label: m["dropped_malformed_by_matcher"] for label, m in bus["matchers"].items()}
    evaluator = bus["evaluator"]["dropped_malformed"]
    print(f"\ninjected: {injected}; dropped per matcher (sample key): {seen}; "
          f"dropped by evaluator (truth and sample keys): {evaluator}; streaming took {results['bench']['stream_s']} s")
    assert sensor > 0 and injected["truth"] > 0
    for label in MATCHERS:
        assert seen[label] == sensor, label
        assert bus["matchers"][label]["matcher_status"] == "done", label
        assert bus["matchers"][label]["sensor_gaps_seen_by_matcher"] == 0, label
    assert evaluator == injected["truth"] + injected["sample"]  # it takes the source's samples too
    assert sum(s["gaps"] for s in bus["streams"]) == 0


def test_fixes_equal_a_clean_run(injected_run, clean_offline):
    out, results, _ = injected_run
    tracks = np.load(out / "tracks" / f"{PRESET}-seed{SEED}.npz")
    for label in MATCHERS:
        np.testing.assert_array_equal(tracks[label], clean_offline["tracks"][label], err_msg=label)
        np.testing.assert_array_equal(tracks[label + ".cov"], clean_offline["tracks"][label + ".cov"], err_msg=label)
        assert results["matchers"][label]["rmse_m"] == pytest.approx(clean_offline["rows"][label]["rmse_m"], rel=1e-12)
    print("\nRMSE [m] with injection == clean: "
          + ", ".join(f"{m}={results['matchers'][m]['rmse_m']:.1f}" for m in MATCHERS))
