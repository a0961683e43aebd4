"""Configuration messages that say what to write (issue 14, "Messages"): each case was a
silent surprise or a message that did not help before."""

from __future__ import annotations

from pathlib import Path

import pytest

from bsdf_instrument.config import load_sequence, schema_text
from bsdf_instrument.config.schema import MIN_ORIENTATION_TOLERANCE_ARCSEC, unit_hint
from bsdf_instrument.config.yamlio import load_text
from drivers.errors import ConfigurationError

DEMO = Path(__file__).parents[2] / "sequences" / "demo.yaml"


def _refused(tmp_path: Path, old: str, new: str) -> str:
    text = DEMO.read_text()
    assert old in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace(old, new))
    with pytest.raises(ConfigurationError) as exc:
        load_sequence(bad)
    return str(exc.value)


def test_range_with_a_unit_says_what_is_allowed(tmp_path: Path) -> None:
    # before: "'2mA' is not one of auto (choose one of auto)"
    msg = _refused(tmp_path, "range_a: auto", "range_a: 2mA")
    assert "'2mA' is not auto or a number in A (> 0)" in msg
    assert "write 0.002: 2 mA as a plain number in A" in msg
    msg = _refused(tmp_path, "range_a: auto", "range_a: fast")
    assert "is not auto or a number in A" in msg and "choose one of auto" not in msg


def test_number_with_its_unit_gets_the_plain_number() -> None:
    assert unit_hint("20 nA", "A") == "write 2e-08: 20 nA as a plain number in A"
    assert unit_hint("1PLC", "PLC") == "write 1: a plain number in PLC"
    assert unit_hint("fast", "A") is None and unit_hint("2 mm", "A") is None


def test_leading_zero_id_is_refused_not_read_as_octal(tmp_path: Path) -> None:
    # before: `id: 0012` became 10 (YAML 1.1 octal), then "expected a string, got 10"
    msg = _refused(tmp_path, "id: LAMBERTIAN-DEMO", "id: 0012")
    assert ":7: sample.id: 0012 has a leading zero: YAML 1.1 reads it as octal 10, YAML 1.2 " \
        "as 12" in msg and "quote it ('0012')" in msg
    quoted = tmp_path / "ok.yaml"
    quoted.write_text(DEMO.read_text().replace("id: LAMBERTIAN-DEMO", "id: '0012'"))
    assert load_sequence(quoted).sample["id"] == "0012"


def test_yaml_1_1_booleans_and_sexagesimal_read_as_1_2() -> None:
    doc = load_text("a: yes\nb: off\nc: 1:30\nd: True\ne: 0\nf: -0\ng: 0x1f\nh: 1.5:0\n")
    assert doc.data == {"a": "yes", "b": "off", "c": "1:30", "d": True, "e": 0, "f": 0,
                        "g": 31, "h": "1.5:0"}
    with pytest.raises(ConfigurationError, match="leading zero"):
        load_text("n: 09\n")  # not even octal: 1.1 reads a string, 1.2 the number 9


def test_yes_for_a_boolean_gets_a_hint(tmp_path: Path) -> None:
    from bsdf_instrument.config.schema import Context, Flag

    with pytest.raises(ConfigurationError, match="write true or false") as exc:
        Flag().validate("yes", ("x",), Context(load_text("x: yes\n")))
    assert "YAML 1.2" in str(exc.value)


def test_tolerance_below_the_tracker_resolution_names_the_likely_unit(tmp_path: Path) -> None:
    # before: accepted, then 15 warnings "calibration_tolerance_not_reached"
    msg = _refused(tmp_path, "tolerance_arcsec: 35 ", "tolerance_arcsec: 0.005 ")
    assert "tolerance_arcsec: 0.005 arcsec is below what the tracker resolves" in msg
    assert "was it in degrees? 0.005° = 18″: write 18" in msg
    tiny = _refused(tmp_path, "tolerance_arcsec: 35 ", "tolerance_arcsec: 1e-6 ")
    assert f"write at least {MIN_ORIENTATION_TOLERANCE_ARCSEC:g}" in tiny


def test_schema_lists_the_keys_of_limits_and_twin() -> None:
    # before: "limits: mapping (free)" and "twin: mapping (free)", nothing under them
    text = schema_text()
    assert "mapping (free)" not in "\n".join(ln for ln in text.splitlines()
                                             if ln.startswith(("limits:", "twin:")))
    assert "limits.keep_out.clearance_m: value [m]" in text
    assert "limits.stage.beta_min_deg: value [deg]" in text
    assert "twin.tracker.sigma_m: number in [0, 0.1] [m]; default 1e-05." in text
