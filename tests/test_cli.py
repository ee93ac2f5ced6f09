"""The command line: scenario list/show/plot, data where, one-line errors naming the field."""

import subprocess
import sys

import pytest

from services.cli import main


def test_scenario_list_and_show(capsys):
    assert main(["scenario", "list"]) == 0
    out = capsys.readouterr().out
    for name in ("paper-sim", "strong", "flat", "striped"):
        assert name in out
    assert main(["scenario", "show", "paper-sim", "--set", "trajectory.duration_h=1"]) == 0
    out = capsys.readouterr().out
    assert '"duration_h": 1' in out and "AK_gulf_grav" in out
    assert "RMS gradient" in out and "INS drift" in out


def test_scenario_plot_writes_a_png(tmp_path, capsys):
    out = tmp_path / "scene.png"
    assert main(["scenario", "plot", "strong", "--set", "trajectory.duration_h=0.5", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_bad_field_is_one_clear_line(capsys):
    assert main(["scenario", "show", "paper-sim", "--set", "trajectory.speed_kn=fast"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trajectory.speed_kn" in err[0] and err[0].startswith("gravnav: error:")


def test_data_where_lists_the_search_order(capsys):
    assert main(["data", "where"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert any("shared/data" in line for line in out)


def test_console_script_help_has_examples():
    res = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "example:" in res.stdout and "--seeds" in res.stdout
