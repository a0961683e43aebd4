"""bsdf-instrument: control software for robot-arm BSDF test benches.

The package holds the model of the method (geometry, alignment, compensation, error model, BSDF,
all I/O free) and the application around it (configuration, run store, logging, exports, CLI).
"""

__version__ = "0.1.0"
