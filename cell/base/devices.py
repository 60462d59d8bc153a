"""What every device backend shares: the lifecycle, and the context its `create()` is given.

The lifecycle is ros2_control's: `connect()` opens the link and reads state but never moves or
actuates anything; `activate()` takes control (the UR arm's RTDE control interface, which stops
whatever program runs on the robot); `deactivate()` gives control back; `close()` leaves the
device safe and closes the link. `cell check` only connects, so checking a cell never moves or
stops it. `DeviceLifecycle` writes the context manager and the no-op steps once.

`DeviceContext` holds only what any backend may need: the validated config, the part library,
where relative paths in the config are resolved from, and a store for a resource that several
devices of one backend share (the simulator keeps its one MuJoCo world there).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, Self, TypeVar, runtime_checkable

from cell.base.config import CellConfig
from cell.base.parts import PartSpec

T = TypeVar("T")


@runtime_checkable
class Device(Protocol):
    """The lifecycle every HAL device has (see the module docstring)."""

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def activate(self) -> None: ...

    def deactivate(self) -> None: ...

    def close(self) -> None: ...


class DeviceLifecycle:
    """Defaults for the lifecycle: activation is a no-op, and the device is a context manager that
    connects on entry and closes on exit. A device whose control is a separate step (the UR arm)
    overrides `activate` / `deactivate`."""

    def connect(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    @property
    def is_connected(self) -> bool:
        raise NotImplementedError

    def activate(self) -> None:
        """Take control: after this the device may move or actuate."""

    def deactivate(self) -> None:
        """Give control back; the link stays open."""

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class DeviceContext:
    """What a backend's `create(name, options, ctx)` is given.

    Attributes:
        config: the validated cell config.
        library: the part library (`parts_dir`).
        config_path: the top config file; relative paths in it resolve from its folder.
    """

    config: CellConfig
    library: Mapping[str, PartSpec]
    config_path: Path
    _shared: dict[type, Any] = field(default_factory=dict, repr=False)

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else (self.config_path.parent / p).resolve()

    def shared(self, kind: type[T], make: Callable[[], T]) -> T:
        """The one `kind` every device of this build shares, made by `make()` on first use."""
        if kind not in self._shared:
            self._shared[kind] = make()
        return self._shared[kind]

    def find_shared(self, kind: type[T]) -> T | None:
        """The shared `kind` if a device made one, else None."""
        return self._shared.get(kind)


class DeviceWrapper(DeviceLifecycle):
    """A device in front of another (safety limits, injected faults): the lifecycle passes through."""

    inner: Any

    @property
    def is_connected(self) -> bool:
        return bool(self.inner.is_connected)

    def connect(self) -> None:
        self.inner.connect()

    def activate(self) -> None:
        self.inner.activate()

    def deactivate(self) -> None:
        self.inner.deactivate()

    def close(self) -> None:
        self.inner.close()
