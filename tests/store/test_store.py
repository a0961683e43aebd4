"""Run store: files, schema version, points committed once, events, status, confinement."""

from __future__ import annotations

import dataclasses
import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.store import SCHEMA_VERSION, PointRecord, RunStore, confined
from drivers.errors import ConfigurationError

from .conftest import FIX, FakeClock


def point(i: int, phase: str = "acquire", **kw: object) -> PointRecord:
    base = dict(phase=phase, field_index=i, theta_i=0.1 * i, phi_i=0.0, theta_s=0.2, phi_s=math.pi,
                beta=0.3, s_scat=1e-9, s_scat_std=1e-12, s_src=1e-6, s_dark=1e-13,
                bsdf=0.3, bsdf_std=0.001, orientation_error=2e-5, true_bsdf=None, time=10.0 + i)
    base.update(kw)
    return PointRecord(**base)  # type: ignore[arg-type]


def written_as(store: RunStore, version: int, *sql: str) -> Path:
    """Close ``store`` and make its database what schema ``version`` wrote (``sql``: the
    statements that take the later schema's additions away); its run folder."""
    from bsdf_instrument.store import DB_NAME

    run = store.run_dir
    store.close()
    with sqlite3.connect(run / DB_NAME) as c:
        for statement in sql:
            c.execute(statement)
        c.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(version),))
    c.close()
    return run


def test_run_folder_layout(store: RunStore) -> None:
    d = store.run_dir
    assert (d / "bench.yaml").read_bytes() == (FIX / "bench.yaml").read_bytes()
    assert (d / "sequence.yaml").read_bytes() == (FIX / "sequence.yaml").read_bytes()
    assert (d / "plots").is_dir() and (d / "exports").is_dir() and (d / "run.sqlite").is_file()
    meta = json.loads((d / "metadata.json").read_text())
    assert meta["run_id"] == "run-001" == store.run_id
    assert meta["sample"]["id"] == "SPL-001"
    assert meta["sample"]["orientation_mark"] == "notch at +X of S3"
    assert meta["operator"] == "technician" and meta["note"] == "test"
    assert meta["wavelength_m"] == 633e-9 and meta["bandwidth_m"] == 1e-9
    assert meta["omega_det_sr"] > 0 and meta["incident_polarisation"] == "unpolarised"
    assert len(meta["bench"]["config_hash"]) == 64 and meta["software"]["version"]
    assert meta["start_time"].startswith("2027-01-15T")  # from the injected clock
    assert not list(d.glob(".*.tmp"))


def test_pragmas(store: RunStore) -> None:
    c = store._conn
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert c.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert store.integrity_check() == ["ok"]


def test_refuses_non_empty_folder(tmp_path: Path, configs) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("")
    with pytest.raises(ConfigurationError, match="not empty"):
        RunStore.create(tmp_path / "x", *configs, {})


def test_points_unique_and_ordered(store: RunStore) -> None:
    assert store.add_point(point(2)) is True
    assert store.add_point(point(0, true_bsdf=0.31)) is True
    assert store.add_point(point(2, bsdf=99.0)) is False  # duplicate: ignored, reported
    assert store.add_point(point(2, phase="calibrate")) is True
    pts = store.points()
    assert [p.field_index for p in pts] == [0, 2]
    assert pts[1].bsdf == 0.3 and pts[0].true_bsdf == 0.31 and pts[1].true_bsdf is None
    assert pts[1] == point(2)
    assert store.done_indices("acquire") == {0, 2}
    assert store.done_indices("calibrate") == {2}
    assert len(store.points(None)) == 3


def test_status_events_and_reopen(store: RunStore) -> None:
    store.set_status("running")
    store.record_event("beam_broken", phase="acquire", field=3, instrument="tracker", retry=1)
    with pytest.raises(ValueError, match="unknown run status"):
        store.set_status("exploded")
    store.close()
    s = RunStore.open(store.run_dir, clock=FakeClock())
    assert s.status == "running" and s.run_id == "run-001"
    ev = s.events("beam_broken")
    assert ev == [{"time": ev[0]["time"], "kind": "beam_broken", "phase": "acquire", "field": 3,
                   "instrument": "tracker", "retry": 1}]
    kinds = [e["kind"] for e in s.events()]
    assert kinds == ["run_created", "status", "beam_broken"]
    s.close()


