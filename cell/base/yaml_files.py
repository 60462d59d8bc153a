"""Reading YAML files and turning their mistakes into `ConfigError`s a user can act on.

Config files and part files share this: a missing file, a syntax error (with line and column),
a top level that is not a mapping, and pydantic validation errors rewritten as
`file: dotted.key: what is wrong (allowed keys ...)`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from cell.base.errors import ConfigError


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}:{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def _model_at(model: type[BaseModel], loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The pydantic model class that holds the last element of `loc`, if one can be found."""
    current: Any = model
    for part in loc[:-1]:
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None
        field = current.model_fields.get(str(part))
        if field is None:
            return None
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        candidates = [ann, *args]
        nxt = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
        if nxt is None:
            # dict[str, Model]: skip the key level
            nxt = next(
                (
                    a
                    for c in candidates
                    for a in getattr(c, "__args__", ())
                    if isinstance(a, type) and issubclass(a, BaseModel)
                ),
                None,
            )
            if nxt is not None:
                current = nxt
                continue
            return None
        current = nxt
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def format_validation_error(
    exc: ValidationError, model: type[BaseModel], sources: dict[str, Path] | Path, key_prefix: str = ""
) -> ConfigError:
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        key = key_prefix + (".".join(str(p) for p in loc) or "(top level)")
        src = sources if isinstance(sources, Path) else sources.get(str(loc[0]) if loc else "", None)
        src_text = str(src) if src else "config"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            holder = _model_at(model, loc)
            allowed = ", ".join(holder.model_fields) if holder else "see the documented keys"
            msg = f"unknown key; allowed keys here: {allowed}"
        elif err["type"] == "missing":
            msg = "required key is missing"
        else:
            msg = f"{msg} (got {err.get('input')!r})"
        lines.append(f"{src_text}: {key}: {msg}")
    return ConfigError("invalid config:\n  " + "\n  ".join(lines))
