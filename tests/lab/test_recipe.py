"""The training recipe file: checked before it runs, and run end to end on tiny tours."""

import json

import pytest

from lab.recipe import RecipeError, load_recipe, run_recipe

_TINY_WORLD = {"width": 160, "height": 120, "house": {"max_rooms": 3, "max_area_m2": 50.0}}


def _write(tmp_path, recipe: dict):
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps(recipe))
    return path


def _tiny() -> dict:
    return {
        "name": "tiny",
        "world": _TINY_WORLD,
        "data": [
            {"split": "train", "houses": 1, "seed_base": 3, "max_frames": 60},
            {"split": "val", "houses": 1, "seed_base": 501, "max_frames": 40},
        ],
        "stages": [{"stage": s, "minutes": 0.01} for s in ("encoder", "memory", "qa")],
    }


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"stages": [{"stage": "decoder", "minutes": 1}]}, "recipe.stages[0].stage"),
        ({"stages": [{"stage": "qa", "minutes": 0}]}, "recipe.stages[0].minutes"),
        ({"stages": [{"stage": "qa", "steps": 2.5}]}, "recipe.stages[0].steps"),
        ({"stages": [{"stage": "qa"}]}, "minutes or steps, exactly one"),
        ({"stages": [{"stage": "qa", "minutes": 1, "steps": 10}]}, "minutes or steps"),
        ({"stages": [{"stage": "qa", "minutes": 1, "recolour": 0.5}]}, "unknown keys"),
        ({"data": [{"split": "val", "houses": 1}]}, "no train block"),
        ({"data": [{"split": "train", "houses": 0}]}, "recipe.data[0].houses"),
        ({"world": {"colour": 1}}, "recipe.world: unknown keys ['colour']"),
        ({"world": {"house": {"rooms": 2}}}, "HouseConfig has no fields ['rooms']"),
        ({"calibrate": {"split": "test"}}, "calibrate on val houses"),
        ({"feat_upsample": 3}, "recipe.feat_upsample"),
        (
            {"data": [{"split": "train", "houses": 1},
                      {"split": "val", "houses": 1, "world": {"categories": "all"}}]},
            "label different categories",
        ),
    ],
)
def test_a_recipe_that_cannot_run_is_refused_by_name_before_anything_runs(
    tmp_path, change, named
) -> None:
    """test that a wrong stage, option, count, world field or calibration split is refused
    with a message naming it, before any tour is written."""
    with pytest.raises(RecipeError, match=named.replace("[", r"\[").replace("]", r"\]")):
        load_recipe(_write(tmp_path, {**_tiny(), **change}))
    assert not (tmp_path / "work").exists()


def test_a_file_that_is_not_a_recipe_is_refused(tmp_path) -> None:
    """test that a missing file and a file that is not JSON are refused with the path."""
    with pytest.raises(RecipeError, match=r"nowhere\.json"):
        load_recipe(tmp_path / "nowhere.json")
    (tmp_path / "r.json").write_text("{stages:")
    with pytest.raises(RecipeError, match="not JSON"):
        load_recipe(tmp_path / "r.json")


def test_a_steps_budget_ends_phases_and_schedules_at_its_share_of_the_steps(tmp_path) -> None:
    """test that a stage with a steps budget is done after exactly that many steps whatever
    the time, that its schedule fraction counts steps, that a phase placed at minute m of a
    stage's default budget M starts at m / M of the steps, and that a recipe's steps reach the
    stages as that budget."""
    from lab._stage import Budget, _Stage

    st = _Stage("t", tmp_path, Budget(steps=10), lambda m: None)
    seen = []
    while not st.tick({}, {}, 5):
        seen.append((st.step, st.fraction, st.past(20.0, 47.0)))
    assert st.step == 10 and st.done() and st.fraction == 1.0
    assert [s for s, _, _ in seen] == list(range(1, 10))
    assert [p for _, _, p in seen] == [s >= 10 * 20 / 47 for s in range(1, 10)]
    assert seen[3][1] == pytest.approx(0.4)
    minutes = _Stage("m", tmp_path, 5.0, lambda m: None)
    assert not minutes.done() and not minutes.past(20.0, 47.0) and minutes.budget == Budget(5.0)
    with pytest.raises(ValueError, match="exactly one"):
        Budget(minutes=1.0, steps=3)
    recipe = load_recipe(_write(tmp_path, {**_tiny(), "stages": [{"stage": "qa", "steps": 7}]}))
    assert recipe.stages[0].budget == Budget(steps=7) and str(recipe.stages[0].budget) == "7 steps"


