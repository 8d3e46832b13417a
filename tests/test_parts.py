"""warp_afford.parts: numbered parts under a size limit join back into the same bytes."""

import os

import pytest

from warp_afford.parts import join_parts, write_parts


@pytest.mark.parametrize("size", [0, 1, 1024, 1025, 3000])
def test_parts_round_trip_and_sizes(tmp_path, size):
    blob = os.urandom(size)
    part_mib = 1024 / 2**20  # 1 KiB parts
    paths = write_parts(blob, str(tmp_path), "x.part", part_mib)
    assert [os.path.basename(p) for p in paths] == [f"x.part{i:02d}" for i in range(len(paths))]
    assert len(paths) == max(1, -(-size // 1024))
    assert all(os.path.getsize(p) <= 1024 for p in paths)
    assert join_parts(paths) == blob


def test_stale_parts_are_removed_and_bad_size_refused(tmp_path):
    write_parts(os.urandom(5000), str(tmp_path), "x.part", 1024 / 2**20)
    (tmp_path / "other.txt").write_text("kept")
    paths = write_parts(b"abc", str(tmp_path), "x.part", 1024 / 2**20)
    assert sorted(os.listdir(tmp_path)) == ["other.txt", "x.part00"]
    assert join_parts(paths) == b"abc"
    with pytest.raises(ValueError, match="-1"):
        write_parts(b"abc", str(tmp_path), "x.part", -1)
