"""A run in Tiled (issue 18, part 2): written from its documents (afterwards, and live point
by point), read back by a Tiled client as arrays with units and metadata."""

from __future__ import annotations

import asyncio
import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("event_model", reason="the bluesky extra is not installed (event-model): "
                                          "pip install '.[bluesky]'")
pytest.importorskip("tiled.server", reason="the bluesky extra is not installed "
                                           "(tiled[server]): pip install '.[bluesky]'")

from bsdf_instrument.cli.main import main
from bsdf_instrument.facility import documents as bdocs
from bsdf_instrument.facility.tiled_sink import TiledSink, write_documents
from bsdf_instrument.store import RunStore


def _catalog(folder: Path) -> Any:
    """A writable SQLite catalogue in ``folder`` (DuckDB tables, files in data/). Initialised
    in this process: ``from_uri(init_if_not_exists=True)`` runs ``python -m tiled catalog
    init`` in a subprocess (seconds on a loaded machine)."""
    from sqlalchemy.ext.asyncio import create_async_engine
    from tiled.catalog import from_uri

    (folder / "data").mkdir()
    uri = f"sqlite+aiosqlite:///{folder / 'catalog.db'}"
    try:
        from tiled.alembic_utils import stamp_head
        from tiled.catalog.alembic_constants import ALEMBIC_DIR, ALEMBIC_INI_TEMPLATE_PATH
        from tiled.catalog.core import initialize_database

        async def init() -> None:
            engine = create_async_engine(uri)
            await initialize_database(engine)
            await engine.dispose()

        asyncio.run(init())
        stamp_head(ALEMBIC_INI_TEMPLATE_PATH, ALEMBIC_DIR, uri)
        init_here = False
    except ImportError:  # another tiled layout: its own (slower) initialisation
        init_here = True
    return from_uri(uri, writable_storage=[folder / "data", f"duckdb:///{folder / 'tab.db'}"],
                    init_if_not_exists=init_here)


@pytest.fixture(scope="module")
def tiled_client(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """An in-process Tiled server (no socket) and a client of it."""
    from tiled.client import Context, from_context
    from tiled.server.app import build_app

    context = Context.from_app(build_app(_catalog(tmp_path_factory.mktemp("tiled"))))
    yield from_context(context)
    context.close()


def _csv_bsdf(run: Path, tmp_path: Path) -> dict[int, float]:
    out = tmp_path / "acquire.csv"
    assert main(["export", str(run), "--format", "csv", "--output", str(out)]) == 0
    return {int(r["field_index"]): float(r["bsdf_sr-1"]) for r in csv.DictReader(out.open())}


def test_a_twin_run_validated_ingested_and_read_back_equals_export_csv(
        twin_run: Path, tiled_client: Any, tmp_path: Path) -> None:
    """The issue's must-show: the documents validate, go into Tiled, and the BSDF array a
    Tiled client reads back is the CSV export's BSDF column, with units and metadata."""
    with RunStore.open(twin_run, read_only=True) as store:
        docs = bdocs.run_documents(store)
        n_smr = len(store.steps("characterise", "smr"))
    assert bdocs.validate(docs) == len(docs)
    write_documents(tiled_client.create_container("exported"), docs)
    csv_bsdf = _csv_bsdf(twin_run, tmp_path)

    run = tiled_client["exported"][docs[0][1]["uid"]]  # a fresh read through the client
    assert run.specs[0].name == "BlueskyRun"
    assert run.metadata["start"]["sample"]["id"] == "LAMBERTIAN-DEMO"
    assert run.metadata["stop"]["exit_status"] == "success"
    acquire = run["acquire"]
    dk = acquire.metadata["data_keys"]
    assert dk["bsdf"]["units"] == "1/sr" and dk["theta_s"]["units"] == "rad"
    bsdf = np.asarray(acquire["bsdf"].read())
    fields = np.asarray(acquire["field_index"].read())
    assert {int(i): float(v) for i, v in zip(fields, bsdf, strict=True)} == csv_bsdf
    assert np.asarray(acquire["joints"].read()).shape == (len(csv_bsdf), 6)
    assert len(run["characterise_smr"]["key"].read()) == n_smr


def test_the_live_sink_makes_each_point_readable_as_it_is_stored(twin_run: Path,
                                                                  tiled_client: Any) -> None:
    """``run --publish tiled:URI`` (batch of 1): a stored point is in Tiled before the stop."""
    docs = list(bdocs.read_jsonl(twin_run / "documents.jsonl"))
    acquire = next(d for n, d in docs if n == "descriptor" and d["name"] == "acquire")
    events = [d for n, d in docs if n == "event" and d["descriptor"] == acquire["uid"]]
    node = tiled_client.create_container("live")
    sink = TiledSink(node, batch_size=1)
    sink("start", docs[0][1])
    sink("descriptor", acquire)
    sink("event", events[0])
    uid = docs[0][1]["uid"]
    assert list(node[uid]["acquire"]["bsdf"].read()) == [events[0]["data"]["bsdf"]]
    assert "stop" not in node[uid].metadata
    sink("event", events[1])
    sink("stop", docs[-1][1])
    assert list(node[uid]["acquire"]["bsdf"].read()) == [e["data"]["bsdf"] for e in events[:2]]
    assert node[uid].metadata["stop"] == docs[-1][1]


def test_export_format_tiled_sends_a_past_run(twin_run: Path, tiled_client: Any,
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """``export RUN --format tiled --output URI``: the URI goes to Tiled's client (here the
    in-process server's node), the run lands under it; without --output it is refused."""
    node = tiled_client.create_container("cli")
    asked: list[str] = []

    def from_uri(uri: str, *, batch_size: int = 1) -> TiledSink:
        asked.append(uri)
        return TiledSink(node, batch_size=batch_size)

    monkeypatch.setattr(TiledSink, "from_uri", staticmethod(from_uri))
    assert main(["export", str(twin_run), "--format", "tiled", "--output",
                 "http://tiled.lab:8000/api"]) == 0
    uid = next(bdocs.read_jsonl(twin_run / "documents.jsonl"))[1]["uid"]
    assert asked == ["http://tiled.lab:8000/api"]
    assert capsys.readouterr().out.split() == ["http://tiled.lab:8000/api", uid]
    assert node[uid].metadata["stop"]["exit_status"] == "success"
    assert main(["export", str(twin_run), "--format", "tiled"]) == 2
    assert "--output" in capsys.readouterr().err
