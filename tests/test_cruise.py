"""Cruise scenarios: real ship tracks as the true trajectory, measured gravity as the gravimeter."""

import dataclasses
import json

import numpy as np
import pytest

from gravnav.configio import ConfigError, from_dict, to_dict
from gravnav.scenario.config import ScenarioConfig, load_scenario
from gravnav.scenario.cruise import resolve_cruise
from gravnav.scenario.world import build_world, matching_sampler_for
from gravnav.conventions import geodesic_m

CRUISES = ("cruise-dme28", "cruise-c2308", "cruise-ship03")
GEOMETRY = ("track-alaska", "track-tasman")


def first_samples(world, n):
    """The first ``n`` matching samples of a world, by the streaming sampler (the rest is not formed)."""
    sampler, out = world.sampler(), []
    for epoch in world.raw_epochs():
        sample = sampler.push(epoch)
        if sample is not None:
            out.append(sample)
            if len(out) == n:
                break
    return out


@pytest.fixture(scope="module")
def worlds():
    return {name: build_world(load_scenario(name), 0) for name in CRUISES + GEOMETRY}


def test_every_new_preset_builds_a_resolved_track_world(worlds):
    # how fast they build is a benchmark's business (no timed unit tests)
    for name in CRUISES + GEOMETRY:
        w = worlds[name]
        assert w.config.trajectory.kind == "track" and w.track is not None
        assert w.reference.contains(w.trajectory.p).all()
        # resolved: the interval is a number, the duration is the track's
        interval = w.config.sampling.match_interval_s
        assert isinstance(interval, float) and interval >= 1.0
        assert w.config.trajectory.duration_h == pytest.approx(w.track.duration_s / 3600.0)
        assert w.trajectory.duration == pytest.approx(w.track.duration_s, abs=1.0)
        assert matching_sampler_for(w.config, w.maps).match_interval_s == interval
        samples = first_samples(w, 12)
        t = np.array([s.t for s in samples])
        assert np.all(np.diff(t) > 0) and t[-1] <= 11 * interval
        # a sparse record is tagged at its own time (ALGORITHM.md §1: the mean time of the readings averaged)
        for s in samples[1:]:
            if s.n_z == 1:
                assert np.isfinite(w.z[int(round(s.t))]), (name, s.k, s.t)
        assert np.isfinite([s.z for s in samples]).mean() > 0.7


def test_measured_gravity_only_at_record_epochs(worlds):
    for name in CRUISES:
        w = worlds[name]
        tr = w.track
        assert w.config.gravimeter.source == "track"
        assert w.truth is w.reference  # no separate truth field for real gravity
        k = np.minimum(np.rint(tr.t[tr.measured]).astype(int), len(w.z) - 1)  # nearest 1-Hz epoch
        assert np.unique(k).size == k.size
        finite = np.flatnonzero(np.isfinite(w.z))
        np.testing.assert_array_equal(finite, k)
        np.testing.assert_array_equal(w.z[k], tr.gravity[tr.measured])  # no synthetic noise
        # the true track passes through the fixes (exactly when they fall on whole seconds)
        fixes = np.column_stack(w.reference.frame.forward(tr.lon, tr.lat))
        on = tr.t <= w.trajectory.t[-1]
        at = np.column_stack([np.interp(tr.t[on], w.trajectory.t, w.trajectory.p[:, i]) for i in (0, 1)])
        whole = np.all(tr.t == np.round(tr.t))
        np.testing.assert_allclose(at, fixes[on], atol=1e-6 if whole else 5.0)


def test_matching_interval_follows_the_data(worlds):
    assert worlds["cruise-dme28"].config.sampling.match_interval_s == 600.0  # 10-min records
    assert worlds["cruise-c2308"].config.sampling.match_interval_s == 1200.0  # gravity every ~20 min
    assert worlds["cruise-ship03"].config.sampling.match_interval_s == 60.0  # ~310 m at 10 kn
    assert worlds["track-alaska"].config.sampling.match_interval_s == 60.0  # fixed in the preset
    # never less than the raw sample period
    slow = resolve_cruise(load_scenario("cruise-ship03", {"sampling": {"sample_rate_hz": 0.01}}))
    assert slow.sampling.match_interval_s == 100.0
    # a number given stays
    fixed = resolve_cruise(load_scenario("cruise-dme28", {"sampling": {"match_interval_s": 300.0}}))
    assert fixed.sampling.match_interval_s == 300.0
    # an unresolved config still gets the right sampler
    w = worlds["cruise-c2308"]
    assert load_scenario("cruise-c2308").sampling.match_interval_s == "auto"
    assert matching_sampler_for(load_scenario("cruise-c2308"), w.maps).match_interval_s == 1200.0


def test_resolution_is_idempotent_and_survives_json():
    raw = load_scenario("cruise-dme28")
    once = resolve_cruise(raw)
    assert resolve_cruise(once) == once
    back = from_dict(ScenarioConfig, json.loads(json.dumps(to_dict(once))))
    assert back == once and back.trajectory.track_slice == (345, 489)
    paper = load_scenario("paper-sim")
    assert resolve_cruise(paper) is paper


