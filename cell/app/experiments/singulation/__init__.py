"""The paper's Fig. 7 experiment in simulation: singulation actions per cluster size and method.

Each trial lays a random cluster of k random library parts, touching, on the manipulation tray,
then loops: sense the tray → if a part has a collision-free grasp, pick it with the real grasp
motion and place it in the placing tray (a pick, not counted as an action) → else plan a push
with the method under test, check it, execute it (one singulation action) — until the tray is
empty or the action budget is spent. Every method sees the same layouts (the trial seed fixes
the cluster) and the same planner seed.

Sensing is one of two modes (`MODES`). `ground_truth`: part poses come from the simulator
(`SimWorld.part_states`), and a grasp is feasible when the two open fingertips beside the part
clear every other part's footprint and the tray walls (the check the fine-stage detector makes on
pixels). `perception` (`cell experiment singulation --perception`): each step captures the tray
camera's frame through the configured sensor model, registers it, and runs the fine stage's
segmentation and grasp detection on it, as the cell's leaves do (`perceived`); the part is
singulated when the detector finds a feasible grasp, the pick is the detector's best grasp, and
the pushes are planned from the segmented instances. The ground truth then only scores: whether
the tray is empty, which part a pick lifted, what was lost, and how each look compared with the
truth. Picks are executed for real (`cell.runtime.motions.grasp_steps` + `release_steps`), so a
failed pick leaves the part on the tray; a pick counts when the lift carried the part off the tray.

A trial ends when the tray is empty, when the action budget (`budget_for`) is spent
(`exhausted`), or when parts are left that no method can push (`stuck`, typically one part
pressed into a corner or against a wall: no grasp fits beside it and no push can get behind it;
the cell's reflow would sweep it back to the bin; for Algorithm 1 also when its progress check
finds that every cluster left has had its useless pushes, see `perception.singulation.PushHistory`).
`useless_pushes` counts, for every method, pushes after which the layout was no less clustered
(no part picked, no touching group split; Algorithm 1 steers by this, the others do not).
`lost` counts parts that left the tray other than by a counted pick (thrown over a wall, pushed
off the open reflow edge, or carried along with a picked part). In `perception` mode a trial also
ends when perception sees nothing on a tray that still holds parts (`stuck`).

The package is split by what each part knows: `layout` (footprints on the tray, the grasp check
and the random touching clusters), `perceived` (the tray through the tray camera and the cell's
perception), `bench` (the sim cell that senses, picks and pushes through one trial), `protocol`
(the trials, their budgets, the worker pool and the resume checks) and `results` (CSV, the
per-mode summary with its targets, and the Fig. 7 plot). The names below are the package's
interface.
"""

from __future__ import annotations

from cell.app.experiments.singulation.bench import (
    GROUND_TRUTH,
    MODES,
    PERCEPTION,
    SingulationBench,
    TrialResult,
    TrialSpec,
)
from cell.app.experiments.singulation.layout import (
    GRASP_CLEARANCE_M,
    GRASP_SAFETY_M,
    Grasp,
    TrayPart,
    feasible_grasp,
    footprint_m,
    make_cluster,
    part_rect,
    rects_overlap,
)
from cell.app.experiments.singulation.protocol import (
    budget_for,
    check_resume,
    interrupted_mode,
    mode_flag,
    run_experiment,
    trial_specs,
)
from cell.app.experiments.singulation.results import (
    CSV_FIELDS,
    MODE_TITLES,
    PERCEPTION_COUNTS,
    mode_summaries,
    plot,
    read_csv,
    save_outputs,
    summarise,
    targets,
    write_csv,
)

__all__ = [
    "CSV_FIELDS",
    "GRASP_CLEARANCE_M",
    "GRASP_SAFETY_M",
    "GROUND_TRUTH",
    "Grasp",
    "MODES",
    "MODE_TITLES",
    "PERCEPTION",
    "PERCEPTION_COUNTS",
    "SingulationBench",
    "TrayPart",
    "TrialResult",
    "TrialSpec",
    "budget_for",
    "check_resume",
    "feasible_grasp",
    "footprint_m",
    "interrupted_mode",
    "make_cluster",
    "mode_flag",
    "mode_summaries",
    "part_rect",
    "plot",
    "rects_overlap",
    "run_experiment",
    "save_outputs",
    "summarise",
    "targets",
    "trial_specs",
    "read_csv",
    "write_csv",
]
