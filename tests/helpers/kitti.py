"""The optional real KITTI snippets: where they are, or a skip that says how
to get them."""

from __future__ import annotations

import os
from pathlib import Path

#: The environment variable naming the folder of the real KITTI snippets.
KITTI_DIR_VARIABLE = "GTSAM_ROTFIT_KITTI_DIR"
KITTI_HOWTO = (
    f"set {KITTI_DIR_VARIABLE} to a folder holding KITTI_sequence_1/ and KITTI_sequence_2/ (each image_l/ "
    "image_r/ calib.txt poses.txt: the KITTI snippets of github.com/niconielsen32/VisualSLAM, CC BY-NC-SA, "
    "not in this repository)"
)


def kitti_sequence(name: str) -> Path:
    """The folder of the real KITTI snippet ``name`` (``KITTI_sequence_1``...);
    skips the test, saying how to get the data, where it is absent."""
    import pytest

    root = os.environ.get(KITTI_DIR_VARIABLE)
    if not root:
        pytest.skip(f"no real KITTI data: {KITTI_HOWTO}")
    path = Path(root) / name
    if not path.is_dir():
        pytest.skip(f"{path} is not a folder: {KITTI_HOWTO}")
    return path