def test_characterisation_and_calibration_round_trip(store: RunStore) -> None:
    assert store.load_characterisation() is None and store.load_calibration() is None
    beta = np.linspace(0, 1, 5)
    store.save_characterisation({"beta": beta, "v_incident": [1.0, 0, 0], "rms_m": np.float64(2)})
    c = store.load_characterisation()
    assert c is not None and isinstance(c["beta"], np.ndarray)
    np.testing.assert_array_equal(c["beta"], beta)
    assert c["rms_m"] == 2.0
    table = {"fields": np.zeros((2, 4)), "r_corr": np.tile(np.eye(3), (2, 1, 1))}
    its = [{"iteration": 0, "orientation_error": np.full((2, 3), 1e-3)},
           {"iteration": 1, "orientation_error": np.full((2, 3), 1e-5)}]
    store.save_calibration(table, its)
    store.save_calibration(table, its[:1])
    t, it = store.load_calibration()  # type: ignore[misc]
    assert t["r_corr"].shape == (2, 3, 3) and len(it) == 1  # the latest one


def test_schema_version_checked(store: RunStore) -> None:
    store.close()
    db = store.run_dir / "run.sqlite"
    with sqlite3.connect(db) as c:
        c.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION + 1),))
    with pytest.raises(ConfigurationError, match="schema version") as exc:
        RunStore.open(store.run_dir)
    assert exc.value.field == "meta.schema_version" and "newer" in str(exc.value)
    with sqlite3.connect(db) as c:
        c.execute("UPDATE meta SET value='0' WHERE key='schema_version'")
    with pytest.raises(ConfigurationError, match="version that wrote it"):
        RunStore.open(store.run_dir)


