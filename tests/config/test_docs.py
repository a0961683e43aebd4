"""docs/files.md stays true: its examples load, its table lists every validated field."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bsdf_instrument.config import load_bench, load_sequence, schema_fields
from drivers.errors import ConfigurationError

DOC = Path(__file__).parents[2] / "bsdf_instrument" / "docs" / "files.md"


def _blocks() -> list[str]:
    return re.findall(r"```yaml\n(.*?)```", DOC.read_text(), flags=re.S)


def test_worked_examples_load(tmp_path: Path) -> None:
    bench_text, seq_text = _blocks()[:2]
    (tmp_path / "lab-common.yaml").write_text("name: common\nvisa_library: '@py'\n")
    (tmp_path / "lab.yaml").write_text(bench_text)
    b = load_bench(tmp_path / "lab.yaml")
    assert b.name == "lab-bench" and len(b.instruments) == 4 and b.geometry is not None
    (tmp_path / "demo.yaml").write_text(seq_text)
    s = load_sequence(tmp_path / "demo.yaml")
    assert s.phases[1].fields.shape == (6, 4) and s.phases[2].fields.shape == (28, 4)


def test_worked_sequence_passes_sequence_check(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 14: the example had θi = θs = 0 (α = 0), which `sequence check` refuses."""
    from bsdf_instrument.cli.main import main

    (tmp_path / "demo.yaml").write_text(_blocks()[1])
    assert main(["sequence", "check", str(tmp_path / "demo.yaml")]) == 0, capsys.readouterr()
    assert ": ok" in capsys.readouterr().out


def test_quoted_error_messages_are_real(tmp_path: Path) -> None:
    bench_text, seq_text = _blocks()[:2]
    text = DOC.read_text()
    (tmp_path / "lab-common.yaml").write_text("name: common\n")
    (tmp_path / "lab.yaml").write_text(bench_text.replace("focal_length_m", "focal_lenght_m"))
    with pytest.raises(ConfigurationError) as exc:
        load_bench(tmp_path / "lab.yaml")
    assert f"`{str(exc.value).replace(str(tmp_path) + '/', '')}`" in text
    (tmp_path / "demo.yaml").write_text(seq_text.replace("theta_i_deg: [0, 30, 45, 70]",
                                                         "theta_i_deg: [0, 95]"))
    with pytest.raises(ConfigurationError) as exc:
        load_sequence(tmp_path / "demo.yaml")
    assert f"`{str(exc.value).replace(str(tmp_path) + '/', '')}`" in text


def test_every_field_is_documented() -> None:
    """files.md lists every field; the keys of ``limits:`` and ``twin:`` (which ``sequence
    schema`` lists too) are documented in safety.md and twin.md."""
    text = DOC.read_text()
    safety = (DOC.parent / "safety.md").read_text()
    twin = (DOC.parent / "twin.md").read_text()
    missing = []
    for f in schema_fields():
        if f.path.startswith("limits."):
            leaf = f.path.rsplit(".", 1)[-1]
            ok = re.search(r"[`\s{,]" + re.escape(leaf) + r"\b", safety) is not None
        elif f.path.startswith("twin."):
            ok = f"`{f.path.removeprefix('twin.')}`" in twin
        else:
            ok = f"`{f.path}`" in text
        if not ok:
            missing.append(f.path)
    assert not missing
