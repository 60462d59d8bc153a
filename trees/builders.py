"""Tree builders: the two-stage cycle of the paper and the traditional one-stage baseline.

Both read like the cycle they run:

    two-stage: rough stage (sense bin → estimate → rough grab → place on tray → look), retried
               at the next candidate when a grab brought nothing; fine stage (pick one with a
               collision-free grasp, else Algorithm 1 and push; look again) until the target is
               placed, the tray is empty or the singulation budget is spent; reflow leftovers
               to the bin; the whole attempt repeated (bounded) until the target is placed.
               With `keep_tray_leftovers` (config/cell.yaml) the attempt starts by looking at
               the tray and skips the rough stage while parts are left there, and reflows only
               a load the fine stage gave up.
    one-stage: sense bin → detect grasps in the bin → pick one → place → verify, a few tries.

Each root is `Selector[cycle, SafeState→FAILURE]`, so SafeState (vent, retreat) always runs
when the cycle fails; the run loop runs `safe_state_tree` on interrupt.
"""

from __future__ import annotations

from collections.abc import Callable

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.composites import Parallel, Selector, Sequence

from trees import behaviours as b
from trees import keys, recovery
from trees.decorators import RepeatUntil, SimTimeout

STRATEGIES = ("two-stage", "one-stage")


def _reader(name: str, *read: str) -> py_trees.blackboard.Client:
    """The client the decorators' `done()` conditions read their keys through."""
    client = py_trees.blackboard.Client(name=name)
    for key in read:
        client.register_key(key=key, access=py_trees.common.Access.READ)
    return client


def _with_safe_state(name: str, cycle: Behaviour) -> Behaviour:
    # memory=True: once the cycle has failed and SafeState runs, the cycle must not restart.
    return Selector(
        name=name,
        memory=True,
        children=[
            recovery.SafeStopGuard(name="SafeStopGuard", child=cycle),
            py_trees.decorators.SuccessIsFailure(name="ThenFail", child=b.SafeState("SafeState")),
        ],
    )


def sweep_until_empty(prefix: str, names: tuple[str, str, str], tray_empty: Callable[[], bool]) -> Behaviour:
    """Look at the tray, find the parts, sweep them into the bin; up to 3 passes until it is empty.

    `names` name the look, find and sweep leaves (node names are unique within a tree)."""
    look, find, sweep = names
    return RepeatUntil(
        name=f"{prefix}UntilEmpty",
        child=Sequence(
            name=f"{prefix}Pass",
            memory=True,
            children=[b.SenseTray(look), b.DetectGrasps(find), b.Reflow(sweep)],
        ),
        done=tray_empty,
        max_iterations=3,
    )


def reflow_overflow(tray_empty: Callable[[], bool]) -> Behaviour:
    """Sweep an overflowing tray into the bin (until it looks empty, 3 passes), then FAILURE so
    the rough stage grabs again."""
    sweep = sweep_until_empty("ReflowOverflow", ("LookAtOverflow", "FindOverflow", "Sweep"), tray_empty)
    return Sequence(name="ReflowOverflow", memory=True, children=[sweep, recovery.Overflowed("Overflowed")])


def _look_at_tray(name: str, pipelined: bool) -> Behaviour:
    """A look at the manipulation tray for the fine stage: the pipelined cycle needs only that
    tray clear and exposes as soon as the arm has left it; the sequential one waits at the
    camera's clear pose with both trays clear."""
    return b.LookAtTrayOnTheWay(name) if pipelined else b.SenseTray(name)


def _current_look(name: str, sense: Behaviour, detect: Behaviour, pipelined: bool) -> Behaviour:
    """Look at the tray and detect; pipelined, only when the last look no longer holds (something
    touched the tray since): the look taken after a pick shows what is left, so the next cycle and
    the reflow start from it."""
    look = Sequence(name=name, memory=True, children=[sense, detect])
    if not pipelined:
        return look
    return Selector(name=f"{name}IfChanged", memory=True, children=[b.TrayLookCurrent(f"{name}Holds?"), look])


