"""The leaves of the trees, one verb each, never blocking a tick, grouped by stage.

    base         CellBehaviour (context, declared blackboard keys), MotionBehaviour and
                 PerceptionBehaviour (work on the perception thread, polled)
    sensing      Sense, SenseBin, SenseTray, LookAtTrayOnTheWay, LookAtPlacingOnTheWay
    rough        EstimateRoughGrasp, RoughGrab, PlaceOnTray, GrabbedSomething, DragFromWall
    fine         DetectGrasps, HasGrasp, TrayHasParts, TrayLookCurrent, TargetPlaced, FinePick, PlaceInOutput,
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
    TrayLookCurrent,
    VerifyPlaced,
)
from trees.behaviours.reflow import Reflow
from trees.behaviours.rough import DragFromWall, EstimateRoughGrasp, GrabbedSomething, PlaceOnTray, RoughGrab
from trees.behaviours.safe_state import SafeState
from trees.behaviours.sensing import LookAtPlacingOnTheWay, LookAtTrayOnTheWay, Sense, SenseBin, SenseTray
from trees.behaviours.singulation import ChooseSingulation, Push, SingulationBudgetLeft

__all__ = [
    "CellBehaviour",
    "ChooseSingulation",
    "DetectGrasps",
    "DragFromWall",
    "EstimateRoughGrasp",
    "FinePick",
    "GrabbedSomething",
    "HasGrasp",
    "MotionBehaviour",
    "PlaceInOutput",
    "PlaceOnTray",
    "Push",
    "Reflow",
    "RoughGrab",
    "SafeState",
    "Sense",
    "LookAtPlacingOnTheWay",
    "LookAtTrayOnTheWay",
    "SenseBin",
    "SenseTray",
    "SingulationBudgetLeft",
    "TargetPlaced",
    "TrayHasParts",
    "TrayLookCurrent",
    "VerifyPlaced",
]
