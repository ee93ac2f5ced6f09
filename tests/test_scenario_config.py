"""Scenario presets resolve, and bad config fields give an error that names the field."""

import pytest

from gravnav.configio import ConfigError
from gravnav.scenario.config import load_scenario, parse_override, preset_names


def test_presets_ship_and_resolve():
    names = preset_names()
    for required in ("paper-sim", "strong", "flat", "striped"):
        assert required in names
    cfg = load_scenario("paper-sim")
    assert cfg.map.source == "AK_gulf_grav.nc"
    assert cfg.trajectory.kind == "lawnmower" and 4.0 <= cfg.trajectory.speed_kn <= 6.0
    assert cfg.trajectory.duration_h == pytest.approx(8.0)
    assert cfg.sampling.match_interval_s == 60.0 and cfg.gravimeter.noise_mgal == 0.5
    strong = load_scenario("strong")
    assert strong.map.synthetic == "strong" and strong.trajectory.start_frame == "map"
    # inherited from paper-sim
    assert strong.trajectory.speed_kn == cfg.trajectory.speed_kn


@pytest.mark.parametrize(
    "override, field",
    [
        ({"trajectory": {"speed_kn": "fast"}}, "trajectory.speed_kn"),
        ({"trajectory": {"speed_knots": 5}}, "trajectory.speed_knots"),
        ({"map": {"method": "nearest"}}, "map.method"),
        ({"ins": {"gyro_bias_deg_h": [1, 2]}}, "ins.gyro_bias_deg_h"),
        ({"gravimeter": {"noise_mgal": True}}, "gravimeter.noise_mgal"),
        ({"map": {"scale_sigmas_cells": [1.0]}}, "map.scale_sigmas_cells"),
        ({"trajectory": {"duration_h": -1.0}}, "trajectory.duration_h"),
        ({"experiment": {"seeds": 0}}, "experiment.seeds"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_fields_are_named(override, field):
    with pytest.raises(ConfigError) as exc:
        load_scenario("paper-sim", override)
    assert field in str(exc.value)


def test_unknown_preset_lists_the_available_ones():
    with pytest.raises(ConfigError, match="paper-sim"):
        load_scenario("no-such-scenario")


def test_override_parsing():
    assert parse_override("trajectory.duration_h=2") == {"trajectory": {"duration_h": 2}}
    assert parse_override("map.source=synthetic") == {"map": {"source": "synthetic"}}
    assert parse_override("experiment.matchers=['ins','pf']") == {"experiment": {"matchers": ["ins", "pf"]}}
    with pytest.raises(ConfigError, match="FIELD=VALUE"):
        parse_override("no-equals")


def test_toml_file_with_inherits(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('inherits = "strong"\nname = "mine"\n[trajectory]\nduration_h = 1.5\n')
    cfg = load_scenario(f)
    assert cfg.name == "mine" and cfg.trajectory.duration_h == 1.5 and cfg.map.synthetic == "strong"
    bad = tmp_path / "bad.toml"
    bad.write_text("[trajectory\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_scenario(bad)
