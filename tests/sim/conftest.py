"""Small worlds shared by the sim tests (small houses, low resolution, so the suite stays fast)."""

import pytest

from sim.house import HouseConfig
from sim.world import WorldConfig, generate_world

SMALL = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=4, max_area_m2=60.0))


@pytest.fixture(scope="session")
def small_world():
    return generate_world(5, "train", SMALL)


@pytest.fixture(scope="session")
def small_tour(tmp_path_factory):
    """A written tour of the small world, cut at 120 frames, and its summary."""
    from sim.world import write_tour

    path = tmp_path_factory.mktemp("tour") / "t.mcap"
    summary = write_tour(5, path, "train", SMALL, max_frames=120)
    return path, summary
