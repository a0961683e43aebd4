"""``bsdf-bench budget``: the paper's error budget (sec. 3–5) for a bench configuration.

Defaults are the paper's configuration 1; ``--baselines 1 1 1 0.3 --control-error 14.2`` is its
configuration 2. Arcseconds and degrees are converted to radians here, at the edge.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable

NAME = "budget"
HELP = "print the orientation and BSDF error budget of the paper's method"

_N_FRAMES = 4


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _positive(unit: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        value = _number(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be a positive {unit}")
        return value

    parse.__name__ = f"positive {unit}"
    return parse


def _non_negative_arcsec(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a non-negative angle in arcsec")
    return value


def _field_angle(text: str) -> float:
    value = _number(text)
    if not 0 <= value < 90:
        raise argparse.ArgumentTypeError(f"{text!r} must be an angle in [0, 90) degrees")
    return value


# argparse only takes "-1" or "-.5" as a negative number, so "--tracker-error -1e-5" would be
# reported as a missing argument instead of naming the bad value; accept exponents too.
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    if hasattr(parser, "_negative_number_matcher"):
        parser._negative_number_matcher = _NEGATIVE_NUMBER
    metres = _positive("length in metres")
    parser.add_argument("--tracker-error", type=metres, default=10e-6, metavar="A",
                        help="laser-tracker SMR position error A, m (default 10e-6)")
    parser.add_argument("--baselines", type=metres, nargs="+", default=[1.0, 1.0, 1.0, 0.6],
                        metavar="L", help="SMR spacings L0 L1 L2 L3 of frames S0..S3, m "
                        "(default 1 1 1 0.6; 1 1 1 0.3 is configuration 2)")
    parser.add_argument("--theodolite-error", type=_non_negative_arcsec, default=3.0,
                        metavar="ARCSEC", help="theodolite error ε_theo, arcsec (default 3)")
    parser.add_argument("--theodolite-distance", type=metres, default=2.0, metavar="M",
                        help="theodolite to rotation-centre SMR distance l, m (default 2)")
    parser.add_argument("--tof-error", type=metres, default=20e-6, metavar="M",
                        help="time-of-flight tracker error A*, m (default 20e-6)")
    parser.add_argument("--mirror-distance", type=metres, default=2.0, metavar="M",
                        help="distance L between an SMR and its image in the autocollimation "
                        "mirror, m (default 2)")
    parser.add_argument("--control-error", type=_non_negative_arcsec, default=11.8,
                        metavar="ARCSEC", help="measured orientation error after compensation "
                        "dθ_control, arcsec (default 11.8)")
    parser.add_argument("--theta-i", type=_field_angle, default=70.0, metavar="DEG",
                        help="incidence angle for the BSDF error, degrees (default 70)")
    parser.add_argument("--theta-s", type=_field_angle, default=70.0, metavar="DEG",
                        help="scatter angle for the BSDF error, degrees (default 70)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _table(data: dict[str, object], frames3_floor_ok: bool) -> str:
    frames = data["frame_errors_arcsec"]
    terms = data["charac_terms_arcsec"]
    inputs = data["inputs"]
    assert isinstance(frames, list) and isinstance(terms, dict) and isinstance(inputs, dict)
    rows: list[tuple[str, str, str]] = []
    for k, (err, L) in enumerate(zip(frames, inputs["baselines_m"], strict=True)):
        rows.append((f"frame S{k} (L = {L:g} m)", f"{err:8.2f} arcsec", "eq. 6"))
    rows += [
        ("frames S0..S3, orientation", f"{data['frames_total_arcsec']:8.2f} arcsec", "eq. 9"),
        ("frames S0..S3, position", f"{data['position_error_m'] * 1e6:8.2f} um", "eq. 8"),
        ("V_incident (theodolite)", f"{terms['incident']:8.2f} arcsec", "sec. 4.2"),
        ("V_observation (theodolite)", f"{terms['observation']:8.2f} arcsec", "sec. 4.2"),
        ("theodolite -> S0", f"{terms['basis_change']:8.2f} arcsec", "sec. 4.2"),
        ("characterisation dθ_charac", f"{data['charac_arcsec']:8.2f} arcsec",
         "sec. 4.2 (worst vector in S0)"),
        ("control dθ_control", f"{data['control_arcsec']:8.2f} arcsec",
         "measured" + ("" if frames3_floor_ok else "  (below the S3 floor of eq. 18!)")),
        ("angle error", f"{data['angle_error_arcsec']:8.2f} arcsec", "eq. 19"),
        (f"BSDF rel. error, RSS at θi={inputs['theta_i_deg']:g}°, θs={inputs['theta_s_deg']:g}°",
         f"{float(data['bsdf_rel_error_rss']) * 100:8.4f} %", "eq. 5"),
        ("BSDF rel. error, algebraic sum", f"{float(data['bsdf_rel_error_sum']) * 100:8.4f} %",
         "eq. 5"),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = ["Error budget (Clermont et al., sec. 3-5)", "-" * (w0 + w1 + 14)]
    lines += [f"{a:<{w0}}  {b:>{w1}}   {c}" for a, b, c in rows]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from bsdf_instrument.error_model import budget
    from bsdf_instrument.units import from_arcsec, from_deg
    from drivers.errors import ConfigurationError

    if len(args.baselines) != _N_FRAMES:
        given = " ".join(f"{b:g}" for b in args.baselines)
        raise ConfigurationError(
            f"expected {_N_FRAMES} SMR spacings (S0 S1 S2 S3), got {len(args.baselines)}: {given}",
            field="--baselines",
            value=args.baselines,
        )
    try:
        result = budget(
            tracker_error=args.tracker_error,
            baselines=tuple(args.baselines),
            theodolite_error=float(from_arcsec(args.theodolite_error)),
            theodolite_distance=args.theodolite_distance,
            tof_error=args.tof_error,
            mirror_distance=args.mirror_distance,
            control_error=float(from_arcsec(args.control_error)),
            theta_i=float(from_deg(args.theta_i)),
            theta_s=float(from_deg(args.theta_s)),
        )
    except ValueError as exc:
        raise ConfigurationError(str(exc)) from exc
    data = result.to_json_dict()
    if args.json:
        sys.stdout.write(json.dumps(data) + "\n")
    else:
        print(_table(data, result.control_floor_ok))
    return 0