def test_a_work_folder_holding_other_tours_is_refused_before_anything_runs(tmp_path) -> None:
    """test that tours listed for another recipe's data, or tours no recipe listed, are refused
    by name (a recipe must not train on tours it did not ask for), with nothing written."""
    recipe = load_recipe(_write(tmp_path, _tiny()))
    work = tmp_path / "work"
    (work / "data").mkdir(parents=True)
    (work / "data" / "recipe-data.json").write_text('{"tours": []}')
    with pytest.raises(RecipeError, match="another recipe's tours"):
        run_recipe(recipe, tmp_path / "w", work, lambda m: None)
    (work / "data" / "recipe-data.json").unlink()
    (work / "data" / "train").mkdir()
    (work / "data" / "train" / "train-00003.mcap").write_bytes(b"")
    with pytest.raises(RecipeError, match="no recipe listed"):
        run_recipe(recipe, tmp_path / "w", work, lambda m: None)
    assert sorted(p.name for p in (work / "data").rglob("*")) == ["train", "train-00003.mcap"]


@pytest.mark.slow
def test_the_recipe_writes_its_tours_trains_every_stage_and_records_itself(tmp_path) -> None:
    """test that a recipe of the 30 categories writes its tours, trains its stages into
    31-class weights that load knowing every category, records itself (name, sha256, content)
    in train_log.json, resumes without redoing anything, and refuses to continue a folder that
    another recipe made."""
    from models.pipeline import Pipeline
    from storage.conventions import CATEGORIES

    every = {**_tiny(), "world": {**_TINY_WORLD, "categories": "all"}}
    recipe = load_recipe(_write(tmp_path, every))
    out, work = tmp_path / "weights", tmp_path / "work"
    said: list[str] = []
    record = run_recipe(recipe, out, work, said.append)
    assert sorted(p.name for p in (work / "data" / "train").iterdir()) == ["train-00003.mcap"]
    assert sorted(p.name for p in (work / "data" / "val").iterdir()) == ["val-00501.mcap"]
    assert {"encoder", "memory", "qa"} <= set(record)
    log = json.loads((out / "train_log.json").read_text())
    assert log["recipe"]["name"] == "tiny" and log["recipe"]["sha256"] == recipe.sha256
    assert log["recipe"]["recipe"] == every
    assert Pipeline.from_dir(out).categories == CATEGORIES  # loaded as the service loads them

    said.clear()
    run_recipe(recipe, out, work, said.append)
    assert not any(m.startswith("data:") for m in said)
    assert sum("already trained" in m for m in said) == 3

    other = load_recipe(_write(tmp_path, {**every, "name": "other"}))
    with pytest.raises(RecipeError, match="made by another recipe"):
        run_recipe(other, out, work, said.append)


def test_the_recipes_in_the_repo_load_and_merge_their_worlds(tmp_path) -> None:
    """test that every recipe under lab/recipes/ passes the checks, and that a data block's
    world is merged into the shared one key by key (the shared sensor kept beside a block's
    camera)."""
    from pathlib import Path

    import lab
    from lab.recipe import world_config

    paths = sorted((Path(lab.__file__).parent / "recipes").glob("*.json"))
    assert paths
    for path in paths:
        recipe = load_recipe(path)
        for spec in recipe.data:
            cfg = world_config(spec.world)
            assert cfg.sensor == world_config(recipe.data[-1].world).sensor
    emqa30 = load_recipe(Path(lab.__file__).parent / "recipes" / "emqa30.json")
    robot = world_config(emqa30.data[1].world)
    assert robot.tour.camera.height_m == (0.3, 1.0) and robot.sensor.depth_noise
    assert emqa30.num_classes == 31  # its models learn all 30 categories
    assert load_recipe(_write(tmp_path, _tiny())).num_classes == 13
