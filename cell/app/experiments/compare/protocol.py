"""What decides the compare trials and what each records: the protocol, the trial specs and seeds,
the trial record (one row of trials.jsonl) and how a failure is classified.

The protocol is stored with the results and compared on resume, so everything that changes a
trial's outcome belongs in it, including the identity of the density weights the two-stage cell
loads. The environment it ran in (Python, package versions, CPU: `environment_record`) is stored
beside it; it is not part of the comparison, since a new machine may rerun a protocol, but a
stored protocol read back in another environment warns, naming each difference (the sim's piles
differ between environments).
"""

from __future__ import annotations

import hashlib
import logging
import re
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.app.environment import environment_differences, environment_record
from cell.base.config import LoadedConfig
from cell.base.errors import CheckpointError, ConfigError
from cell.runtime.ticklog import read_jsonl_records
from trees.builders import STRATEGIES

log = logging.getLogger(__name__)

DEFAULT_PARTS = (
    "m3_nut",
    "m5_nut",
    "m8_nut",
    "m6_washer",
    "m3x10_screw",
    "m4x12_bolt",
    "pin_4x16",
    "spacer_8x6",
)
"""Eight library types spanning the shapes: small / medium / large nuts, a thin washer, a screw,
a bolt, a pin and a spacer (the washer and the bolt are the density model's held-out types)."""
QUICK_PARTS = ("m5_nut", "m6_washer")
BIN_COUNT_RANGE = (100, 300)
QUICK_BIN_COUNT_RANGE = (20, 40)

PAPER_TABLE_II = {
    "speed": 0.3,
    "two-stage": {"success_rate": 0.925, "mean_cycle_s": 50.1},
    "one-stage": {"success_rate": 0.375, "mean_cycle_s": 29.9},
}
"""Cao et al., Table II (real cell, 30 % robot speed, five bins, one part per bin, five repeats)."""
TARGET_SUCCESS_RATE = 0.97
TARGET_CYCLE_S = {0.3: 40.0, 1.0: 15.0}
TARGET_PICKS_PER_HOUR = 240.0

RESULTS_FILE = "trials.jsonl"
SUMMARY_FILE = "summary.json"
KIND = "compare"


DROPS_AND_MULTI_PICKS = ("multi-pick", "dropped", "success with a drop")
"""The failures the truth finds (parts counted where they landed), whatever the tree said."""


@dataclass(frozen=True)
class Protocol:
    """Everything that decides the trials; stored with the results (and checked on resume)."""

    parts: tuple[str, ...]
    trials: int
    speed: float
    seed: int
    bin_count_range: tuple[int, int]
    rough: str
    config: str
    strategies: tuple[str, ...] = STRATEGIES
    cycle_timeout_s: float = 240.0
    quick: bool = False
    density_model: str = ""
    """The density checkpoint the two-stage rough stage loads, as `<models.density as the config
    names it> sha256:<16 hex>` (`density_model_identity`); '' with the depth heuristic. Part of
    the protocol, so a run is not resumed on other weights."""
    camera_profile: str = ""
    """The sim cameras' profile (`sim.camera_profile`) the trials run with; '' keeps the config's."""
    sensing: str = ""
    """How the trials' cameras see, in words (`sensing_summary`): profile, calibration error."""

    def __post_init__(self) -> None:
        lo, hi = self.bin_count_range
        if not 1 <= lo <= hi <= 400:
            raise ConfigError(f"bin count range {self.bin_count_range}: need 1 <= low <= high <= 400")
        if not 0.0 < self.speed <= 1.0:
            raise ConfigError(f"--speed {self.speed}: a fraction in (0, 1]")
        unknown = [s for s in self.strategies if s not in STRATEGIES]
        if unknown:
            raise ConfigError(f"unknown strategies {unknown}; known: {', '.join(STRATEGIES)}")
        if self.trials < 1 or not self.parts or not self.strategies:
            raise ConfigError("the protocol needs at least one part, one trial and one strategy")

    def to_json(self) -> dict[str, Any]:
        """The protocol, its kind and the environment of this process (`environment_record`)."""
        return {**asdict(self), "kind": KIND, "environment": environment_record()}

    @classmethod
    def from_json(cls, data: dict[str, Any], *, check_environment: bool = True) -> Protocol:
        """The protocol of `to_json`'s dict. With `check_environment` (trials are to be run under
        it: a resume, a worker), a stored environment unlike this process's is logged as a
        warning that names each difference (`environment_warning`)."""
        if check_environment and (warning := environment_warning(data)):
            log.warning("%s", warning)
        fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for name in ("parts", "bin_count_range", "strategies"):
            fields[name] = tuple(fields[name])
        return cls(**fields)


def environment_warning(data: dict[str, Any]) -> str:
    """'' when the stored protocol's environment is this one's (or it has none), else a warning
    naming what differs: its trials will not repeat the stored ones exactly."""
    differences = environment_differences(data.get("environment"))
    if not differences:
        return ""
    return (
        "THE ENVIRONMENT DIFFERS from the one these results were made in ("
        + "; ".join(differences)
        + "): new trials will not repeat the stored ones exactly (the sim's piles depend on it); "
        "install requirements.lock (scripts/setup.sh) to match it"
    )


@dataclass(frozen=True)
class TrialSpec:
    part: str
    trial: int
    seed: int
    bin_count: int
    speed: float

    @property
    def key(self) -> str:
        return f"{self.part}#{self.trial}"


