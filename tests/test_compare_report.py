"""The compare harness's protocol and aggregation on hand-made records, the report built from a
synthetic result folder, the CLI registration, and (slow) a `--quick` run end to end."""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cell.app.experiments.compare import (
    Protocol,
    TrialRecord,
    aggregate,
    density_model_identity,
    failure_category,
    prepare_out,
    read_records,
    save_outputs,
    summarise,
    trial_specs,
)
from cell.app.report import CompareResult, find_inputs, load_compare, targets_table
from cell.base.errors import CellError, CheckpointError
from cell.runtime.config_loading import load_config

CONFIG = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _protocol(**kw) -> Protocol:
    base = {
        "parts": ("m5_nut", "pin_4x16"),
        "trials": 2,
        "speed": 0.3,
        "seed": 7,
        "bin_count_range": (100, 300),
        "rough": "depth",
        "config": str(CONFIG),
    }
    return Protocol(**{**base, **kw})


def _rec(strategy: str, part: str, trial: int, outcome: str, cycle_s: float, **kw) -> TrialRecord:
    fault = kw.pop("fault", "")
    gave_up = kw.pop("gave_up", "")
    return TrialRecord(
        strategy=strategy,
        part=part,
        trial=trial,
        seed=100 + trial,
        bin_count=150,
        speed=kw.pop("speed", 0.3),
        outcome=outcome,
        failure=failure_category(outcome, fault, gave_up),
        reason=fault or gave_up,
        last_stage=kw.pop("last_stage", "verify placed"),
        cycle_s=cycle_s,
        wall_s=2 * cycle_s,
        cpu_s=cycle_s / 2,
        singulations=kw.pop("singulations", 0),
        rough_grabs=kw.pop("rough_grabs", 1 if strategy == "two-stage" else 0),
        fine_picks=1,
        placed_truth=1 if outcome == "success" else 0,
        held_per_grab=kw.pop("held", []),
        landed_per_grab=kw.pop("landed", []),
        stage_s=kw.pop("stage_s", {"rough grab": cycle_s / 2, "reflow": cycle_s / 2}),
        rough_estimator="depth" if strategy == "two-stage" else "",
        placed_at=kw.pop("placed_at", {"place in output": 1} if outcome == "success" else {}),
    )


def _records(speed: float = 0.3) -> list[TrialRecord]:
    two = "two-stage"
    one = "one-stage"
    return [
        _rec(two, "m5_nut", 0, "success", 40.0, held=[3], landed=[3], speed=speed),
        _rec(two, "m5_nut", 1, "success", 50.0, held=[0, 2], landed=[0, 2], rough_grabs=2, speed=speed),
        _rec(two, "pin_4x16", 0, "success", 30.0, held=[1], landed=[1], singulations=2, speed=speed),
        _rec(
            two,
            "pin_4x16",
            1,
            "gave up",
            60.0,
            held=[4],
            landed=[4],
            gave_up="singulation budget of 8 spent",
            last_stage="choose singulation",
            stage_s={"singulate": 45.0, "reflow": 15.0},
            speed=speed,
        ),
        _rec(one, "m5_nut", 0, "success", 20.0, speed=speed),
        _rec(
            one,
            "m5_nut",
            1,
            "gave up",
            4.0,
            fault="SafeState: arm: protective stop: 165 N at the tool (limit 150 N)",
            last_stage="fine pick",
            speed=speed,
        ),
        _rec(one, "pin_4x16", 0, "multi-pick", 25.0, placed_at={"place in output": 2}, speed=speed),
        _rec(
            one,
            "pin_4x16",
            1,
            "gave up",
            5.0,
            fault="SafeState: arm: protective stop: 201 N at the tool (limit 150 N)",
            last_stage="fine pick",
            speed=speed,
        ),
    ]


# -- protocol --------------------------------------------------------------------------------


def test_trial_specs_same_seed_same_piles_independent_of_part_list():
    a = trial_specs(_protocol())
    b = trial_specs(_protocol(parts=("pin_4x16", "m5_nut", "m8_nut")))
    assert len(a) == 4
    by_key = {s.key: s for s in b}
    for spec in a:
        assert by_key[spec.key] == spec
        assert 100 <= spec.bin_count <= 300
    assert len({s.seed for s in a}) == 4
    assert trial_specs(_protocol(seed=8))[0].seed != a[0].seed


