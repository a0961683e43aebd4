"""Property tests: whatever the input, only ConfigurationError comes out of the loaders."""

from __future__ import annotations

import os
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bsdf_instrument.config import load_bench, load_sequence
from drivers.errors import ConfigurationError

FIX = Path(__file__).parent / "fixtures"
_SETTINGS = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "150")), deadline=None,
                     suppress_health_check=[HealthCheck.function_scoped_fixture])

_KEYS = st.sampled_from(["name", "phases", "acquire", "grid", "theta_i_deg", "fields", "sample",
                         "id", "geometry", "smrs", "S0", "detector", "radius_m", "optics",
                         "instruments", "tracker", "driver", "extends", "start", "stop", "step",
                         "omega_det_sr", "calibrate", "samples", "x"])
_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_TREES = st.recursive(_SCALARS, lambda kids: st.one_of(
    st.lists(kids, max_size=5), st.dictionaries(_KEYS, kids, max_size=5)), max_leaves=30)

_YAMLISH = st.one_of(
    st.text(alphabet=st.sampled_from(list("abc:-[]{},&*!|>'\"#\n\t 0123.e%@`?<")), max_size=120),
    st.text(max_size=60))


def _check(load, path: Path) -> None:  # type: ignore[no-untyped-def]
    try:
        load(path)
    except ConfigurationError as exc:
        assert exc.file is not None
        str(exc)


def _mutate(base: dict, path_keys: list, value: object) -> dict:  # type: ignore[type-arg]
    node = base
    for k in path_keys[:-1]:
        if (isinstance(node, dict) and k in node) or (
                isinstance(node, list) and isinstance(k, int) and k < len(node)):
            node = node[k]
        else:
            return base
    if isinstance(node, dict):
        node[path_keys[-1]] = value
    elif isinstance(node, list) and node:
        node[0] = value
    return base


@_SETTINGS
@given(text=_YAMLISH)
def test_random_text(tmp_path_factory, text: str) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path_factory.mktemp("f") / "x.yaml"
    p.write_text(text)
    _check(load_bench, p)
    _check(load_sequence, p)


@_SETTINGS
@given(tree=_TREES)
def test_random_structures(tmp_path_factory, tree) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path_factory.mktemp("f") / "x.yaml"
    p.write_text(yaml.safe_dump(tree))
    _check(load_bench, p)
    _check(load_sequence, p)


_BENCH = yaml.safe_load((FIX / "bench.yaml").read_text())
_SEQ = yaml.safe_load((FIX / "sequence.yaml").read_text())
_BENCH_PATHS = st.sampled_from([
    ["geometry", "smrs", "S0"], ["geometry", "detector", "radius_m"], ["geometry", "tool"],
    ["geometry", "incident_s0"], ["optics", "focal_length_m"], ["optics"], ["instruments"],
    ["instruments", "robot", "options"], ["geometry", "detector", "characterisation_betas_deg"],
    ["geometry", "smrs", "S3", "S3-1"], ["name"], ["extends"], ["visa_library"],
    ["geometry", "home", "rotvec_deg"], ["geometry"]])
_SEQ_PATHS = st.sampled_from([
    ["phases"], ["phases", 2, "acquire", "grid"], ["phases", 2, "acquire", "grid", "theta_s_deg"],
    ["phases", 1, "calibrate", "grid", "theta_i_deg"], ["phases", 2, "acquire", "samples"],
    ["phases", 3, "acquire", "fields"], ["sample"], ["sample", "id"], ["operator"],
    ["phases", 0], ["phases", 2, "acquire", "range_a"], ["phases", 2, "acquire", "reference"]])


@_SETTINGS
@given(where=_BENCH_PATHS, value=_TREES)
def test_mutated_bench(tmp_path_factory, where, value) -> None:  # type: ignore[no-untyped-def]
    import copy

    p = tmp_path_factory.mktemp("f") / "b.yaml"
    p.write_text(yaml.safe_dump(_mutate(copy.deepcopy(_BENCH), where, value)))
    _check(load_bench, p)


@_SETTINGS
@given(where=_SEQ_PATHS, value=_TREES)
def test_mutated_sequence(tmp_path_factory, where, value) -> None:  # type: ignore[no-untyped-def]
    import copy

    p = tmp_path_factory.mktemp("f") / "s.yaml"
    p.write_text(yaml.safe_dump(_mutate(copy.deepcopy(_SEQ), where, value), allow_unicode=True))
    _check(load_sequence, p)
