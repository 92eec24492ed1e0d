"""librealsense's Python examples that read a recording, run with rsbag by changing only the import.

``read_bag_example.py`` and ``align-depth2color.py``, restated in
``tests/fixtures/librealsense_examples.py`` (display lines taken out, one printed line
per frame instead), are run on the same .bag with pyrealsense2 2.57 (its x86 ``rs.align``
path, which rsbag follows pixel for pixel) and with rsbag; they must print the same.
"""

from __future__ import annotations

import subprocess

import pytest
from fixtures.librealsense_examples import EXAMPLES
from fixtures.realsense_envs import FIXTURES, interpreter, make_recording

from drivers.camera import rsbag

FRAMES = 4


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """A D435i-like recording: 640x480 Z16 and BGR8 with extrinsics and device info."""
    path = tmp_path_factory.mktemp("examples") / "d435i.bag"
    make_recording(
        "2.57", path, "--frames", str(FRAMES), "--width", "640", "--height", "480",
        "--color-format", "bgr8", "--device-info", "--baseline-m", "0.015",
    )  # fmt: skip
    return path


def with_pyrealsense2(example, path, frames):
    script = FIXTURES / "librealsense_examples.py"
    result = subprocess.run(
        [str(interpreter("2.57")), str(script), example, str(path), str(frames)],
        capture_output=True, text=True, timeout=120, cwd=FIXTURES, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout.strip().splitlines()


def test_read_bag_example(bag):
    """Depth only, colorized, twice round the file (the example's default: repeat playback).

    The example plays in real time, where pyrealsense2 drops a frame when the reader
    falls behind (seen under load, going round the file): each frame pyrealsense2
    prints must print the same with rsbag, and rsbag prints every frame, in turn.
    """
    theirs = with_pyrealsense2("read_bag", bag, 2 * FRAMES)
    ours = EXAMPLES["read_bag"](rsbag, str(bag), 2 * FRAMES)
    numbers = [int(line.split()[1]) for line in ours]
    assert numbers == [100 + i % FRAMES for i in range(2 * FRAMES)]  # make_recordings numbers from 100
    mine = dict(zip(numbers, ours, strict=True))
    assert len(mine) == FRAMES and len(set(ours)) == FRAMES  # the same line each time round
    for line in theirs:
        assert line == mine[int(line.split()[1])]
    assert len(set(theirs)) >= FRAMES - 1


def test_align_depth2color_example(bag):
    """Depth aligned to colour, far background greyed.

    The example plays in real time, going round the file. pyrealsense2's syncer may drop
    a set or pair a depth frame with another number's colour frame; under load it did so
    for most sets of a run (2 of 12 sets well paired), and then its aligned depth is not
    that frame number's either. So both play three times round; every (depth, colour)
    pair of one number that both print must print the same, and rsbag prints every such
    pair, the same each time round.
    """
    count = 3 * FRAMES
    theirs = with_pyrealsense2("align", bag, count)
    ours = EXAMPLES["align"](rsbag, str(bag), count)
    assert ours[:2] == theirs[:2] == ["product line D400", "Depth Scale is: 9.999999747378752e-05"]

    def by_pair(lines):
        return {tuple(line.split()[1:4:2]): line for line in lines[2:]}

    mine, want = by_pair(ours), by_pair(theirs)
    assert sorted(mine) == [(str(n), str(n)) for n in range(100, 100 + FRAMES)]  # one number a pair
    assert len(set(ours[2:])) == FRAMES  # the same line each time round
    assert len(theirs) == len(ours) == count + 2
    common = set(mine) & set(want)
    assert common, theirs  # pyrealsense2 paired at least one set well
    for pair in common:
        assert mine[pair] == want[pair]
