"""The console: one line per event, human units, no logger names; ``--verbose`` shows the info
events (issue 14: "15 raw warnings with 14-digit floats and logger names")."""

from __future__ import annotations

import io
import logging
from pathlib import Path

from sequences import logs


def _lines(tmp_path: Path, level: int) -> list[str]:
    out = io.StringIO()
    with logs.run_logging(tmp_path, "r1", console=out, console_level=level):
        log = logs.get_logger("sequences.machine")
        with logs.bound(phase="calibrate", field=3):
            log.warning("calibration_tolerance_not_reached", error_arcsec=16.701283306936812,
                        selected_error_arcsec=4.553541797832084, tolerance_arcsec=1.0,
                        iterations=3)
        with logs.bound(instrument="tracker"):
            log.info("connected", identity="SimTracker", address="twin://tracker")
        log.info("reference", s_src_a=0.00010000080248270011, s_dark_a=5.010341618088147e-13)
        log.info("summary", state="finished", points={"acquire": 16})
    return out.getvalue().splitlines()


def test_a_warning_is_one_line_in_human_units(tmp_path: Path) -> None:
    lines = _lines(tmp_path, logging.WARNING)
    assert lines == ["warning [calibrate, field 3] calibration tolerance not reached: "
                     "error 16.7″, selected error 4.6″, tolerance 1.0″, iterations 3"]
    assert "sequences.machine" not in lines[0]


def test_verbose_shows_connections_and_the_reference(tmp_path: Path) -> None:
    lines = _lines(tmp_path, logging.INFO)
    assert "[tracker] connected: identity SimTracker, address twin://tracker" in lines
    assert "reference: s src 100 µA, s dark 501 fA" in lines
    assert not any(ln.startswith("summary") for ln in lines)  # the closing summary prints it
    assert len(lines) == 3


def test_every_event_still_in_the_json_file(tmp_path: Path) -> None:
    _lines(tmp_path, logging.WARNING)
    text = (tmp_path / logs.LOG_FILE).read_text()
    assert '"error_arcsec": 16.701283306936812' in text and '"event": "connected"' in text


def test_multiline_values_stay_on_one_line() -> None:
    line = logs.console_line({"level": "error", "event": "fault", "detail": "a\nb",
                              "hint": "check\nit"})
    assert "\n" not in line and line == "error fault: detail a b (check it)"


def test_the_log_timestamp_is_structlogs_iso_utc_format(monkeypatch: object) -> None:
    """The run log's timestamp (formatted once per second) reads as structlog's
    ``TimeStamper(fmt="iso", utc=True)``: microseconds, ``Z``, no fraction when it is zero."""
    import datetime as dt
    import time

    import structlog

    ref = structlog.processors.TimeStamper(fmt="iso", utc=True)
    for ns in (1_797_000_000_123_456_789, 1_797_000_000_000_000_000, 1_797_000_001_000_999_000,
               1_797_000_001_999_999_999):
        monkeypatch.setattr(time, "time_ns", lambda ns=ns: ns)  # type: ignore[attr-defined]
        got = logs._timestamp(None, "", {})["timestamp"]
        when = dt.datetime.fromtimestamp(ns // 1000 / 1e6, dt.UTC)
        want = when.isoformat().replace("+00:00", "Z")
        assert got == want
        assert dt.datetime.fromisoformat(got.replace("Z", "+00:00")) == when
    monkeypatch.undo()  # type: ignore[attr-defined]
    ours = dt.datetime.fromisoformat(logs._timestamp(None, "", {})["timestamp"][:-1])
    theirs = dt.datetime.fromisoformat(ref(None, "", {})["timestamp"][:-1])
    assert abs((theirs - ours).total_seconds()) < 1.0
