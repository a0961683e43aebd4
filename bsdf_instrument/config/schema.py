"""The declarative field table of bench and sequence files, used to validate and to document.

Each file kind is a tree of small spec objects (:class:`Struct`, :class:`Num`, :class:`Vec`, ...).
The same tree validates a parsed :class:`~bsdf_instrument.config.yamlio.Document` (types, units,
ranges, required keys, defaults, unknown keys with a "did you mean" hint) and flattens into
:func:`schema_fields` / :func:`schema_text`, so the reference can never drift from the checks.
Values stay in file units (deg, m, arcsec) here; the loaders convert to SI.
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from drivers.errors import ConfigurationError

from .yamlio import Document, PathKey, control_character, dotted, path_problem

ROLES = ("tracker", "robot", "stage", "radiometer")
#: the arm models bsdf_instrument.kinematics knows (kept in step by a test)
ARM_MODELS = ("UR3e", "UR5e", "UR10e", "UR16e", "UR20", "UR30")
#: the nominal V_incident must be at least this far from the detector axis (nominally it is
#: perpendicular to it: α(β) = |β|); closer, the detector could not turn to the fields' α
MIN_INCIDENT_AXIS_DEG = 10.0
_MISSING: Any = object()


@dataclass(frozen=True)
class FieldDoc:
    """One row of the field table."""

    kind: str  # "bench" | "sequence"
    path: str  # dotted, with <name> for free keys and [] for list items
    type: str
    unit: str
    default: object
    required: bool
    meaning: str


class Context:
    """Raises located errors while validating one document."""

    def __init__(self, doc: Document, file_of: Callable[[PathKey], Document] | None = None):
        self.doc = doc
        self.file_of = file_of

    def error(self, path: PathKey, message: str, value: object = None,
              hint: str | None = None) -> ConfigurationError:
        doc = self.file_of(path) if self.file_of else self.doc
        return ConfigurationError(message, file=doc.file, line=doc.line_of(path),
                                  field=dotted(path) or None, value=value, hint=hint)

    def require_increasing(self, path: PathKey, values: Any) -> None:
        """Stage angles (an α(β) table's abscissa) must be strictly increasing."""
        v = [float(x) for x in values]
        if any(b <= a for a, b in itertools.pairwise(v)):
            raise self.error(path, "stage angles must be strictly increasing", v)


def show(value: object) -> str:
    """``repr(value)`` cut to 60 characters, for messages."""
    s = repr(value)
    return s if len(s) <= 60 else s[:57] + "..."


_show = show


class Spec:
    type_name = "value"
    unit = ""

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        raise NotImplementedError

    def docs(self, kind: str, path: str, required: bool, default: object,
             meaning: str) -> Iterator[FieldDoc]:
        yield FieldDoc(kind, path, self.type_name, self.unit,
                       None if default is _MISSING else default, required, meaning)


@dataclass(frozen=True)
class Field:
    spec: Spec
    meaning: str
    required: bool = False
    default: object = _MISSING


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_SI_PREFIXES = {"": 1.0, "k": 1e3, "m": 1e-3, "u": 1e-6, "µ": 1e-6, "n": 1e-9, "p": 1e-12,
                "f": 1e-15}
_WITH_UNIT = re.compile(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([^\W\d_]+)\s*")


def unit_hint(text: str, unit: str) -> str | None:
    """The fix for a number written with its unit (``2mA`` in a field in A): "write 0.002:
    2 mA as a plain number in A"; None when ``text`` is not a number with a prefix of ``unit``."""
    m = _WITH_UNIT.fullmatch(text)
    if m is None or not unit:
        return None
    number, suffix = float(m.group(1)), m.group(2)
    if not suffix.endswith(unit) or suffix[: -len(unit)] not in _SI_PREFIXES:
        return None
    prefix = suffix[: -len(unit)]
    as_unit = f"{m.group(1)} {suffix} as " if prefix else ""
    return f"write {number * _SI_PREFIXES[prefix]:g}: {as_unit}a plain number in {unit}"


class Num(Spec):
    """A finite number in ``unit`` with optional bounds (``lo``/``hi``; ``*_open`` excludes)."""

    def __init__(self, unit: str = "", lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False, integer: bool = False):
        self.unit, self.lo, self.hi = unit, lo, hi
        self.lo_open, self.hi_open, self.integer = lo_open, hi_open, integer
        self.type_name = "int" if integer else "number"

    def range_text(self) -> str:
        lo = "" if self.lo is None else ("(" if self.lo_open else "[") + f"{self.lo:g}"
        hi = "" if self.hi is None else f"{self.hi:g}" + (")" if self.hi_open else "]")
        if self.lo is not None and self.hi is not None:
            return f"in {lo}, {hi}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return ""

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        unit = f" {self.unit}" if self.unit else ""
        if self.integer:
            if not isinstance(value, int) or isinstance(value, bool):
                raise ctx.error(path, f"expected an integer, got {_show(value)}", value)
        elif not _is_number(value):
            hint = unit_hint(value, self.unit) if isinstance(value, str) else None
            raise ctx.error(path, f"expected a number{unit and ' in' + unit}, got {_show(value)}",
                            value, hint=hint or "write a plain number such as 0.5")
        v = float(value)  # type: ignore[arg-type]
        if not math.isfinite(v):
            raise ctx.error(path, f"must be finite, got {value!r}", value)
        bad = (self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo))) or (
            self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)))
        if bad:
            raise ctx.error(path, f"{value!r}{unit} is out of range: must be {self.range_text()}",
                            value)
        return int(value) if self.integer else v  # type: ignore[call-overload]

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        rng = self.range_text()
        yield FieldDoc(kind, path, self.type_name + (f" {rng}" if rng else ""), self.unit,
                       None if default is _MISSING else default, required, meaning)


