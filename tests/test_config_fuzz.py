"""Bad input, property-based: valid configs and part files mutated (wrong types, missing keys,
out-of-range numbers, unknown backends and keys, bad part dimensions) load or fail with a
ConfigError, never with another exception."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.base.errors import ConfigError
from cell.base.parts import load_library
from cell.base.yaml_files import deep_merge, read_yaml
from cell.runtime.config_loading import load_config

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _valid_config() -> dict[str, Any]:
    """sim.yaml merged with cell.yaml into one file's content, the part library by absolute path."""
    top = read_yaml(CONFIG_DIR / "sim.yaml")
    top.pop("include")
    data = deep_merge(read_yaml(CONFIG_DIR / "cell.yaml"), top)
    data["parts_dir"] = str(CONFIG_DIR / "parts")
    data["sim"]["faults"] = {
        "seed": 1,
        "slip": {"probability": 0.1},
        "camera_timeout": {"at": [0, 3], "repeat": 2},
    }
    return data


VALID = _valid_config()
PART_FILES = sorted((CONFIG_DIR / "parts").glob("*.yaml"))


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


BAD_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=6),
    st.integers(min_value=-(10**12), max_value=10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.one_of(st.integers(), st.text(max_size=3)), max_size=4),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


@st.composite
def mutations(draw: st.DrawFn, valid: dict[str, Any]) -> tuple[dict[str, Any], str]:
    data = copy.deepcopy(valid)
    path = draw(st.sampled_from(_paths(data)))
    parent: Any = data
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    kinds = ["delete", "wrong type", "out of range", "unknown key"] + (
        ["unknown backend"] if "devices" in data else []
    )
    kind = draw(st.sampled_from(kinds))
    old = parent[last]
    if kind == "delete":
        if isinstance(parent, list):
            parent.pop(last)
        else:
            del parent[last]
    elif kind == "out of range" and isinstance(old, int | float) and not isinstance(old, bool):
        parent[last] = old * draw(st.sampled_from([-1.0, 1e6, -1e6, 0.0])) + draw(
            st.sampled_from([0.0, -1.0])
        )
    elif kind == "unknown key" and isinstance(old, dict):
        old[draw(st.text(min_size=1, max_size=8))] = draw(BAD_VALUES)
    elif kind == "unknown backend":
        device = draw(st.sampled_from(sorted(data["devices"])))
        data["devices"][device]["backend"] = draw(st.text(max_size=10).filter(lambda s: s != "sim"))
    else:
        parent[last] = draw(BAD_VALUES)
    return data, f"{kind} at {'.'.join(map(str, path))}"


def _write(path: Path, data: Any) -> Path:
    path.write_text(yaml.safe_dump(data, allow_unicode=True))
    return path


@FUZZ
@given(case=mutations(VALID))
def test_mutated_cell_config_loads_or_raises_config_error(tmp_path: Path, case: tuple[dict, str]) -> None:
    data, what = case
    try:
        load_config(_write(tmp_path / "cell.yaml", data))
    except ConfigError as exc:
        assert str(exc), what
    # Any other exception escapes and fails the test, with hypothesis naming the mutation.


def _part(path: Path) -> dict[str, Any]:
    return yaml.safe_load(path.read_text())


@FUZZ
@given(
    part_file=st.sampled_from(PART_FILES),
    data=st.data(),
)
def test_mutated_part_file_loads_or_raises_config_error(
    tmp_path: Path, part_file: Path, data: st.DataObject
) -> None:
    spec, what = data.draw(mutations(_part(part_file)))
    lib = tmp_path / "parts"
    lib.mkdir(exist_ok=True)
    for old in lib.glob("*.yaml"):
        old.unlink()
    _write(lib / part_file.name, spec)
    try:
        library = load_library(lib)
    except ConfigError as exc:
        assert str(exc), what
        return
    part = library[part_file.stem]
    # What loads must make physical sense: a real size and mass.
    assert 4e-3 <= part.size_m <= 40e-3 and math.isfinite(part.mass_kg) and part.mass_kg > 0, what


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda d: d["geometry"].pop("bin"), "geometry.bin: required key is missing"),
        (lambda d: d["devices"]["arm"].update(backend="ur5_magic"), "unknown backend 'ur5_magic'"),
        (lambda d: d["safety"].update(max_speed_mps=-1.0), "safety.max_speed_mps"),
        (lambda d: d["motion"].update(speed_mps="fast"), "motion.speed_mps"),
        (lambda d: d["sim"]["faults"]["slip"].update(probability=1.5), "sim.faults.slip.probability"),
        (lambda d: d["sim"]["faults"].update(arm_explodes={"at": [0]}), "allowed keys here"),
        (lambda d: d["sim"]["faults"]["camera_timeout"].update(at=[-1]), "sim.faults.camera_timeout.at"),
    ],
)
def test_specific_bad_configs_name_the_key(tmp_path: Path, mutate: Any, words: str) -> None:
    data = copy.deepcopy(VALID)
    mutate(data)
    with pytest.raises(ConfigError, match=None) as err:
        load_config(_write(tmp_path / "cell.yaml", data))
    assert words in str(err.value)


@pytest.mark.parametrize(
    ("dimensions", "words"),
    [
        ({"shape": "hex_nut", "across_flats": 8.0, "thickness": 4.0, "hole_diameter": 9.0}, "hole_diameter"),
        ({"shape": "hex_nut", "across_flats": -8.0, "thickness": 4.0, "hole_diameter": 5.0}, "across_flats"),
        ({"shape": "donut", "outer_diameter": 8.0}, "dimensions_mm"),
        ({"shape": "hex_nut", "across_flats": "8", "thickness": None, "hole_diameter": 5.0}, "thickness"),
        (
            {"shape": "washer", "outer_diameter": 8.0, "inner_diameter": 9.0, "thickness": 1.0},
            "inner_diameter",
        ),
    ],
)
def test_bad_part_dimensions_name_the_key(tmp_path: Path, dimensions: dict, words: str) -> None:
    spec = _part(CONFIG_DIR / "parts" / "m5_nut.yaml")
    spec["dimensions_mm"] = dimensions
    lib = tmp_path / "parts"
    lib.mkdir()
    _write(lib / "m5_nut.yaml", spec)
    with pytest.raises(ConfigError) as err:
        load_library(lib)
    assert words in str(err.value) and "m5_nut.yaml" in str(err.value)


def test_valid_config_and_library_load(tmp_path: Path) -> None:
    loaded = load_config(_write(tmp_path / "cell.yaml", VALID))
    assert loaded.config.sim.faults is not None and loaded.config.sim.faults.camera_timeout.repeat == 2
    assert "m5_nut" in load_library(CONFIG_DIR / "parts")
