"""Loading a cell config: read the file, merge its `include:`, validate the models, check every
device's backend and options against the registry.

A top-level file (e.g. `config/sim.yaml`) may `include:` a base file (`cell.yaml`); the two are
deep-merged, the including file winning. Every error names the file, the dotted key, and what
is allowed, as a `ConfigError`. A config that names a calibration file (`calibration.file`) gets
that file's camera poses in place of `cameras.*.pose_in_base` (`cell.runtime.calibration_file`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pydantic import ValidationError

from cell.base.config import CellConfig, LoadedConfig
from cell.base.errors import ConfigError
from cell.base.yaml_files import deep_merge, format_validation_error, read_yaml
from cell.runtime.calibration_file import apply_calibration
from cell.runtime.part_limits import check_library_fits
from cell.runtime.registry import validate_devices


def load_config(path: str | Path, *, calibration_missing_ok: bool = False) -> LoadedConfig:
    """Load, merge (`include:`) and validate a cell config, with its calibration file's camera
    poses in force, and check that the cell can pick every part of its library
    (`cell.runtime.part_limits`). Raises ConfigError.

    `calibration_missing_ok`: a calibration file the config names but that does not exist yet
    leaves the configured camera poses (for `cell calibrate cameras`, which makes it)."""
    path = Path(path)
    data = read_yaml(path)
    sources: dict[str, Path] = {}
    include = data.pop("include", None)
    if include is not None:
        if not isinstance(include, str):
            raise ConfigError(f"{path}: include: must be a file name, got {include!r}")
        base_path = (path.parent / include).resolve()
        base = read_yaml(base_path)
        if "include" in base:
            raise ConfigError(f"{base_path}: include: nested includes are not supported")
        sources.update({k: base_path for k in base})
        data = deep_merge(base, data)
    sources.update({k: path for k in data if k not in sources or k in read_yaml(path)})
    calibration = data.get("calibration")
    if isinstance(calibration, dict) and "replaced_camera_poses" in calibration:
        raise ConfigError(
            f"{sources.get('calibration', path)}: calibration.replaced_camera_poses is set by the loader "
            "from the calibration file; remove it (name the file in calibration.file)"
        )
    try:
        config = CellConfig.model_validate(data)
    except ValidationError as exc:
        raise format_validation_error(exc, CellConfig, sources) from None
    loaded = LoadedConfig(config, path.resolve(), sources)
    # Backend names and options are checked at load time too, not when the device opens.
    validate_devices(loaded)
    loaded = apply_calibration(loaded, missing_ok=calibration_missing_ok)
    # A part the cell cannot pick is refused here, by every command, not at the first pick.
    check_library_fits(loaded)
    return loaded


def with_sim_overrides(loaded: LoadedConfig, **fields: object) -> LoadedConfig:
    """`loaded` with fields of its `sim:` section replaced (those given as None are kept), validated
    as if the file had said so: e.g. `camera_profile="ideal"` from a command line option."""
    changes = {k: v for k, v in fields.items() if v is not None}
    if not changes:
        return loaded
    sim = loaded.config.sim.model_dump()
    sim.update(changes)
    data = loaded.config.model_dump()
    data["sim"] = sim
    try:
        config = CellConfig.model_validate(data)
    except ValidationError as exc:
        raise format_validation_error(exc, CellConfig, loaded.sources) from None
    return dataclasses.replace(loaded, config=config)
