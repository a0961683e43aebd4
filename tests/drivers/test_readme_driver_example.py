"""The README's worked driver example is real code: it imports, registers and instantiates."""

from __future__ import annotations

import re
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import pyvisa
from conformance.radiometer import RadiometerConformance

from drivers import registry
from drivers.interfaces import Radiometer

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_pm100_example_builds_through_the_registry(tmp_path: Path, monkeypatch) -> None:
    text = README.read_text(encoding="utf-8")
    block = re.search(r"```python\n(# my_lab_drivers/pm100.py\n.*?)```", text, re.S)
    assert block, "the README lost its driver example"
    pkg = tmp_path / "my_lab_drivers"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "pm100.py").write_text(block.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        inst = registry.create("radiometer", "my_lab_drivers.pm100:PM100", name="pm",
                               address="USB0::0x1313::0x8072::P000::INSTR")
        assert isinstance(inst, Radiometer)
        assert inst.link.address.startswith("USB0")
    finally:
        sys.modules.pop("my_lab_drivers.pm100", None)
        sys.modules.pop("my_lab_drivers", None)


PM100_SIM = """\
spec: "1.1"
devices:
  pm100:
    eom:
      USB INSTR: {q: "\\n", r: "\\n"}
    dialogues:
      - q: "*IDN?"
        r: "Thorlabs,PM100USB,P1000000,1.6.0"
      - q: "SENS:CORR:COLL:ZERO"
      - q: "MEAS:CURR?"
        r: "{RANDOM(0.000001, 0.000002, 1):.6E}"
    properties:
      auto_range:
        default: "ON"
        getter: {q: "SENS:CURR:RANG:AUTO?", r: "{}"}
        setter: {q: "SENS:CURR:RANG:AUTO {}"}
        specs: {type: str, valid: ["ON", "OFF"]}
      current_range:
        default: 1.0E-03
        getter: {q: "SENS:CURR:RANG?", r: "{:.3E}"}
        setter: {q: "SENS:CURR:RANG {}"}
        specs: {type: float, min: 1.0E-09, max: 1.0E-02}
resources:
  USB0::0x1313::0x8072::P1000000::INSTR:
    device: pm100
"""


class TestReadmePM100Conformance(RadiometerConformance):
    """The example as a driver developer would test it: the role's conformance suite."""

    @pytest.fixture
    def instrument(self, tmp_path: Path, monkeypatch) -> Iterator[Radiometer]:
        text = README.read_text(encoding="utf-8")
        block = re.search(r"```python\n(# my_lab_drivers/pm100.py\n.*?)```", text, re.S)
        assert block
        pkg = tmp_path / "my_lab_drivers"
        pkg.mkdir()
        (pkg / "__init__.py").write_text("")
        (pkg / "pm100.py").write_text(block.group(1))
        sim = tmp_path / "pm100.yaml"
        sim.write_text(PM100_SIM)
        monkeypatch.syspath_prepend(str(tmp_path))
        rm = pyvisa.ResourceManager(f"{sim}@sim")
        try:
            cls = registry.resolve("my_lab_drivers.pm100:PM100", "radiometer")
            inst = cls("pm", "USB0::0x1313::0x8072::P1000000::INSTR", rm=rm)
            inst.connect()
            yield inst
            inst.close()
        finally:
            rm.close()
            sys.modules.pop("my_lab_drivers.pm100", None)
            sys.modules.pop("my_lab_drivers", None)