#: below this an orientation tolerance is under what the tracker resolves (its S3 orientation
#: scatters by arcseconds per measurement, docs/model.md): never reached, so most likely a value
#: written in another unit (0.005 meaning 0.005° = 18″)
MIN_ORIENTATION_TOLERANCE_ARCSEC = 0.1


class Tolerance(Num):
    """An orientation tolerance in arcsec; a value below
    :data:`MIN_ORIENTATION_TOLERANCE_ARCSEC` is refused with the unit it was likely meant in."""

    def __init__(self, hi: float | None = None):
        super().__init__("arcsec", MIN_ORIENTATION_TOLERANCE_ARCSEC, hi)

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        lo = MIN_ORIENTATION_TOLERANCE_ARCSEC
        if _is_number(value) and 0 < float(value) < lo:  # type: ignore[arg-type]
            v = float(value)  # type: ignore[arg-type]
            as_deg = v * 3600
            degrees = as_deg >= lo and (self.hi is None or as_deg <= self.hi)
            raise ctx.error(path, f"{v:g} arcsec is below what the tracker resolves (a tolerance "
                            f"under {lo:g}″ is never reached)", value,
                            hint=f"was it in degrees? {v:g}° = {as_deg:g}″: write {as_deg:g}"
                            if degrees else f"write at least {lo:g} (arcsec)")
        return super().validate(value, path, ctx)


class Text(Spec):
    type_name = "string"

    def __init__(self, choices: tuple[str, ...] | None = None, pattern: str | None = None,
                 what: str = "", path: bool = False, multiline: bool = False):
        self.choices, self.what, self.path = choices, what, path
        self.multiline = multiline  # False: one line, no control characters or separators
        self.pattern = re.compile(pattern) if pattern else None
        if choices:
            self.type_name = "one of " + "|".join(choices)
        elif what:
            self.type_name = f"string ({what})"

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, str):
            raise ctx.error(path, f"expected a string, got {_show(value)}", value,
                            hint="quote the value")
        control = control_character(value, multiline=self.multiline)
        if control is not None:
            raise ctx.error(path, f"{_short_path(value)!r} {control}", value,
                            hint="remove the escape (\\x.., \\u..) or the character")
        if self.choices and value not in self.choices:
            close = difflib.get_close_matches(value, self.choices, n=1)
            hint = f"did you mean {close[0]!r}?" if close else "choose one of " + ", ".join(
                self.choices)
            raise ctx.error(path, f"{value!r} is not one of {', '.join(self.choices)}", value,
                            hint=hint)
        if self.pattern and not self.pattern.fullmatch(value):
            raise ctx.error(path, f"{value!r} is not a valid {self.what or 'value'}", value)
        problem = path_problem(value) if self.path else None
        if problem is not None:
            raise ctx.error(path, f"{problem}: {_short_path(value)!r}", value,
                            hint="check the path")
        return value


def _short_path(text: str) -> str:
    return text if len(text) <= 60 else text[:57] + "..."


class Flag(Spec):
    type_name = "bool"

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, bool):
            yaml11 = isinstance(value, str) and value.lower() in ("yes", "no", "on", "off")
            raise ctx.error(path, f"expected true or false, got {_show(value)}", value,
                            hint="write true or false (yes/no/on/off are text in YAML 1.2, "
                            "which this file is read as)" if yaml11 else None)
        return value


#: one documented key of a section another layer validates: (sub-path, type, unit, default,
#: meaning)
KeyDoc = tuple[str, str, str, object, str]


class Free(Spec):
    """A mapping passed through here and validated where it is used (driver options; the safety
    limits, the twin parameters). ``keys``: ``"module:function"`` returning the :data:`KeyDoc`
    rows of the section, so ``sequence schema`` lists them (imported only to document)."""

    type_name = "mapping (free)"

    def __init__(self, keys: str | None = None, checked_by: str = ""):
        self.keys, self.checked_by = keys, checked_by
        if keys:
            self.type_name = "mapping"

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, dict):
            raise ctx.error(path, f"expected a mapping, got {_show(value)}", value)
        return value

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        yield from super().docs(kind, path, required, default, meaning)
        if self.keys:
            import importlib

            module, _, name = self.keys.partition(":")
            for sub, type_, unit, dflt, what in getattr(importlib.import_module(module), name)():
                yield FieldDoc(kind, f"{path}.{sub}", type_, unit, dflt, False, what)


