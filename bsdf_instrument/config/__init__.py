"""Bench and sequence files: safe YAML with line numbers, a declarative schema, the loaders.

Import from here: :func:`load_bench`, :func:`load_sequence`, :func:`schema_text`,
:func:`schema_fields`. This package reads files but knows no instruments.
"""

from .bench import BenchConfig, InstrumentSpec, load_bench
from .schema import ROLES, FieldDoc, schema_fields, schema_text
from .sequence import PhaseSpec, SequenceConfig, expand_grid, load_sequence

__all__ = [
    "ROLES",
    "BenchConfig",
    "FieldDoc",
    "InstrumentSpec",
    "PhaseSpec",
    "SequenceConfig",
    "expand_grid",
    "load_bench",
    "load_sequence",
    "schema_fields",
    "schema_text",
]
