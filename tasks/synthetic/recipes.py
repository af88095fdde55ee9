"""What goes in each room type: builders by name and the placement recipes.

A recipe entry is ``(builder, mode, (min, max) count, probability)``. Modes: ``wall`` (back
against a wall), ``corner``, ``beside:<builder>`` (same wall, next to it), ``front:<builder>``
(free-standing in front of it), ``free`` (anywhere, following the walls or, with probability
``rotated_furniture``, any yaw), ``mount`` (on a wall plane), ``above:<b1>|<b2>`` (on the wall of
one of those, above it).
"""

from __future__ import annotations

from tasks.synthetic import fixtures as fx
from tasks.synthetic import furniture as fu
from tasks.synthetic import props as pr

BUILDERS = {
    "bed": lambda rng, h: fu.bed(rng),
    "night_stand": lambda rng, h: fu.night_stand(rng),
    "dresser": lambda rng, h: fu.dresser(rng),
    "cabinet": lambda rng, h: fu.cabinet(rng),
    "bookshelf": lambda rng, h: fu.bookshelf(rng),
    "desk_set": lambda rng, h: fu.desk_set(rng),
    "desk": lambda rng, h: fu.desk(rng),
    "dining_set": lambda rng, h: fu.dining_set(rng),
    "table": lambda rng, h: fu.table(rng, "dining"),
    "coffee_table": lambda rng, h: fu.table(rng, "coffee"),
    "side_table": lambda rng, h: fu.table(rng, "side"),
    "chair": lambda rng, h: fu.chair(rng),
    "sofa": lambda rng, h: fu.sofa(rng),
    "other": lambda rng, h: fu.other_furniture(rng),
    "counter": lambda rng, h: fx.counter(rng),
    "refrigerator": lambda rng, h: fx.refrigerator(rng),
    "toilet": lambda rng, h: fx.toilet(rng),
    "bathtub": lambda rng, h: fx.bathtub(rng),
    "pedestal_sink": lambda rng, h: fx.pedestal_sink(rng),
    "picture": lambda rng, h: pr.picture(rng, "picture"),
    "whiteboard": lambda rng, h: pr.picture(rng, "whiteboard"),
    "mirror": lambda rng, h: pr.picture(rng, "mirror"),
    "wall_tv": lambda rng, h: pr.wall_tv(rng),
    "wall_shelf": lambda rng, h: pr.wall_shelf(rng),
    "towel": lambda rng, h: pr.towel(rng),
    "upper_cabinet": lambda rng, h: pr.upper_cabinet(rng, h),
}

RECIPES = {
    "bedroom": [
        ("bed", "wall", (1, 1), 1.0), ("night_stand", "beside:bed", (1, 2), 0.8), ("cabinet", "corner", (1, 1), 0.5),
        ("dresser", "wall", (1, 1), 0.5), ("desk_set", "wall", (1, 1), 0.5), ("bookshelf", "wall", (1, 1), 0.4),
        ("chair", "free", (1, 1), 0.3), ("other", "free", (1, 1), 0.3), ("sofa", "wall", (1, 1), 0.15),
        ("floor_clutter", "free", (0, 3), 1.0), ("picture", "mount", (1, 3), 0.9), ("wall_shelf", "mount", (1, 1), 0.3),
        ("wall_tv", "mount", (1, 1), 0.15), ("mirror", "mount", (1, 1), 0.2),
    ],
    "living": [
        ("sofa", "wall", (1, 1), 1.0), ("coffee_table", "front:sofa", (1, 1), 0.8), ("sofa", "wall", (1, 1), 0.3),
        ("chair", "free", (1, 2), 0.6), ("cabinet", "wall", (1, 1), 0.6), ("bookshelf", "wall", (1, 2), 0.5),
        ("dining_set", "free", (1, 1), 0.3), ("side_table", "beside:sofa", (1, 1), 0.4), ("other", "free", (1, 1), 0.4),
        ("desk_set", "wall", (1, 1), 0.2), ("floor_clutter", "free", (0, 3), 1.0), ("picture", "mount", (1, 4), 0.95),
        ("wall_tv", "mount", (1, 1), 0.3), ("wall_shelf", "mount", (1, 1), 0.3),
    ],
    "office": [
        ("desk_set", "wall", (1, 3), 1.0), ("desk_set", "free", (1, 1), 0.3), ("bookshelf", "wall", (1, 2), 0.7),
        ("cabinet", "wall", (1, 2), 0.7), ("dining_set", "free", (1, 1), 0.3), ("chair", "free", (1, 2), 0.4),
        ("table", "free", (1, 1), 0.2), ("sofa", "wall", (1, 1), 0.15), ("other", "free", (1, 1), 0.2),
        ("floor_clutter", "free", (1, 4), 1.0), ("whiteboard", "mount", (1, 1), 0.6), ("picture", "mount", (0, 2), 0.7),
        ("wall_shelf", "mount", (1, 2), 0.3),
    ],
    "kitchen": [
        ("counter", "wall", (1, 1), 1.0), ("counter", "beside:counter", (1, 2), 0.7), ("refrigerator", "beside:counter", (1, 1), 0.8),
        ("upper_cabinet", "above:counter", (1, 3), 0.8), ("dining_set", "free", (1, 1), 0.7), ("cabinet", "wall", (1, 1), 0.4),
        ("other", "free", (1, 2), 0.4), ("table", "free", (1, 1), 0.2), ("bookshelf", "wall", (1, 1), 0.15),
        ("floor_clutter", "free", (0, 2), 1.0), ("picture", "mount", (0, 2), 0.6), ("wall_shelf", "mount", (1, 1), 0.3),
    ],
    "bathroom": [
        ("bathtub", "corner", (1, 1), 0.85), ("toilet", "wall", (1, 1), 1.0), ("counter", "wall", (1, 1), 0.55),
        ("pedestal_sink", "wall", (1, 1), 0.6), ("mirror", "above:counter|pedestal_sink", (1, 1), 0.8),
        ("cabinet", "wall", (1, 1), 0.5), ("towel", "mount", (1, 2), 0.9), ("other", "free", (1, 1), 0.2),
        ("floor_clutter", "free", (0, 2), 0.8), ("picture", "mount", (0, 1), 0.4), ("wall_shelf", "mount", (1, 1), 0.3),
    ],
}  # fmt: skip

