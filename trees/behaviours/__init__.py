"""The leaves of the trees, one verb each, never blocking a tick, grouped by stage.

    base         CellBehaviour (context, declared blackboard keys) and MotionBehaviour
    sensing      Sense, SenseBin, SenseTray
    rough        EstimateRoughGrasp, RoughGrab, PlaceOnTray
    fine         DetectGrasps, HasGrasp, TrayHasParts, TargetPlaced, FinePick, PlaceInOutput,
                 VerifyPlaced
    singulation  SingulationBudgetLeft, ChooseSingulation, Push
    reflow       Reflow
    safe_state   SafeState

The recovery leaves (operator refill, tray overflow, the safe-stop guard) are in trees.recovery.
"""

from trees.behaviours.base import CellBehaviour, MotionBehaviour
from trees.behaviours.fine import (
    DetectGrasps,
    FinePick,
    HasGrasp,
    PlaceInOutput,
    TargetPlaced,
    TrayHasParts,
    VerifyPlaced,
)
from trees.behaviours.reflow import Reflow
from trees.behaviours.rough import EstimateRoughGrasp, PlaceOnTray, RoughGrab
from trees.behaviours.safe_state import SafeState
from trees.behaviours.sensing import Sense, SenseBin, SenseTray
from trees.behaviours.singulation import ChooseSingulation, Push, SingulationBudgetLeft

__all__ = [
    "CellBehaviour",
    "ChooseSingulation",
    "DetectGrasps",
    "EstimateRoughGrasp",
    "FinePick",
    "HasGrasp",
    "MotionBehaviour",
    "PlaceInOutput",
    "PlaceOnTray",
    "Push",
    "Reflow",
    "RoughGrab",
    "SafeState",
    "Sense",
    "SenseBin",
    "SenseTray",
    "SingulationBudgetLeft",
    "TargetPlaced",
    "TrayHasParts",
    "VerifyPlaced",
]