def test_failure_category():
    assert failure_category("success", "an earlier fault", "") == ""
    assert failure_category("multi-pick", "", "") == "multi-pick"
    assert failure_category("gave up", "SafeState: arm: protective stop: 165 N", "") == "protective stop"
    assert failure_category("gave up", "DetectGrasps: no frame", "") == "fault"
    assert failure_category("gave up", "", "bin looks empty") == "gave up"
    assert failure_category("nothing", "", "") == "nothing"


def test_protocol_validation_and_resume_guard(tmp_path: Path):
    with pytest.raises(CellError):
        _protocol(bin_count_range=(300, 100))
    with pytest.raises(CellError):
        _protocol(strategies=("two-stage", "teleport"))
    out = tmp_path / "run"
    assert prepare_out(out, _protocol()) == []
    (out / "trials.jsonl").write_text(json.dumps(_records()[0].to_json()) + "\n" + '{"strategy": "two-st')
    kept = prepare_out(out, _protocol())
    assert [r.cycle_s for r in kept] == [40.0]  # the cut-short line is dropped
    with pytest.raises(CellError, match="another protocol"):
        prepare_out(out, _protocol(trials=3))


def test_protocol_names_the_density_weights(tmp_path: Path):
    """A Table II run records which density checkpoint its rough stage loaded (path and hash), and
    a run is not resumed on other weights."""
    loaded = load_config(CONFIG)
    model = loaded.resolve(loaded.config.models["density"])
    ident = density_model_identity(loaded, "density")
    assert ident.endswith(" sha256:" + hashlib.sha256(model.read_bytes()).hexdigest()[:16])
    assert density_model_identity(loaded, "depth") == ""

    copy = tmp_path / "model.pt"
    copy.write_bytes(model.read_bytes() + b"\0")  # other weights
    cfg = tmp_path / "other.yaml"
    cell_yaml = CONFIG.parent / "cell.yaml"
    cfg.write_text(
        f"include: {cell_yaml}\nparts_dir: {CONFIG.parent / 'parts'}\nmodels:\n  density: {copy}\n"
        "devices:\n  arm: {backend: sim}\n  regulator: {backend: sim}\n"
        "  bin_camera: {backend: sim}\n  tray_camera: {backend: sim}\n"
    )
    other = density_model_identity(load_config(cfg), "density")
    assert other.startswith(str(copy)) and other.split("sha256:")[1] != ident.split("sha256:")[1]

    out = tmp_path / "run"
    prepare_out(out, _protocol(rough="density", density_model=ident))
    assert json.loads((out / "protocol.json").read_text())["density_model"] == ident
    with pytest.raises(CellError, match="another protocol"):
        prepare_out(out, _protocol(rough="density", density_model=other))

    copy.unlink()
    with pytest.raises(CheckpointError, match="cell train density"):
        density_model_identity(load_config(cfg), "density")


# -- aggregation -----------------------------------------------------------------------------


def test_aggregate_on_hand_made_records():
    recs = _records()
    two = aggregate([r for r in recs if r.strategy == "two-stage"])
    assert two["trials"] == 4 and two["successes"] == 3
    assert two["success_rate"] == pytest.approx(0.75)
    assert two["mean_cycle_s"] == pytest.approx(45.0)
    assert two["mean_success_cycle_s"] == pytest.approx(40.0)
    assert two["picks_per_hour"] == pytest.approx(3600 * 3 / 180.0)
    # landed per grab: 3, 0, 2, 1, 4 -> mean 2.0, one empty grab
    assert two["parts_per_rough_grab"] == pytest.approx(2.0)
    assert two["empty_rough_grabs"] == 1
    assert two["failures"] == {"gave up": 1}
    assert two["failure_reasons"] == {"gave up, at choose singulation: singulation budget of # spent": 1}
    assert two["mean_stage_s"]["singulate"] == pytest.approx(45.0 / 4)

    one = aggregate([r for r in recs if r.strategy == "one-stage"])
    assert one["success_rate"] == pytest.approx(0.25)
    assert one["parts_per_rough_grab"] is None
    assert one["failures"] == {"protective stop": 2, "multi-pick": 1}
    assert one["failure_reasons"]["multi-pick, placed: 2 in place in output"] == 1
    # the two protective stops (165 N and 201 N) are one pattern
    assert (
        one["failure_reasons"][
            "protective stop, at fine pick: SafeState: arm: protective stop: # N at the tool (limit # N)"
        ]
        == 2
    )


