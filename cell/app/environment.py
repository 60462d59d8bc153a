"""What a result was made with, and the lock file that makes that environment again.

`environment_record()` is stored in every experiment's output (compare's protocol.json and
summary.json, the singulation summary.json, the faults JSON, `cell run --json`, `cell eval density
--json`): Python, the versions of the packages that decide a result, and the CPU (its model and the
instruction sets that pick a code path: bfloat16 inference where the CPU has AVX512-BF16 or AMX).
Reading it costs no import of those packages (`importlib.metadata` and `/proc/cpuinfo`), so worker
processes can compare it too.

`requirements.lock` at the repository root pins every distribution the project needs, exactly:
the transitive closure of pyproject's dependencies and of all its extras, read from the installed
environment (not re-resolved: torch is this workplace's CPU build from a local wheel, which a
resolver would replace by the CUDA build and its nvidia-* packages). `scripts/setup.sh` installs it
with `--no-deps`. Refresh it from a verified environment with

    python3 -m cell.app.environment lock            # rewrite requirements.lock
    python3 -m cell.app.environment lock --check    # exit 1 when the environment differs from it

and `python3 -m cell.app.environment record` prints this environment's record.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata as md
import os
import platform
import sys
import tomllib
from collections.abc import Iterable, Mapping
from functools import cache
from pathlib import Path
from typing import Any

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO_ROOT = Path(__file__).resolve().parents[2]
LOCK_FILE = REPO_ROOT / "requirements.lock"
PYPROJECT = REPO_ROOT / "pyproject.toml"
PROJECT = "twostage-cell"

RESULT_PACKAGES = (
    "mujoco",
    "numpy",
    "torch",
    "opencv-python-headless",
    "scipy",
    "scikit-learn",
    "py_trees",
    "pydantic",
)
"""The distributions whose versions can change a result: the physics, the arrays and random numbers,
the network, the image operations, the fits, the tree and the config models."""
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")
"""CPU features that select a code path in numpy / torch / MuJoCo (bfloat16 density inference)."""
NEVER_LOCKED = ("pip", "setuptools", "wheel")
"""Installers, not dependencies: left as the machine has them."""


def _version(name: str) -> str | None:
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return None


@cache
def _cpu() -> dict[str, Any]:
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:  # not Linux
        pass
    return {
        "model": model or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "flags": [f for f in CPU_FLAGS if f in flags],
    }


def _lock_state() -> dict[str, Any] | None:
    """The lock file's hash and the locked distributions installed at another version (or missing)."""
    if not LOCK_FILE.is_file():
        return None
    text = LOCK_FILE.read_text()
    differs = {
        name: {"locked": locked, "installed": _public(_version(name))}
        for name, locked in read_lock(text).items()
        if _public(_version(name)) != locked
    }
    return {"sha256": hashlib.sha256(text.encode()).hexdigest()[:16], "differs": differs}


def environment_record() -> dict[str, Any]:
    """Python, the result-deciding packages' versions, the CPU, and how the install matches the lock.

    Example: {"python": "3.11.7", "platform": "Linux-x86_64", "packages": {"mujoco": "4.2.0",
    "numpy": "2.4.6", "torch": "2.13.0+cpu", ...}, "cpu": {"model": "AMD EPYC", "cores": 2, "flags":
    ["avx2", "fma", "avx512f", "avx512_bf16"]}, "lock": {"sha256": "…", "differs": {}}}
    """
    return {
        "python": platform.python_version(),
        "platform": f"{platform.system()}-{platform.machine()}",
        "packages": {name: _version(name) for name in RESULT_PACKAGES},
        "cpu": dict(_cpu()),
        "lock": _lock_state(),
    }


def environment_differences(old: Mapping[str, Any] | None, new: Mapping[str, Any] | None = None) -> list[str]:
    """What differs between two records, one 'what: old -> new' line each ([] when alike or unknown)."""
    if not old:
        return []
    new = environment_record() if new is None else new
    lines = []
    for key in ("python", "platform"):
        if old.get(key) != new.get(key):
            lines.append(f"{key}: {old.get(key)} -> {new.get(key)}")
    old_p, new_p = old.get("packages") or {}, new.get("packages") or {}
    for name in sorted(set(old_p) | set(new_p)):
        if old_p.get(name) != new_p.get(name):
            lines.append(f"{name}: {old_p.get(name)} -> {new_p.get(name)}")
    old_c, new_c = old.get("cpu") or {}, new.get("cpu") or {}
    for key in ("model", "cores", "flags"):
        if old_c.get(key) != new_c.get(key):
            lines.append(f"cpu {key}: {old_c.get(key)} -> {new_c.get(key)}")
    return lines


# --- the lock ---------------------------------------------------------------------------------------


