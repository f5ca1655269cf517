"""pigps: Path Integral Guided Policy Search — the transport-free algorithm core."""

__version__ = "0.1.0"
