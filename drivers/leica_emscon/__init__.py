"""Leica AT4xx laser tracker over the emScon TPI (binary structs on TCP port 700)."""

from drivers.leica_emscon.driver import EmsconTracker

__all__ = ["EmsconTracker"]
