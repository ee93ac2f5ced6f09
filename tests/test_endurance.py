"""A 24-hour mission at full speed through the bench: every service's memory stays flat.

The launcher samples each child's resident set size about once a second while the
stream runs (``results["bench"]["rss_mb"]``). Flat means: what a service holds at
the end of the stream exceeds what it held half-way by at most a few MB plus a
small fraction, i.e. no growth with the length of the mission (the evaluator keeps
the truth only at the matching samples; matchers keep fixed-size windows). The
evaluator keeps, by design, what its results are made of: every fix (measured
1.7 KB a decoded fix), every sample (1.5 KB without the whole INS state's matrices)
and the bound's transition of every interval (2.3 KB); its allowance adds that for
the second half's samples (6.5 MB with three matchers), so what is checked is still
that nothing grows with the 43 200 epochs of a half (a leak of a few hundred bytes an epoch fails).
"""

from __future__ import annotations

import pytest

from services.bench_plan import simulated_plan

from services.launcher import Bench

#: What the evaluator keeps for each matching sample by design [KB]: a fix per matcher, the sample, a transition.
EVALUATOR_KB_PER_SAMPLE = {"per_matcher": 1.8, "fixed": 1.5 + 2.3}


@pytest.mark.slow
def test_a_24_hour_mission_keeps_every_service_flat(tmp_path):
    plan = simulated_plan("paper-sim", out=tmp_path / "day", seed=0, matchers=["ins", "tercom", "pf"],
                          overrides=["trajectory.duration_h=24"], timeout_s=900)
    results = Bench(plan).run()
    bus = results["bus"]
    assert bus["end_of_stream"]["epochs"] == 86401
    # This test is about memory. On a starved host a consumer can stall past zenoh's 5-s BLOCK wait and the
    # messages then in flight are lost (counted, bridged; docs/architecture.md, "Faults"): tolerate a small,
    # counted loss here, and print it.
    gaps = sum(s["gaps"] for s in bus["streams"])
    received = sum(s["received"] for s in bus["streams"])
    rss = results["bench"]["rss_mb"]
    print(f"24-h mission: {results['bench']['wall_s']:.1f} s wall, {results['bench']['recorder']['written']} messages, "
          f"{gaps} counted lost at the evaluator")
    assert gaps <= 0.05 * (received + gaps), (gaps, received)
    for name, r in rss.items():
        print(f"  {name:16s} RSS start {r['start']:6.1f}  mid {r['mid']:6.1f}  end of stream {r['end_of_stream']:6.1f} MB"
              f"  (after results {r['end']:6.1f}, max {r['max']:6.1f})")
    samples_half = 24 * 60 // 2
    kept_mb = samples_half * (3 * EVALUATOR_KB_PER_SAMPLE["per_matcher"] + EVALUATOR_KB_PER_SAMPLE["fixed"]) / 1024
    for name, r in rss.items():
        growth = r["end_of_stream"] - r["mid"]
        allowed = 8.0 + 0.05 * r["mid"] + (kept_mb if name == "evaluator" else 0.0)
        assert growth <= allowed, f"{name}: {growth:.1f} MB more in the second half of the mission (allowed {allowed:.1f})"
