"""The environment record and the lock file.

The record must name what decides a result (Python, the physics / array / network / image / fit
packages, the CPU); a resumed compare run in another environment must warn, naming what differs;
the lock must pin every requirement of pyproject exactly, torch at the workplace's CPU build
and no CUDA package.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from cell.app.environment import (
    LOCK_FILE,
    RESULT_PACKAGES,
    closure,
    environment_differences,
    environment_record,
    project_requirements,
    read_lock,
)
from cell.app.experiments.compare.protocol import Protocol, environment_warning

LOCK = read_lock(LOCK_FILE.read_text())


def test_record_names_versions_and_cpu() -> None:
    env = environment_record()
    assert set(env["packages"]) == set(RESULT_PACKAGES)
    for name in ("mujoco", "numpy", "torch", "opencv-python-headless", "scipy", "scikit-learn", "py_trees"):
        assert env["packages"][name], name
    assert env["python"].count(".") == 2
    assert env["cpu"]["model"] and env["cpu"]["cores"] >= 1
    json.dumps(env)  # stored in JSON outputs
    assert environment_record() == env, "the same in one process (a result's output must repeat)"


def test_differences_name_each_change() -> None:
    env = environment_record()
    other = json.loads(json.dumps(env))
    other["packages"]["mujoco"] = "3.3.0"
    other["cpu"]["model"] = "Some Other CPU"
    lines = environment_differences(other, env)
    assert f"mujoco: 3.3.0 -> {env['packages']['mujoco']}" in lines
    assert any(line.startswith("cpu model: Some Other CPU") for line in lines)
    assert environment_differences(env, env) == []
    assert environment_differences(None, env) == []  # results made before records were kept


def _protocol() -> Protocol:
    return Protocol(
        parts=("m5_nut",), trials=1, speed=0.3, seed=0, bin_count_range=(20, 40), rough="depth", config="x"
    )


def test_protocol_stores_environment_and_resume_warns(caplog: pytest.LogCaptureFixture) -> None:
    data = _protocol().to_json()
    assert data["environment"] == environment_record()
    with caplog.at_level(logging.WARNING):
        assert Protocol.from_json(data) == _protocol()
    assert not caplog.records, "the same environment: no warning"
    data["environment"]["packages"]["numpy"] = "1.26.4"
    assert "numpy: 1.26.4 ->" in environment_warning(data)
    with caplog.at_level(logging.WARNING):
        assert Protocol.from_json(data) == _protocol(), "a new environment does not change the protocol"
    assert "THE ENVIRONMENT DIFFERS" in caplog.text and "numpy: 1.26.4 ->" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        Protocol.from_json(data, check_environment=False)  # the report reads old results quietly
    assert not caplog.records


def test_lock_pins_every_requirement_exactly() -> None:
    """Every requirement of pyproject (default and every extra) is in the lock at a version its
    specifier allows; every line is name==version."""
    for extra, requirements in project_requirements().items():
        for text in requirements:
            req = Requirement(text)
            name = canonicalize_name(req.name)
            assert name in LOCK, f"{text} ({extra or 'default'}) is not in requirements.lock"
            assert req.specifier.contains(LOCK[name], prereleases=True), f"{text}: locked {LOCK[name]}"


def test_lock_is_the_cpu_torch_and_no_cuda() -> None:
    assert LOCK["torch"] == "2.13.0"
    cuda = [n for n in LOCK if n.startswith(("nvidia-", "cuda-", "cupy")) or n == "triton"]
    assert not cuda, f"CUDA packages in the lock: {cuda}"
    text = LOCK_FILE.read_text()
    assert "+cpu" not in text, "pins carry no local label (==2.13.0 matches the local 2.13.0+cpu)"


def test_lock_matches_this_environment() -> None:
    """The lock is this environment's closure (`python3 -m cell.app.environment lock` refreshes it):
    nothing the project needs is missing, nothing is pinned at another version than installed."""
    roots = [r for reqs in project_requirements().values() for r in reqs]
    installed = {canonicalize_name(n): v.split("+", 1)[0] for n, v in closure(roots).items()}
    installed = {n: v for n, v in installed.items() if n not in {"pip", "setuptools", "wheel"}}
    assert LOCK == installed


def test_lock_file_is_at_the_repo_root() -> None:
    assert LOCK_FILE == Path(__file__).resolve().parents[1] / "requirements.lock"


def test_report_names_each_folders_environment(tmp_path: Path) -> None:
    from cell.app.report.document import Table, render_markdown
    from cell.app.report.inputs import Inputs
    from cell.app.report.sections import environment_blocks

    made, old = tmp_path / "singulation", tmp_path / "density"
    made.mkdir()
    old.mkdir()
    (made / "summary.json").write_text(json.dumps({"mean_actions": {}, "environment": environment_record()}))
    (old / "eval.json").write_text(json.dumps({"per_part": {"m5_nut": {"density_mse": 0.1}}}))
    blocks = environment_blocks(Inputs(compare=[], singulation=made, density=old))
    table = next(b for b in blocks if isinstance(b, Table))
    assert table.rows[0][table.header.index("mujoco")] == environment_record()["packages"]["mujoco"]
    assert environment_record()["cpu"]["model"] in table.rows[0][-1]
    assert table.rows[1][1] == "not recorded"
    assert "## Environment" in render_markdown(blocks)
