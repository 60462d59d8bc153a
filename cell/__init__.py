"""Two-stage bin-picking cell controller: HAL, config, geometry, run loop and CLI."""

__version__ = "0.1.0"
