"""Nothing poisons a run (issue 14, item 3).

A short bench (``strong`` cut to 1.2 h; matchers ins, tercom, pf and ``broken``, a
matcher that now and then gives a NaN position, started as an external process)
runs while a foreign zenoh client on its router publishes well-formed messages that
would poison it:

* on ``sensor/ins``, ``sensor/gravity``, ``sample`` and ``truth``, messages of a foreign publisher
  (one far in the future, t = 1e6 s, one at a plausible time), an ``end_of_stream``
  of a foreign publisher announcing 0 epochs;
* the same keys with the *source's* publisher id (spoofed) and t = 1e6 s;
* NaN / infinite positions, velocities, gravity, samples and a NaN fix (valid msgpack, valid
  schema shape, non-finite values);
* (no access control here) an evaluator ``done`` and a matcher ``done`` announcing 0
  fixes, under a publisher id that never held the service's liveliness token.

The fixes, tracks and scores must equal a clean offline run, every refused message
must be counted where it was refused, the broken matcher's NaN fixes must never reach
the bus and be scored as failed fixes (at the INS position, flagged diverged), and a
replay of the recording must reproduce the recorded fixes.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from gravnav.experiment.plan import load_experiment
from gravnav.experiment.runner import Case, MatcherRun, run_task, score_run
from gravnav.matchers.base import Fix as LibFix
from messages import keys
from messages.codec import EXT_NDARRAY, DecodeError, array_ext_payload, decode, encode
from messages.sequence import Stamper
from messages.examples import EXAMPLES
from messages.types import Control, Fix, GravitySample, InsSolution, Sample, ServiceStatus, Truth
from services.bench_plan import replay_plan, simulated_plan
from services.files.mcap_reader import iter_session
from services.files.sessions import compare_with_recording
from services.launcher import Bench
from services.runtime.run_context import fetch_run_info
from services.runtime.stream_source import payload_fields
from services.runtime.zenoh_config import zenoh_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
import broken_matcher  # noqa: E402  (registers "broken" in this process too, for the offline run)

PRESET = "strong"
DURATION_H = 1.2
MATCHERS = ["ins", "tercom", "pf"]
SEED = 11
ROUNDS = 3
#: 1.2 h streams in ~2.9 s at 1500x: the injection (right after ``start``) lands while everyone consumes.
REALTIME = 1500.0
BROKEN = f"{{python}} {Path(broken_matcher.__file__).resolve()} --run {{run}} --matcher {{label}} --mode client --connect {{connect}}"
FAR_FUTURE_NS = 1_000_000 * 1_000_000_000  # t = 1e6 s, far beyond the 1.2-h run


def with_value(msg, field: str, value) -> bytes:
    """``msg`` encoded with ``field`` replaced by ``value`` (a float, or an array sent as ext type 1)."""
    doc = msgpack.unpackb(encode(msg), raw=False)
    doc[field] = msgpack.ExtType(EXT_NDARRAY, array_ext_payload(np.asarray(value, dtype="<f8"))) \
        if isinstance(value, (list, np.ndarray)) else value
    return msgpack.packb(doc, use_bin_type=True)


def poison(run: str, source: str) -> dict[str, list[bytes]]:
    """The payloads, by key kind and by the counter that must count them."""
    intruder, spoofed = Stamper(run_id=run, publisher="intruder-1"), Stamper(run_id=run, publisher=source)
    p, v, cov = [1000.0, 2000.0], [3.0, 0.0], [[100.0, 0.0], [0.0, 100.0]]

    sample_fields = payload_fields(EXAMPLES["sample"])

    def sensors(st, t_ns):
        return {"ins": encode(st.make(InsSolution, t_ns=t_ns, position=p, velocity=v, covariance=cov)),
                "gravity": encode(st.make(GravitySample, t_ns=t_ns, anomaly_mgal=12.5)),
                "sample": encode(st.make(Sample, **{**sample_fields, "t_ns": t_ns, "end_t_ns": t_ns})),
                "truth": encode(st.make(Truth, t_ns=t_ns, position=p, velocity=v))}

    out = {f"{kind}/{counter}": [] for kind in ("ins", "gravity", "sample", "truth", "control", "fix")
           for counter in ("ignored_foreign", "rejected_time", "dropped_nonfinite")}
    status = {"received": 0, "published": 0, "dropped_malformed": 0, "gaps": 0}
    out["status-evaluator/refused"] = [encode(intruder.make(ServiceStatus, service="evaluator", state="done", **status,
                                                            detail={"results": "forged"}))]
    out["status-matcher-tercom/refused"] = [encode(intruder.make(ServiceStatus, service="matcher-tercom", state="done",
                                                                 **status, detail={"fixes": 0, "label": "tercom"}))]
    for t_ns in (FAR_FUTURE_NS, 600 * 1_000_000_000):  # far future, and a plausible time
        for kind, data in sensors(intruder, t_ns).items():
            out[f"{kind}/ignored_foreign"].append(data)
    for kind, data in sensors(spoofed, FAR_FUTURE_NS).items():
        out[f"{kind}/rejected_time"].append(data)
    ins = spoofed.make(InsSolution, t_ns=0, position=p, velocity=v, covariance=cov)
    out["ins/dropped_nonfinite"] += [with_value(ins, "position", [math.nan, 0.0]), with_value(ins, "velocity", [0.0, math.inf]),
                                     with_value(ins, "covariance", [[math.nan, 0.0], [0.0, 1.0]])]
    grav = spoofed.make(GravitySample, t_ns=0, anomaly_mgal=1.0)
    out["gravity/dropped_nonfinite"] += [with_value(grav, "anomaly_mgal", math.inf), with_value(grav, "anomaly_mgal", -math.inf)]
    sample = spoofed.make(Sample, **{**sample_fields, "t_ns": 0, "end_t_ns": 0})
    out["sample/dropped_nonfinite"] += [with_value(sample, "ins_position", [math.nan, 0.0]),
                                        with_value(sample, "anomaly_mgal", math.inf)]
    truth = spoofed.make(Truth, t_ns=0, position=p, velocity=v)
    out["truth/dropped_nonfinite"].append(with_value(truth, "position", [math.nan, math.nan]))
    fix = intruder.make(Fix, matcher="tercom", k=70, t_ns=70 * 60 * 1_000_000_000, position=p, covariance=None,
                        matched=True, diagnostics={}, compute_ms=1.0)
    out["fix/dropped_nonfinite"].append(with_value(fix, "position", [math.nan, 0.0]))
    out["control/ignored_foreign"].append(encode(intruder.make(Control, command="end_of_stream", detail={"epochs": 0})))
    for data in (out["ins/dropped_nonfinite"] + out["gravity/dropped_nonfinite"] + out["sample/dropped_nonfinite"]
                 + out["fix/dropped_nonfinite"]):
        with pytest.raises(DecodeError):  # the payloads really are what they claim: refused at decode
            decode(data)
    return out


@pytest.fixture(scope="module")
def poisoned_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("poison")
    sent: dict[str, int] = {}

    def inject(bench: Bench) -> None:
        run = bench.plan.run_id
        with zenoh.open(zenoh_config("client", connect=[bench.endpoint])) as session:
            payloads = poison(run, fetch_run_info(session, run, timeout_s=10).publisher)
            key_of = {"ins": keys.sensor_ins(run), "gravity": keys.sensor_gravity(run), "sample": keys.sample(run),
                      "truth": keys.truth(run),
                      "control": keys.control(run), "fix": keys.fix(run, "tercom"),
                      "status-evaluator": keys.status(run, "evaluator"),
                      "status-matcher-tercom": keys.status(run, "matcher-tercom")}
            pubs = {kind: session.declare_publisher(key) for kind, key in key_of.items()}
            for _ in range(ROUNDS):
                for name, datas in payloads.items():
                    for data in datas:
                        pubs[name.split("/")[0]].put(data)
                        sent[name] = sent.get(name, 0) + 1
                time.sleep(0.05)
            time.sleep(0.3)  # let the router forward before the session closes
            for p in pubs.values():
                p.undeclare()

    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=MATCHERS, overrides=[f"trajectory.duration_h={DURATION_H}"],
                          realtime=REALTIME, timeout_s=240, external={"broken": BROKEN})
    plan.on_started = inject
    results = Bench(plan).run()
    return out, results, sent


@pytest.fixture(scope="module")
def clean_offline():
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": DURATION_H}})
    run = exp.runs[0]
    return run_task(run.scenario, SEED, (*run.cases, Case("broken", "broken", {})))


def test_results_equal_a_clean_run(poisoned_run, clean_offline):
    out, results, _ = poisoned_run
    assert all(code == 0 for code in results["bench"]["exit_codes"].values()), results["bench"]["exit_codes"]
    tracks = np.load(out / "tracks" / f"{PRESET}-seed{SEED}.npz")
    for label in [*MATCHERS, "broken"]:
        np.testing.assert_array_equal(tracks[label], clean_offline["tracks"][label], err_msg=label)
        np.testing.assert_array_equal(tracks[label + ".cov"], clean_offline["tracks"][label + ".cov"], err_msg=label)
        assert results["matchers"][label]["rmse_m"] == pytest.approx(clean_offline["rows"][label]["rmse_m"], rel=1e-12)
    assert results["bus"]["end_of_stream"]["epochs"] == int(DURATION_H * 3600) + 1  # the source's own, not the forgery
    print("\nRMSE [m] under poison == clean: " + ", ".join(f"{m}={results['matchers'][m]['rmse_m']:.1f}"
                                                       for m in [*MATCHERS, "broken"]))


def test_every_refused_message_is_counted_where_it_was_refused(poisoned_run):
    _, results, sent = poisoned_run
    bus = results["bus"]
    # the matchers read the source's samples (and control), not the raw epochs
    expect_matcher = {"ignored_foreign": sent["sample/ignored_foreign"] + sent["control/ignored_foreign"],
                      "rejected_time": sent["sample/rejected_time"],
                      "dropped_nonfinite": sent["sample/dropped_nonfinite"]}
    # the evaluator reads the truth and the source's samples (and control, fixes)
    expect_evaluator = {"ignored_foreign": sent["truth/ignored_foreign"] + sent["sample/ignored_foreign"]
                        + sent["control/ignored_foreign"],
                        "rejected_time": sent["truth/rejected_time"] + sent["sample/rejected_time"],
                        "dropped_nonfinite": sent["truth/dropped_nonfinite"] + sent["sample/dropped_nonfinite"]
                        + sent["fix/dropped_nonfinite"]}
    print(f"\nsent {sent}")
    for label in [*MATCHERS, "broken"]:
        row = bus["matchers"][label]
        got = {k: row[k] for k in expect_matcher}
        print(f"{label}: refused {got}, malformed {row['dropped_malformed_by_matcher']}")
        assert got == expect_matcher, label
        assert row["dropped_malformed_by_matcher"] == expect_matcher["dropped_nonfinite"], label
        assert row["sensor_gaps_seen_by_matcher"] == 0 and row["matcher_status"] == "done", label
    got = {k: bus["evaluator"][k] for k in expect_evaluator}
    print(f"evaluator: refused {got}")
    assert got == expect_evaluator
    assert sum(s["gaps"] for s in bus["streams"]) == 0
    assert all(s["publisher"] != "intruder-1" for s in bus["streams"] if s["kind"] == "truth"), "foreign truth was taken"


def test_forged_statuses_from_outside_the_roster_are_refused_and_the_run_completes(poisoned_run):
    _, results, sent = poisoned_run
    refused = results["bench"]["refused_statuses"]
    print(f"\nlauncher refused {len(refused)} statuses: {refused[:2]}; evaluator refused "
          f"{results['bus']['evaluator']['refused_status']} matcher statuses")
    assert len(refused) == sent["status-evaluator/refused"] + sent["status-matcher-tercom/refused"]
    assert {r["key_service"] for r in refused} == {"evaluator", "matcher-tercom"}
    assert all(r["publisher"] == "intruder-1" for r in refused)
    assert results["bus"]["evaluator"]["refused_status"] == sent["status-matcher-tercom/refused"]
    assert results["bus"]["matchers"]["tercom"]["fixes_received"] == int(DURATION_H * 60) + 1  # not cut short


def test_a_matchers_nonfinite_fixes_never_reach_the_bus_and_score_as_failed(poisoned_run, clean_offline):
    out, results, _ = poisoned_run
    n = int(DURATION_H * 3600 / 60) + 1  # matching samples of the strong preset (one a minute)
    failed = broken_matcher.failed_samples(n)
    row, bus_row = results["matchers"]["broken"], results["bus"]["matchers"]["broken"]
    assert failed > 0 and bus_row["nonfinite_fixes"] == failed and row["failed_fixes"] == failed
    assert bus_row["fixes_published"] == bus_row["fixes_received"] == n - failed
    assert row["diverged_runs"] == 1 and clean_offline["rows"]["broken"]["failed_fixes"] == failed
    recorded = [decode(m.payload) for m in iter_session(out / "session.mcap", kinds=["fix"])]
    assert recorded and all(np.isfinite(f.position).all() for f in recorded)
    assert all(f.covariance is None for f in recorded if f.matcher == "broken" and f.k % 7 == 5)
    # scored at the INS position: the RMSE is that of the INS-only matcher (broken == ins wherever it is finite)
    assert row["rmse_m"] == pytest.approx(results["matchers"]["ins"]["rmse_m"], rel=1e-12)
    print(f"\nbroken: {failed} NaN fixes of {n} kept off the bus, scored as failed; RMSE {row['rmse_m']:.1f} m "
          f"= ins {results['matchers']['ins']['rmse_m']:.1f} m")


def test_a_replay_of_the_poisoned_recording_reproduces_its_fixes(poisoned_run, tmp_path):
    out, _, _ = poisoned_run
    plan = replay_plan(out / "session.mcap", out=tmp_path / "replay", matchers=MATCHERS, timeout_s=240)
    Bench(plan).run()
    verdict = compare_with_recording(out / "session.mcap", tmp_path / "replay" / "session.mcap", MATCHERS)
    print(f"\nreplay of the poisoned session: {verdict}")
    assert verdict["identical"], verdict


def test_a_failed_fix_is_scored_at_the_ins_position_and_flagged_diverged():
    p_true = np.zeros((4, 2))
    p_ins = np.full((4, 2), 30.0)
    fixes = [LibFix(k=k, t=float(k), position=np.array([3.0, 4.0]) if k != 2 else np.full(2, np.nan), covariance=None,
                    matched=True, diagnostics={}) for k in range(4)]
    run = MatcherRun("m", fixes, np.ones(4))
    row = score_run(run, p_true, score_from=0, success_radius_m=100.0, p_ins=p_ins)
    assert row["failed_fixes"] == 1 and row["diverged_steps"] == 1
    assert row["rmse_m"] == pytest.approx(math.sqrt((3 * 25.0 + 1800.0) / 4))  # 5 m three times, 42.4 m once
    assert row["n"] == 4 and row["n_missing"] == 0  # nothing left out of the score