class ListOf(Spec):
    def __init__(self, item: Spec, min_items: int = 0, max_items: int | None = None,
                 unit: str | None = None):
        self.item, self.min_items, self.max_items = item, min_items, max_items
        self.unit = item.unit if unit is None else unit
        n = f"{min_items}+" if max_items is None else (
            str(min_items) if min_items == max_items else f"{min_items}..{max_items}")
        rng = item.range_text() if isinstance(item, Num) else ""
        self.type_name = f"list[{n}] of {item.type_name}" + (f" {rng}" if rng else "")

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, list):
            raise ctx.error(path, f"expected a list, got {_show(value)}", value)
        n = len(value)
        if n < self.min_items or (self.max_items is not None and n > self.max_items):
            want = (f"exactly {self.min_items}" if self.min_items == self.max_items
                    else f"at least {self.min_items}" if self.max_items is None
                    else f"{self.min_items} to {self.max_items}")
            raise ctx.error(path, f"expected {want} items, got {n}", value)
        return [self.item.validate(v, (*path, i), ctx) for i, v in enumerate(value)]

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        yield FieldDoc(kind, path, self.type_name, self.unit,
                       None if default is _MISSING else default, required, meaning)
        if isinstance(self.item, Struct | Tagged | MapOf):
            yield from (d for d in self.item.docs(kind, f"{path}[]", False, _MISSING, "")
                        if d.path != f"{path}[]")


class Tuple(Spec):
    """A list of fixed length whose items have their own specs (a field [θi, φi, θs, φs])."""

    def __init__(self, items: tuple[Spec, ...], names: tuple[str, ...], unit: str = ""):
        self.items, self.names, self.unit = items, names, unit
        self.type_name = "[" + ", ".join(names) + "]"

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, list) or len(value) != len(self.items):
            raise ctx.error(path, f"expected {self.type_name} ({len(self.items)} numbers), got "
                            f"{_show(value)}", value)
        return [s.validate(v, (*path, i), ctx) for i, (s, v) in enumerate(zip(self.items, value,
                                                                             strict=True))]


#: physical sanity bounds of bench numbers (docs/files.md "Ranges"): every position and length
#: within 1 km of the origin, rotation vectors within one turn, directions of length >= 1e-6
MAX_POSITION_M = 1000.0
MAX_ROTVEC_DEG = 360.0
MIN_DIRECTION_NORM = 1e-6


def Vec(n: int, unit: str, lo: float | None = None, hi: float | None = None,
        *, nonzero: bool = False) -> Spec:
    """A list of exactly ``n`` numbers (a 3-vector, a field quadruple)."""
    return _NonZero(ListOf(Num(unit, lo, hi), n, n)) if nonzero else ListOf(Num(unit, lo, hi), n, n)


def Position(unit: str = "m") -> Spec:
    """A point or offset: 3 numbers within ±:data:`MAX_POSITION_M`."""
    return Vec(3, unit, -MAX_POSITION_M, MAX_POSITION_M)


def Direction() -> Spec:
    """A direction (normalised where used): 3 numbers within ±1000, of length at least
    :data:`MIN_DIRECTION_NORM` (smaller would lose its precision when normalised)."""
    return Vec(3, "", -1000.0, 1000.0, nonzero=True)


class _NonZero(Spec):
    def __init__(self, inner: ListOf):
        self.inner, self.unit = inner, inner.unit
        self.type_name = inner.type_name + f", length >= {MIN_DIRECTION_NORM:g}"

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        out = self.inner.validate(value, path, ctx)
        if math.hypot(*out) < MIN_DIRECTION_NORM:  # type: ignore[misc]
            raise ctx.error(path, "a direction cannot be the zero vector (its length must be at "
                            f"least {MIN_DIRECTION_NORM:g})", value)
        return out


class Struct(Spec):
    """A mapping with known keys; unknown keys are errors with a 'did you mean' hint."""

    type_name = "mapping"

    def __init__(self, fields: dict[str, Field],
                 check: Callable[[dict[str, Any], PathKey, Context], None] | None = None,
                 note: str = ""):
        self.fields, self.check, self.note = fields, check, note

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, dict):
            raise ctx.error(path, f"expected a mapping, got {_show(value)}", value)
        for key in value:
            if key not in self.fields:
                close = difflib.get_close_matches(str(key), list(self.fields), n=1, cutoff=0.6)
                hint = (f"did you mean {close[0]!r}?" if close
                        else "allowed keys: " + ", ".join(self.fields))
                raise ctx.error((*path, key), f"unknown key {key!r}", key, hint=hint)
        out: dict[str, Any] = {}
        for key, f in self.fields.items():
            if key in value and value[key] is not None:
                out[key] = f.spec.validate(value[key], (*path, key), ctx)
            elif f.required:
                raise ctx.error((*path, key) if key in value else path,
                                f"missing required key {key!r}" if key not in value
                                else f"{key!r} needs a value", None,
                                hint=f"{key}: {f.meaning}")
            elif f.default is not _MISSING:
                out[key] = _copy(f.default)
        if self.check:
            self.check(out, path, ctx)
        return out

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        if path:
            yield FieldDoc(kind, path, "mapping", "", None, required,
                           meaning + (f" ({self.note})" if self.note else ""))
        for key, f in self.fields.items():
            sub = f"{path}.{key}" if path else key
            yield from f.spec.docs(kind, sub, f.required, f.default, f.meaning)


