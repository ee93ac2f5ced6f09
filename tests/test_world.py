"""The seeded world of a scenario: deterministic, honest (truth != map), consistent streams."""

import numpy as np
import pytest

from gravnav.configio import ConfigError
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world, matcher_rng

SHORT = {"trajectory": {"duration_h": 1.5}}


@pytest.fixture(scope="module")
def paper_short():
    return load_scenario("paper-sim", SHORT)


def test_same_seed_same_world_other_seed_other_world(paper_short):
    a, b, c = build_world(paper_short, 3), build_world(paper_short, 3), build_world(paper_short, 4)
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.ins.p_ins, b.ins.p_ins)
    np.testing.assert_array_equal(a.truth.values, b.truth.values)
    assert not np.array_equal(a.z, c.z)
    assert not np.array_equal(a.ins.p_ins, c.ins.p_ins)
    assert not np.array_equal(a.truth.values, c.truth.values)
    # the geography does not depend on the run seed
    assert a.reference is c.reference


def test_truth_field_differs_from_the_matchers_map(paper_short):
    w = build_world(paper_short, 0)
    diff = w.truth.values - w.reference.values
    assert np.nanstd(diff) == pytest.approx(paper_short.world.map_error_sigma_mgal, rel=0.05)
    # measurements come from the truth, with the gravimeter noise on top
    resid = w.z - w.truth.interp(w.trajectory.p)
    assert np.std(resid) == pytest.approx(paper_short.gravimeter.noise_mgal, rel=0.05)
    assert abs(np.mean(resid)) < 0.05
    # along the track the truth departs from the reference map by the correlated error
    along = w.truth.interp(w.trajectory.p) - w.reference.interp(w.trajectory.p)
    assert np.std(along) > 0.2 and np.max(np.abs(along)) > 0.5


def test_stream_shapes_and_matching_samples(paper_short):
    w = build_world(paper_short, 0)
    n_raw = len(w.trajectory.t)
    assert n_raw == pytest.approx(1.5 * 3600 + 1, abs=1)
    epochs = list(w.raw_epochs())
    assert len(epochs) == n_raw
    samples = w.matching_samples()
    assert len(samples) == int(1.5 * 60) + 1
    assert [s.k for s in samples] == list(range(len(samples)))
    # tagged at the middles of their intervals: 0, 30, 90, 150, ... s
    np.testing.assert_allclose(np.diff([s.t for s in samples]), [30.0] + [60.0] * (len(samples) - 2))
    # delta_s sums to the INS displacement
    total = np.sum([s.delta_s for s in samples], axis=0)
    np.testing.assert_allclose(total, samples[-1].p_ins - samples[0].p_ins, atol=1e-6)
    # the INS drifts: P_INS grows, Q_k is a per-minute quantity far below P_INS
    assert np.trace(samples[-1].P_ins) > 10 * np.trace(samples[1].P_ins)
    assert np.sqrt(np.trace(samples[-1].Q_step)) < 0.2 * np.sqrt(np.trace(samples[-1].P_ins))
    p_true = w.truth_at([s.t for s in samples])
    np.testing.assert_array_equal(p_true[0], w.trajectory.p[0])


def test_the_mid_interval_tag_removes_the_systematic_residual(paper_short):
    """At the true track the averaged gravity matches the truth at the interval's middle (ALGORITHM.md §1 rev. 2).

    Tagged with the end of its interval it would carry a systematic residual far above
    the averaged gravimeter noise sigma_g / sqrt(60).
    """
    w = build_world(paper_short, 0)
    samples = w.matching_samples()[1:]
    z = np.array([s.z for s in samples])
    t_mid = np.array([s.t for s in samples])
    at_mid = z - w.truth.interp(w.truth_at(t_mid))
    at_end = z - w.truth.interp(w.truth_at(t_mid + 30.0))
    noise = paper_short.gravimeter.noise_mgal / np.sqrt(60.0)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(at_mid) < 1.6 * noise, (rms(at_mid), noise)
    assert rms(at_end) > 3.0 * rms(at_mid), (rms(at_end), rms(at_mid))


def test_belief_model_is_a_separate_object(paper_short):
    w = build_world(paper_short, 0)
    assert w.belief_model() is not w.belief_model()


def test_matcher_rng_is_stable_and_distinct():
    a = matcher_rng(5, "pf").random(3)
    np.testing.assert_array_equal(a, matcher_rng(5, "pf").random(3))
    assert not np.array_equal(a, matcher_rng(5, "pc-mapf-gm").random(3))
    assert not np.array_equal(a, matcher_rng(6, "pf").random(3))


def test_synthetic_scenarios_build():
    for name in ("strong", "flat", "striped"):
        w = build_world(load_scenario(name, {"trajectory": {"duration_h": 0.5}}), 0)
        assert np.isfinite(w.z).all()
        assert w.reference.frame is None


def test_track_off_the_map_is_a_named_error():
    cfg = load_scenario("strong", {"trajectory": {"start": [1.0e6, 0.0]}})
    with pytest.raises(ConfigError, match="trajectory"):
        build_world(cfg, 0)


def test_a_world_without_its_sensors_has_the_same_maps_truth_and_track(paper_short):
    full, bare = build_world(paper_short, 3), build_world(paper_short, 3, sensors=False)
    assert bare.ins is None and bare.z is None
    assert "truth" not in vars(bare)  # its truth field is built only when asked for (the evaluator never does)
    np.testing.assert_array_equal(bare.truth.values, full.truth.values)
    assert bare.truth is bare.truth
    import pickle

    np.testing.assert_array_equal(pickle.loads(pickle.dumps(bare)).truth.values, full.truth.values)  # still a value
    np.testing.assert_array_equal(bare.reference.values, full.reference.values)
    np.testing.assert_array_equal(bare.trajectory.p, full.trajectory.p)
    np.testing.assert_array_equal(bare.trajectory.t, full.trajectory.t)
    with pytest.raises(ValueError, match="without its sensors"):
        bare.matching_samples()


def test_the_truth_can_be_read_smoothly_while_the_matchers_read_bilinearly(paper_short):
    """world.truth_method: the gravimeter reads the same truth values another way, with the same noise; the bound
    linearizes that reading; "map" is the map's method."""
    from gravnav.configio import merge
    from gravnav.experiment.bound import bound_inputs

    as_map = build_world(paper_short, 2)
    explicit = build_world(load_scenario("paper-sim", merge(SHORT, {"world": {"truth_method": "bilinear"}})), 2)
    smooth = build_world(load_scenario("paper-sim", merge(SHORT, {"world": {"truth_method": "bicubic"}})), 2)
    np.testing.assert_array_equal(as_map.z, explicit.z)
    assert smooth.reference.method == "bilinear" and smooth.truth.method == "bicubic"
    np.testing.assert_array_equal(smooth.truth.values, as_map.truth.values)
    p = smooth.trajectory.p
    difference = smooth.truth.interp(p) - as_map.truth.interp(p)
    assert np.abs(difference).max() > 0.01  # mGal: the two readings differ between the nodes
    np.testing.assert_allclose(smooth.z - as_map.z, difference, atol=1e-9)
    samples = smooth.matching_samples()
    p_true, grad, _, _ = bound_inputs(smooth, samples)
    np.testing.assert_array_equal(grad, smooth.reference.gradient(p_true, "bicubic"))
    with pytest.raises(ConfigError, match="world.truth_method"):
        load_scenario("paper-sim", {"world": {"truth_method": "spline"}})
