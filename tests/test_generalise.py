"""Random catalogue parts and what is measured with them: the seeded generator, `cell experiment
generalise` (a part added as the README says, then picked; its results, its resume, its
refusals) and `cell eval grasps --random-parts`."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shlex
from pathlib import Path

import py_trees
import pytest
from typer.testing import CliRunner

from cell.app.cli import _register_commands, app
from cell.app.experiments import generalise
from cell.app.experiments.generalise import (
    TEACH_IN,
    TEACH_IN_SCENES,
    GeneraliseProtocol,
    make_protocol,
    prepare_out,
    run_generalise,
)
from cell.app.synth.catalogue_parts import (
    FAMILIES,
    LIBRARY_TOLERANCE,
    config_with_library,
    draw_catalogue_parts,
    write_library,
)
from cell.base.errors import CellError, ConfigError
from cell.base.parts import PartSpec, load_library, load_part
from cell.runtime.config_loading import load_config

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "sim.yaml"
LIBRARY = load_library(REPO / "config" / "parts")


@pytest.fixture(autouse=True)
def _clear_blackboard():
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


# -- the generator -------------------------------------------------------------------------------


def test_the_draws_repeat_per_seed_and_a_longer_draw_begins_with_a_shorter_one() -> None:
    a = draw_catalogue_parts(12, seed=3, library=LIBRARY)
    b = draw_catalogue_parts(12, seed=3, library=LIBRARY)
    assert [p.spec for p in a.parts] == [p.spec for p in b.parts]
    assert [p.spec for p in draw_catalogue_parts(5, seed=3, library=LIBRARY).parts] == [
        p.spec for p in a.parts[:5]
    ]
    other = draw_catalogue_parts(12, seed=4, library=LIBRARY)
    assert [p.spec.dimensions_mm for p in other.parts] != [p.spec.dimensions_mm for p in a.parts]
    later = draw_catalogue_parts(6, seed=3, library=LIBRARY, start=6)
    assert [p.spec for p in later.parts] == [p.spec for p in a.parts[6:]]


def test_the_draws_are_valid_part_files_of_every_family_and_none_is_a_library_part(tmp_path: Path) -> None:
    draw = draw_catalogue_parts(24, seed=0, library=LIBRARY)
    assert {p.family for p in draw.parts} == set(FAMILIES)
    assert {p.spec.dimensions_mm.shape for p in draw.parts} == set(FAMILIES)
    assert {p.spec.density_kg_m3 for p in draw.parts} <= {8500.0, 7850.0, 1150.0}
    folder = write_library(tmp_path / "lib", [p.spec for p in draw.parts], base=REPO / "config" / "parts")
    for part in draw.parts:
        spec = part.spec
        assert spec.name.startswith("gen_") and spec.name not in LIBRARY
        assert PartSpec.model_validate(spec.model_dump()) == spec
        assert load_part(folder / f"{spec.name}.yaml") == spec  # the written file is a real part file
        for lib in LIBRARY.values():
            mine, theirs = spec.dimensions_mm.model_dump(), lib.dimensions_mm.model_dump()
            if mine["shape"] == theirs["shape"]:
                assert any(
                    abs(mine[k] - theirs[k]) > LIBRARY_TOLERANCE * theirs[k] for k in mine if k != "shape"
                )
    assert set(load_library(folder)) == set(LIBRARY) | {p.spec.name for p in draw.parts}


def test_a_draw_like_a_library_part_or_refused_by_the_check_is_drawn_again_and_counted() -> None:
    first = draw_catalogue_parts(2, seed=5).parts
    lookalike = {"shop_nut": first[0].spec.model_copy(update={"name": "shop_nut"})}
    again = draw_catalogue_parts(2, seed=5, library=lookalike)
    assert again.parts[0].spec != first[0].spec and again.parts[0].attempts == 2
    assert again.parts[1].spec == first[1].spec
    assert "within 3% of library part shop_nut" in again.refusals[0].reason

    def refuse_washers(spec: PartSpec) -> None:
        if spec.dimensions_mm.shape == "washer":
            raise ConfigError(f"{spec.name}: too thin by 0.3 mm")

    with pytest.raises(ConfigError, match="every one of 5 draws was refused"):
        draw_catalogue_parts(2, seed=5, check=refuse_washers, max_attempts=5)
    seen: list[str] = []

    def refuse_the_first_washer(spec: PartSpec) -> None:
        if spec.dimensions_mm.shape == "washer" and not seen:
            seen.append(spec.name)
            raise ConfigError(f"{spec.name}: too thin by 0.3 mm")

    counted = draw_catalogue_parts(2, seed=5, check=refuse_the_first_washer)
    assert [p.attempts for p in counted.parts] == [1, 2]
    assert counted.refusal_counts() == {"washer: gen_#_washer: too thin by # mm": 1}


def test_a_config_with_another_library_keeps_the_cell_and_names_the_new_folder(tmp_path: Path) -> None:
    spec = draw_catalogue_parts(1, seed=1, library=LIBRARY).parts[0].spec
    folder = write_library(tmp_path / "lib", [spec], base=REPO / "config" / "parts")
    model = tmp_path / "density.pt"
    written = config_with_library(
        CONFIG, tmp_path / "sub" / "config.yaml", folder, density_model=model, bin_part=spec.name
    )
    loaded, original = load_config(written), load_config(CONFIG)
    assert loaded.resolve(loaded.config.parts_dir) == folder.resolve()
    assert loaded.resolve(loaded.config.models["density"]) == model.resolve()
    assert loaded.config.sim.bin_part == spec.name
    assert (
        loaded.config.gripper == original.config.gripper and loaded.config.cameras == original.config.cameras
    )
    with pytest.raises(ConfigError, match="already has a part 'm5_nut'"):
        write_library(tmp_path / "again", [LIBRARY["m5_nut"]], base=REPO / "config" / "parts")


# -- the README's teach-in is the experiment's ----------------------------------------------------


def test_the_readme_teach_in_is_what_the_experiment_runs() -> None:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text[text.index("### Adding a part") :]
    block = re.search(r"```\n(.*?)```", section, re.S)
    assert block is not None
    lines = [shlex.split(line) for line in block.group(1).splitlines() if line.strip()]
    fill = {"data": "data/calib_my_part", "part": "my_part", "scenes": str(TEACH_IN_SCENES)}
    assert lines == [["cell", *(a.format(**fill) for a in command.split())] for command in TEACH_IN]
    commands = generalise.teach_in_commands(
        Path("D"), "p", 9, config=Path("C"), model=Path("M"), out=Path("O")
    )
    # what the experiment adds says only where: the config, one worker, the checkpoint in and out
    assert commands[0][commands[0].index("--config") :] == ["--config", "C", "--workers", "1"]
    assert commands[1][commands[1].index("--model") :] == ["--model", "M", "--out", "O"]


# -- cell experiment generalise ------------------------------------------------------------------


def test_a_tiny_generalise_run_writes_its_results_resumes_and_refuses_another_protocol(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _register_commands()
    model = REPO / "models" / "density.pt"
    committed = hashlib.sha256(model.read_bytes()).hexdigest()
    out = tmp_path / "gen"
    args = ["experiment", "generalise", "--parts", "1", "--cycles", "1", "--teach-scenes", "8"]
    args += [
        "--pile",
        "20-40",
        "--seed",
        "0",
        "--jobs",
        "1",
        "--config",
        str(CONFIG),
        "--out",
        str(out),
        "--json",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout[result.stdout.index("{") :])
    assert summary["parts_done"] == 1 and summary["cycles"] == 1
    part = summary["parts"][0]
    assert part["part"] == "gen_00_hex_nut" and part["family"] == "hex_nut"
    assert set(part["aspect_ratios"]) == {"axial", "mid_over_long", "short_over_long"}
    assert len(part["cycles"]) == 1 and part["cycles"][0]["outcome"]
    assert part["teach_in"]["scenes"] == 8 and part["teach_in"]["count_error_calibrated"] is not None
    assert "picks_per_hour" in part["run"] and "empty_rough_grabs" in part["run"]
    folder = out / "parts" / "gen_00_hex_nut"
    assert (folder / "library" / "gen_00_hex_nut.yaml").exists() and (folder / "density.pt").exists()
    assert (out / "success_vs_aspect.png").stat().st_size > 1000
    assert len((out / "parts.jsonl").read_text().splitlines()) == 1
    assert hashlib.sha256(model.read_bytes()).hexdigest() == committed  # the committed model is untouched

    # resumed: the finished part is not run again
    def no_part(task: object) -> None:
        raise AssertionError(f"{task} run again")

    monkeypatch.setattr(generalise, "run_one", no_part)
    protocol = make_protocol(CONFIG, parts=1, seed=0, cycles=1, pile=(20, 40), teach_scenes=8)
    assert GeneraliseProtocol.from_json(json.loads((out / "protocol.json").read_text())) == protocol
    again = run_generalise(protocol, out)
    assert [r.part for r in again] == ["gen_00_hex_nut"]
    assert len((out / "parts.jsonl").read_text().splitlines()) == 1

    with pytest.raises(CellError, match="another protocol: cycles 1 \\(now 2\\)"):
        prepare_out(out, dataclasses.replace(protocol, cycles=2))
    other = tmp_path / "compare"
    other.mkdir()
    (other / "protocol.json").write_text(json.dumps({"kind": "compare", "parts": ["m5_nut"]}))
    with pytest.raises(CellError, match="another experiment \\(compare\\)"):
        prepare_out(other, protocol)


# -- cell eval grasps --random-parts -------------------------------------------------------------


def test_eval_grasps_on_random_parts_lays_out_only_catalogue_parts_and_reports() -> None:
    _register_commands()
    result = CliRunner().invoke(app, ["eval", "grasps", "--random-parts", "--scenes", "3", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout[result.stdout.index("{") :])
    drawn = summary["random_parts"]
    assert len(drawn["sets"]) == 1 and {p["family"] for p in drawn["sets"][0]["parts"]} == set(FAMILIES)
    names = {p["part"] for p in drawn["sets"][0]["parts"]}
    assert summary["type_confusion"] and set(summary["type_confusion"]) <= names
    assert summary["counts"]["gt_parts"] > 0
    for key in ("feasible_precision", "feasible_recall", "type_accuracy", "mask_iou_mean"):
        assert key in summary
