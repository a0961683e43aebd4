"""``bsdf-bench instruments``: connect to every instrument of a bench file and identify it.

Exit status: 0 every instrument answered and is ready; 1 one did not answer (the line says
why); :data:`EXIT_NOT_READY` (4) all answered but one is not ready (the tracker not initialised,
the robot powered off, ...): each such line carries a hint. ``bsdf-bench run`` does those set-up
steps itself at connect (initialise the tracker, power the robot on, home the stage), so 4 is
what a bench just switched on reports; 1 is a wiring or address problem."""

from __future__ import annotations

import argparse
import contextlib
import json
from typing import Any

from bsdf_instrument.cli.paths import user_path

NAME = "instruments"
HELP = "connect to each instrument of a bench file, identify it and print its status"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bench", required=True, metavar="FILE", type=user_path,
                   help="bench file (a path, or the name of a shipped one such as emulators)")
    p.add_argument("--seed", type=int, default=0, help="twin seed for `sim` drivers")
    p.add_argument("--json", action="store_true", help="print one JSON object")


#: exit status when every instrument answered but one is not ready
EXIT_NOT_READY = 4

#: what brings each role to ready, and that the run does it itself
READY_HINTS = {
    "tracker": "`bsdf-bench run` initialises it at connect; if that fails, let the tracker warm "
               "up with the beam free and an SMR in the home nest",
    "robot": "`bsdf-bench run` powers it on and releases the brakes through the dashboard server "
             "(the robot must be in remote control); or power it on at the teach pendant",
    "stage": "`bsdf-bench run` homes it at connect; check the controller's motor power and cable",
    "radiometer": "`bsdf-bench run` configures it at connect; check zero check and the input",
}


def not_ready_hint(role: str, state: str) -> str:
    """The hint printed for an instrument that answered but is not ready."""
    return f"not ready ({state}): " + READY_HINTS.get(
        role, "`bsdf-bench run` sets it up at connect; see its driver's documentation")


def probe(role: str, spec: Any, context: Any) -> dict[str, Any]:
    """Connect, identify, read the status and close one instrument; never raises BenchError."""
    from drivers import registry
    from drivers.errors import BenchError

    row: dict[str, Any] = {"role": role, "driver": spec.driver, "address": spec.address}
    inst = None
    try:
        inst = registry.create(role, spec.driver, name=role, address=spec.address,
                               options=spec.options, context=context)
        identity = inst.connect()
        status = inst.status()
        row.update(ok=True, identity=str(identity), status=status.state,
                   status_ok=status.ok, detail={k: str(v) for k, v in status.detail.items()})
        if not status.ok:
            row["hint"] = not_ready_hint(role, status.state)
    except BenchError as exc:
        row.update(ok=False, error=str(exc), error_type=type(exc).__name__)
    finally:
        if inst is not None:
            with contextlib.suppress(BenchError):
                inst.close()
    return row


def run(args: argparse.Namespace) -> int:
    from bsdf_instrument.config import load_bench
    from drivers.registry import DriverContext
    from sim.resources import bench_path, resolve_visa_library

    bench = load_bench(bench_path(args.bench))
    context = DriverContext(visa_library=bench.visa_library, visa_resolver=resolve_visa_library)
    if any(spec.driver == "sim" for spec in bench.instruments.values()):
        from sequences.runner import build_twin  # the twin behind `sim` drivers

        context.twin = build_twin(bench, args.seed, None)
        context.clock = context.twin.clock
    rows = [probe(role, spec, context) for role, spec in bench.instruments.items()]
    failed = [r for r in rows if not r["ok"]]
    not_ready = [r for r in rows if r["ok"] and not r["status_ok"]]
    if args.json:
        print(json.dumps({"bench": str(bench.path), "instruments": rows}))
    else:
        for r in rows:
            state = r.get("identity", "") + (f"  [{r['status']}]" if r["ok"] else "")
            line = state if r["ok"] else f"FAILED: {r['error']}"
            print(f"{r['role']:<11} {r['driver']:<13} {r['address']:<40} {line}")
            if r.get("hint"):
                print(f"{'':<11} hint: {r['hint']}")
    return 1 if failed else EXIT_NOT_READY if not_ready else 0