class MapOf(Spec):
    """A mapping from free (or chosen) names to values of one spec."""

    def __init__(self, value: Spec, key_name: str, keys: tuple[str, ...] | None = None,
                 key_pattern: str | None = None, min_items: int = 0):
        self.value, self.key_name, self.keys, self.min_items = value, key_name, keys, min_items
        self.key_pattern = re.compile(key_pattern) if key_pattern else None
        self.type_name = f"mapping of {key_name}" + (f" ({'|'.join(keys)})" if keys else "")

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, dict):
            raise ctx.error(path, f"expected a mapping, got {_show(value)}", value)
        if len(value) < self.min_items:
            raise ctx.error(path, f"needs at least {self.min_items} entries, got {len(value)}",
                            value)
        out: dict[str, Any] = {}
        for key, v in value.items():
            if self.keys is not None and key not in self.keys:
                close = difflib.get_close_matches(str(key), self.keys, n=1)
                hint = f"did you mean {close[0]!r}?" if close else "allowed: " + ", ".join(
                    self.keys)
                raise ctx.error((*path, key), f"unknown {self.key_name} {key!r}", key, hint=hint)
            if self.key_pattern and not self.key_pattern.fullmatch(str(key)):
                raise ctx.error((*path, key), f"{key!r} is not a valid {self.key_name}", key)
            out[key] = self.value.validate(v, (*path, key), ctx)
        return out

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        yield FieldDoc(kind, path, self.type_name, "", None if default is _MISSING else default,
                       required, meaning)
        yield from self.value.docs(kind, f"{path}.<{self.key_name}>", False, _MISSING,
                                   f"one {self.key_name}")


class Either(Spec):
    """One of several specs, chosen by the YAML type of the value (list, map, str, number)."""

    def __init__(self, options: dict[str, Spec]):
        self.options = options
        self.type_name = " or ".join(s.type_name for s in options.values())
        self.unit = next((s.unit for s in options.values() if s.unit), "")

    @staticmethod
    def _kind(value: object) -> str:
        if isinstance(value, list):
            return "list"
        if isinstance(value, dict):
            return "map"
        if isinstance(value, str):
            return "str"
        return "number" if _is_number(value) else type(value).__name__

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        spec = self.options.get(self._kind(value))
        if spec is None:
            raise ctx.error(path, f"expected {self.allowed()}, got {_show(value)}", value)
        number = self.options.get("number")
        if (isinstance(value, str) and isinstance(spec, Text) and spec.choices
                and value not in spec.choices and isinstance(number, Num)):
            # a text that is not a choice, where a number is allowed too: say both
            close = difflib.get_close_matches(value, spec.choices, n=1)
            hint = unit_hint(value, number.unit) or (
                f"did you mean {close[0]!r}?" if close else
                f"write {' or '.join(spec.choices)}, or a plain number in {number.unit}")
            raise ctx.error(path, f"{value!r} is not {self.allowed()}", value, hint=hint)
        return spec.validate(value, path, ctx)

    def allowed(self) -> str:
        """The values this field takes, in words: "auto or a number in A (> 0)"."""
        words = []
        for spec in self.options.values():
            if isinstance(spec, Text) and spec.choices:
                words.append(" or ".join(spec.choices))
            elif isinstance(spec, Num):
                rng = spec.range_text()
                words.append(f"a number{' in ' + spec.unit if spec.unit else ''}"
                             + (f" ({rng})" if rng else ""))
            else:
                words.append(spec.type_name)
        return " or ".join(words)

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        yield FieldDoc(kind, path, self.type_name, self.unit,
                       None if default is _MISSING else default, required, meaning)
        for k, spec in self.options.items():
            if isinstance(spec, Struct):
                yield from (d for d in spec.docs(kind, f"{path}{{{k}}}", False, _MISSING, "")
                            if d.path != f"{path}{{{k}}}")


class Tagged(Spec):
    """A one-key mapping whose key chooses the spec: ``- acquire: {...}``."""

    def __init__(self, kinds: dict[str, Spec], what: str):
        self.kinds, self.what = kinds, what
        self.type_name = f"one-key mapping ({'|'.join(kinds)})"

    def validate(self, value: object, path: PathKey, ctx: Context) -> object:
        if not isinstance(value, dict) or len(value) != 1:
            raise ctx.error(path, f"each {self.what} is a one-key mapping such as "
                            f"'- {next(iter(self.kinds))}: {{...}}', got {_show(value)}", value)
        (key, body), = value.items()
        if key not in self.kinds:
            close = difflib.get_close_matches(str(key), list(self.kinds), n=1)
            hint = f"did you mean {close[0]!r}?" if close else "choose " + ", ".join(self.kinds)
            raise ctx.error((*path, key), f"unknown {self.what} {key!r}", key, hint=hint)
        return {key: self.kinds[key].validate({} if body is None else body, (*path, key), ctx)}

    def docs(self, kind, path, required, default, meaning):  # type: ignore[no-untyped-def]
        yield FieldDoc(kind, path, self.type_name, "", None, required, meaning)
        for k, spec in self.kinds.items():
            yield from spec.docs(kind, f"{path}.{k}", False, _MISSING, f"a {k} {self.what}")


