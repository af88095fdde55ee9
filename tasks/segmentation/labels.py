"""The one label space of semrecon: NYU40 ids, the 20 ScanNet benchmark classes, the palette.

0 is "unlabelled" everywhere. The ScanNet benchmark scores the 20 ids in ``SCANNET20_IDS``;
ground truth with any other id is ignored, predictions of any other id count as errors.
"""

from __future__ import annotations

import numpy as np

NYU40_NAMES = (
    "unlabeled", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow",
    "mirror", "floor mat", "clothes", "ceiling", "books", "refridgerator", "television", "paper",
    "towel", "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink",
    "lamp", "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)  # fmt: skip

NYU40_ID = {name: i for i, name in enumerate(NYU40_NAMES)}

# The ScanNet benchmark's 20 classes (NYU40 ids), in its order.
SCANNET20_IDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
# Short names as in the paper's Table II header, same order as SCANNET20_IDS.
SCANNET20_SHORT = (
    "wall", "floor", "cab", "bed", "chair", "sofa", "table", "door", "window", "bkshf", "pic",
    "cntr", "desk", "curt", "fridge", "shower", "toilet", "sink", "bath", "other",
)  # fmt: skip

# ScanNet's create_color_palette() (util.py of the ScanNet repository), indexed by NYU40 id.
NYU40_PALETTE = np.array(
    [
        (0, 0, 0), (174, 199, 232), (152, 223, 138), (31, 119, 180), (255, 187, 120),
        (188, 189, 34), (140, 86, 75), (255, 152, 150), (214, 39, 40), (197, 176, 213),
        (148, 103, 189), (196, 156, 148), (23, 190, 207), (178, 76, 76), (247, 182, 210),
        (66, 188, 102), (219, 219, 141), (140, 57, 197), (202, 185, 52), (51, 176, 203),
        (200, 54, 131), (92, 193, 61), (78, 71, 183), (172, 114, 82), (255, 127, 14),
        (91, 163, 138), (153, 98, 156), (140, 153, 101), (158, 218, 229), (100, 125, 154),
        (178, 127, 135), (120, 185, 128), (146, 111, 194), (44, 160, 44), (112, 128, 144),
        (96, 207, 209), (227, 119, 194), (213, 92, 176), (94, 106, 211), (82, 84, 163),
        (100, 85, 144),
    ],
    dtype=np.uint8,
)  # fmt: skip


def colorize(labels: np.ndarray) -> np.ndarray:
    """RGB uint8 colours of NYU40 ids in the ScanNet palette (ids > 40 are black)."""
    labels = np.asarray(labels)
    safe = np.where((labels >= 0) & (labels < len(NYU40_PALETTE)), labels, 0)
    return NYU40_PALETTE[safe]


def to_scannet20(labels: np.ndarray) -> np.ndarray:
    """NYU40 ids with every id outside the 20 benchmark classes set to 0 (ignored)."""
    labels = np.asarray(labels)
    return np.where(np.isin(labels, SCANNET20_IDS), labels, 0).astype(labels.dtype)
