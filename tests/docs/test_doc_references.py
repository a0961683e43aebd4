"""Every ``*.md`` file the README, the package docs and the shipped files refer to exists
(issue 14: ``metrology.md`` and ``prompts/app_api.md`` were referenced and did not exist)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).parents[2]
DOCS = ROOT / "bsdf_instrument" / "docs"
#: the project's research notes outside the package (shared/reference), cited by code comments
#: for protocol and kinematics facts; not shipped, named explicitly here
RESEARCH_NOTES = {"protocols.md", "kinematics.md"}
_REF = re.compile(r"[A-Za-z0-9_./-]*[A-Za-z0-9_-]+\.md\b")


def _sources() -> list[Path]:
    files = [ROOT / "README.md", *DOCS.glob("*.md"), *(ROOT / "sim" / "benches").glob("*.yaml"),
             *(ROOT / "sequences").glob("*.yaml")]
    for pkg in ("bsdf_instrument", "sequences", "sim", "drivers"):
        files += (ROOT / pkg).rglob("*.py")
    return files


def _exists(ref: str) -> bool:
    name = Path(ref).name
    if "shared/reference/" in ref or (ref == name and name in RESEARCH_NOTES):
        return name in RESEARCH_NOTES
    candidates = [ROOT / ref, DOCS / name, ROOT / "bsdf_instrument" / ref]
    return any(c.is_file() for c in candidates)


def test_every_referenced_markdown_file_exists() -> None:
    missing = sorted({f"{src.relative_to(ROOT)}: {ref}" for src in _sources()
                      for ref in _REF.findall(src.read_text(encoding="utf-8"))
                      if not _exists(ref)})
    assert not missing, "\n".join(missing)
