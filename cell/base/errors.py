"""The project's error types. Every backend raises these, never a bare library exception.

Each message names the problem and, where there is one, the fix.
"""


class CellError(Exception):
    """Base class of every error the cell controller raises on purpose."""


class ConfigError(CellError):
    """A config file is missing, malformed or out of range (the message names file and key)."""


class DeviceError(CellError):
    """A device misbehaved. `device` names it in the cell (e.g. "arm", "regulator")."""

    def __init__(self, message: str, *, device: str = "") -> None:
        super().__init__(f"{device}: {message}" if device else message)
        self.device = device


class DeviceNotConnectedError(DeviceError):
    """The device is not connected, or the connection was lost."""


class DeviceTimeoutError(DeviceError):
    """The device did not answer in time."""


class ProtectiveStopError(DeviceError):
    """The arm is protective-stopped; an operator must clear it (`cell recover`)."""


class SafetyLimitError(CellError):
    """A command lies outside the configured safety limits and was refused before the device."""


class DeviceFaultError(DeviceError):
    """The device reported a fault (exception response, error word, robot fault)."""


class CheckpointError(CellError):
    """A model checkpoint is missing, corrupt or does not match the configuration."""


class PerceptionError(CellError):
    """A perception step cannot run on the input it was given (e.g. an empty frame)."""