def _copy(v: object) -> object:
    if isinstance(v, list):
        return [_copy(x) for x in v]
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    return v


# --- bench file ----------------------------------------------------------------------------
_DRIVER = r"[a-z0-9][a-z0-9_.-]*|[A-Za-z_][\w.]*:[A-Za-z_]\w*"


def _pose(meaning: str) -> Field:
    return Field(Struct({
        "rotvec_deg": Field(Vec(3, "deg", -MAX_ROTVEC_DEG, MAX_ROTVEC_DEG),
                            "rotation vector (axis × angle), degrees", default=[0.0, 0.0, 0.0]),
        "translation_m": Field(Position(), "origin of the child frame in the parent", True),
    }), meaning, True)


def _check_optics(v: dict[str, Any], path: PathKey, ctx: Context) -> None:
    has_omega = "omega_det_sr" in v
    has_pin = "pinhole_diameter_m" in v or "focal_length_m" in v
    if has_omega == has_pin:
        raise ctx.error(path, "give either omega_det_sr or pinhole_diameter_m + focal_length_m"
                        + (" (not both)" if has_omega else ""), None,
                        hint="the detector solid angle is a required ASTM E2387 item")
    if has_pin:
        for k in ("pinhole_diameter_m", "focal_length_m"):
            if k not in v:
                raise ctx.error(path, f"missing {k!r} (needed with the pin-hole form)", None)
        if v["pinhole_diameter_m"] >= 2 * v["focal_length_m"]:
            raise ctx.error((*path, "pinhole_diameter_m"),
                            "pin-hole larger than twice the focal length", v["pinhole_diameter_m"])


_DEFAULT_BETAS = [10.0, 30.0, 50.0, 70.0, 90.0, 110.0, 130.0, 150.0, 170.0]

#: per-instrument fault policy ``instruments.<role>.faults`` (docs/reliability.md); what is not
#: given takes the default (``sequences.faults.FaultPolicy``)
FAULTS = Struct({
    "beam_break_retries": Field(Num("", 0, 20, integer=True), "tracker: re-measurements after "
                                "a beam break before pausing for the operator", default=3),
    "reconnect_attempts": Field(Num("", 0, 20, integer=True), "reconnections after a dropped "
                                "connection or a timeout before faulting", default=3),
    "reconnect_backoff_s": Field(ListOf(Num("s", 0, 600), 1), "waits before the reconnection "
                                 "attempts (the last repeats)", default=[1.0, 2.0, 4.0]),
    "call_timeout_s": Field(Num("s", 0, 3600, lo_open=True), "how long an injected slow reply "
                            "waits before its timeout (fault injection); a real call's deadline "
                            "is the driver's options.timeout_s", default=10.0),
    "overflow": Field(Text(("range_up", "fault")), "radiometer overflow: next range up and "
                      "read again, or fault", default="range_up"),
    "protective_stop": Field(Text(("pause", "fault")), "robot protective/emergency stop: "
                             "safing then pause for the operator, or fault", default="pause"),
})

