"""A run's event-model documents (issue 18, part 1): built from the store, valid against
event-model's schemas, the same live (``run --publish``) as exported afterwards."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("event_model", reason="the bluesky extra is not installed (event-model): "
                                          "pip install '.[bluesky]'")

import jsonschema

from bsdf_instrument.cli.main import main
from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.facility import documents as bdocs
from bsdf_instrument.facility.publish import Publisher, parse_spec
from bsdf_instrument.store import PointRecord, RunStore
from drivers.errors import ConfigurationError

FIX = Path(__file__).parents[1] / "config" / "fixtures"


def test_twin_run_documents_pass_event_model_validation(twin_run: Path) -> None:
    docs = list(bdocs.read_jsonl(twin_run / "documents.jsonl"))
    assert bdocs.validate(docs) == len(docs)
    names = [n for n, _ in docs]
    assert names[0] == "start" and names[-1] == "stop" and names.count("stop") == 1
    start, stop = docs[0][1], docs[-1][1]
    assert start["sample"]["id"] == "LAMBERTIAN-DEMO" and start["bench"]["name"]
    assert start["sequence"]["name"] == "demo"
    assert stop["exit_status"] == "success" and stop["run_start"] == start["uid"]
    descriptors = {d["uid"]: d for n, d in docs if n == "descriptor"}
    streams = sorted(d["name"] for d in descriptors.values())
    assert streams == sorted(["characterise_smr", "characterise_detector", "calibrate_try",
                              "calibrate_verify", "acquire"])
    events = [d for n, d in docs if n == "event"]
    per_stream: dict[str, int] = {}
    for e in events:
        name = descriptors[e["descriptor"]]["name"]
        per_stream[name] = per_stream.get(name, 0) + 1
        assert set(e["data"]) == set(descriptors[e["descriptor"]]["data_keys"])
    assert stop["num_events"] == per_stream
    with RunStore.open(twin_run, read_only=True) as store:
        points = store.points("acquire")
        n_smr = len(store.steps("characterise", "smr"))
    assert per_stream["acquire"] == len(points) > 0 and per_stream["characterise_smr"] == n_smr
    acquire = next(d for d in descriptors.values() if d["name"] == "acquire")
    dk = acquire["data_keys"]
    assert dk["bsdf"] == {"dtype": "number", "shape": [], "units": "1/sr",
                          "source": dk["bsdf"]["source"]}
    assert dk["joints"]["shape"] == [6] and dk["theta_s"]["units"] == "rad"
    by_field = {e["data"]["field_index"]: e["data"] for e in events
                if e["descriptor"] == acquire["uid"]}
    assert {p.field_index: p.bsdf for p in points} == {i: d["bsdf"] for i, d in by_field.items()}


def test_live_documents_equal_the_export(twin_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "export.jsonl"
    assert main(["export", str(twin_run), "--format", "bluesky-jsonl",
                 "--output", str(out)]) == 0
    assert out.read_bytes() == (twin_run / "documents.jsonl").read_bytes()
    for line in out.read_text().splitlines():
        name, doc = json.loads(line)  # strict JSON, [name, doc] per line
        assert isinstance(name, str) and isinstance(doc, dict)


def test_the_schema_check_refuses_a_bad_document(twin_run: Path) -> None:
    docs = list(bdocs.read_jsonl(twin_run / "documents.jsonl"))
    name, event = next((n, d) for n, d in docs if n == "event")
    with pytest.raises(jsonschema.ValidationError):
        bdocs.validate([(name, {k: v for k, v in event.items() if k != "seq_num"})])


def _store(tmp_path: Path, status: str, n_points: int = 2) -> RunStore:
    store = RunStore.create(tmp_path / status, load_bench(FIX / "bench.yaml"),
                            load_sequence(FIX / "sequence.yaml"), {})
    store.record_event("phase_started", phase="acquire")
    for k in range(n_points):
        store.add_point(PointRecord("acquire", k, 0.1, 0.0, 0.2 * k, 3.1, 0.3, 1e-9, 1e-13,
                                    1e-4, 1e-13, 0.3, 0.001, None, None, float(k)))
    if status != "created":
        store.set_status(status)
    if status in ("aborted", "faulted"):
        store.record_event("run_ended", state=status, reason="operator request",
                           error="tracker lost" if status == "faulted" else None)
    return store


@pytest.mark.parametrize(("status", "exit_status", "reason"), [
    ("finished", "success", ""), ("aborted", "abort", "operator request"),
    ("faulted", "fail", "tracker lost"), ("paused", "abort", "paused for an operator")])
def test_the_stop_says_the_outcome(tmp_path: Path, status: str, exit_status: str,
                                   reason: str) -> None:
    with _store(tmp_path, status) as store:
        docs = bdocs.run_documents(store)
    assert bdocs.validate(docs) == 1 + 1 + 2 + 1
    name, stop = docs[-1]
    assert name == "stop" and stop["exit_status"] == exit_status
    assert stop["reason"].startswith(reason) and stop["num_events"] == {"acquire": 2}


@pytest.mark.parametrize("status", ["created", "running"])
def test_a_run_without_an_outcome_has_no_stop(tmp_path: Path, status: str) -> None:
    with _store(tmp_path, status) as store:
        docs = bdocs.run_documents(store)
    assert [n for n, _ in docs] == ["start", "descriptor", "event", "event"]


def test_export_is_reproducible_and_the_uids_are_the_runs(tmp_path: Path) -> None:
    with _store(tmp_path, "finished") as store:
        a, b = bdocs.run_documents(store), bdocs.run_documents(store)
    assert a == b
    with _store(tmp_path / "other", "finished") as other:
        c = bdocs.run_documents(other)
    assert c[0][1]["uid"] != a[0][1]["uid"]


def test_a_failing_sink_is_dropped_and_the_others_get_everything(twin_run: Path) -> None:
    got: list[str] = []
    errors: list[dict[str, object]] = []

    def broken(name: str, doc: dict[str, object]) -> None:
        raise OSError("server gone")

    class Log:
        def error(self, event: str, **kw: object) -> None:
            errors.append({"event": event, **kw})

    with RunStore.open(twin_run, read_only=True) as store:
        pub = Publisher(store, [broken, lambda n, d: got.append(n)], Log())
        pub("point_stored", {})  # before the start: ignored
        pub("run_started", {})
        pub("run_ended", {})
    assert got[0] == "start" and got[-1] == "stop"
    assert len(got) == sum(1 for _ in bdocs.read_jsonl(twin_run / "documents.jsonl"))
    assert [e["event"] for e in errors] == ["publish_failed"]


@pytest.mark.parametrize("spec", ["kafka:broker", "tiled", "tiled:", "json:x"])
def test_a_bad_publish_spec_is_refused_naming_it(spec: str) -> None:
    with pytest.raises(ConfigurationError) as err:
        parse_spec(spec)
    assert "--publish" in str(err.value) and spec in str(err.value)


def test_run_refuses_a_bad_publish_spec_before_making_the_run(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    assert main(["run", "demo", "--out", str(tmp_path / "r"), "--publish", "kafka:x"]) == 2
    assert not (tmp_path / "r").exists()
    assert "--publish" in capsys.readouterr().err


def test_bluesky_csv_agree_on_every_point(twin_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "a.csv"
    assert main(["export", str(twin_run), "--output", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    docs = list(bdocs.read_jsonl(twin_run / "documents.jsonl"))
    acquire = next(d["uid"] for n, d in docs if n == "descriptor" and d["name"] == "acquire")
    ev = {d["data"]["field_index"]: d["data"] for n, d in docs
          if n == "event" and d["descriptor"] == acquire}
    assert {int(r["field_index"]): float(r["bsdf_sr-1"]) for r in rows} == {
        i: d["bsdf"] for i, d in ev.items()}


def test_each_point_is_published_as_it_is_stored(live: tuple[Path, Any]) -> None:
    """The live sink is fed by the run's point_stored observations, not at the end: the
    acquire stream's n-th event arrives when the store holds n points."""
    _, arrivals = live
    acquire = next(d["uid"] for n, d, _ in arrivals.seen
                   if n == "descriptor" and d["name"] == "acquire")
    events = [(d["seq_num"], held) for n, d, held in arrivals.seen
              if n == "event" and d["descriptor"] == acquire]
    assert len(events) > 1 and all(seq == held for seq, held in events)
    assert arrivals.seen[0][0] == "start" and arrivals.seen[-1][0] == "stop"


def test_run_publish_from_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "docs.jsonl"
    assert main(["run", "calibrate-only", "--out", str(tmp_path / "r"), "--seed", "1",
                 "--quiet", "--publish", f"jsonl:{out}"]) == 0
    docs = list(bdocs.read_jsonl(out))
    assert bdocs.validate(docs) == len(docs) and docs[-1][1]["exit_status"] == "success"
    assert {d["name"] for n, d in docs if n == "descriptor"} >= {"calibrate_verify"}