def rough_stage(max_rough_grabs: int, tray_empty: Callable[[], bool], pipelined: bool = False) -> Behaviour:
    """Sense the bin, estimate (or have the operator refill it), grab, spread the grab on the tray
    and look at it; retried at the next candidate when a grab brought nothing."""
    return py_trees.decorators.Retry(
        name="RoughStage",
        num_failures=max_rough_grabs,
        child=Sequence(
            name="RoughAttempt",
            memory=True,
            children=[
                b.SenseBin(),
                Selector(
                    name="EstimateOrRefill",
                    memory=True,
                    children=[
                        b.EstimateRoughGrasp("EstimateRoughGrasp"),
                        # A part dragged off a wall: FAILURE, so the attempt looks at the bin again.
                        py_trees.decorators.SuccessIsFailure(
                            name="ThenLookAgain", child=b.DragFromWall("DragFromWall")
                        ),
                        recovery.OperatorRefillsBin(),
                    ],
                ),
                b.RoughGrab("RoughGrab"),
                b.PlaceOnTray("PlaceOnTray"),
                _look_at_tray("LookAtTray", pipelined),
                b.DetectGrasps("DetectOnTray"),
                Selector(
                    name="TrayOverflow",
                    memory=True,
                    children=[
                        recovery.TrayFits("TrayFits?"),
                        reflow_overflow(tray_empty),
                    ],
                ),
                b.GrabbedSomething("GrabbedSomething?"),
            ],
        ),
    )


def fine_stage(max_fine_iterations: int, placed: Callable[[], bool], pipelined: bool = False) -> Behaviour:
    """Pick one part with a collision-free grasp, else choose a push and push; look again; until
    the target is placed, the tray is empty or the singulation budget is spent (all SUCCESS).

    Pipelined, the look after a pick is taken while the arm is still over the placing tray, and
    the grasp detection on it runs while the arm goes back over the manipulation tray, where the
    placing tray, now clear, is looked at and counted (a `Parallel` that needs both)."""
    pick = Sequence(
        name="Pick",
        memory=True,
        children=[b.HasGrasp("HasGrasp?"), b.FinePick("FinePick"), b.PlaceInOutput("PlaceInOutput")],
    )
    singulate = Sequence(
        name="Singulate",
        memory=True,
        children=[
            b.TrayHasParts("PartsLeft?"),
            b.SingulationBudgetLeft("BudgetLeft?"),
            b.ChooseSingulation("ChooseSingulation"),
            b.Push("Push"),
        ],
    )
    if pipelined:
        look_again: list[Behaviour] = [
            b.LookAtTrayOnTheWay("SenseTray"),
            Parallel(
                name="PerceiveOnTheWay",
                policy=py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=True),
                children=[
                    b.DetectGrasps("DetectGrasps"),
                    Sequence(
                        name="VerifyOnTheWay",
                        memory=True,
                        children=[
                            b.LookAtPlacingOnTheWay("LookAtPlacing"),
                            b.VerifyPlaced("VerifyPlaced", frame_key=keys.PLACING_FRAME),
                        ],
                    ),
                ],
            ),
        ]
    else:
        look_again = [
            b.SenseTray("SenseTray"),
            b.DetectGrasps("DetectGrasps"),
            b.VerifyPlaced("VerifyPlaced"),
        ]
    fine_iteration = Sequence(
        name="FineIteration",
        memory=True,
        children=[Selector(name="PickOrSingulate", memory=True, children=[pick, singulate]), *look_again],
    )
    return py_trees.decorators.FailureIsSuccess(
        name="FineStageEnds",
        child=RepeatUntil(
            name="FineStage", child=fine_iteration, done=placed, max_iterations=max_fine_iterations
        ),
    )