BENCH = Struct({
    "name": Field(Text(), "bench name (default: the file name without extension)"),
    "extends": Field(Text(what="path", path=True), "bench file whose sections this file "
                     "inherits (relative to this file); a section given here replaces the "
                     "inherited one whole"),
    "visa_library": Field(Text(what="pyvisa library"), "pyvisa backend: '@py', or "
                          "'<file>@sim' (file relative to this bench file) for pyvisa-sim",
                          default="@py"),
    "instruments": Field(MapOf(Struct({
        "driver": Field(Text(pattern=_DRIVER, what="driver name"),
                        "short name (sim, ur, esp301, keithley6485, leica-emscon) or "
                        "package.module:Class", True),
        "address": Field(Text(), "VISA resource or twin:// address", default=""),
        "options": Field(Free(), "driver-specific keyword options", default={}),
        "faults": Field(FAULTS, "fault policy of this instrument (docs/reliability.md)",
                        default={}),
    }), "role", keys=ROLES), "instrument role -> driver and address", default={}),
    "geometry": Field(Struct({
        "s0_in_tracker": _pose("S0 in the tracker frame T (approximate: used to point the beam)"),
        "s1_in_s0": _pose("robot base S1 in S0 (nominal)"),
        "tool": _pose("sample frame S3 in the flange S2 (nominal)"),
        "home": _pose("flange S2 in S1 at the robot's home"),
        "smrs": Field(MapOf(MapOf(Position(), "smr", key_pattern=r"[^\s]+", min_items=3),
                            "frame", key_pattern=r"S[0-3]"),
                      "frame -> SMR name -> nominal xyz in that frame (m); S0, S1, S3 required, "
                      "at least 3 non-collinear SMRs each", True),
        "detector": Field(Struct({
            "smr": Field(Text(), "name of the SMR on the detector block", True),
            "radius_m": Field(Num("m", 0, MAX_POSITION_M, lo_open=True),
                              "distance of that SMR from the axis",
                              True),
            "centre_s0_m": Field(Position(), "nominal rotation centre in S0", True),
            "axis_s0": Field(Direction(), "nominal rotation axis in S0", True),
            "characterisation_betas_deg": Field(
                ListOf(Num("deg", -360, 360), 3), "stage angles of the circle fit and α(β)",
                default=_DEFAULT_BETAS),
        }), "detector block on the rotation stage", True),
        "incident_s0": Field(Direction(),
                             "nominal V_incident in S0 (from the sample towards the source; at "
                             f"least {MIN_INCIDENT_AXIS_DEG:g} deg from axis_s0)", True),
    }), "nominal bench geometry (BenchGeometry)"),
    "optics": Field(Struct({
        "omega_det_sr": Field(Num("sr", 0, 2 * math.pi, lo_open=True), "detector solid angle"),
        "pinhole_diameter_m": Field(Num("m", 0, 1, lo_open=True), "pin-hole diameter"),
        "focal_length_m": Field(Num("m", 0, 100, lo_open=True), "OAP focal length"),
        "wavelength_m": Field(Num("m", 0, 1e-3, lo_open=True),
                              "source wavelength (null = not recorded)"),
        "bandwidth_m": Field(Num("m", 0, 1e-3), "source bandwidth (null = not recorded)"),
        "incident_polarisation": Field(Text(), "incident polarisation", default="unpolarised"),
        "detected_polarisation": Field(Text(), "analyser polarisation", default="unpolarised"),
        "spot_diameter_m": Field(Num("m", 0, 10), "beam spot diameter on the sample",
                                 default=0.0),
        "source_drift_rel_per_h": Field(Num("1/h", 0, 1), "the source's stated relative power "
                                        "drift per hour (its stability: the bound u(S_src) "
                                        "carries until two references measure the drift, "
                                        "which is then corrected for)", default=0.0),
        "omega_det_u_rel": Field(Num("1", 0, 1), "relative standard uncertainty of Ω_det "
                                 "(each point's budget; 0 = not stated)", default=0.0),
        "detector_linearity_u_rel": Field(Num("1", 0, 1), "relative standard uncertainty of "
                                          "the detector's gain between a point's and the "
                                          "reference's readings (nonlinearity, range "
                                          "changes; each point's budget; 0 = not stated)",
                                          default=0.0),
    }, check=_check_optics, note="omega_det_sr, or pinhole_diameter_m + focal_length_m"),
        "detector and source facts (BenchOptics, ASTM E2387 metadata)"),
    "characterisation_file": Field(Text(what="path", path=True), "V_incident / "
                                   "V_observation(β) measured with a theodolite (real bench; "
                                   "relative to this file)"),
    "arm": Field(Struct({
        "model": Field(Text(ARM_MODELS), "UR arm model (nominal DH kinematics: "
                       "docs/model.md)", True),
        "base_in_s1": Field(Struct({
            "rotvec_deg": Field(Vec(3, "deg", -MAX_ROTVEC_DEG, MAX_ROTVEC_DEG),
                                "rotation vector (axis × angle), degrees",
                                default=[0.0, 0.0, 0.0]),
            "translation_m": Field(Position(), "origin of the arm's base in S1",
                                   default=[0.0, 0.0, 0.0]),
        }), "the arm's base frame in S1 (identity: S1 is the controller's base)", default={}),
        "payload_kg": Field(Num("kg", 0, 100), "sample + holder mass on the flange",
                            default=0.0),
        "payload_cog_m": Field(Position(), "payload centre of mass in the flange frame S2",
                               default=[0.0, 0.0, 0.0]),
        "home_joints_deg": Field(Vec(6, "deg", -360, 360), "the joints at the home pose: they "
                                 "fix the IK branch every linear move keeps", True),
    }), "the robot arm: joint-space safety checks (limits.joints) and the twin's arm"),
    "limits": Field(Free("bsdf_instrument.limits:schema_rows"),
                    "safety limits (validated by the safety layer, docs/safety.md)", default={}),
    "twin": Field(Free("sim.twin.params:schema_rows"),
                  "twin physics parameters (validated by sim.twin, docs/twin.md)"),
})

# --- sequence file -------------------------------------------------------------------------
_THETA = Num("deg", 0, 90, hi_open=True)
_PHI = Num("deg", -360, 360)


def _axis(elem: Num, meaning: str, default: object = _MISSING, required: bool = False) -> Field:
    rng = Struct({
        "start": Field(elem, "first value", True),
        "stop": Field(elem, "last value (included when start + k·step reaches it)", True),
        "step": Field(Num("deg", 0, lo_open=True), "increment", True),
    }, check=_check_range)
    return Field(Either({"list": ListOf(elem, 1), "number": elem, "map": rng}), meaning,
                 required, default)


def _check_range(v: dict[str, Any], path: PathKey, ctx: Context) -> None:
    if v["stop"] < v["start"]:
        raise ctx.error((*path, "stop"), f"stop {v['stop']:g} is below start {v['start']:g}",
                        v["stop"])
    if (v["stop"] - v["start"]) / v["step"] > 100_000:
        raise ctx.error((*path, "step"), "the range has more than 100000 values", v["step"])