@dataclass
class TrialRecord:
    """One strategy on one pile (one row of trials.jsonl)."""

    strategy: str
    part: str
    trial: int
    seed: int
    bin_count: int
    speed: float
    outcome: str
    failure: str  # "" on success, else the failure category (see `failure_category`)
    reason: str  # the fault or give-up text of the cycle ("" when none)
    last_stage: str  # the last stage before SafeState (where a failed cycle stopped)
    cycle_s: float
    wall_s: float
    cpu_s: float  # this process's CPU seconds for the cycle (wall_s / cpu_s shows a shared machine's load)
    singulations: int
    rough_grabs: int
    fine_picks: int
    placed_truth: int
    held_per_grab: list[int] = field(default_factory=list)
    landed_per_grab: list[int] = field(default_factory=list)
    stage_s: dict[str, float] = field(default_factory=dict)
    rough_estimator: str = ""
    placed_at: dict[str, int] = field(default_factory=dict)  # stage -> parts into the placing tray
    dropped_at: dict[str, int] = field(default_factory=dict)  # stage -> parts onto the floor
    believed: str = ""  # the outcome the tree believed from its cameras ("" in older results)

    @classmethod
    def of_trial(cls, spec: TrialSpec, strategy: str, **measured: Any) -> TrialRecord:
        """`strategy`'s record on `spec`'s pile: the spec's fields, and what the cycle measured."""
        return cls(
            strategy=strategy,
            part=spec.part,
            trial=spec.trial,
            seed=spec.seed,
            bin_count=spec.bin_count,
            speed=spec.speed,
            **measured,
        )

    @property
    def failed_at(self) -> str:
        """Where the cycle was lost: the stages in which parts entered the placing tray (multi-pick)
        or fell (dropped), else the last stage before SafeState."""
        if self.outcome == "multi-pick" and self.placed_at:
            return "placed: " + " + ".join(f"{n} in {s}" for s, n in self.placed_at.items())
        if self.outcome in ("dropped", "success with a drop") and self.dropped_at:
            return "fell: " + " + ".join(f"{n} in {s}" for s, n in self.dropped_at.items())
        if self.outcome in DROPS_AND_MULTI_PICKS:
            return f"cycle ended in {self.last_stage or '?'}"
        return f"at {self.last_stage or '?'}"

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def belief_disagrees(self) -> bool:
        """The tree believed another outcome than the truth scored (unknown in older results)."""
        return bool(self.believed) and self.believed != self.outcome

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "success": self.success}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrialRecord:
        return cls(**{k: v for k, v in data.items() if k in cls.__dataclass_fields__})


def trial_seed(seed: int, part: str, trial: int) -> int:
    return int(np.random.SeedSequence([seed, zlib.crc32(part.encode()), trial]).generate_state(1)[0])


def trial_specs(protocol: Protocol) -> list[TrialSpec]:
    """Every (part, trial), trial-major: a run stopped early still covers every part type."""
    lo, hi = protocol.bin_count_range
    specs = []
    for t in range(protocol.trials):
        for part in protocol.parts:
            s = trial_seed(protocol.seed, part, t)
            count = int(np.random.default_rng(s).integers(lo, hi + 1))
            specs.append(TrialSpec(part=part, trial=t, seed=s, bin_count=count, speed=protocol.speed))
    return specs


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?")


def failure_category(outcome: str, fault: str, gave_up: str) -> str:
    """'' on success; else multi-pick / dropped / success with a drop (from truth), protective
    stop, fault (another device or planning fault), gave up (the tree stopped trying), nothing
    (never saw a part)."""
    if outcome == "success":
        return ""
    if outcome in DROPS_AND_MULTI_PICKS:
        return outcome
    if "protective stop" in fault:
        return "protective stop"
    if fault:
        return "fault"
    if gave_up:
        return "gave up"
    return outcome


def reason_pattern(reason: str) -> str:
    """A failure text with its numbers blanked, so alike failures group together."""
    return _NUMBER.sub("#", reason)


def read_records(path: Path) -> list[TrialRecord]:
    """The records in a trials.jsonl (a line cut short by a kill is dropped)."""
    return read_jsonl_records(path, TrialRecord.from_json)


def density_model_identity(loaded: LoadedConfig, rough: str) -> str:
    """`<path> sha256:<first 16 hex of the file>` of the config's density checkpoint when the rough
    stage runs the U-Net (`rough` = 'density'), else ''; a missing file is a CheckpointError."""
    name = loaded.config.models.get("density")
    if rough != "density" or name is None:  # none configured: the cell's own error says so
        return ""
    path = loaded.resolve(name)
    if not path.is_file():
        from perception.density import MAKE_ONE

        raise CheckpointError(f"density model {path}: not found; {MAKE_ONE}")
    return f"{name} sha256:{hashlib.sha256(path.read_bytes()).hexdigest()[:16]}"


def sensing_summary(sim: Any) -> str:
    """A `SimConfig`'s sensing in words, e.g. "d415, calibration error 1.5 mm / 0.3°, gripper
    table 0.3 mm off" (for the protocol and the report)."""
    err = sim.calibration_error
    words = [sim.camera_profile]
    if sim.camera_noise_scale != 1.0:
        words.append(f"depth noise ×{sim.camera_noise_scale:g}")
    words.append(
        f"calibration error {err.translation_mm:g} mm / {err.rotation_deg:g}°"
        if err.translation_mm or err.rotation_deg
        else "exact extrinsics"
    )
    if sim.gripper.aperture_error_mm:
        words.append(f"gripper table {sim.gripper.aperture_error_mm:g} mm off")
    return ", ".join(words)
