"""Third-party matchers join through the ``gravnav.matchers`` entry-point group."""

import sys
from pathlib import Path

import numpy as np
import pytest

from gravnav.experiment.runner import Case, run_case
from gravnav.matchers import registry
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world

PLUGIN_DIR = Path(__file__).resolve().parents[1] / "examples" / "plugin"


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """Install the example plugin the way pip would expose it: a dist-info with entry_points.txt."""
    dist = tmp_path / "gravnav_pmf_example-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: gravnav-pmf-example\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text("[gravnav.matchers]\nexample-pmf = gravnav_pmf_example:PointMassFilter\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    yield
    sys.modules.pop("gravnav_pmf_example", None)


def test_plugin_is_discovered_and_runs_like_a_builtin(installed_plugin):
    assert "example-pmf" in registry.available()
    cls = registry.matcher_class("example-pmf")
    assert cls.__module__ == "gravnav_pmf_example"
    with pytest.raises(ValueError, match="step_m"):
        registry.make_config("example-pmf", {"step_m": -1.0})
    with pytest.raises(ValueError, match="bogus"):
        registry.make_config("example-pmf", {"bogus": 1})
    cfg = load_scenario("strong", {"trajectory": {"duration_h": 2.0}})
    world = build_world(cfg, 1)
    samples = world.matching_samples()
    run = run_case(world, Case("example-pmf", "example-pmf"), samples)
    truth = world.truth_at([s.t for s in samples])
    err = np.linalg.norm(run.positions - truth, axis=-1)
    ins_err = np.linalg.norm(np.array([s.p_ins for s in samples]) - truth, axis=-1)
    # a working matcher on a strong field: clearly better than INS over the second hour
    assert np.sqrt(np.mean(err[60:] ** 2)) < 0.7 * np.sqrt(np.mean(ins_err[60:] ** 2))
    again = run_case(world, Case("example-pmf", "example-pmf"), samples)
    assert again.positions.tobytes() == run.positions.tobytes()


def test_unknown_matcher_names_the_available_ones():
    with pytest.raises(KeyError, match="pc-mapf-gm"):
        registry.matcher_class("no-such-matcher")
