"""Merged exports (issue 14, sequences): a run's acquire phases (``--phase all``) and several
runs of one sample (``export RUN_A RUN_B --output F``); runs of other samples or benches are
refused; duplicated fields are kept, one row each, told apart by the phase and run columns."""

from __future__ import annotations

import contextlib
import csv
import io
from pathlib import Path

import pytest

from bsdf_instrument.cli.main import main
from sequences import runner

SEQ = """\
sample: {{id: {sample}}}
phases:
  - characterise: {{}}
  - acquire:
      grid: {{theta_i_deg: [0], theta_s_deg: [15, 30]}}
      samples: 2
      calibration: none
      reference: {{samples: 2}}
      dark: {{samples: 2}}
  - acquire:
      grid: {{theta_i_deg: [0], theta_s_deg: [30, 45]}}
      samples: 2
      calibration: none
      reference: {{samples: 2}}
      dark: {{samples: 2}}
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("merge")
    out = {}
    for name, sample, seed in (("a", "SPL-1", 1), ("b", "SPL-1", 2), ("other", "SPL-2", 3)):
        seq = root / f"{name}.yaml"
        seq.write_text(SEQ.format(sample=sample))
        prepared = runner.prepare_new(seq, out=root / name, seed=seed)
        assert runner.execute(prepared, console=None).state == "finished"
        out[name] = root / name
    return out


def _cli(*args: str) -> tuple[int, str, str]:
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        rc = main(["export", *args])
    return rc, o.getvalue(), e.getvalue()


def _rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def test_phase_all_merges_a_runs_acquire_phases(runs: dict[str, Path]) -> None:
    rc, out, err = _cli(str(runs["a"]), "--phase", "all")
    assert rc == 0, err
    rows = _rows(Path(out.strip()))
    assert [(r["phase"], r["field_index"], r["theta_s_deg"]) for r in rows] == [
        ("acquire", "0", "15.0"), ("acquire", "1", "30.0"),
        ("acquire-2", "0", "30.0"), ("acquire-2", "1", "45.0")]  # θs = 30 twice: both kept


def test_several_runs_of_one_sample_merge_with_a_run_column(runs: dict[str, Path],
                                                            tmp_path: Path) -> None:
    from bsdf_instrument.store import RunStore

    rc, _, err = _cli(str(runs["a"]), str(runs["b"]), "--output", str(tmp_path / "m.csv"))
    assert rc == 0, err
    rows = _rows(tmp_path / "m.csv")
    ids = []
    for name in ("a", "b"):
        with RunStore.open(runs[name], read_only=True) as store:
            ids.append(store.run_id)
    assert [r["run"] for r in rows] == [ids[0]] * 4 + [ids[1]] * 4
    assert len({(r["run"], r["phase"], r["field_index"]) for r in rows}) == 8
    rc, _, err = _cli(str(runs["a"]), str(runs["b"]), "--format", "zemax", "--output",
                      str(tmp_path / "m.bsdf"))
    assert rc == 0, err
    assert f"runs {ids[0]}, {ids[1]} (acquire phases merged)" in (tmp_path / "m.bsdf").read_text()


def test_runs_of_another_sample_are_refused(runs: dict[str, Path], tmp_path: Path) -> None:
    rc, _, err = _cli(str(runs["a"]), str(runs["other"]), "--output", str(tmp_path / "x.csv"))
    assert rc == 2
    assert "cannot merge runs of different samples" in err
    assert "'SPL-1'" in err and "'SPL-2'" in err
    assert not (tmp_path / "x.csv").exists()


def test_a_merge_needs_an_output(runs: dict[str, Path]) -> None:
    rc, _, err = _cli(str(runs["a"]), str(runs["b"]))
    assert rc == 2 and "give --output FILE" in err
    rc, _, err = _cli(str(runs["a"]), str(runs["b"]), "--phase", "acquire-2", "--output", "x")
    assert rc == 2 and "several runs merge every acquire phase" in err


def test_runs_of_another_bench_are_refused() -> None:
    from types import SimpleNamespace

    from bsdf_instrument.exports import check_mergeable
    from drivers.errors import ConfigurationError

    def run(folder: str, bench: str) -> SimpleNamespace:
        return SimpleNamespace(run_dir=Path(folder), metadata={"sample": {"id": "SPL-1"}},
                               recorded_hashes=lambda: (bench, "seq"))

    check_mergeable([run("a", "1" * 64), run("b", "1" * 64)])  # type: ignore[list-item]
    with pytest.raises(ConfigurationError, match="cannot merge runs of different benches: a ran "
                                                 "on bench config 111111111111…, b on 222222"):
        check_mergeable([run("a", "1" * 64), run("b", "2" * 64)])  # type: ignore[list-item]