FLOOR_CLUTTER = {  # what lies about on the floor, by room type
    "bedroom": ("bag", "box", "bin", "floor lamp", "plant", "clothes"),
    "living": ("plant", "floor lamp", "box", "bin", "bag"),
    "office": ("box", "bin", "plant", "bag", "box"),
    "kitchen": ("bin", "box", "plant", "bag"),
    "bathroom": ("bin", "small box", "bin"),
}

ROOM_SIZES = {  # (width range, depth range) metres
    "bedroom": ((3.0, 5.0), (3.0, 4.5)),
    "living": ((4.0, 7.0), (3.5, 6.0)),
    "office": ((3.5, 7.0), (3.0, 6.0)),
    "kitchen": ((3.0, 5.5), (3.0, 5.0)),
    "bathroom": ((2.8, 4.0), (2.6, 3.6)),
}
ROOM_TYPE_P = (0.24, 0.22, 0.2, 0.19, 0.15)

WINDOWS = {"bedroom": (1, 2), "living": (1, 3), "office": (1, 3), "kitchen": (1, 2), "bathroom": (1, 1)}
COVERINGS = {  # curtain, blinds, none
    "bedroom": (0.7, 0.15, 0.15), "living": (0.65, 0.15, 0.2), "office": (0.25, 0.45, 0.3),
    "kitchen": (0.35, 0.25, 0.4), "bathroom": (0.25, 0.35, 0.4),
}  # fmt: skip

# What stands on what: the support's template name prefix -> clutter kinds.
ON_TOP = {
    "desk": ("monitor", "laptop", "lamp", "book stack", "bottle", "small box", "small plant"),
    "dining table": ("bottle", "book stack", "small plant", "laptop", "small box"),
    "round table": ("bottle", "small plant", "book stack"),
    "coffee table": ("book stack", "small plant", "bottle", "laptop"),
    "side table": ("lamp", "small plant", "bottle"),
    "counter": ("bottle", "small box", "small plant"),
    "night stand": ("lamp", "book stack", "bottle"),
    "dresser": ("lamp", "small box", "small plant", "book stack", "tv"),
    "tv stand": ("tv", "small plant", "small box"),
    "low cabinet": ("lamp", "small box", "small plant", "book stack", "tv"),
    "file cabinet": ("small box", "small plant", "book stack"),
    "wardrobe": ("small box",),
    "bookshelf": ("small box", "small plant"),
    "refrigerator": ("small box",),
    "shelves": ("book stack", "small plant", "small box", "bottle"),
    "bed": ("clothes",),
    "sofa": ("clothes",),
    "armchair": ("clothes",),
    "ottoman": ("small box", "book stack", "clothes"),
    "bench": ("small box", "clothes"),
}
