"""Pool workers that end with the process that started them.

A `ProcessPoolExecutor` cleans up its workers when its parent exits normally; a parent killed with
SIGKILL (or by the out-of-memory killer) never runs that cleanup, and each orphaned worker would
go on with its trial or scene and keep a core busy. `exit_with_parent` is called from the pools'
initializers.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from collections.abc import Sequence


def exit_with_parent() -> None:
    """In a worker process: end this process as soon as its parent is gone. No-op in the main
    process (where the experiments also call their initializers with `--jobs 1`)."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the parent's sentinel closes, i.e. the parent has exited
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def init_sim_worker(quiet: Sequence[str] = ("sim_backend", "trees")) -> None:
    """What every sweep's pool initializer does first: end with the parent (`exit_with_parent`)
    and let the `quiet` loggers report errors only (a warning per trial from the sim or the tree
    would bury the driver's progress)."""
    exit_with_parent()
    for name in quiet:
        logging.getLogger(name).setLevel(logging.ERROR)
