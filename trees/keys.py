"""Every blackboard key the trees use, in one place. All live under the `/cycle` namespace; the
run loop resets those in `INITIAL` at the start of each cycle, the others keep the last value a
leaf wrote until a leaf writes them again."""

NAMESPACE = "/cycle"

BIN_FRAME = "/cycle/bin_frame"  # RGBDFrame of the bin
ROUGH_CANDIDATES = "/cycle/rough_candidates"  # list[RoughGrasp], best first
ROUGH_ATTEMPT = "/cycle/rough_attempt"  # int: rough grabs tried this cycle
WALL_PARTS = "/cycle/wall_parts"  # list[perception.rough_lone.WallPart]: parts against the bin walls
TRAY_FRAME = "/cycle/tray_frame"  # RGBDFrame of the manipulation tray (and placing tray)
PLACING_FRAME = "/cycle/placing_frame"  # RGBDFrame the pipelined cycle verifies the placing tray on
TRAY_LOOK_CURRENT = "/cycle/tray_look_current"  # bool: nothing touched the tray since it was last seen
TRAY_SEGMENTATION = "/cycle/tray_segmentation"  # perception.segmentation.Segmentation
GRASPS = "/cycle/grasps"  # list[Grasp] on the tray (feasible first)
SELECTED_GRASP = "/cycle/selected_grasp"  # Grasp | None
PUSH_PLAN = "/cycle/push_plan"  # perception.singulation.PushPlan
SINGULATIONS = "/cycle/singulations"  # int: pushes this cycle
TRAY_SINGULATIONS = "/cycle/tray_singulations"  # int: pushes since parts were last put on the tray
FINE_PICKS = "/cycle/fine_picks"  # int: fine picks attempted this cycle
PLACED_COUNT = "/cycle/placed_count"  # int: parts VerifyPlaced saw in the placing tray
TRAY_COUNT = "/cycle/tray_count"  # int: instances on the manipulation tray at the last look
ROUGH_GRABS = "/cycle/rough_grabs"  # int: rough grabs executed
STAGE = "/cycle/stage"  # str: what the cell is doing, for the operator
FAULT = "/cycle/fault"  # str: the last device or planning fault ("" when none)
GAVE_UP = "/cycle/gave_up"  # str: why the cycle stopped trying ("" when it did not)
SAFE_STOP = "/cycle/safe_stop"  # str: the fault that safe-stops the cycle, and what to check
OPERATOR_REQUEST = "/cycle/operator_request"  # str: what the operator is asked to do ("" when none)
OPERATOR_REPLY = "/cycle/operator_reply"  # str: "done" or "unattended" ("" until answered)

ALL = [
    BIN_FRAME,
    ROUGH_CANDIDATES,
    ROUGH_ATTEMPT,
    WALL_PARTS,
    TRAY_FRAME,
    PLACING_FRAME,
    TRAY_LOOK_CURRENT,
    TRAY_SEGMENTATION,
    GRASPS,
    SELECTED_GRASP,
    PUSH_PLAN,
    SINGULATIONS,
    TRAY_SINGULATIONS,
    FINE_PICKS,
    PLACED_COUNT,
    TRAY_COUNT,
    ROUGH_GRABS,
    STAGE,
    FAULT,
    GAVE_UP,
    SAFE_STOP,
    OPERATOR_REQUEST,
    OPERATOR_REPLY,
]

# Initial values written at the start of every cycle.
INITIAL = {
    ROUGH_ATTEMPT: 0,
    SINGULATIONS: 0,
    TRAY_SINGULATIONS: 0,
    FINE_PICKS: 0,
    PLACED_COUNT: 0,
    TRAY_COUNT: 0,
    ROUGH_GRABS: 0,
    STAGE: "start",
    FAULT: "",
    GAVE_UP: "",
    SAFE_STOP: "",
    OPERATOR_REQUEST: "",
    OPERATOR_REPLY: "",
    SELECTED_GRASP: None,
    TRAY_LOOK_CURRENT: False,
    WALL_PARTS: [],
}

CARRIED_WHEN_PIPELINED = (TRAY_COUNT, SELECTED_GRASP, TRAY_LOOK_CURRENT)
"""Keys the pipelined cycle carries into the next cycle: the look at the tray taken after the
last pick still holds when nothing touched the tray since (`TRAY_LOOK_CURRENT`), so the next
cycle starts from it instead of looking again."""
