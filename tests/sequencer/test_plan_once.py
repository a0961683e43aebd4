"""Plan once, in chunks (issue 15 part 3): the preflight's visiting order is stored with the run
and the acquire phase (and a resume) visits in it without ordering again; the preflight plans
each phase once; the limit check gives the same findings whatever its chunk size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bsdf_instrument import dryrun, limits
from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.dryrun import StepNames, concat_commands, nominal_characterisation
from bsdf_instrument.planning import plan_fields
from bsdf_instrument.store import RunStore
from sequences import runner
from sequences.phases import acquire
from sequences.preflight import preflight, sequence_commands
from sim.resources import packaged_bench
from tests.sequencer.test_ordering_eta import _execute, _run, _visit_order, _write

N_FIELDS = 18


def _stored_order(run_dir: Path) -> list[int]:
    with RunStore.open(run_dir) as store:
        data = store.steps("acquire", "order")[acquire.ORDER_STEP]
    raw = np.frombuffer(__import__("base64").b64decode(data["order"]), "<i4")
    return [int(i) for i in raw]


def _count_orderings(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []
    real = acquire.order_fields

    def counting(plan: Any, *a: Any, **k: Any) -> Any:
        calls.append(len(plan))
        return real(plan, *a, **k)

    monkeypatch.setattr(acquire, "order_fields", counting)
    return calls


def test_acquire_visits_the_preflight_order_without_ordering_again(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _count_orderings(monkeypatch)
    in_phase: list[int] = []  # orderings made inside the phase's planned_visit
    real_visit = acquire.planned_visit

    def visit(*a: Any, **k: Any) -> Any:
        before = len(calls)
        out = real_visit(*a, **k)
        in_phase.append(len(calls) - before)
        return out

    monkeypatch.setattr(acquire, "planned_visit", visit)
    run_dir = tmp_path / "run"
    _run(_write(tmp_path), run_dir)
    # the preflight's (its first order, and those learning the sequential moves), and not
    # again in the phase
    assert calls and set(calls) == {N_FIELDS}
    assert len(calls) <= 1 + acquire.SEQUENTIAL_ATTEMPTS and in_phase == [0]
    order = _stored_order(run_dir)
    assert sorted(order) == list(range(N_FIELDS)) and order != sorted(order)
    assert _visit_order(run_dir) == order


def test_resume_visits_the_rest_of_the_stored_order(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    run_dir = tmp_path / "run"
    _run(_write(tmp_path), run_dir, kill_after=7)
    stored = _stored_order(run_dir)
    assert _visit_order(run_dir) == stored[:7]
    calls = _count_orderings(monkeypatch)
    _execute(runner.prepare_resume(run_dir), None)
    assert calls == []  # the stored order is reused, not made again
    assert _visit_order(run_dir) == stored


class _Store:
    def __init__(self) -> None:
        self.data: dict[tuple[str, str, str], Any] = {}

    def steps(self, phase: str, kind: str | None = None) -> dict[tuple[str, str], Any]:
        return {(k, key): d for (p, k, key), d in self.data.items()
                if p == phase and kind in (None, k)}

    def add_step(self, phase: str, kind: str, key: str, data: dict[str, Any]) -> bool:
        self.data.setdefault((phase, kind, key), data)
        return True


class _Ctx:
    def __init__(self) -> None:
        self.store = _Store()


class _Phase:
    key = "acquire"


def _plan() -> Any:
    bench = load_bench(packaged_bench("csl-config1"))
    char = nominal_characterisation(bench.geometry)
    f = np.radians([[t_i, 0.0, t_s, p_s] for t_i in (0, 40) for t_s in (25, 55, 75)
                    for p_s in (0, 90, 180)])
    return plan_fields(char, f), bench


def test_an_order_made_for_another_time_model_or_other_fields_is_not_reused(
        monkeypatch: pytest.MonkeyPatch) -> None:
    plan, bench = _plan()
    model = acquire.bench_time_model(bench, 2, 1.0)
    ctx = _Ctx()
    todo = list(range(len(plan)))
    mine = np.arange(len(plan))[::-1].copy()
    ctx.store.add_step("acquire", *acquire.ORDER_STEP, acquire.order_data(
        mine, acquire.order_key(model, "motion", plan.fields)))
    calls = _count_orderings(monkeypatch)
    visit, reused = acquire.planned_visit(ctx, _Phase(), plan, todo[3:], model, "motion")
    assert reused and calls == [] and visit.tolist() == [i for i in mine if i >= 3]
    slower = acquire.dataclasses.replace(model, robot_settle_s=model.robot_settle_s + 1.0)
    visit, reused = acquire.planned_visit(ctx, _Phase(), plan, todo, slower, "motion")
    assert not reused and calls == [len(plan)]
    moved = acquire.dataclasses.replace(plan, fields=plan.fields + 1e-9)
    _, reused = acquire.planned_visit(ctx, _Phase(), moved, todo, model, "motion")
    assert not reused


def test_the_preflight_plans_each_phase_once(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    real = dryrun.plan_fields

    def counting(char: Any, fields: Any, *a: Any, **k: Any) -> Any:
        calls.append(len(fields))
        return real(char, fields, *a, **k)

    monkeypatch.setattr(dryrun, "plan_fields", counting)
    bench = load_bench(packaged_bench("csl-config1"))
    report = preflight(bench, load_sequence(_write(tmp_path)))
    assert calls == [N_FIELDS]
    (planned,) = report.orders
    assert planned.phase == "acquire" and sorted(planned.order.tolist()) == list(range(N_FIELDS))


def test_the_check_in_chunks_finds_what_the_whole_check_finds(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    # file order: φs flips between 0 and 180 deg at every θs and the arm sweeps through the
    # holder, so there are keep-out violations to find
    from tests.reliability.test_preflight_order import SEQUENCE

    seq = tmp_path / "file.yaml"
    seq.write_text(SEQUENCE.format(order="file"))
    bench = load_bench(packaged_bench("csl-config1"))
    char = nominal_characterisation(bench.geometry)
    _counts, chunks, _early = sequence_commands(bench, load_sequence(seq), char)
    cmds = concat_commands(chunks)
    whole = limits.check_commands(bench.safety_limits, char, cmds, beta_start=0.0,
                                  arm=bench.arm, chunk=len(cmds.beta))
    assert any(v.kind == "keep_out" for v in whole.violations)
    for size, sweep in ((1, 1), (5, 3), (7, 1000)):
        monkeypatch.setattr(limits, "SWEEP_CHUNK", sweep)
        part = limits.check_commands(bench.safety_limits, char, cmds, beta_start=0.0,
                                     arm=bench.arm, chunk=size)
        assert [v.to_dict() for v in part.violations] == [v.to_dict() for v in whole.violations]
        assert part.margins.keys() == whole.margins.keys()
        for k, v in whole.margins.items():  # a chunk's matrix products may round differently
            assert part.margins[k] == pytest.approx(v, rel=0, abs=1e-12)
        np.testing.assert_allclose(part.clearance_m, whole.clearance_m, rtol=0, atol=1e-12)


def test_step_names_are_made_on_demand_and_follow_take_and_concat() -> None:
    made: list[int] = []

    def name(k: int) -> str:
        made.append(k)
        return f"field {k}"

    names = StepNames.of(name, 1_000_000)
    assert len(names) == 1_000_000 and made == []
    sub = names.take([5, 2])
    both = StepNames.concat([StepNames.listed(["park"]), None, sub], [1, 2, 2])
    assert list(both) == ["park", None, None, "field 5", "field 2"]
    assert both[-1] == "field 2" and made == [5, 2, 2]
    with pytest.raises(IndexError):
        both[5]
    made.clear()
    picked = both.take([4, 0, 1])  # across parts: still nothing named until read
    assert len(picked) == 3 and made == []
    assert list(picked) == ["field 2", "park", None] and made == [2]
