"""Fixtures of the live view's tests: a headless chromium (skipped where none is installed) and
a view server on 127.0.0.1 in this process."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from .cdp import Browser, chromium_path


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Browser]:
    pytest.importorskip("bokeh", reason="the view needs bokeh: pip install '.[view]'")
    pytest.importorskip("tornado", reason="the DevTools client uses tornado (bokeh's)")
    if chromium_path() is None:
        pytest.skip("no chromium on this machine (Debian: apt-get install chromium); "
                    ".ci/run installs it")
    b = Browser(tmp_path / "chromium-profile")
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def serve() -> Iterator[Callable[..., Any]]:
    """``serve(run_dir, interval_s=0.2, page_kw=None)`` → a started ViewServer (stopped after
    the test); ``page_kw`` goes to ``build_page``."""
    pytest.importorskip("bokeh", reason="the view needs bokeh: pip install '.[view]'")
    from bsdf_instrument.view.data import RunFollower
    from bsdf_instrument.view.page import build_page
    from bsdf_instrument.view.server import ViewServer

    started: list[Any] = []

    def start(run_dir: Path, interval_s: float = 0.2, page_kw: dict[str, Any] | None = None,
              **kw: Any) -> Any:
        follower = RunFollower(run_dir)
        server = ViewServer(follower, build_page(follower.incidences, interval_s=interval_s,
                                                 run_label=run_dir.name, **(page_kw or {})),
                            **kw)
        server.start()
        started.append(server)
        return server

    yield start
    for server in started:
        server.shutdown()
        server.follower.close()
