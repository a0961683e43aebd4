"""The README's worked driver example is real code: it imports, registers and instantiates."""

from __future__ import annotations

import re
import sys
from pathlib import Path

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