def test_open_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="no run database"):
        RunStore.open(tmp_path)
    (tmp_path / "run.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ConfigurationError, match="not a run database"):
        RunStore.open(tmp_path)


def test_metadata_update_atomic(store: RunStore) -> None:
    store.update_metadata(end_time="2027-01-15T10:00:00Z", wavelength_m=math.nan)
    m = store.metadata
    assert m["end_time"] == "2027-01-15T10:00:00Z" and m["wavelength_m"] is None
    assert m["run_id"] == "run-001"


@pytest.mark.parametrize("bad", ["/etc/passwd", "../x.csv", "plots/../../x.png", ""])
def test_paths_confined(store: RunStore, bad: str) -> None:
    with pytest.raises(ConfigurationError, match="run folder"):
        store.path_in_run(bad)


def test_symlink_escape_refused(store: RunStore, tmp_path: Path) -> None:
    (store.run_dir / "out").symlink_to(tmp_path)
    with pytest.raises(ConfigurationError, match="leaves"):
        confined(store.run_dir, "out/x.csv")
    assert store.path_in_run("exports/a/b.csv") == store.run_dir / "exports/a/b.csv"
    assert (store.run_dir / "exports/a").is_dir()


def test_concurrent_adds_from_threads(store: RunStore) -> None:
    import threading

    results: list[bool] = []
    lock = threading.Lock()

    def work(offset: int) -> None:
        for i in range(50):
            r = store.add_point(point((i + offset) % 60))
            with lock:
                results.append(r)

    threads = [threading.Thread(target=work, args=(k * 20,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(results) == len(store.points()) == len(store.done_indices("acquire")) == 60


def test_points_carry_the_arms_joints_and_a_version_1_store_is_migrated(store: RunStore
                                                                          ) -> None:
    """Schema 2 stores the joint vector of each point; a store written before (version 1, no
    joint columns) opens read-only as it is and is migrated in place when opened writable."""

    q = (0.1, -1.2, 1.3, -0.4, 1.5, 6.5)
    assert store.add_point(point(0, joints=q))
    assert store.add_point(point(1))
    got = store.points()
    assert got[0].joints == q and got[1].joints is None
    run = written_as(store, 1, *(f"ALTER TABLE points DROP COLUMN joint_{k}"  # no joints
                                 for k in range(1, 7)))
    ro = RunStore.open(run, read_only=True)
    assert [p.joints for p in ro.points()] == [None, None] and ro.schema_version == 1
    ro.close()
    rw = RunStore.open(run)
    assert rw.schema_version == SCHEMA_VERSION
    assert rw.add_point(point(2, joints=q)) and rw.points()[2].joints == q
    rw.close()


def test_steps_stored_once_in_order_and_a_version_2_store_is_migrated(store: RunStore) -> None:
    """Schema 3 keeps characterise's and calibrate's measurements one by one (``steps``,
    UNIQUE per phase, kind and key); a version-2 store (no such table) reads as having none
    and is migrated in place when opened writable."""

    assert store.add_step("calibrate", "try", "3/0", {"row": {"error_s0_rad": [1e-5, 0, 0]}})
    assert store.add_step("calibrate", "verify", "3", {"e": np.arange(3.0)})
    assert not store.add_step("calibrate", "try", "3/0", {"row": "another"})  # the first stands
    assert store.add_step("characterise", "smr", "S0/a", {"xyz": [1.0, 2.0, 3.0]})
    got = store.steps("calibrate")
    assert list(got) == [("try", "3/0"), ("verify", "3")]
    assert got[("try", "3/0")] == {"row": {"error_s0_rad": [1e-5, 0, 0]}}
    assert np.array_equal(got[("verify", "3")]["e"], np.arange(3.0))
    assert list(store.steps("calibrate", "verify")) == [("verify", "3")]
    assert store.steps("acquire") == {}
    run = written_as(store, 2, "DROP TABLE steps")  # no steps table
    ro = RunStore.open(run, read_only=True)
    assert ro.schema_version == 2 and ro.steps("calibrate") == {}
    ro.close()
    rw = RunStore.open(run)
    assert rw.schema_version == SCHEMA_VERSION and rw.steps("calibrate") == {}
    assert rw.add_step("calibrate", "try", "0/0", {"row": {}})
    rw.close()


def test_points_carry_achieved_angles_and_a_version_3_store_is_migrated(store: RunStore
                                                                        ) -> None:
    """Schema 4 stores each point's achieved angles (None when nothing was measured at the
    point); a version-3 store (no such columns) reads as it is and is migrated when writable,
    its points keeping None."""

    a = (0.1, 0.2, 0.3, 0.4)
    assert store.add_point(dataclasses.replace(point(0), achieved=a))
    assert store.add_point(point(1))
    assert [p.achieved for p in store.points()] == [a, None]
    run = written_as(store, 3, *(f"ALTER TABLE points DROP COLUMN achieved_{name}"  # none
                                 for name in ("theta_i", "phi_i", "theta_s", "phi_s")))
    ro = RunStore.open(run, read_only=True)
    assert ro.schema_version == 3 and [p.achieved for p in ro.points()] == [None, None]
    ro.close()
    rw = RunStore.open(run)
    assert rw.schema_version == SCHEMA_VERSION
    assert rw.add_point(dataclasses.replace(point(2), achieved=a))
    assert [p.achieved for p in rw.points()] == [None, None, a]
    rw.close()


def test_points_carry_their_budget_and_a_version_4_store_is_migrated(store: RunStore) -> None:
    """Schema 5 stores each point's uncertainty budget (JSON) and reads it back whole; a
    version-4 store (no budget column) reads as it is, its points without a budget, and is
    migrated when writable."""
    from bsdf_instrument.uncertainty import point_budget

    b = point_budget(s_meas=1e-7, u_meas=1e-11, s_dark=5e-13, u_dark=1e-14, s_src=1e-4,
                     s_src_reference=1e-4, u_src_reference=1e-9, u_src_drift=2e-9,
                     omega_det=1.26e-5, u_omega_rel=0.01, theta_i=0.5, u_linearity_rel=1e-3,
                     u_angle=5e-5, angle_sensitivity_rel=0.6)
    assert store.add_point(dataclasses.replace(point(0), bsdf=b.bsdf, bsdf_std=b.u_c,
                                               budget=b))
    assert store.add_point(point(1))
    got = store.points()
    assert got[0].budget == b and got[1].budget is None
    assert got[0].budget.u_c == pytest.approx(got[0].bsdf_std, rel=1e-12)
    run = written_as(store, 4, "ALTER TABLE points DROP COLUMN budget")  # no budget
    ro = RunStore.open(run, read_only=True)
    assert ro.schema_version == 4 and [p.budget for p in ro.points()] == [None, None]
    ro.close()
    rw = RunStore.open(run)
    assert rw.schema_version == SCHEMA_VERSION == 5
    assert rw.add_point(dataclasses.replace(point(2), bsdf=b.bsdf, budget=b))
    assert [p.budget for p in rw.points()] == [None, None, b]
    rw.close()