def _check_fields_or_grid(v: dict[str, Any], path: PathKey, ctx: Context) -> None:
    if ("fields" in v) == ("grid" in v):
        raise ctx.error(path, "give either `fields:` or `grid:`" + (" (not both)"
                        if "fields" in v else ""), None)


def _check_calibrate_fields(v: dict[str, Any], path: PathKey, ctx: Context) -> None:
    _check_fields_or_grid(v, path, ctx)
    if v.get("fields") == "auto" and "exclude" in v:
        raise ctx.error((*path, "exclude"), "`fields: auto` places the fields on the next "
                        "acquire phase's, which its own exclude regions already drop", None,
                        hint="move the exclude to that acquire phase")


GRID = Struct({
    "theta_i_deg": _axis(_THETA, "incidence polar angles θi", required=True),
    "phi_i_deg": _axis(_PHI, "incidence azimuths φi", default=[0.0]),
    "theta_s_deg": _axis(_THETA, "scatter polar angles θs", required=True),
    "phi_s_deg": _axis(_PHI, "scatter azimuths φs", default=[180.0]),
}, note="each axis a list, a number or {start, stop, step}; expanded as the cartesian "
        "product θi (outermost), φi, θs, φs (innermost)")

def _check_region_range(v: dict[str, Any], path: PathKey, ctx: Context) -> None:
    """A ``range`` region names at least one interval, each [lo, hi] with lo ≤ hi (φ: less
    than a turn apart, modulo 360°)."""
    given = [k for k in ("theta_i_deg", "phi_i_deg", "theta_s_deg", "phi_s_deg") if k in v]
    if not given:
        raise ctx.error(path, "a range region needs at least one interval (theta_i_deg, "
                        "phi_i_deg, theta_s_deg, phi_s_deg)", v,
                        hint="e.g. `- range: {name: cable, phi_s_deg: [100, 110]}`")
    for key in given:
        lo, hi = v[key]
        if hi < lo:
            hint = (f"an interval across 0 is written [{lo - 360:g}, {hi:g}]"
                    if key.startswith("phi") else f"write [{hi:g}, {lo:g}]")
            raise ctx.error((*path, key), f"the interval [{lo:g}, {hi:g}] has its end below its "
                            "start", [lo, hi], hint=hint)
        if key.startswith("phi") and hi - lo >= 360:
            raise ctx.error((*path, key), f"the interval [{lo:g}, {hi:g}] spans a whole turn or "
                            "more (every azimuth)", [lo, hi],
                            hint="leave the azimuth out to mean every azimuth")


def _cone(about: str) -> Struct:
    return Struct({
        "half_angle_deg": Field(Num("deg", 0, 90, lo_open=True), "the cone's half-angle "
                                f"about the {about}", True),
        "name": Field(Text(), "what the region is, in the preflight's count"),
    })


_INTERVAL = "[lo, hi] deg: fields with the angle in it (both ends included)"
EXCLUDE = Field(ListOf(Tagged({
    "retro": _cone("retro-reflection (θs, φs) = (θi, φi), where the detector shadows the "
                   "incident beam"),
    "specular": _cone("specular direction (θs, φs) = (θi, φi + 180)"),
    "range": Struct({
        "theta_i_deg": Field(ListOf(Num("deg", 0, 90), 2, 2), "θi " + _INTERVAL),
        "phi_i_deg": Field(ListOf(_PHI, 2, 2), "φi " + _INTERVAL + ", modulo 360"),
        "theta_s_deg": Field(ListOf(Num("deg", 0, 90), 2, 2), "θs " + _INTERVAL),
        "phi_s_deg": Field(ListOf(_PHI, 2, 2), "φs " + _INTERVAL + ", modulo 360"),
        "name": Field(Text(), "what the region is, in the preflight's count"),
    }, check=_check_region_range, note="a field inside every interval given is dropped"),
}, "region"), 1), "regions whose fields are dropped before planning (docs/files.md, "
   "Excluding fields); the preflight reports each region's count")

_FIELD = Tuple((_THETA, _PHI, _THETA, _PHI), ("θi", "φi", "θs", "φs"), "deg")
_FIELDS = Field(ListOf(_FIELD, 1), "explicit fields [θi, φi, θs, φs] in degrees "
                "(θ in [0, 90), φ in [-360, 360])")
_SAMPLES = Struct({"samples": Field(Num("", 1, 100_000, integer=True), "readings", default=10)})

