"""The matcher benchmark's structure (its figures are the benchmark's business, not a test's)."""

import numpy as np

from gravnav.experiment.speed import particle_filter_scenario, step_floor, time_particle_filters


def test_the_step_floor_is_the_noise_draw_plus_one_lookup():
    maps, samples = particle_filter_scenario()
    floor = step_floor(500, maps, samples, steps=5)
    assert set(floor) == {"noise_ms", "lookup_ms", "floor_ms"}
    assert floor["noise_ms"] > 0 and floor["lookup_ms"] > 0
    assert np.isclose(floor["floor_ms"], floor["noise_ms"] + floor["lookup_ms"])


def test_the_particle_filter_benchmark_reports_the_yardstick_ratio_and_the_floor():
    out = time_particle_filters(ns=(200,), names=("pf", "bootstrap-1"), n_steps=5)
    for name in ("pf", "bootstrap-1"):
        row = out[name]["200"]
        assert row["n_steps"] == 5 and row["median_ms"] > 0 and row["peak_traced_mb"] > 0
    assert out["pf_speedup_vs_bootstrap_1"]["200"] > 0
    floor = out["step_floor"]["200"]
    assert np.isclose(floor["bootstrap_1_over_floor"], out["bootstrap-1"]["200"]["median_ms"] / floor["floor_ms"])


def test_the_first_messages_benchmark_delivers_every_large_message_over_loopback():
    # three real processes on 127.0.0.1 with the services' zenoh config; the figures are the benchmark's
    from benchmarks.bench_first_messages import LARGE_MESSAGES, one_mode

    out = one_mode(False, 4000)
    assert len(out["latency_ms"]) == LARGE_MESSAGES
    assert all(ms > 0 for ms in out["latency_ms"]) and len(out["first_two_ms"]) == 2