def test_a_drop_beside_a_success_fails_and_the_trees_belief_is_counted():
    """A trial that placed its part and dropped another is a failure of its own category, and the
    tree that believed it a success disagrees with the truth; records without a belief (older
    results) are left out of the rate."""
    recs = [
        dataclasses.replace(_rec("two-stage", "m5_nut", 0, "success", 10.0), believed="success"),
        dataclasses.replace(
            _rec("two-stage", "m5_nut", 1, "success with a drop", 10.0, last_stage="place in output"),
            believed="success",
            placed_truth=1,
            dropped_at={"transfer": 1},
        ),
        _rec("two-stage", "m5_nut", 2, "success", 10.0),
    ]
    agg = aggregate(recs)
    assert agg["successes"] == 2
    assert agg["failures"] == {"success with a drop": 1}
    assert agg["failure_reasons"] == {"success with a drop, fell: 1 in transfer": 1}
    assert agg["belief_disagreements"] == 1
    assert agg["belief_disagreement_rate"] == pytest.approx(0.5)


def test_summarise_shape_per_part_and_targets():
    s = summarise(_records(), _protocol(), 123.4, command="cell experiment compare --seed 7")
    assert set(s) >= {"two-stage", "one-stage", "protocol", "wall_s", "targets", "paper_table_ii", "command"}
    for strategy in ("two-stage", "one-stage"):
        assert {"success_rate", "mean_cycle_s", "picks_per_hour", "per_part"} <= set(s[strategy])
    per = s["two-stage"]["per_part"]
    assert per["m5_nut"]["success_rate"] == 1.0 and per["pin_4x16"]["success_rate"] == 0.5
    assert per["m5_nut"]["picks_per_hour"] == pytest.approx(3600 * 2 / 90.0)
    assert s["one-stage"]["per_part"]["pin_4x16"]["successes"] == 0
    assert s["targets"]["success_rate"]["met"] is False
    assert s["targets"]["mean_cycle_s"] == {"target": 40.0, "value": 45.0, "met": False}
    assert s["wall_s"] == 123.4 and s["cycles"] == 8


# -- the report ------------------------------------------------------------------------------


