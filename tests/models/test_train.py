"""The training recipe: its pieces, and the whole of it on tiny generated tours."""

import numpy as np

from models.train import _class_weights


def test_class_weights_keep_void_at_one_and_bound_rare_classes():
    """test that void weighs 1, rarer classes weigh more, and no weight exceeds the bound."""
    labels = np.zeros(10000, np.uint8)
    labels[:100] = 3  # 1% cushion
    labels[100:110] = 7  # 0.1% table
    w = _class_weights(labels, max_weight=4.0).numpy()
    assert w[0] == 1.0
    assert 1.0 < w[3] < w[7] <= 4.0
    assert w[5] == 4.0  # absent classes get the bound


def test_the_whole_recipe_runs_resumes_and_loads(tmp_path) -> None:
    """test that `emqa train` runs every stage on tiny generated tours, writes a weights folder
    the pipeline and the evaluator load (with calibrated thresholds), and skips finished
    stages when run again."""
    from models._evalmodels import load_models
    from models.pipeline import Pipeline
    from models.train import STAGES, train
    from sim.house import HouseConfig
    from sim.world import WorldConfig, write_tour

    small = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=3, max_area_m2=50.0))
    (tmp_path / "data" / "train").mkdir(parents=True)
    (tmp_path / "data" / "val").mkdir()
    write_tour(3, tmp_path / "data/train/t.mcap", "train", small, max_frames=60)
    write_tour(501, tmp_path / "data/val/v.mcap", "val", small, max_frames=40)
    out = tmp_path / "w"
    said: list[str] = []
    minutes = dict.fromkeys(STAGES, 0.01)
    record = train(tmp_path / "data", out, list(STAGES), minutes, said.append)
    assert set(record) == set(STAGES)
    assert record["qa"]["val"]["ours+temporal"]["threshold"] in (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    pipe = Pipeline.from_dir(out)
    assert pipe.cfg.answer_threshold == record["qa"]["val"]["ours+temporal"]["threshold"]
    assert pipe.lingunet.config.out_stride == 2 and pipe.encoder.config.input_scale == 0.5
    models = load_models(out)
    assert not models.skipped and set(models.thresholds) == {"Ours+temporal", "Ours", "LangOnly"}
    said.clear()
    train(tmp_path / "data", out, list(STAGES), minutes, said.append)
    assert all("skipped" in line for line in said) and len(said) == len(STAGES)
    # the qa stage's second phase: longer windows on bigger crops (here 40 steps, 120 cells)
    from models.train import train_qa

    (out / ".train" / "qa.pt").unlink()
    qa = train_qa(tmp_path / "data", out, 0.01, said.append, long_from_minutes=0.0,
                  long_windows=((40, 120),), long_per_house=1, long_share=1.0)  # fmt: skip
    assert qa["long_windows"] == 1 and qa["long_steps"] >= 1
    assert Pipeline.from_dir(out).lingunet.config.out_stride == 2
