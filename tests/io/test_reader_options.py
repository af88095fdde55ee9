"""Options every reader shares, checked the same way by all: ``dataset.scene`` must stay under
``dataset.root``, and ``dataset.intrinsics`` values are named when they are not a camera's."""

import pytest

from tasks.io import READERS, open_sequence


@pytest.mark.parametrize("dataset", sorted(READERS))
@pytest.mark.parametrize("scene", ["../escape", "a/../../escape", "/etc", "./x", "a//b"])
def test_a_scene_that_leaves_the_dataset_root_is_refused_naming_dataset_scene(tmp_path, dataset, scene):
    (tmp_path / "escape" / "depth").mkdir(parents=True)  # a folder there, as a redwood scene would be
    (tmp_path / "root").mkdir()
    with pytest.raises(ValueError, match=rf"{dataset}: dataset\.scene='{scene}' must name a folder under dataset\.root"):
        open_sequence(dataset, str(tmp_path / "root"), scene)


@pytest.mark.parametrize("dataset", sorted(READERS))
@pytest.mark.parametrize("intrinsics, option", [
    ({"fx": 0}, "dataset.intrinsics.fx"),
    ({"fy": -5.0}, "dataset.intrinsics.fy"),
    ({"cx": "centre"}, "dataset.intrinsics.cx"),
    ({"cy": float("nan")}, "dataset.intrinsics.cy"),
    ({"depth": {"fx": 0.0}}, "dataset.intrinsics.depth.fx"),
    ({"color": {"fy": True}}, "dataset.intrinsics.color.fy"),
])
def test_an_intrinsics_value_that_is_not_a_camera_names_its_option(tmp_path, dataset, intrinsics, option):
    with pytest.raises(ValueError, match=rf"{dataset}: {option.replace('.', '[.]')} must be a"):
        open_sequence(dataset, str(tmp_path), None, intrinsics=intrinsics)