def _synthetic_results(root: Path) -> None:
    for speed in (0.3, 1.0):
        out = root / f"speed_{speed}"
        protocol = _protocol(speed=speed)
        prepare_out(out, protocol)
        recs = _records(speed)
        (out / "trials.jsonl").write_text("".join(json.dumps(r.to_json()) + "\n" for r in recs))
        save_outputs(
            read_records(out / "trials.jsonl"),
            protocol,
            out,
            60.0,
            command=f"cell experiment compare --speed {speed}",
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sing = root / "singulation"
    sing.mkdir()
    (sing / "summary.json").write_text(
        json.dumps(
            {
                "mean_actions": {"baseline": {"2": 3.0, "10": 9.5}, "algorithm1": {"2": 1.2, "10": 4.0}},
                "trials": 20,
                "wall_s": 99.0,
            }
        )
    )
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.bar([0, 1], [3.0, 1.2])
    fig.savefig(sing / "singulation_fig7.png")
    plt.close(fig)
    dens = root / "density"
    dens.mkdir()
    per_part = {
        "m5_nut": {
            "scenes": 6,
            "density_mse": 0.0812,
            "count_mae": 7.5,
            "relative_count_error": 0.05,
            "relative_count_error_network": 0.08,
            "calibrated": True,
            "seen_in_training": True,
        }
    }
    (dens / "density_eval.json").write_text(json.dumps({"per_part": per_part, "model": "models/density.pt"}))
    _synthetic_clearing(root / "clear")
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.imshow([[0.0, 1.0], [1.0, 0.0]])
    fig.savefig(dens / "density_eval.png")
    plt.close(fig)


def _synthetic_clearing(out: Path) -> None:
    """A `cell experiment clear` folder with one hand-made clearing of 5 parts (one left)."""
    from cell.app.experiments.clearing import ClearingRecord, ClearProtocol, LeftPart
    from cell.app.experiments.clearing import prepare_out as prepare_clear

    protocol = ClearProtocol(parts=("m5_nut",), seeds=(0,), count=5, speed=1.0, config="config/sim.yaml")
    prepare_clear(out, protocol)
    rec = ClearingRecord(
        part="m5_nut", seed=0, cycle="pipelined", count=5, speed=1.0, picks=4, fine_picks=4,
        multi_picks=0, cycles=5, sim_s=20.0, wall_s=10.0, rough_grabs=2, empty_rough_grabs=0,
        singulations=0, dropped=0, dropped_at={},
        left=[LeftPart("bin", 0.45, -0.196, 4.0, "against the bin wall (4 mm from it)")],
        ended="bin cleared as far as the gripper reaches", stage_s={"fine pick": 8.0},
        remaining_after=[4, 3, 2, 1, 1], time_after_s=[4.0, 8.0, 12.0, 16.0, 20.0],
        picks_after=[1, 2, 3, 4, 4], outcomes=["success"] * 4 + ["safe-stopped"],
    )  # fmt: skip
    (out / "clearings.jsonl").write_text(json.dumps(rec.to_json()) + "\n")


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`cell report` (through the CLI) on a synthetic two-speed result folder, built once: the
    figures take tens of seconds on a loaded machine."""
    import cell.app.commands.report  # noqa: F401
    from cell.app.cli import app

    tmp = tmp_path_factory.mktemp("report")
    _synthetic_results(tmp / "compare")
    result = CliRunner().invoke(app, ["report", str(tmp / "compare"), "--out", str(tmp / "report")])
    assert result.exit_code == 0, result.output
    return tmp / "report"


def test_find_inputs_locates_speeds_singulation_and_density(report_dir: Path):
    root = report_dir.parent / "compare"
    inputs = find_inputs(root)
    assert [c.speed for c in inputs.compare] == [0.3, 1.0]
    assert inputs.singulation == root / "singulation" and inputs.density == root / "density"
    assert [c.speed for c in find_inputs(root / "speed_1.0").compare] == [1.0]


def test_report_markdown_tables_and_figures(report_dir: Path):
    md = (report_dir / "report.md").read_text()
    # Table II beside the paper, both speeds, the measured figures
    assert "## Table II" in md
    row = next(line for line in md.splitlines() if line.startswith("| success rate"))
    assert row.count("|") == 8  # label + paper + 2 sim columns per strategy
    assert "92.5 %" in row and "37.5 %" in row and "75.0 %" in row and "25.0 %" in row
    assert "| time cost per cycle (s) | 50.1 | 45.0 | 45.0 | 29.9 | 13.5 | 13.5 |" in md
    # per part, failures, shortfalls naming the stage and the reason
    assert "| pin_4x16 | 2 | 50.0 % |" in md
    assert "singulation budget of # spent" in md
    assert "**Time (30% speed)**" in md and "singulate 11.2 s" in md
    assert "**Parts (30% speed)**" in md
    # wall time against the cycles' CPU time (wall_s = 2 × cycle_s, cpu_s = cycle_s / 2 above)
    assert "| 30% speed | 8 | 60 | 58.5 | 14.6 | 4.0 |" in md
    # singulation and density sections
    assert "Singulation (Fig. 7 in simulation)" in md and "| algorithm1 | 1.2 | 4.0 |" in md
    assert "| m5_nut | seen | 6 | 0.0812 | 7.5 | 5.0 % | 8.0 % |" in md  # calibrated, and the network alone
    # every compare figure states the command and the seed
    captions = [c for c in re.findall(r"^\*(.+)\*$", md, flags=re.M) if "Made by" in c]
    assert len(captions) == 4
    assert all("cell experiment compare --speed 0.3" in c and "seed 7" in c for c in captions)
    # the bin clearing found beside them: 4 picks in 20 sim s = 720 per hour, the part left and why
    assert "## Bin clearing" in md and "| pipelined | m5_nut | 720 | 100.0 % | 1 | 0 |" in md
    assert "against the bin wall" not in md and "bin cleared as far as the gripper reaches; 1 left" in md
    names = re.findall(r"\]\(figures/([^)]+)\)", md)
    assert len(names) == 7
    for name in names:
        assert (report_dir / "figures" / name).read_bytes().startswith(PNG_MAGIC)


def test_targets_table_judges_each_target_at_its_speed():
    def result(speed: float, rate: float, cycle_s: float, per_hour: float) -> CompareResult:
        two = {"success_rate": rate, "mean_cycle_s": cycle_s, "picks_per_hour": per_hour}
        return CompareResult(Path("x"), {"protocol": {"speed": speed}, "two-stage": two}, [])

    rows = targets_table([result(0.3, 0.975, 24.4, 144.0), result(1.0, 0.96, 14.7, 239.5)]).rows
    assert rows == [
        ["two-stage success (30% speed)", "≥ 97.0 %", "97.5 %", "met"],
        ["two-stage cycle (30% speed)", "≤ 40 s", "24.4 s", "met"],
        ["two-stage success (100% speed)", "≥ 97.0 %", "96.0 %", "**not met**"],
        ["two-stage cycle (100% speed)", "≤ 15 s", "14.7 s", "met"],
        # 239.5 picks/h misses 240: the table must not round it up to a "240" that reads as met
        ["two-stage picks per hour (100% speed)", "≥ 240", "239.5", "**not met**"],
    ]


def test_report_html_is_self_contained(report_dir: Path):
    page = (report_dir / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(images) == 7  # 4 compare figures, the singulation, density and clearing figures
    assert all(base64.b64decode(i).startswith(PNG_MAGIC) for i in images)
    assert "figures/" not in page and "<table>" in page and "92.5 %" in page
    assert "<code>cell experiment compare --speed 0.3</code>" in page


def test_unfinished_folder_is_summarised_from_its_records(tmp_path: Path):
    out = tmp_path / "unfinished"
    prepare_out(out, _protocol())
    recs = _records()[:3]
    (out / "trials.jsonl").write_text("".join(json.dumps(r.to_json()) + "\n" for r in recs))
    res = load_compare(out)
    assert res.summary["complete"] is False
    assert res.summary["cycles"] == 3 and res.summary["expected_cycles"] == 8
    assert res.summary["two-stage"]["successes"] == 3
    assert res.summary["wall_from"] == "protocol.json to the last record" and res.summary["wall_s"] >= 0
    assert "--trials 2 --speed 0.3 --seed 7" in res.summary["command"]
    assert "--parts m5_nut,pin_4x16" in res.summary["command"]


def test_report_rejects_a_folder_without_results(tmp_path: Path):
    with pytest.raises(CellError, match="no compare results"):
        find_inputs(tmp_path)


def test_cli_registers_compare():
    import cell.app.commands.compare  # noqa: F401
    from cell.app.cli import app

    assert "--jobs" in CliRunner().invoke(app, ["experiment", "compare", "--help"]).output


@pytest.mark.slow
def test_quick_compare_end_to_end(tmp_path: Path):
    import cell.app.commands.compare  # noqa: F401
    from cell.app.cli import app

    out = tmp_path / "quick"
    result = CliRunner().invoke(
        app,
        ["experiment", "compare", "--quick", "--rough", "depth", "--out", str(out), "--config", str(CONFIG)],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["two-stage"]["trials"] == 2 and summary["one-stage"]["trials"] == 2
    recs = read_records(out / "trials.jsonl")
    assert {r.part for r in recs} == {"m5_nut", "m6_washer"}
    assert all(20 <= r.bin_count <= 40 and r.cycle_s > 0 for r in recs)
    two = [r for r in recs if r.strategy == "two-stage"]
    assert all(len(r.landed_per_grab) >= 1 for r in two if r.rough_grabs > 0)


def test_runs_under_two_camera_profiles_are_told_apart_by_their_sensing() -> None:
    from cell.app.experiments.compare import sensing_summary
    from cell.runtime.config_loading import with_sim_overrides

    loaded = load_config(Path(__file__).resolve().parents[1] / "config" / "sim.yaml")
    real = sensing_summary(loaded.config.sim)
    ideal = sensing_summary(with_sim_overrides(loaded, camera_profile="ideal").config.sim)
    assert real.startswith("d415, calibration error 1.5 mm / 0.3°") and ideal.startswith("ideal,")
    two = {"success_rate": 1.0, "mean_cycle_s": 10.0, "picks_per_hour": 300.0}
    rows = targets_table(
        [
            CompareResult(Path(name), {"protocol": {"speed": 1.0, "sensing": s}, "two-stage": two}, [])
            for name, s in (("a", real), ("b", ideal))
        ]
    ).rows
    labels = [r[0] for r in rows if r[0].startswith("two-stage success")]
    assert labels == [f"two-stage success (100% speed, {real})", f"two-stage success (100% speed, {ideal})"]
