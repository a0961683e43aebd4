"""A run folder is created atomically: SIGKILL at any moment of ``RunStore.create`` (or of
``bsdf-bench run`` as the folder appears) leaves either no run folder — so ``run --out`` takes
the same folder — or a run that ``resume`` accepts.

Two campaigns, both with real SIGKILLs of a child process: deterministic kill points (an audit
hook kills the child at its k-th file-system operation of the creation, for every k), and
seeded random delays after the folder (or its temporary name) appears. The children are forked
by a warm interpreter (:mod:`.warm`): separate processes, really killed, without paying the
project's imports for each."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import time
from pathlib import Path

import pytest

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.store import RunStore
from sequences.runner import bench_file, prepare_resume, read_metadata, sequence_file

from .warm import CLI, Done, Warm

#: random-delay kills per test run; ATOMIC_KILLS=100 for a longer campaign
KILLS = int(os.environ.get("ATOMIC_KILLS", "8"))

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")

_CHILD = r"""
import os, signal, sys
from pathlib import Path
from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.store import RunStore
from sequences.runner import bench_file, sequence_file

bench, seq = load_bench(bench_file(None)), load_sequence(sequence_file("demo"))
kill_at, seen = int(sys.argv[2]), 0
EVENTS = {"open", "os.mkdir", "os.rename", "os.replace", "os.remove", "os.rmdir", "os.unlink",
          "os.truncate", "os.chmod", "os.listdir", "os.scandir", "shutil.rmtree",
          "sqlite3.connect"}

def hook(event, args):
    global seen
    if event in EVENTS:
        seen += 1
        if seen == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

sys.addaudithook(hook)
RunStore.create(Path(sys.argv[1]), bench, seq, {"run_id": "atomic"}).close()
sys.stdout.write(f"{seen}\n")
"""




def _create_child(warm: Warm, run_dir: Path, kill_at: int) -> Done:
    return warm.run(_CHILD, str(run_dir), str(kill_at))


def assert_nothing_or_resumable(run_dir: Path) -> str:
    """The state a kill left: ``"nothing"`` (no folder, or an empty one: a new run may use it)
    or ``"resumable"`` (resume accepts it). Anything else fails."""
    if not run_dir.exists() or not any(run_dir.iterdir()):
        bench, seq = load_bench(bench_file(None)), load_sequence(sequence_file("demo"))
        RunStore.create(run_dir, bench, seq, {"run_id": "again"}).close()  # run --out takes it
        return "nothing"
    assert read_metadata(run_dir)["run_id"]
    prepared = prepare_resume(run_dir)  # opens the store, checks the files, takes the lock
    try:
        assert prepared.store.status in ("created", "running", "faulted", "aborted", "paused")
    finally:
        prepared.store.close()
        prepared.lock.release()
    return "resumable"


def test_kill_at_every_file_operation_of_the_creation(tmp_path: Path, warm: Warm) -> None:
    count = _create_child(warm, tmp_path / "count", 0)
    assert count.returncode == 0, count.stderr[-2000:]
    total = int(count.stdout.split()[-1])
    assert total >= 5, total  # the hook sees the creation's file operations
    seen: dict[str, int] = {"nothing": 0, "resumable": 0}
    for k in range(1, total + 1):
        run_dir = tmp_path / f"k{k}" / "run"
        run_dir.parent.mkdir()
        done = _create_child(warm, run_dir, k)
        assert done.returncode == -signal.SIGKILL, (k, done.returncode, done.stderr[-2000:])
        seen[assert_nothing_or_resumable(run_dir)] += 1
        leftovers = [p.name for p in run_dir.parent.iterdir() if p.name != "run"]
        assert leftovers == []  # a killed creation's temporary folder went with the next one
    assert seen["nothing"] > 0 and seen["resumable"] > 0, seen


def _kill_run_after_folder_appears(warm: Warm, parent: Path, rng: random.Random) -> float:
    """Start ``bsdf-bench run demo --out parent/run``; SIGKILL it a random 0-90 ms after
    anything appears in ``parent`` (every other kill within 0-5 ms: the creation takes a few
    ms on a fast disk). Returns the delay (s)."""
    child = warm.start(CLI, "run", "demo", "--out", str(parent / "run"), "--quiet")
    delay = rng.uniform(0.0, 0.005) if rng.random() < 0.5 else rng.uniform(0.0, 0.09)
    try:
        deadline = time.monotonic() + 120
        while not any(parent.iterdir()):
            assert child.alive(), "the run ended before its folder appeared"
            assert time.monotonic() < deadline, "the run folder never appeared"
            time.sleep(0.0005)
        time.sleep(delay)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(child.pid, signal.SIGKILL)
        done = child.wait()
    assert done.returncode == -signal.SIGKILL, "the run ended before it was killed"
    return delay


@pytest.mark.slow
def test_run_killed_as_its_folder_appears(tmp_path: Path, warm: Warm) -> None:
    rng = random.Random(10)
    for k in range(KILLS):
        parent = tmp_path / f"p{k}"
        parent.mkdir()
        delay = _kill_run_after_folder_appears(warm, parent, rng)
        state = assert_nothing_or_resumable(parent / "run")
        assert state in ("nothing", "resumable"), (k, delay)


def test_an_empty_mount_point_is_refused_in_one_line(tmp_path: Path) -> None:
    """A folder that is a mount point cannot be renamed into: say so, and what to do."""
    from drivers.errors import ConfigurationError

    from .mounts import tmpfs

    with tmpfs(tmp_path / "m", "1m") as mount:
        bench, seq = load_bench(bench_file(None)), load_sequence(sequence_file("demo"))
        with pytest.raises(ConfigurationError, match="mount point") as info:
            RunStore.create(mount, bench, seq)
        assert str(mount / "run1") in str(info.value)
        RunStore.create(mount / "run1", bench, seq).close()  # inside it works
