"""lab._tours: tours written side by side, each whole or not at all."""

from __future__ import annotations

import pytest

from lab._tours import TourJob, write_tours


def test_a_tour_that_fails_stops_the_whole_and_leaves_no_file(tmp_path) -> None:
    """test that a job whose tour cannot be made raises its own error out of the pool and
    leaves neither its file nor a partial one, and that files already there are not redone."""
    kept = tmp_path / "train-00000.mcap"
    kept.write_bytes(b"already written")
    jobs = [TourJob(0, kept, "train", None, 5)]
    jobs += [TourJob(s, tmp_path / f"nope-{s:05d}.mcap", "nope", None, 5) for s in (1, 2)]
    with pytest.raises(Exception, match="nope"):
        write_tours(jobs, workers=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train-00000.mcap"]
    assert kept.read_bytes() == b"already written"