def test_real_geometry_with_simulated_measurements(worlds):
    for name in GEOMETRY:
        w = worlds[name]
        assert w.config.gravimeter.source == "model" and w.config.trajectory.track_placement == "start"
        assert np.isfinite(w.z).all()  # a reading every epoch
        resid = w.z - w.truth.interp(w.trajectory.p)
        assert np.std(resid) == pytest.approx(w.config.gravimeter.noise_mgal, rel=0.05)
        assert w.truth is not w.reference
        # the first fix is at trajectory.start, and the track keeps its shape
        start = np.array(w.reference.frame.forward(*w.config.trajectory.start))
        np.testing.assert_allclose(w.trajectory.p[0], start, atol=1e-6)
        tr = w.track
        p = w.trajectory.p[np.rint(tr.t).astype(int)]
        np.testing.assert_allclose(np.hypot(*(p - p[0]).T), geodesic_m(tr.lon[0], tr.lat[0], tr.lon, tr.lat),
                                   rtol=5e-3, atol=50.0)


def test_ins_drifts_away_from_the_true_track(worlds):
    for name in ("cruise-dme28", "track-alaska"):
        w = worlds[name]
        err = np.linalg.norm(w.ins.p_ins - w.trajectory.p, axis=-1)
        hour = 3600
        assert err[0] < 50.0
        assert err[hour] < err[4 * hour] < np.max(err[8 * hour:])
        assert np.max(err) > 1000.0
    # seeds give different INS errors on the same true track
    w = worlds["track-alaska"]
    other = build_world(w.config, 1)
    np.testing.assert_array_equal(other.trajectory.p, w.trajectory.p)
    assert not np.array_equal(other.ins.p_ins, w.ins.p_ins)


def test_off_map_only_when_allowed():
    small = {"map": {"region": [156.0, 160.0, 20.0, 24.0]}, "trajectory": {"track_slice": [345, 420]}}
    with pytest.raises(ConfigError, match="allow_off_map"):
        build_world(load_scenario("cruise-dme28", small), 0)
    allowed = {**small, "trajectory": {"track_slice": [345, 420], "allow_off_map": True}}
    w = build_world(load_scenario("cruise-dme28", allowed), 0)
    off = ~w.reference.contains(w.trajectory.p)
    assert 0 < off.mean() < 1
    assert np.isnan(w.reference.interp(w.trajectory.p[off])).all()
    assert np.isfinite(w.z[off]).any()  # the ship still measured there
    # simulated readings: NaN off the map
    edge = {"trajectory": {"start": [-135.6, 55.2], "allow_off_map": True, "track_slice": [3480, 3560]}}
    m = build_world(load_scenario("track-alaska", edge), 0)
    off = ~m.reference.contains(m.trajectory.p)
    assert off.any() and np.isnan(m.z[off]).all() and np.isfinite(m.z[~off]).all()


def test_bias_is_added_to_real_gravity_noise_is_not():
    cfg = load_scenario("cruise-ship03", {"gravimeter": {"bias_mgal": 5.0, "noise_mgal": 3.0},
                                          "trajectory": {"track_slice": [0, 100]}, "belief": {"calibration_h": 0.0}})
    w = build_world(cfg, 0)
    k = np.minimum(np.rint(w.track.t).astype(int), len(w.z) - 1)
    np.testing.assert_allclose(w.z[k], w.track.gravity + 5.0, atol=1e-12)


@pytest.mark.parametrize(
    "override, field",
    [
        ({"trajectory": {"kind": "track", "track": None}}, "trajectory.track"),
        ({"gravimeter": {"source": "track"}}, "gravimeter.source"),
        ({"gravimeter": {"source": "satellite"}}, "gravimeter.source"),
        ({"sampling": {"match_interval_s": "auto"}}, "sampling.match_interval_s"),
        ({"sampling": {"match_interval_s": "often"}}, "sampling.match_interval_s"),
        ({"trajectory": {"kind": "track", "track": "c2308.txt", "track_slice": [5, 5]}}, "trajectory.track_slice"),
        ({"trajectory": {"track_placement": "somewhere"}}, "trajectory.track_placement"),
        ({"trajectory": {"allow_off_map": "yes"}}, "trajectory.allow_off_map"),
    ],
)
def test_config_errors_name_the_field(override, field):
    with pytest.raises(ConfigError) as exc:
        load_scenario("paper-sim", override)
    assert field in str(exc.value)


def test_build_time_errors_name_the_field():
    with pytest.raises(ConfigError, match="trajectory.track:.*no_such_cruise"):
        build_world(load_scenario("cruise-dme28", {"trajectory": {"track": "no_such_cruise.m77t"}}), 0)
    with pytest.raises(ConfigError, match="trajectory.track_slice"):
        resolve_cruise(load_scenario("cruise-dme28", {"trajectory": {"track_slice": [90000, 90010]}}))
    with pytest.raises(ConfigError, match="gravimeter.source"):  # no gravity in these c2308 records
        resolve_cruise(load_scenario("cruise-c2308", {"trajectory": {"track_slice": [0, 20]}, "belief": {"calibration_h": 0}}))
    with pytest.raises(ConfigError, match="trajectory.track_placement"):
        build_world(load_scenario("strong", {"trajectory": {"kind": "track", "track": "c2308.txt",
                                                            "track_slice": [3480, 3500]}}), 0)


def test_track_shape_over_a_synthetic_map():
    cfg = load_scenario("strong", {"trajectory": {"kind": "track", "track": "c2308.txt", "track_slice": [3480, 3560],
                                                  "track_placement": "start", "start": [-30000.0, 20000.0]}})
    w = build_world(cfg, 0)
    np.testing.assert_allclose(w.trajectory.p[0], [-30000.0, 20000.0], atol=1e-6)
    assert np.isfinite(w.z).all() and w.config.trajectory.duration_h == pytest.approx(w.track.duration_s / 3600)
    assert dataclasses.replace(w.config, trajectory=cfg.trajectory) == cfg
