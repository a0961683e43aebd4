"""sequences.lazy: a module stand-in that imports on the first attribute read (the phases reach
the run's logging through it, so the preflight imports no structlog)."""

from __future__ import annotations

import sys

import pytest

from sequences import lazy


@pytest.fixture()
def probe_module(tmp_path, monkeypatch):
    name = "lazy_probe_module_s8"
    (tmp_path / f"{name}.py").write_text("LOADS = [1]\nVALUE = 'real'\n", encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, name, raising=False)
    yield name
    sys.modules.pop(name, None)


def test_imports_on_first_attribute_read_only(probe_module):
    mod = lazy.module(probe_module)
    assert probe_module not in sys.modules  # made, not imported
    assert "not imported yet" in repr(mod)
    assert mod.VALUE == "real"
    assert probe_module in sys.modules
    assert mod.LOADS is sys.modules[probe_module].LOADS  # the one module, executed once
    assert mod.LOADS == [1]


def test_writes_go_to_the_real_module(probe_module, monkeypatch):
    mod = lazy.module(probe_module)
    monkeypatch.setattr(mod, "VALUE", "patched")
    assert sys.modules[probe_module].VALUE == "patched"
    monkeypatch.undo()
    assert sys.modules[probe_module].VALUE == "real"


def test_a_missing_module_fails_at_first_use_naming_it():
    mod = lazy.module("no_such_module_s8")
    with pytest.raises(ModuleNotFoundError, match="no_such_module_s8"):
        _ = mod.anything


def test_phases_bind_the_real_logging_context():
    from sequences import logs
    from sequences.phases import acquire, common

    assert common.logs.bound is logs.bound
    assert acquire.logs.bound is logs.bound
