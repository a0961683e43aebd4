"""The preflight checks acquire's moves in the order the phase will make them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.dryrun import nominal_characterisation
from sequences.preflight import preflight, sequence_commands
from sim.resources import packaged_bench

SEQUENCE = """\
name: order-check
sample: {{id: X, orientation_mark: notch}}
operator: test
phases:
  - characterise: {{}}
  - acquire:
      grid: {{theta_i_deg: [0, 30, 60], phi_i_deg: [0], theta_s_deg: [15, 45, 75],
             phi_s_deg: [0, 180]}}
      calibration: none
      order: {order}
"""


def _acquire_indices(tmp_path: Path, order: str) -> tuple[np.ndarray, object]:
    path = tmp_path / f"{order}.yaml"
    path.write_text(SEQUENCE.format(order=order))
    bench = load_bench(packaged_bench("csl-config1"))
    seq = load_sequence(path)
    char = nominal_characterisation(bench.geometry)
    _counts, chunks, early = sequence_commands(bench, seq, char)
    assert not early
    acquire = [c for c in chunks if c.fields is not None]
    assert len(acquire) == 1
    return acquire[0].index, preflight(bench, seq)


def test_file_order_is_checked_in_file_order(tmp_path: Path) -> None:
    idx, report = _acquire_indices(tmp_path, "file")
    np.testing.assert_array_equal(idx, np.arange(len(idx)))
    # in file order φs flips between 0 and 180 at every θs: the arm sweeps through the holder
    acquire = next(p for p in report.phases if p.name == "acquire")
    assert acquire.by_kind.get("keep_out", 0) > 0


def test_motion_order_is_checked_in_the_visiting_order(tmp_path: Path) -> None:
    idx, report = _acquire_indices(tmp_path, "motion")
    assert sorted(idx.tolist()) == list(range(len(idx)))
    assert idx.tolist() != list(range(len(idx)))
    assert report.ok, report.text()


# --- the order learns the check's refusals -----------------------------------------------------
def _overhead_sequence(tmp_path: Path, n: int, seed: int):  # type: ignore[no-untyped-def]
    """bench_overhead's sequence with ``n`` of its random fields (seeded)."""
    import dataclasses
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_overhead import SEQUENCE as OVERHEAD
    from bench_overhead import _fields

    bench = load_bench(packaged_bench("csl-config1"))
    path = tmp_path / "overhead.yaml"
    path.write_text(OVERHEAD)
    seq = load_sequence(path)
    acq = dataclasses.replace(seq.phases[1], fields=_fields(bench, n, seed))
    return bench, dataclasses.replace(seq, phases=(seq.phases[0], acq))


def _ordering(monkeypatch, *, free_start: bool, learn: bool) -> list[int]:  # type: ignore[no-untyped-def]
    """Patch acquire's ordering: the start dropped (a free-start tour, as the reverted iterated
    search made) and/or the refusals not learned; returns the list of refusal counts seen."""
    import sequences.phases.acquire as acquire

    real, seen = acquire.order_fields, []
    real_vo = acquire.visiting_order

    def order(plan, model, method="motion", *, start=None, **kw):  # type: ignore[no-untyped-def]
        return real(plan, model, method, start=None if free_start else start, **kw)

    def visiting(plan, todo, model, method, *, start=None, refused=None):  # type: ignore[no-untyped-def]
        check = None
        if learn and refused is not None:
            def check(o):  # type: ignore[no-untyped-def]
                bad = refused(o)
                seen.append(len(bad.refused if isinstance(bad, acquire.CheckedOrder) else bad))
                return bad
        return real_vo(plan, todo, model, method, start=start, refused=check)

    monkeypatch.setattr(acquire, "order_fields", order)
    monkeypatch.setattr(acquire, "visiting_order", visiting)
    return seen


