"""Issue 14, "three preflights that disagree": ``sequence check``, ``run --dry-run`` and ``run``
are one preflight (:func:`sequences.preflight.run_preflight`).

A table of bad benches and sequences, each written as small files in ``tmp_path``: the three
commands give the identical finding and the documented exit code (docs/sequencer.md,
"Preflight"): 2 for input that cannot run on the bench (one line, the same line from all three),
1 for planned moves that break a limit (``sequence check`` and ``run`` print the first violation
and the count, ``--dry-run`` lists that violation among all of them). ``run`` refuses before
anything is built or connected (``build_instruments`` is a sentinel) and leaves no run folder.
All in-process on the twin bench: no emulator, no instrument.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from sim.resources import packaged_bench

TWIN = packaged_bench("csl-config1")
TWIN_TEXT = TWIN.read_text()

#: θi, φi, θs, φs (deg) of a field every check passes on the twin
GOOD = "[0, 0, 30, 180]"

SEQ = """\
name: bad
sample: {{id: X}}
phases:
  - characterise: {{{characterise}}}
  - acquire:
      fields:
        - {first}
        - {second}
      calibration: none{extra}
"""

CHAR_FILE = """\
incident_s0: [-1.0, 0.0, 0.0]
observation_s0:
  betas_deg: [10, 20, 30, 40]
  vectors: [[-1, 0.1763, 0], [-1, 0.364, 0], [-1, 0.5774, 0], [-1, 0.8391, 0]]
"""


def seq(first: str = GOOD, second: str = GOOD, extra: str = "", characterise: str = "") -> str:
    return SEQ.format(first=first, second=second, extra=extra, characterise=characterise)


def twin_with(old: str, new: str) -> str:
    """The shipped twin bench with one text replaced (the limits section is replaced whole when
    a file extends it, so a changed limit is written into a copy)."""
    assert old in TWIN_TEXT, old
    return TWIN_TEXT.replace(old, new, 1)


def emulators_bench(extra: str = "", radiometer: str = "keithley6485") -> str:
    """The twin's geometry on the real drivers (nothing is connected): characterise then reads
    the bench's characterisation_file."""
    rows = [f"extends: {TWIN}", "name: real-drivers", "instruments:"]
    for port, (role, driver) in enumerate((("tracker", "leica-emscon"), ("robot", "ur"),
                                           ("stage", "esp301"), ("radiometer", radiometer))):
        rows.append(f"  {role}: {{driver: {driver}, address: 'TCPIP0::127.0.0.1::{port + 1}"
                    "::SOCKET'}")
    return "\n".join(rows) + "\n" + extra


def twin_extending(body: str, base: str = "csl-config1") -> str:
    """A bench that extends the shipped twin by its name (as ``--bench`` takes it)."""
    return f"extends: {base}\nname: variant\n{body}"


def _no_radiometer() -> str:
    start = TWIN_TEXT.index("  radiometer: {driver: sim")
    end = TWIN_TEXT.index("geometry:")
    return TWIN_TEXT[:start] + TWIN_TEXT[end:]


def _stage_limit(beta_max: float) -> str:
    return twin_with("stage: {beta_min_deg: -175, beta_max_deg: 175}",
                     f"stage: {{beta_min_deg: -175, beta_max_deg: {beta_max:g}}}")


@dataclass(frozen=True)
class Case:
    name: str
    sequence: str
    rc: int
    #: what the finding must say (a regular expression searched in the finding)
    want: str
    bench: str | None = None  # None: the shipped twin
    files: tuple[tuple[str, str], ...] = ()  # other files next to the bench