def two_stage_tree(
    *,
    target_count: int,
    max_rough_grabs: int,
    max_fine_iterations: int,
    cycle_timeout_s: float,
    keep_tray_leftovers: bool = False,
    pipelined: bool = False,
) -> Behaviour:
    """The paper's cycle. With `keep_tray_leftovers` a cycle first looks at the manipulation
    tray and, when parts are left there from the previous cycle, goes straight to the fine stage;
    the leftovers are reflowed only when the fine stage gives a tray load up, not after a pick.
    `pipelined` (see `fine_stage`): the frames are taken on the way, and a cycle that starts with
    the previous cycle's look at the tray still current (nothing touched the tray since) starts
    from it."""
    bb = _reader("two-stage conditions", keys.PLACED_COUNT, keys.TRAY_COUNT)

    def placed() -> bool:
        return int(bb.get(keys.PLACED_COUNT)) >= target_count

    def tray_empty() -> bool:
        return int(bb.get(keys.TRAY_COUNT)) == 0

    rough = rough_stage(max_rough_grabs, tray_empty, pipelined)
    fine = fine_stage(max_fine_iterations, placed, pipelined)
    # One pass: a part a sweep missed is found by the next look at the tray (every tray load is
    # looked at after PlaceOnTray), so a look to confirm the tray is empty would only cost time
    # (the arm leaves the camera's view and comes back).
    reflow = Sequence(
        name="ReflowPass",
        memory=True,
        children=[
            _current_look(
                "LeftoversLook", b.SenseTray("SenseLeftovers"), b.DetectGrasps("FindLeftovers"), pipelined
            ),
            b.Reflow("Reflow"),
        ],
    )
    if keep_tray_leftovers:
        look = _current_look(
            "LookAtLeftovers",
            _look_at_tray("LookForLeftovers", pipelined),
            b.DetectGrasps("DetectLeftovers"),
            pipelined,
        )
        leftovers = Sequence(name="UseLeftovers", memory=True, children=[look, b.TrayHasParts("Leftovers?")])
        rough = Selector(name="LeftoversOrRough", memory=True, children=[leftovers, rough])
        reflow = Selector(
            name="ReflowUnlessPlaced",
            memory=True,
            children=[
                b.TargetPlaced("Placed?"),
                reflow,
            ],
        )
    attempt = Sequence(name="Attempt", memory=True, children=[rough, fine, reflow])
    cycle = SimTimeout(
        name="CycleTimeout",
        duration_s=cycle_timeout_s,
        child=RepeatUntil(name="TwoStageCycle", child=attempt, done=placed, max_iterations=max_rough_grabs),
    )
    return _with_safe_state("TwoStage", cycle)


def one_stage_tree(*, target_count: int, max_attempts: int, cycle_timeout_s: float) -> Behaviour:
    bb = _reader("one-stage conditions", keys.PLACED_COUNT)

    def placed() -> bool:
        return int(bb.get(keys.PLACED_COUNT)) >= target_count

    attempt = Sequence(
        name="OneStageAttempt",
        memory=True,
        children=[
            b.SenseBin(),
            b.DetectGrasps("DetectInBin", view_name="bin", frame_key=keys.BIN_FRAME, best_guess=True),
            b.FinePick("PickFromBin", on_pile=True),
            b.PlaceInOutput("PlaceInOutput"),
            b.SenseTray("LookAtOutput"),
            b.VerifyPlaced("VerifyPlaced"),
        ],
    )
    cycle = SimTimeout(
        name="CycleTimeout",
        duration_s=cycle_timeout_s,
        child=RepeatUntil(
            name="OneStageCycle",
            child=py_trees.decorators.FailureIsSuccess(name="TryAgain", child=attempt),
            done=placed,
            max_iterations=max_attempts,
        ),
    )
    return _with_safe_state("OneStage", cycle)


def safe_state_tree() -> Behaviour:
    return b.SafeState("SafeState")


def build_tree(
    strategy: str,
    *,
    target_count: int,
    max_rough_grabs: int,
    singulation_budget: int,
    max_fine_attempts: int,
    cycle_timeout_s: float = 240.0,
    keep_tray_leftovers: bool = False,
    pipelined: bool = False,
) -> Behaviour:
    if strategy == "two-stage":
        return two_stage_tree(
            target_count=target_count,
            max_rough_grabs=max_rough_grabs,
            max_fine_iterations=max_fine_attempts + singulation_budget,
            cycle_timeout_s=cycle_timeout_s,
            keep_tray_leftovers=keep_tray_leftovers,
            pipelined=pipelined,
        )
    if strategy == "one-stage":
        return one_stage_tree(
            target_count=target_count, max_attempts=max_fine_attempts, cycle_timeout_s=cycle_timeout_s
        )
    raise ValueError(f"unknown strategy '{strategy}'; choose one of {', '.join(STRATEGIES)}")