def _public(version: str | None) -> str | None:
    """'2.13.0+cpu' -> '2.13.0': a pin without the local label matches the local build."""
    return None if version is None else version.split("+", 1)[0]


def read_lock(text: str) -> dict[str, str]:
    """{canonical name: version} of a lock file's `name==version` lines."""
    pins = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        if not sep:
            raise ValueError(f"lock line '{line}': not name==version")
        pins[canonicalize_name(name.strip())] = version.strip()
    return pins


def project_requirements(pyproject: Path = PYPROJECT) -> dict[str, list[str]]:
    """{'': default dependencies, extra: its requirements} as pyproject.toml lists them."""
    project = tomllib.loads(pyproject.read_text())["project"]
    return {"": list(project.get("dependencies", [])), **project.get("optional-dependencies", {})}


def _requires(dist: md.Distribution, extras: Iterable[str]) -> list[Requirement]:
    env = default_environment()
    wanted = []
    for text in dist.requires or []:
        req = Requirement(text)
        if req.marker is None:
            wanted.append(req)
        elif any(req.marker.evaluate({**env, "extra": e}) for e in ("", *extras)):
            wanted.append(req)
    return wanted


def closure(roots: Iterable[str]) -> dict[str, str]:
    """{distribution name: installed version} of every distribution the requirements `roots` need,
    transitively, with the environment markers of this interpreter and platform. A requirement
    that is not installed, or installed at a version it excludes, is an error: lock only a
    verified environment."""
    env = default_environment()
    pinned: dict[str, str] = {}
    seen: set[tuple[str, frozenset[str]]] = set()
    todo = [r for r in map(Requirement, roots) if r.marker is None or r.marker.evaluate({**env, "extra": ""})]
    problems = []
    while todo:
        req = todo.pop()  # its marker holds (`_requires` evaluated it with the parent's extras)
        key = canonicalize_name(req.name)
        if key == PROJECT or (key, frozenset(req.extras)) in seen:
            continue
        seen.add((key, frozenset(req.extras)))
        try:
            dist = md.distribution(req.name)
        except md.PackageNotFoundError:
            problems.append(f"{req} is not installed")
            continue
        if req.specifier and not req.specifier.contains(dist.version, prereleases=True):
            problems.append(f"{req}: {dist.version} is installed")
        pinned[dist.metadata["Name"]] = dist.version
        todo.extend(_requires(dist, req.extras))
    if problems:
        raise SystemExit("cannot lock this environment:\n  " + "\n  ".join(problems))
    return pinned


def lock_text(pins: Mapping[str, str], roots: Iterable[str]) -> str:
    lines = [
        "# Exact versions of every distribution twostage-cell needs (default + all extras), read from",
        "# the verified environment the results were made with (Linux x86_64, CPython "
        f"{platform.python_version()}).",
        "# Installed by scripts/setup.sh (pip install --no-deps -r requirements.lock).",
        "# Refresh: python3 -m cell.app.environment lock   (check: ... lock --check)",
        f"# roots: {', '.join(sorted(set(roots)))}",
    ]
    skipped = {canonicalize_name(n) for n in NEVER_LOCKED}
    for name in sorted(pins, key=canonicalize_name):
        if canonicalize_name(name) not in skipped:
            lines.append(f"{name}=={_public(pins[name])}")
    return "\n".join(lines) + "\n"


def _roots(also: Iterable[str]) -> list[str]:
    return [r for reqs in project_requirements().values() for r in reqs] + list(also)


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python3 -m cell.app.environment", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    lock = sub.add_parser("lock", help="write requirements.lock from this environment")
    lock.add_argument("--out", type=Path, default=LOCK_FILE)
    lock.add_argument("--check", action="store_true", help="only compare; exit 1 when it would change")
    lock.add_argument(
        "--also", action="append", default=[], help="a requirement to lock beside pyproject's (repeatable)"
    )
    sub.add_parser("record", help="print this environment's record as JSON")
    args = parser.parse_args(argv)
    if args.command == "record":
        import json

        sys.stdout.write(json.dumps(environment_record(), indent=1) + "\n")
        return 0
    roots = _roots(args.also)
    text = lock_text(closure(roots), roots)
    if args.check:
        old = args.out.read_text() if args.out.is_file() else ""
        a, b = read_lock(old), read_lock(text)
        diff = [f"{n}: {a.get(n)} -> {b.get(n)}" for n in sorted(set(a) | set(b)) if a.get(n) != b.get(n)]
        sys.stdout.write("".join(line + "\n" for line in diff) or f"{args.out} matches this environment\n")
        return 1 if diff else 0
    args.out.write_text(text)
    sys.stdout.write(f"wrote {args.out}: {len(read_lock(text))} pins\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
