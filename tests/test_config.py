"""Config validation: every bad input is a ConfigError naming the file, the key and what is allowed."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from cell.base.errors import ConfigError
from cell.base.parts import load_library
from cell.runtime.config_loading import load_config

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"


@pytest.fixture
def cfg_dir(tmp_path: Path) -> Path:
    dst = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, dst)
    return dst


def _edit(path: Path, mutate) -> None:
    data = yaml.safe_load(path.read_text())
    mutate(data)
    path.write_text(yaml.safe_dump(data))


def test_shipped_configs_load() -> None:
    loaded = load_config(CONFIG_DIR / "sim.yaml")
    assert loaded.config.devices.arm.backend == "sim"
    assert loaded.config.geometry.bin.inner_size_m == (0.13, 0.10)
    library = load_library(loaded.resolve(loaded.config.parts_dir))
    assert len(library) >= 8
    sizes_mm = [p.size_m * 1e3 for p in library.values()]
    assert min(sizes_mm) >= 4.0 and max(sizes_mm) <= 25.0


def test_every_part_reports_the_bounding_box_of_its_geometry() -> None:
    """`extents_m` (the density model's shape inputs, the footprint) is the collision geometry's
    bounding box: the M4 bolt once reported its hex head's flats (7.0 mm) where its box is as wide
    as the corners (8.1 mm), telling the density network it was slimmer than it is."""
    from sim_backend.scene import part_frame_extents_m

    for name, spec in load_library(CONFIG_DIR / "parts").items():
        box_m = np.sort(part_frame_extents_m(spec))[::-1]
        np.testing.assert_allclose(spec.extents_m, box_m, rtol=1e-6, err_msg=name)


def test_unknown_key_names_file_key_and_allowed(cfg_dir: Path) -> None:
    _edit(cfg_dir / "cell.yaml", lambda d: d["motion"].update(sped_mps=1.0))
    with pytest.raises(ConfigError) as err:
        load_config(cfg_dir / "sim.yaml")
    text = str(err.value)
    assert "cell.yaml" in text and "motion.sped_mps" in text
    assert "speed_mps" in text  # the allowed keys are listed


def test_wrong_type_names_key(cfg_dir: Path) -> None:
    _edit(cfg_dir / "cell.yaml", lambda d: d["safety"].update(max_speed_mps="fast"))
    with pytest.raises(ConfigError, match=r"cell.yaml: safety.max_speed_mps: .*'fast'"):
        load_config(cfg_dir / "sim.yaml")


def test_out_of_range_names_limit(cfg_dir: Path) -> None:
    _edit(cfg_dir / "sim.yaml", lambda d: d.setdefault("sim", {}).update(bin_count=5000))
    with pytest.raises(ConfigError, match=r"sim.yaml: sim.bin_count: .*less than or equal to 400"):
        load_config(cfg_dir / "sim.yaml")


def test_unstable_contact_stiffness_names_the_limit(cfg_dir: Path) -> None:
    def stiffer(d: dict) -> None:
        d.setdefault("sim", {}).setdefault("physics", {})["static_contact_time_constant_s"] = 0.001

    _edit(cfg_dir / "sim.yaml", stiffer)
    with pytest.raises(ConfigError, match=r"sim.physics: .*below 2 × timestep_s"):
        load_config(cfg_dir / "sim.yaml")


def test_unknown_backend_lists_known(cfg_dir: Path) -> None:
    _edit(cfg_dir / "sim.yaml", lambda d: d["devices"]["arm"].update(backend="kuka"))
    with pytest.raises(
        ConfigError, match=r"devices.arm.backend: unknown backend 'kuka'; known backends: sim, ur_rtde"
    ):
        load_config(cfg_dir / "sim.yaml")


def test_non_monotonic_calibration_rejected(cfg_dir: Path) -> None:
    _edit(cfg_dir / "cell.yaml", lambda d: d["gripper"].update(calibration=[[-60, 30], [0, 40]]))
    with pytest.raises(ConfigError, match=r"gripper.calibration: .*apertures must decrease"):
        load_config(cfg_dir / "sim.yaml")


def test_malformed_yaml_names_line(cfg_dir: Path) -> None:
    (cfg_dir / "sim.yaml").write_text("include: cell.yaml\ndevices: {arm: [\n")
    with pytest.raises(ConfigError, match=r"sim.yaml: line \d+.*not valid YAML"):
        load_config(cfg_dir / "sim.yaml")


def test_missing_include(cfg_dir: Path) -> None:
    (cfg_dir / "cell.yaml").unlink()
    with pytest.raises(ConfigError, match=r"cell.yaml: file not found"):
        load_config(cfg_dir / "sim.yaml")


def test_bad_part_names_part_file(cfg_dir: Path) -> None:
    _edit(cfg_dir / "parts" / "m5_nut.yaml", lambda d: d["dimensions_mm"].update(hole_diameter=12.0))
    with pytest.raises(ConfigError, match=r"m5_nut.yaml: .*hole_diameter must be below"):
        load_library(cfg_dir / "parts")


def test_part_with_unknown_shape(cfg_dir: Path) -> None:
    _edit(cfg_dir / "parts" / "pin_4x16.yaml", lambda d: d["dimensions_mm"].update(shape="sphere"))
    with pytest.raises(ConfigError, match=r"pin_4x16.yaml: dimensions_mm"):
        load_library(cfg_dir / "parts")


def test_rough_estimator_is_one_config_line(cfg_dir: Path) -> None:
    """`--rough auto` runs task.rough_estimator: the U-Net as shipped, the depth heuristic on request."""
    from cell.app.runner import CellRun, RunOptions
    from perception.rough_density import DensityRoughEstimator
    from perception.rough_depth import DepthPeakEstimator

    model = CONFIG_DIR.parent / "models" / "density.pt"
    _edit(cfg_dir / "cell.yaml", lambda d: d["models"].update(density=str(model)))
    shipped = CellRun(load_config(cfg_dir / "sim.yaml"), RunOptions(bin_count=5))
    assert shipped.rough_name == "density" and isinstance(shipped.ctx.rough, DensityRoughEstimator)
    assert not shipped.ctx.rough.model.half_turn_average  # task.density_half_turn as shipped
    _edit(cfg_dir / "cell.yaml", lambda d: d["task"].update(density_half_turn=True))
    averaged = CellRun(load_config(cfg_dir / "sim.yaml"), RunOptions(bin_count=5))
    assert averaged.ctx.rough.model.half_turn_average
    _edit(cfg_dir / "cell.yaml", lambda d: d["task"].update(rough_estimator="depth"))
    chosen = CellRun(load_config(cfg_dir / "sim.yaml"), RunOptions(bin_count=5))
    assert chosen.rough_name == "depth" and isinstance(chosen.ctx.rough, DepthPeakEstimator)
    _edit(cfg_dir / "cell.yaml", lambda d: d["task"].update(rough_estimator="u-net"))
    with pytest.raises(ConfigError, match="rough_estimator"):
        load_config(cfg_dir / "sim.yaml")
