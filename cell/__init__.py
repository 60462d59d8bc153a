"""Two-stage bin-picking cell controller. Layers, bottom up: `cell.base` (HAL, config models), the
packages beside it (`perception`, `sim_backend`, `drivers`), `cell.runtime` (the cell built from
a config), `trees` (the behaviour tree) and `cell.app` (CLI, run loop, experiments); see
docs/architecture.md."""

__version__ = "0.1.0"
