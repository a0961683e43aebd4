"""`bsdf-bench emulate` and `bsdf-bench instruments` end to end, as a tester runs them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from bsdf_instrument.cli.main import main
from sim.emulators.runner import parse_ports, running_emulators
from sim.resources import packaged_bench

ALL_FREE = ["--port", "tracker=0", "--port", "robot=0", "--port", "stage=0",
            "--port", "radiometer=0"]


def _bench_for(addresses: dict[str, str], tmp_path: Path) -> Path:
    drivers = {"tracker": "leica-emscon", "robot": "ur", "stage": "esp301",
               "radiometer": "keithley6485"}
    lines = ["name: emulators-test", "instruments:"]
    for role, addr in addresses.items():
        lines += [f"  {role}:", f"    driver: {drivers[role]}", f'    address: "{addr}"']
    path = tmp_path / "bench.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_emulate_prints_addresses_and_instruments_identifies_every_one(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "bsdf_instrument.cli.main", "emulate", *ALL_FREE, "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        line = proc.stdout.readline()
        addresses = json.loads(line)
        assert set(addresses) == {"tracker", "robot", "stage", "radiometer"}
        assert all(a.startswith("TCPIP0::127.0.0.1::") for a in addresses.values())
        bench = _bench_for(addresses, tmp_path)
        out = subprocess.run(
            [sys.executable, "-m", "bsdf_instrument.cli.main", "instruments", "--bench",
             str(bench), "--json"], capture_output=True, text=True, timeout=120,
        )
        # every one answers; the tracker (not initialised) and the robot (powered off) are not
        # ready yet, which `run` sets up itself: exit 4 with a hint each (issue 14)
        assert out.returncode == 4, out.stdout + out.stderr
        report = json.loads(out.stdout)
        rows = {r["role"]: r for r in report["instruments"]}
        assert set(rows) == set(addresses)
        assert all(r["ok"] and r["identity"] for r in rows.values()), rows
        assert {role for role, r in rows.items() if not r["status_ok"]} == {"tracker", "robot"}
        assert "initialises it" in rows["tracker"]["hint"]
        assert "powers it on" in rows["robot"]["hint"]
        assert "hint" not in rows["stage"]
        assert "Leica" in rows["tracker"]["identity"] or "AT" in rows["tracker"]["identity"]
        assert "KEITHLEY" in rows["radiometer"]["identity"].upper()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert proc.returncode == 0


def test_instruments_on_the_packaged_pyvisa_sim_bench(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["instruments", "--bench", str(packaged_bench("pyvisa-sim")), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["instruments"]
    assert {r["role"] for r in rows} == {"stage", "radiometer"}
    assert all(r["ok"] and r["identity"] for r in rows)


def test_instruments_reports_each_failure_and_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with running_emulators(ports={"stage": 0}, roles=("stage",)) as emus:
        addresses = dict(emus.addresses)
        addresses["radiometer"] = "TCPIP0::127.0.0.1::1::SOCKET"  # nothing listens there
        bench = _bench_for(addresses, tmp_path)
        assert main(["instruments", "--bench", str(bench), "--json"]) == 1
    rows = {r["role"]: r for r in json.loads(capsys.readouterr().out)["instruments"]}
    assert rows["stage"]["ok"]
    assert not rows["radiometer"]["ok"]
    assert "127.0.0.1::1" in rows["radiometer"]["error"]


def test_bad_bench_file_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("instruments:\n  laser: {driver: esp301, address: ASRL1::INSTR}\n")
    assert main(["instruments", "--bench", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.yaml" in err[0]


@pytest.mark.parametrize("item", ["robot", "arm=5", "stage=x", "stage=70000"])
def test_port_option_errors_name_the_item(item: str) -> None:
    from drivers.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="--port"):
        parse_ports([item])