def test_a_free_start_tour_gets_a_refused_move_and_the_product_order_does_not(
        tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """600 of bench_overhead's fields (seed 7): the unconstrained (free-start) tour makes a move
    the check refuses; the preflight's own order (from the park) passes the same check, and it
    is the order stored for the acquire phase."""
    from sequences.phases.common import MOVE_KINDS

    bench, seq = _overhead_sequence(tmp_path, 600, 7)
    with monkeypatch.context() as m:
        _ordering(m, free_start=True, learn=False)
        refused = preflight(bench, seq)
    assert any(v.kind in MOVE_KINDS for v in refused.violations), refused.text()
    report = preflight(bench, seq)
    assert report.ok, report.text()
    assert len(report.orders) == 1 and len(report.orders[0].order) == 600


def test_the_order_is_remade_around_the_moves_the_check_refuses(
        tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The same free-start tour, but learning: the preflight sees the refusal, orders again with
    the refused moves avoided (bounded attempts) and ends with an order the check accepts."""
    import sequences.phases.acquire as acquire

    bench, seq = _overhead_sequence(tmp_path, 600, 7)
    seen = _ordering(monkeypatch, free_start=True, learn=True)
    # the refusals alone: learning the sequential moves may find an order without them first
    monkeypatch.setattr(acquire, "SEQUENTIAL_ATTEMPTS", 0)
    report = preflight(bench, seq)
    assert report.ok, report.text()
    assert any(n > 0 for n in seen), seen
    assert any("remade avoiding" in n for n in report.notes)


def test_visiting_order_avoids_refused_moves_and_gives_up_after_its_attempts() -> None:
    from bsdf_instrument.timing import BenchTimeModel
    from sequences.phases import acquire

    bench = load_bench(packaged_bench("csl-config1"))
    char = nominal_characterisation(bench.geometry)
    rng = np.random.default_rng(4)
    f = np.radians(np.column_stack([rng.uniform(10, 60, 60), np.zeros(60),
                                    rng.uniform(10, 70, 60), rng.uniform(0, 359, 60)]))
    from bsdf_instrument.alignment import field_alpha
    from bsdf_instrument.planning import plan_fields

    f = f[(field_alpha(*f.T) > np.radians(10)) & (field_alpha(*f.T) < np.radians(100))]
    plan = plan_fields(char, f)
    model = BenchTimeModel()
    todo = list(range(len(plan)))
    first = acquire.visiting_order(plan, todo, model, "motion")
    bad_pair = (int(first[2]), int(first[3]))

    def refuse_pair(order):  # type: ignore[no-untyped-def]
        at = [p for p in range(1, len(order)) if (order[p - 1], order[p]) == bad_pair
              or (order[p], order[p - 1]) == bad_pair]
        return np.array(at, dtype=np.int64)

    learned = acquire.visiting_order(plan, todo, model, "motion", refused=refuse_pair)
    assert sorted(learned.tolist()) == todo
    assert refuse_pair(learned).size == 0
    calls = []

    def refuse_always(order):  # type: ignore[no-untyped-def]
        calls.append(1)
        return np.array([len(calls)], dtype=np.int64)  # a new position each time

    acquire.visiting_order(plan, todo, model, "motion", refused=refuse_always)
    assert len(calls) == acquire.REORDER_ATTEMPTS


# --- the order learns the moves robot and stage may not make together ------------------------
def test_the_order_learns_the_moves_the_overlap_check_does_not_clear() -> None:
    """A check that clears every move for robot and stage together except the plain order's
    move with the most to lose (the largest min(robot, stage)): the plain ordering takes that
    move (charged max), the learned order is checked again and is kept because its executed
    time, each order with its own overlap flags, is lower."""
    from bsdf_instrument.alignment import field_alpha
    from bsdf_instrument.planning import plan_fields
    from bsdf_instrument.timing import BenchTimeModel, robot_path_times, stage_move_time
    from sequences.phases import acquire

    bench = load_bench(packaged_bench("csl-config1"))
    char = nominal_characterisation(bench.geometry)
    rng = np.random.default_rng(4)
    f = np.radians(np.column_stack([rng.uniform(10, 60, 60), np.zeros(60),
                                    rng.uniform(10, 70, 60), rng.uniform(0, 359, 60)]))
    f = f[(field_alpha(*f.T) > np.radians(10)) & (field_alpha(*f.T) < np.radians(100))]
    plan = plan_fields(char, f)
    model = BenchTimeModel()
    todo = list(range(len(plan)))
    plain = acquire.visiting_order(plan, todo, model, "motion")
    R, t, b = plan.flange_rotation_s1[plain], plan.flange_translation_s1[plain], plan.beta[plain]
    both = np.minimum(robot_path_times(R, t, model), stage_move_time(b[:-1], b[1:], model))
    k = int(np.argmax(both)) + 1  # the move plain[k-1] → plain[k]
    assert both[k - 1] > 0
    slow = {(int(plain[k - 1]), int(plain[k])), (int(plain[k]), int(plain[k - 1]))}

    def flags(order):  # type: ignore[no-untyped-def]
        return np.array([p == 0 or (int(order[p - 1]), int(order[p])) not in slow
                         for p in range(len(order))])

    def check(order):  # type: ignore[no-untyped-def]
        return acquire.CheckedOrder(np.zeros(0, dtype=np.int64), flags(order))

    def executed(order) -> float:  # type: ignore[no-untyped-def]
        return float(acquire.phase_point_times(plan, order, model, overlap=flags(order)).sum())

    learned = acquire.visiting_order(plan, todo, model, "motion", refused=check)
    assert sorted(learned.tolist()) == todo
    assert executed(learned) < executed(plain) - 1e-6, (executed(learned), executed(plain))
    # a check without overlap flags (refusals only) leaves the plain order
    none = acquire.visiting_order(plan, todo, model, "motion",
                                  refused=lambda o: np.zeros(0, dtype=np.int64))
    np.testing.assert_array_equal(none, plain)
