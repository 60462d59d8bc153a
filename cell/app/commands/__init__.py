"""CLI command groups. Each module registers its commands on the apps of `cell.app.cli`."""
