"""Bench and sequence files are data; instrument replies are checked; outputs stay in the run
folder; emulators listen on loopback unless told otherwise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.store import confined
from drivers.errors import ConfigurationError, ProtocolError
from drivers.interfaces import RadiometerReading, TrackerPoint
from drivers.transport import parse_number
from sequences.faults import check_reply
from sim.resources import bench_path

from .helpers import Flaky, proxy

TWIN = Path(bench_path("csl-config1"))


def _bench(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "b.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("payload", [
    "name: !!python/object/apply:os.system ['touch /tmp/pwned']\n",
    "name: !!python/name:os.system\n",
    "name: !custom x\n",
])
def test_yaml_tags_are_refused_nothing_is_evaluated(tmp_path: Path, payload: str) -> None:
    with pytest.raises(ConfigurationError):
        load_bench(_bench(tmp_path, payload))
    assert not Path("/tmp/pwned").exists()


def test_expressions_are_not_numbers(tmp_path: Path) -> None:
    path = _bench(tmp_path, f"extends: {TWIN}\nlimits:\n  stage: {{beta_max_deg: '170 + 5'}}\n")
    with pytest.raises(ConfigurationError, match="expected a finite number"):
        load_bench(path)


def test_oversized_and_alias_bomb_files_are_refused(tmp_path: Path) -> None:
    big = _bench(tmp_path, "name: x\n" + "#" * (1024 * 1024 + 10) + "\n")
    with pytest.raises(ConfigurationError, match="byte limit"):
        load_bench(big)
    bomb = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi", strict=True))
    with pytest.raises(ConfigurationError):
        load_sequence(_bench(tmp_path, bomb))


@pytest.mark.parametrize("driver,match", [
    ("os:system", "not a class"),
    ("subprocess:Popen", "is not a"),
    ("no_such_module_xyz:Thing", "no_such_module_xyz"),
])
def test_driver_code_only_from_registered_names_or_instrument_classes(
        tmp_path: Path, driver: str, match: str) -> None:
    from drivers.registry import resolve

    with pytest.raises(ConfigurationError, match=match):
        resolve(driver, "tracker")


def test_output_paths_stay_in_the_run_folder(tmp_path: Path) -> None:
    assert confined(tmp_path, "exports/points.csv") == tmp_path / "exports" / "points.csv"
    for bad in ("../escape.csv", "/etc/passwd", "exports/../../x"):
        with pytest.raises(ConfigurationError):
            confined(tmp_path, bad)
    (tmp_path / "link").symlink_to("/tmp")
    with pytest.raises(ConfigurationError):
        confined(tmp_path, "link/x.csv")


@pytest.mark.parametrize("reply", ["nan", "inf", "-Infinity", "0x1p3", "", "1_000", "+9.9E37x"])
def test_number_replies_are_strict(reply: str) -> None:
    with pytest.raises(ValueError):
        parse_number(reply)


def test_non_finite_measurements_are_protocol_errors_and_reconnected() -> None:
    with pytest.raises(ProtocolError, match="non-finite"):
        check_reply("radiometer", "read", RadiometerReading(float("nan"), 0.0, 1, False, 0.0))
    with pytest.raises(ProtocolError):
        check_reply("tracker", "measure", TrackerPoint("S0-1", np.array([0, np.inf, 0]),
                                                       np.zeros(3), 0.0))
    check_reply("stage", "move_to", 1.0)
    good = RadiometerReading(1e-6, 0.0, 1, False, 0.0)
    bad = RadiometerReading(float("nan"), 0.0, 1, False, 0.0)
    inner = Flaky([], value=bad)
    p, rec, _ = proxy(inner, reconnect_attempts=2)
    with pytest.raises(ProtocolError):  # every reply bad: fault after the reconnections
        p.read(1)
    assert rec.kinds("fault") == ["bad_reply"] * 3
    inner = Flaky([ProtocolError("truncated reply", instrument="radiometer")], value=good)
    p, rec, _ = proxy(inner)
    assert p.read(1) is good and rec.kinds("fault_recovered") == ["bad_reply"]


def test_emulators_bind_loopback_by_default() -> None:
    import inspect

    from sim.emulators.base import LOOPBACK, EmulatorServer

    assert LOOPBACK == "127.0.0.1"
    assert inspect.signature(EmulatorServer.__init__).parameters["host"].default == LOOPBACK
