"""CLI messages that say what works (issue 14, "Messages"), each against a real demo run."""

from __future__ import annotations

from pathlib import Path

import pytest

from bsdf_instrument.cli.main import ORDER, build_parser


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One finished demo run with ``--verbose`` (its stderr kept)."""
    import contextlib
    import io

    from bsdf_instrument.cli.main import main

    out = tmp_path_factory.mktemp("demo") / "run"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", "demo", "--out", str(out), "--seed", "1", "--verbose"]) == 0
    return out, err.getvalue()


def test_verbose_shows_connections_transitions_and_the_reference(demo_run) -> None:  # type: ignore[no-untyped-def]
    _, err = demo_run
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if "|" not in ln]
    assert any(ln.startswith("[tracker] connected: identity ") for ln in lines)
    assert "state: state calibrating, source characterising, trigger calibrate" in lines
    assert any(ln.startswith("[acquire] reference: s src ") and "µA" in ln for ln in lines)
    assert not any("sequences." in ln for ln in lines)  # no logger names


def test_run_without_verbose_shows_no_info_events(tmp_path: Path, cli) -> None:  # type: ignore[no-untyped-def]
    rc, _, err = cli("run", "demo", "--out", tmp_path / "r", "--seed", "1")
    assert rc == 0 and "connected" not in err and "reference:" not in err


def test_export_of_a_missing_phase_lists_the_stored_ones(demo_run, cli) -> None:  # type: ignore[no-untyped-def]
    # before: "no points stored for phase 'acquire-3' (run or resume the sequence first)"
    rc, _, err = cli("export", demo_run[0], "--phase", "acquire-3")
    assert rc == 2
    assert "this run has points of acquire: give --phase acquire" in err


def test_run_on_a_finished_run_suggests_what_works(demo_run, cli) -> None:  # type: ignore[no-untyped-def]
    # before: "continue it with `bsdf-bench resume ...`", which refuses a finished run
    run_dir = demo_run[0]
    rc, _, err = cli("run", "demo", "--out", run_dir)
    assert rc == 2 and "holds a finished run" in err and "bsdf-bench resume" not in err
    assert f"bsdf-bench report {run_dir}" in err
    rc, _, err = cli("resume", run_dir)
    assert rc == 2 and "already finished" in err and "--out NEW_FOLDER" in err
    assert "sequences/demo.yaml" in err  # the sequence the run was started from


def test_help_lists_commands_in_the_order_of_work() -> None:
    # before: alphabetical (budget, emulate, export, instruments, report, resume, run, ...)
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = list(sub.choices)  # type: ignore[union-attr]
    assert names[:5] == ["sequence", "run", "resume", "report", "export"]
    assert [n for n in ORDER if n in names] == names[: len([n for n in ORDER if n in names])]


def test_export_format_has_help_and_its_default() -> None:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    text = " ".join(sub.choices["export"].format_help().split())  # type: ignore[union-attr]
    assert "(default: csv)" in text and "Zemax tabular" in text


def test_instruments_not_ready_gets_a_hint_and_exit_4(cli) -> None:  # type: ignore[no-untyped-def]
    # before: "[idle]" (the twin's tracker, not ready) with exit 0 and no hint
    from bsdf_instrument.cli.cmd_instruments import EXIT_NOT_READY

    rc, out, _ = cli("instruments", "--bench", "csl-config1")
    assert rc == EXIT_NOT_READY == 4
    lines = out.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("tracker"))
    assert lines[i + 1].split()[:2] == ["hint:", "not"]
    assert "`bsdf-bench run` initialises it at connect" in lines[i + 1]
