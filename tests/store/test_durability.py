"""A point reported stored survives SIGKILL of the process that stored it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

from bsdf_instrument.store import PointRecord, RunStore

from .conftest import FakeClock

_WRITER = textwrap.dedent("""
    import sys
    from bsdf_instrument.store import PointRecord, RunStore
    store = RunStore.open(sys.argv[1])
    i = 0
    while True:
        p = PointRecord("acquire", i, 0.1, 0.0, 0.2, 3.14, 0.3, 1e-9, 1e-12, 1e-6, 0.0,
                        0.3, 0.01, None, None, float(i))
        store.add_point(p)
        print(i, flush=True)  # reported only after the commit returned
        i += 1
""")


def test_points_survive_sigkill(store: RunStore, tmp_path: Path) -> None:
    store.set_status("running")
    store.close()
    script = tmp_path / "writer.py"
    script.write_text(_WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(store.run_dir)],
                            stdout=subprocess.PIPE, text=True)
    reported = -1
    assert proc.stdout is not None
    for line in proc.stdout:
        reported = int(line)
        if reported >= 40:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    s = RunStore.open(store.run_dir, clock=FakeClock())
    assert s.integrity_check() == ["ok"]
    done = s.done_indices("acquire")
    assert set(range(reported + 1)) <= done          # nothing reported was lost
    assert done == set(range(len(done)))             # no hole, no partial point
    # a resumed run re-adding what is done changes nothing
    again = [s.add_point(PointRecord("acquire", i, 0.1, 0.0, 0.2, 3.14, 0.3, 1e-9, 1e-12, 1e-6,
                                     0.0, 0.3, 0.01)) for i in range(len(done))]
    assert not any(again)
    assert len(s.points()) == len(done)
    assert s.status == "running"
    s.close()
