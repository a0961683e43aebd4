"""`bsdf-bench budget`: the paper's configurations, the JSON contract and bad input."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import pytest

from bsdf_instrument.cli.main import main

KEYS = {"frame_errors_arcsec", "frames_total_arcsec", "position_error_m", "charac_arcsec",
        "angle_error_arcsec", "bsdf_rel_error_rss", "bsdf_rel_error_sum"}


def _json(capsys, *argv: str) -> dict:
    assert main(["budget", "--json", *argv]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.count("\n") == 1
    return json.loads(out)


def test_json_configuration_1(capsys) -> None:
    data = _json(capsys)
    assert data.keys() >= KEYS
    assert [round(x, 2) for x in data["frame_errors_arcsec"]] == [2.92, 2.92, 2.92, 4.86]
    assert round(data["frames_total_arcsec"], 2) == 7.01
    assert data["position_error_m"] == pytest.approx(20e-6)
    assert data["charac_arcsec"] == pytest.approx(4.83, abs=0.005)
    assert data["angle_error_arcsec"] == pytest.approx(
        math.hypot(11.8, data["charac_arcsec"]), rel=1e-12)
    ang = math.radians(data["angle_error_arcsec"] / 3600)
    tan70 = math.tan(math.radians(70))
    assert data["bsdf_rel_error_rss"] == pytest.approx(math.sqrt(2) * tan70 * ang, rel=1e-12)
    assert data["bsdf_rel_error_sum"] == pytest.approx(2 * tan70 * ang, rel=1e-12)


def test_json_configuration_2(capsys) -> None:
    data = _json(capsys, "--baselines", "1", "1", "1", "0.3", "--control-error", "14.2")
    assert [round(x, 2) for x in data["frame_errors_arcsec"]] == [2.92, 2.92, 2.92, 9.72]
    assert round(data["frames_total_arcsec"], 2) == 10.96
    assert data["angle_error_arcsec"] == pytest.approx(15.00, abs=0.005)
    # Eq. 5 RSS at 70°/70° with this angle error: close to the paper's 0.028 % (at 14.9").
    assert data["bsdf_rel_error_rss"] * 100 == pytest.approx(0.028, abs=0.0005)


def test_options_change_the_numbers(capsys) -> None:
    base = _json(capsys)
    tof = _json(capsys, "--tracker-error", "20e-6")
    assert tof["frames_total_arcsec"] == pytest.approx(2 * base["frames_total_arcsec"], rel=1e-6)
    assert tof["position_error_m"] == pytest.approx(40e-6)
    low = _json(capsys, "--theta-i", "45", "--theta-s", "45")
    assert low["bsdf_rel_error_rss"] < base["bsdf_rel_error_rss"]
    theo = _json(capsys, "--theodolite-error", "0", "--tof-error", "1e-9",
                 "--theodolite-distance", "1000", "--mirror-distance", "1000")
    assert theo["charac_arcsec"] < 0.01


def test_table_output(capsys) -> None:
    assert main(["budget"]) == 0
    out, _ = capsys.readouterr()
    assert "7.01 arcsec" in out and "eq. 19" in out and "20.00 um" in out
    assert "0.0240 %" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--baselines", "1", "1", "1"], "--baselines"),
        (["--baselines", "1", "1", "1", "0.6", "2"], "got 5"),
        (["--baselines", "1", "1", "0", "0.6"], "'0'"),
        (["--tracker-error", "-1e-5"], "--tracker-error: '-1e-5'"),
        (["--tracker-error=-1e-5"], "--tracker-error: '-1e-5'"),
        (["--tof-error", "-2."], "--tof-error: '-2.'"),
        (["--tracker-error", "abc"], "'abc' is not a number"),
        (["--mirror-distance", "0"], "--mirror-distance: '0'"),
        (["--theodolite-distance", "nan"], "--theodolite-distance"),
        (["--theta-i", "90"], "--theta-i: '90'"),
        (["--theta-s", "-5"], "--theta-s: '-5'"),
        (["--control-error", "x"], "--control-error: 'x'"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, argv, needle) -> None:
    try:
        code = main(["budget", *argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and needle in err
    assert "Traceback" not in err


def test_installed_script() -> None:
    exe = shutil.which("bsdf-bench") or str(
        __import__("pathlib").Path(sys.executable).with_name("bsdf-bench"))
    ok = subprocess.run([exe, "budget", "--json"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert round(json.loads(ok.stdout)["frames_total_arcsec"], 2) == 7.01
    bad = subprocess.run([exe, "budget", "--baselines", "1", "1"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