SEQUENCE = Struct({
    "name": Field(Text(), "sequence name (default: the file name without extension)"),
    "sample": Field(Struct({
        "id": Field(Text(pattern=r"\S.*", what="non-empty id"), "sample identification", True),
        "orientation_mark": Field(Text(), "fiducial defining the S3 +X axis", default=""),
        "description": Field(Text(multiline=True), "free text (newlines and tabs allowed)",
                             default=""),
    }), "the sample (ASTM E2387 items)", True),
    "operator": Field(Text(), "who runs it", default=""),
    "phases": Field(ListOf(Tagged({
        "characterise": Struct({
            "smr_samples": Field(Num("", 1, 1000, integer=True), "tracker shots per SMR",
                                 default=1),
            "betas_deg": Field(ListOf(Num("deg", -360, 360), 3),
                               "stage angles (default: the bench geometry's)"),
        }),
        "calibrate": Struct({
            "fields": Field(Either({"list": _FIELDS.spec, "str": Text(("auto",))}),
                            "explicit fields [θi, φi, θs, φs] in degrees, or auto: `count` "
                            "fields chosen to cover the next acquire phase's fields "
                            "(farthest-point sampling, bsdf_instrument/placement.py)"),
            "count": Field(Num("", 1, 100_000, integer=True), "with fields: auto, how many",
                           default=24),
            "grid": Field(GRID, "field grid"),
            "exclude": EXCLUDE,
            "tolerance_arcsec": Field(Tolerance(),
                                      "stop iterating below this orientation error (geodesic "
                                      "angle of R_actual·R_desired⁻¹)", default=20.0),
            "max_iterations": Field(Num("", 1, 100, integer=True), "fine-control iterations",
                                    default=3),
            "smr_samples": Field(Num("", 1, 1000, integer=True), "tracker shots per SMR",
                                 default=1),
        }, check=_check_calibrate_fields),
        "acquire": Struct({
            "fields": _FIELDS,
            "grid": Field(GRID, "field grid"),
            "exclude": EXCLUDE,
            "samples": Field(Num("", 1, 100_000, integer=True), "radiometer readings per point",
                             default=5),
            "nplc": Field(Num("PLC", 0.01, 60), "radiometer integration time", default=1.0),
            "range_a": Field(Either({"str": Text(("auto",)), "number": Num("A", 0, lo_open=True)}),
                             "radiometer range", default="auto"),
            "calibration": Field(Text(what="'this', 'none' or a run folder", path=True),
                                 "compensation table: from this run's calibrate phase, none, or "
                                 "an earlier run folder (relative to the sequence file)",
                                 default="this"),
            "compensation": Field(Text(("nearest", "idw", "model")),
                                  "fine control between calibrated fields: nearest (the "
                                  "paper's), idw (inverse-distance on SO(3)) or model (the arm "
                                  "identified from the calibration's measurements; needs the "
                                  "bench's arm: section)", default="nearest"),
            "fine_control": Field(Text(("table", "closed_loop")),
                                  "table: the compensation's correction, moved to once; "
                                  "closed_loop: then measure S3 and correct until within "
                                  "closed_loop.tolerance_arcsec", default="table"),
            "closed_loop": Field(Struct({
                "tolerance_arcsec": Field(Tolerance(3600), "stop below this "
                                          "measured orientation error (geodesic)", default=8.0),
                "max_moves": Field(Num("", 0, 20, integer=True), "corrective moves per field "
                                   "at most", default=15),
                "smr_samples": Field(Num("", 1, 100, integer=True), "shots per SMR per S3 "
                                     "measurement", default=1),
            }), "closed-loop fine control (fine_control: closed_loop)"),
            "order": Field(Text(("motion", "file")),
                           "field visiting order: motion (group fields sharing a sample pose, "
                           "sweep β, shortest tour on the bench time model) or file; points "
                           "keep their file index either way", default="motion"),
            "reference": Field(Struct({
                "samples": Field(Num("", 1, 100_000, integer=True), "readings", default=10),
                "every_min": Field(Num("min", 0.01, 100_000), "renew the reference (park, "
                                   "dark, S_src) after this much bench time; u(S_src) carries "
                                   "the drift since it", default=30.0),
            }), "source reference S_src", default={"samples": 10, "every_min": 30.0}),
            "dark": Field(_SAMPLES, "dark reading", default={"samples": 10}),
        }, check=_check_fields_or_grid),
    }, "phase"), 1), "the phases, run in order", True),
})

KINDS = {"bench": BENCH, "sequence": SEQUENCE}


def validate(kind: str, doc: Document,
             file_of: Callable[[PathKey], Document] | None = None) -> dict[str, Any]:
    """Validate ``doc`` against the ``kind`` table; returns the data with defaults filled."""
    ctx = Context(doc, file_of)
    data = {} if doc.data is None else doc.data
    if not isinstance(data, dict):
        raise ctx.error((), f"a {kind} file is a mapping of sections, got {_show(data)}", None)
    return KINDS[kind].validate(data, (), ctx)  # type: ignore[return-value]


def schema_fields() -> list[FieldDoc]:
    """Every field of both file kinds (the table behind :func:`schema_text`)."""
    out: list[FieldDoc] = []
    for kind, spec in KINDS.items():
        out.extend(spec.docs(kind, "", False, _MISSING, ""))
    return out


def schema_text() -> str:
    """The field table as aligned text (for `bsdf-bench` help and the docs)."""
    lines: list[str] = []
    for kind in KINDS:
        lines.append(f"# {kind} file")
        for f in (d for d in schema_fields() if d.kind == kind):
            req = "required" if f.required else (
                f"default {f.default!r}" if f.default is not None else "optional")
            unit = f" [{f.unit}]" if f.unit else ""
            lines.append(f"{f.path}: {f.type}{unit}; {req}. {f.meaning}".rstrip(". ") + ".")
        lines.append("")
    return "\n".join(lines)
