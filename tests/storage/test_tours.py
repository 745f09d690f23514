"""The tour store: durable numbered parts, idempotency, gaps, persistence across reopening."""

from __future__ import annotations

import pytest

from storage.exceptions import InvalidTour, PartConflict, PartOutOfOrder, TourNotFound
from storage.tours import TourStatus, TourStore, scan_part
from tests.storage._parts import add_part, small_part


def test_parts_are_stored_numbered_and_survive_reopening(tmp_path):
    """test that stored parts, frames and stamps are there after reopening the store."""
    store = TourStore(tmp_path / "d")
    tour_id = store.create("t").id
    a, b = small_part(tmp_path / "a.mcap", 0, 3), small_part(tmp_path / "b.mcap", 3, 2)
    assert add_part(store, tour_id, 1, a)[1] and add_part(store, tour_id, 2, b)[1]
    store.close()
    store = TourStore(tmp_path / "d")
    rec = store.get(tour_id)
    assert (rec.parts, rec.frames, rec.status) == (2, 5, TourStatus.INGESTING)
    assert [p.first_frame for p in store.parts(tour_id)] == [0, 3]
    assert store.frame_stamps(tour_id, [0, 4]) == {0: 0, 4: 400_000_000}
    assert store.part_path(tour_id, 2).read_bytes() == b.read_bytes()
    assert [f.index for f in store.iter_part_frames(tour_id, 2)] == [3, 4]


def test_the_same_part_again_is_no_change_and_other_bytes_conflict(tmp_path):
    """test that a repeated part is (stored, False) and other bytes raise PartConflict."""
    store = TourStore(tmp_path / "d")
    tour_id = store.create().id
    a = small_part(tmp_path / "a.mcap", 0, 3)
    first, created = add_part(store, tour_id, 1, a)
    again, created_again = add_part(store, tour_id, 1, a)
    assert created and not created_again and again == first
    with pytest.raises(PartConflict):
        add_part(store, tour_id, 1, small_part(tmp_path / "b.mcap", 0, 2))
    assert store.get(tour_id).frames == 3


def test_gaps_and_stamps_going_back_are_refused(tmp_path):
    """test that part 3 after part 1, or a part not later in time, raise PartOutOfOrder."""
    store = TourStore(tmp_path / "d")
    tour_id = store.create().id
    add_part(store, tour_id, 1, small_part(tmp_path / "a.mcap", 0, 3))
    with pytest.raises(PartOutOfOrder, match="the next is 2"):
        add_part(store, tour_id, 3, small_part(tmp_path / "c.mcap", 3, 2))
    with pytest.raises(PartOutOfOrder, match="not after"):
        add_part(store, tour_id, 2, small_part(tmp_path / "b.mcap", 2, 2))
    assert store.get(tour_id).parts == 1
    assert sorted(p.name for p in (store.tour_dir(tour_id) / "parts").iterdir()) == ["000001.mcap"]


def test_unknown_and_malformed_ids_raise_tour_not_found(tmp_path):
    """test that an unknown id and a path-like id raise TourNotFound."""
    store = TourStore(tmp_path / "d")
    for bad in ("0123456789abcdef", "../../etc/passwd"):
        with pytest.raises(TourNotFound):
            store.get(bad)
        with pytest.raises(TourNotFound):
            store.tour_dir(bad) if "/" in bad else store.delete(bad)


def test_delete_removes_rows_and_files(tmp_path):
    """test that delete drops the tour's rows and directory."""
    store = TourStore(tmp_path / "d")
    tour_id = store.create().id
    add_part(store, tour_id, 1, small_part(tmp_path / "a.mcap", 0, 2))
    store.delete(tour_id)
    assert store.page() == ([], 0) and not store.tour_dir(tour_id).exists()
    assert store.frame_stamps(tour_id, [0]) == {}


def test_scan_part_refuses_what_is_not_mcap(tmp_path):
    """test that scanning a file that is not MCAP raises InvalidTour."""
    p = tmp_path / "x.mcap"
    p.write_bytes(b"nope" * 100)
    with pytest.raises(InvalidTour):
        scan_part(p)