CASES = [
    # --- exit 2: input that cannot run on this bench -----------------------------------------
    Case("driver typo", seq(), 2, r"bench\.yaml:\d+: instruments\.radiometer\.driver: .*"
         r"did you mean 'keithley6485'", emulators_bench("characterisation_file: c.yaml\n",
                                                         "kiethley6485"),
         (("c.yaml", CHAR_FILE),)),
    Case("driver of another role", seq(), 2, r"instruments\.radiometer\.driver: driver "
         r"'esp301' has no radiometer back end", emulators_bench(
             "characterisation_file: c.yaml\n", "esp301"), (("c.yaml", CHAR_FILE),)),
    Case("driver class path", seq(), 2, r"instruments\.radiometer\.driver: cannot import module "
         r"'nowhere'", emulators_bench("characterisation_file: c.yaml\n", "nowhere:Meter"),
         (("c.yaml", CHAR_FILE),)),
    Case("twin parameter typo", seq(), 2, r"bench\.yaml:4: twin\.robot\.setle_s: .*did you mean "
         r"'settle_s'", twin_extending("twin:\n  robot: {setle_s: 0.1}\n")),
    Case("twin group typo", seq(), 2, r"twin\.robto: unknown twin parameter group.*did you mean "
         r"'robot'", twin_extending("twin:\n  robto: {settle_s: 0.1}\n")),
    Case("twin value out of range", seq(), 2, r"twin\.robot\.settle_s",
         twin_extending("twin:\n  robot: {settle_s: -1}\n")),
    Case("characterisation file missing", seq(), 2, r"bench\.yaml:\d+: characterisation_file: "
         r".*nowhere\.yaml", emulators_bench("characterisation_file: nowhere.yaml\n")),
    Case("no characterisation file", seq(), 2, r"characterisation_file: no V_incident",
         emulators_bench()),
    Case("characterisation file not numbers", seq(), 2, r"c\.yaml:\d+: .*betas_deg",
         emulators_bench("characterisation_file: c.yaml\n"),
         (("c.yaml", CHAR_FILE.replace("[10, 20, 30, 40]", "[10, twenty, 30, 40]")),)),
    Case("extends a missing file", seq(), 2, r"bench\.yaml:1: extends: the extended bench "
         r"file .*does not exist", twin_extending("", base="nowhere.yaml")),
    Case("no radiometer", seq(), 2, r"bench\.yaml: instruments\.radiometer: no instrument for "
         r"role 'radiometer'", _no_radiometer()),
    Case("twin range", seq(extra="\n      range_a: 1.0"), 2,
         r"seq\.yaml:10: phases\[1\]\.acquire\.range_a: range 1 A is not a range of this "
         r"bench's radiometer"),
    Case("keithley range", seq(extra="\n      range_a: 1.0"), 2,
         r"phases\[1\]\.acquire\.range_a: .*keithley6485 ranges",
         emulators_bench("characterisation_file: c.yaml\n"), (("c.yaml", CHAR_FILE),)),
    Case("calibration folder missing", seq().replace("calibration: none",
                                                     "calibration: runs/nope"), 2,
         r"seq\.yaml:9: phases\[1\]\.acquire\.calibration: .*runs/nope"),
    Case("calibrate first", "name: b\nsample: {id: X}\nphases:\n  - calibrate:\n"
         f"      fields: [{GOOD}]\n", 2, r"seq\.yaml:4: phases\[0\]\.calibrate: calibrate needs "
         r"an earlier characterise"),
    Case("this without calibrate", seq().replace("calibration: none", "calibration: this"), 2,
         r"seq\.yaml:9: phases\[1\]\.acquire\.calibration: `this` names the calibrate phase"),
    Case("two characterise", seq().replace("phases:\n", "phases:\n  - characterise: {}\n"), 2,
         r"phases\[1\]\.characterise: a second characterise phase"),
    Case("sequence key typo", seq(extra="\n      smaples: 3"), 2,
         r"seq\.yaml:10: phases\[1\]\.acquire\.smaples: .*did you mean 'samples'"),
    Case("theta out of range", seq(second="[95, 0, 30, 180]"), 2,
         r"seq\.yaml:8: phases\[1\]\.acquire\.fields\[1\]"),
    Case("betas not increasing", seq(characterise="betas_deg: [10, 30, 20]"), 2,
         r"phases\[0\]\.characterise\.betas_deg"),
    Case("bench limits typo", seq(), 2, r"bench\.yaml:\d+: limits\.stage\.beta_maxx_deg: .*did "
         r"you mean 'beta_max_deg'", twin_with("beta_max_deg: 175", "beta_maxx_deg: 175")),
    # --- exit 1: planned moves that break a limit --------------------------------------------
    Case("alpha too small", seq(second="[20, 0, 10, 0]"), 1,
         r"seq\.yaml:8: phases\[1\] acquire, field 1 \(θi, φi, θs, φs\) = \(20, 0, 10, 0\) deg: "
         r"α = 10 deg is outside the reachable 10\.1\.\.169\.9 deg .*detector in the beam"),
    Case("alpha at the largest angle", seq(second="[85, 0, 85, 180]"), 1,
         r"phases\[1\] acquire, field 1 .*α = 170 deg is outside the reachable 10\.1\.\.169\.9 "
         r"deg .*cannot turn that far"),
    Case("alpha beyond the phase's angles", seq(second="[60, 0, 70, 180]",
                                               characterise="betas_deg: [10, 60, 120]"), 1,
         r"field 1 .*α = 130 deg is outside the reachable 10\.1\.\.119\.9 deg"),
    Case("alpha beyond the file's angles", seq(second="[30, 0, 30, 180]"), 1,
         r"field 1 .*α = 60 deg is outside the reachable 9\.999\.\.40 deg "
         r"\(the characterised α\(β\)\)",
         emulators_bench("characterisation_file: c.yaml\n"), (("c.yaml", CHAR_FILE),)),
    Case("calibrate field alpha", seq().replace(
        "  - acquire:", f"  - calibrate:\n      fields: [{GOOD}, [20, 0, 12, 0]]\n  - acquire:"),
         1, r"seq\.yaml:6: phases\[1\] calibrate, field 1 .*α = 8 deg"),
    Case("park pose outside the workspace", seq(), 1,
         r"seq\.yaml:5: phases\[1\] acquire, park pose \(dark, β = 90 deg\): flange origin "
         r"outside the workspace box", twin_with("max: [1.5, 0.6, 1.5]", "max: [1.5, 0.6, 1.2]")),
    Case("field outside the workspace", seq(second="[30, 0, 80, 0]"), 1,
         r"seq\.yaml:8: phases\[1\] acquire, field 1 \(θi, φi, θs, φs\) = \(30, 0, 80, 0\) deg: "
         r"flange origin outside the workspace box in S1: x", twin_with(
             "box_s1_m: {min: [0.5, -0.4, 0.3], max: [1.5, 0.6, 1.5]}",
             "box_s1_m: {min: [0.5, -0.4, 0.3], max: [1.05, 0.6, 1.5]}")),
    Case("dark angle beyond the stage limit", seq(characterise="betas_deg: [10, 40, 80]"), 1,
         r"seq\.yaml:5: phases\[1\] acquire, park pose \(dark, β = 90 deg\): .*β",
         _stage_limit(85)),
    Case("characterise beyond the stage limit", seq(), 1,
         r"seq\.yaml:4: phases\[0\] characterise, stage angle 16 \(β = 170 deg, robot at home\)",
         _stage_limit(165)),
    Case("keep-out sweep", seq(first="[30, 0, 80, 0]", second="[80, 0, 80, 180]"), 1,
         r"phases\[1\] acquire, field 1 \(θi, φi, θs, φs\) = \(80, 0, 80, 180\) deg: .*keep-out"),
    Case("sample floor", seq(), 1, r"phases\[\d\] \w+, .*floor",
         twin_with("floor_z_s0_m: -0.3", "floor_z_s0_m: 0.05")),
    Case("joint excursion", seq(second="[70, 0, 70, 180]"), 1,
         r"phases\[1\] acquire, .*a joint turns .* deg in one move, above the 5 deg bound",
         twin_with("max_joint_move_deg: 200", "max_joint_move_deg: 5")),
    Case("wrist singularity margin", seq(), 1, r"phases\[\d\] \w+, .*wrist singularity",
         twin_with("wrist_min_sin: 0.1", "wrist_min_sin: 0.999")),
]


