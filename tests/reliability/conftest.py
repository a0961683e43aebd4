"""Fixtures of the reliability tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]):  # type: ignore[no-untyped-def]
    """Run ``bsdf-bench ARGS`` in-process; returns (exit code, stdout, stderr)."""
    from bsdf_instrument.cli.main import main

    def run(*args: object) -> tuple[int, str, str]:
        capsys.readouterr()
        rc = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return rc, out, err

    return run
