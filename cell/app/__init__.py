"""The application layer: the CLI and its commands, the run loop that composes cell, tree and
perception, experiments, reports and worker pools."""