def _write(tmp_path: Path, case: Case) -> tuple[Path, Path]:
    seq_path = tmp_path / "seq.yaml"
    seq_path.write_text(case.sequence)
    bench = TWIN
    if case.bench is not None:
        bench = tmp_path / "bench.yaml"
        bench.write_text(case.bench)
    for name, text in case.files:
        (tmp_path / name).write_text(text)
    return seq_path, bench


def _finding(command: str, rc: int, out: str, err: str) -> str:
    """The finding one command reports: its error line (without ``bsdf-bench CMD: error: ``),
    or for a dry run with violations the first VIOLATION line's message."""
    if command == "dry-run" and rc == 1:
        assert not err, err
        first = next(ln for ln in out.splitlines() if ln.startswith("  VIOLATION ["))
        return first.split("] ", 1)[1]
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return re.sub(r"^bsdf-bench \w+: error: ", "", lines[0])


def test_the_table_is_large_enough() -> None:
    assert len(CASES) >= 30
    assert len({c.name for c in CASES}) == len(CASES)
    assert {c.rc for c in CASES} == {1, 2}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_check_dry_run_and_run_give_the_same_finding(
        tmp_path: Path, cli: Any, monkeypatch: pytest.MonkeyPatch, case: Case) -> None:
    import sequences.runner as runner

    def sentinel(*args: object, **kwargs: object) -> None:
        raise AssertionError("instruments were built: the preflight let the input through")

    monkeypatch.setattr(runner, "build_instruments", sentinel)
    monkeypatch.chdir(tmp_path)  # a relative `calibration:` or run folder stays in tmp_path
    seq_path, bench = _write(tmp_path, case)
    out_dir = tmp_path / "run"
    commands = {
        "check": ("sequence", "check", seq_path, "--bench", bench),
        "dry-run": ("run", seq_path, "--bench", bench, "--dry-run"),
        "run": ("run", seq_path, "--bench", bench, "--out", out_dir, "--quiet"),
    }
    findings = {}
    for command, args in commands.items():
        rc, out, err = cli(*args)
        assert "Traceback" not in err, err
        assert rc == case.rc, (command, rc, out, err)
        findings[command] = _finding(command, rc, out, err)
    assert not out_dir.exists()  # no run folder, faulted or otherwise
    if case.rc == 2:  # the same line from all three
        assert findings["check"] == findings["dry-run"] == findings["run"], findings
    else:  # check and run: the first violation and the count; the dry run lists it first
        assert findings["check"] == findings["run"], findings
        count = re.search(r" \((\d+) limit violations? in all\); nothing was moved",
                          findings["run"])
        assert count, findings["run"]
        assert findings["run"].startswith(findings["dry-run"] + " ("), findings
        rc, out, _ = cli(*commands["dry-run"])
        assert f": {count.group(1)} limit violation(s) — nothing may move" in out
    assert re.search(case.want, findings["run"]), (case.want, findings["run"])
