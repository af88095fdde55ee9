"""The artifact store: cache keys, the completion protocol, listing, and fsspec roots."""

import os
import re

import numpy as np
import pytest

from flows.store import ArtifactStore, cache_key


def test_cache_key_depends_on_step_version_config_and_upstream_only():
    base = cache_key("tsdf", "1", {"tsdf": {"voxel_size": 0.02}}, {"frames": "abc", "poses": "def"})
    assert base == cache_key("tsdf", "1", {"tsdf": {"voxel_size": 0.02}}, {"poses": "def", "frames": "abc"})
    assert base != cache_key("tsdf", "2", {"tsdf": {"voxel_size": 0.02}}, {"frames": "abc", "poses": "def"})
    assert base != cache_key("tsdf", "1", {"tsdf": {"voxel_size": 0.04}}, {"frames": "abc", "poses": "def"})
    assert base != cache_key("tsdf", "1", {"tsdf": {"voxel_size": 0.02}}, {"frames": "abc", "poses": "xyz"})
    assert base != cache_key("mesh", "1", {"tsdf": {"voxel_size": 0.02}}, {"frames": "abc", "poses": "def"})


def test_config_key_order_does_not_change_the_key():
    assert cache_key("s", "1", {"a": 1, "b": 2}, {}) == cache_key("s", "1", {"b": 2, "a": 1}, {})


def test_written_artifact_reads_back_with_its_arrays_attrs_and_digest(tmp_path):
    store = ArtifactStore(str(tmp_path))
    ref = store.write("synthetic", "room0000", "poses", "k1", {"poses": np.eye(4)[None]}, {"fps": 30.0})
    assert ref.uri == os.path.join(str(tmp_path), "synthetic/room0000/poses/k1.zarr")
    g = store.open(ref)
    np.testing.assert_array_equal(g["poses"][:], np.eye(4)[None])
    assert g.attrs["fps"] == 30.0 and g.attrs["complete"] is True
    assert store.lookup("synthetic", "room0000", "poses", "k1") == ref


def test_digest_is_the_content_not_the_key(tmp_path):
    store = ArtifactStore(str(tmp_path))
    a = store.write("d", "s", "step", "k1", {"x": np.arange(5)}, {"n": 1})
    b = store.write("d", "s", "step", "k2", {"x": np.arange(5)}, {"n": 1})
    c = store.write("d", "s", "step", "k3", {"x": np.arange(6)}, {"n": 1})
    d = store.write("d", "s", "step", "k4", {"x": np.arange(5)}, {"n": 2})
    assert a.digest == b.digest
    assert len({a.digest, c.digest, d.digest}) == 3


def test_streamed_rows_equal_whole_array(tmp_path):
    store = ArtifactStore(str(tmp_path))
    frames = np.random.default_rng(0).integers(0, 255, (3, 4, 5, 3), dtype=np.uint8)
    with store.writer("d", "s", "frames", "k") as w:
        w.create("color", frames.shape, np.uint8)
        for i, f in enumerate(frames):
            w.append("color", i, f)
    np.testing.assert_array_equal(store.open(w.ref)["color"][:], frames)


def test_a_writer_that_fails_leaves_nothing_that_counts_as_done(tmp_path):
    store = ArtifactStore(str(tmp_path))
    with pytest.raises(RuntimeError):
        with store.writer("d", "s", "step", "k") as w:
            w.put("x", np.arange(3))
            raise RuntimeError("killed mid-step")
    assert store.lookup("d", "s", "step", "k") is None
    assert store.list() == []
    assert not any(p.name.startswith("k.zarr") for p in (tmp_path / "d/s/step").glob("*"))


def test_a_crashed_writers_leftover_is_ignored_then_replaced(tmp_path):
    store = ArtifactStore(str(tmp_path))
    # What SIGKILL leaves: an incomplete group under the final name and a temporary folder.
    leftover = tmp_path / "d/s/step/k.zarr"
    leftover.mkdir(parents=True)
    (leftover / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group", "attributes": {"complete": false}}')
    (tmp_path / "d/s/step/k.zarr.partial-123-abcd").mkdir()
    assert store.lookup("d", "s", "step", "k") is None
    ref = store.write("d", "s", "step", "k", {"x": np.arange(3)}, {})
    assert store.lookup("d", "s", "step", "k") == ref
    assert sorted(store.remove_leftovers()) == [str(tmp_path / "d/s/step/k.zarr.partial-123-abcd")]


def test_list_filters_by_dataset_scene_and_step(tmp_path):
    store = ArtifactStore(str(tmp_path))
    store.write("synthetic", "room0000", "poses", "a", {"x": np.zeros(1)}, {})
    store.write("synthetic", "room0001", "poses", "b", {"x": np.zeros(1)}, {})
    store.write("synthetic", "room0001", "tsdf", "c", {"x": np.zeros(1)}, {})
    assert [r.key for r in store.list(step="poses")] == ["a", "b"]
    assert [r.key for r in store.list(scene="room0001")] == ["b", "c"]


def test_an_fsspec_url_works_as_root():
    store = ArtifactStore("memory://semrecon-test-store")
    ref = store.write("d", "s", "step", "k", {"x": np.arange(4)}, {"a": 1})
    assert ref.uri.startswith("memory://")
    np.testing.assert_array_equal(store.open(ref)["x"][:], np.arange(4))
    assert store.list() == [ref]


def test_a_new_writer_removes_temporaries_of_dead_writers_but_not_of_live_ones(tmp_path):
    import subprocess

    from flows.store_files import HOST as _HOST

    dead = subprocess.Popen(["true"])
    dead.wait()
    folder = tmp_path / "d/s/step"
    folder.mkdir(parents=True)
    (folder / f"k.zarr.partial-{_HOST}-{dead.pid}-aaaa").mkdir()
    (folder / f"k.zarr.partial-{_HOST}-{os.getpid()}-bbbb").mkdir()  # this process: alive
    ArtifactStore(str(tmp_path)).write("d", "s", "step", "k", {"x": np.arange(2)}, {})
    assert sorted(p.name for p in folder.iterdir()) == ["k.zarr", f"k.zarr.partial-{_HOST}-{os.getpid()}-bbbb"]


def test_timings_are_stored_but_not_part_of_the_digest(tmp_path):
    store = ArtifactStore(str(tmp_path))
    refs = []
    for key, seconds in (("a", 1.0), ("b", 2.0)):
        with store.writer("d", "s", "step", key) as w:
            w.put("x", np.arange(3))
            w.timings["compute_seconds"] = seconds
        refs.append(w.ref)
    assert refs[0].digest == refs[1].digest
    assert store.open(refs[1]).attrs["timings"] == {"compute_seconds": 2.0}


ESCAPES = ["../../../escape", "..", ".", "", "/tmp/abs", "a/../../b", "a//b", "a\\..\\b", ".hidden", "x*", "s3://b/x"]


@pytest.mark.parametrize("root", ["local", "memory"])
@pytest.mark.parametrize("scene", ESCAPES)
def test_a_scene_name_that_could_leave_the_store_is_refused_naming_it(tmp_path, root, scene):
    url = str(tmp_path / "x" / "store") if root == "local" else f"memory://escape-{root}/x/store"
    store = ArtifactStore(url)
    with pytest.raises(ValueError, match=re.escape(repr(scene))):
        store.write("synthetic", scene, "frames", "k", {"x": np.arange(2)}, {})
    with pytest.raises(ValueError, match=re.escape(repr(scene))):
        store.lookup("synthetic", scene, "frames", "k")
    if root == "local":
        assert not (tmp_path / "escape").exists() and not (tmp_path / "x" / "store").exists()
    else:
        assert store.fs.find(f"/escape-{root}") == []


@pytest.mark.parametrize("field", ["dataset", "step", "key"])
def test_dataset_step_and_key_names_are_single_components_too(tmp_path, field):
    names = {"dataset": "d", "scene": "s", "step": "frames", "key": "k"}
    names[field] = "../up"
    with pytest.raises(ValueError, match=rf"{field} name '\.\./up'"):
        ArtifactStore(str(tmp_path / "store")).write(**names, arrays={"x": np.zeros(1)}, attrs={})
    assert list(tmp_path.iterdir()) == []


def test_a_path_outside_the_root_is_refused_even_if_a_name_got_through(tmp_path, monkeypatch):
    import flows.store

    monkeypatch.setattr(flows.store, "scene_folder", lambda scene: scene)  # a name check gone wrong
    store = ArtifactStore(str(tmp_path / "store"))
    with pytest.raises(ValueError, match="outside the store"):
        store.write("d", "../../escape", "frames", "k", {"x": np.zeros(1)}, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    remote = ArtifactStore("memory://inside-check/store")
    with pytest.raises(ValueError, match="outside the store"):
        remote.lookup("d", "../../escape", "frames", "k")


def test_a_seven_scenes_scene_with_a_folder_is_one_store_folder_and_listed(tmp_path):
    store = ArtifactStore(str(tmp_path))
    ref = store.write("sevenscenes", "chess/seq-01", "frames", "k", {"x": np.zeros(1)}, {})
    assert ref.uri == str(tmp_path / "sevenscenes" / "chess+seq-01" / "frames" / "k.zarr")
    assert store.list() == [ref] == store.list(scene="chess/seq-01")
    assert ref.scene == "chess/seq-01"


@pytest.mark.parametrize("root", ["local", "memory"])
def test_a_full_disk_names_the_store_and_says_a_rerun_resumes(tmp_path, monkeypatch, root):
    import errno

    from zarr.storage import FsspecStore, LocalStore

    url = str(tmp_path / "store") if root == "local" else "memory://full-disk/store"
    store = ArtifactStore(url)
    done = store.write("d", "s", "frames", "k0", {"x": np.arange(3)}, {})
    cls = LocalStore if root == "local" else FsspecStore
    real_set = cls.set

    async def full(self, key, value):
        if key.startswith("x/c"):  # the first chunk of the array: the disk fills mid-artifact
            raise OSError(errno.ENOSPC, "No space left on device")
        return await real_set(self, key, value)

    monkeypatch.setattr(cls, "set", full)
    with pytest.raises(OSError, match=r"no space left on the device of the store .*store.*rerun .* resumes") as e:
        store.write("d", "s", "poses", "k1", {"x": np.arange(4)}, {})
    assert e.value.errno == errno.ENOSPC and url in str(e.value)
    assert store.lookup("d", "s", "poses", "k1") is None and store.lookup("d", "s", "frames", "k0") == done
    if root == "local":
        assert list((tmp_path / "store" / "d" / "s" / "poses").iterdir()) == []  # no partial left
    monkeypatch.setattr(cls, "set", real_set)  # space freed: the rerun writes it
    assert store.write("d", "s", "poses", "k1", {"x": np.arange(4)}, {}) == store.lookup("d", "s", "poses", "k1")


@pytest.mark.parametrize("dataset", ["synthetic", "redwood"])
def test_a_run_whose_scene_would_escape_the_store_is_refused_before_writing_anything(tmp_path, dataset):
    """``semrecon run +dataset.scene=../../../escape paths.store=scratch/x/store`` used to write all
    its step folders to ``scratch/escape/``."""
    from flows.config import compose
    from flows.reconstruct import reconstruct
    from tests.flows.conftest import SMALL

    (tmp_path / "scratch" / "escape" / "depth").mkdir(parents=True)  # a redwood-like folder there
    before = sorted((tmp_path / "scratch").rglob("*"))
    chosen = SMALL if dataset == "synthetic" else ["dataset=redwood", f"dataset.root={tmp_path / 'scratch' / 'x'}",
                                                   "runner.progress=false"]
    scene = "+dataset.scene" if dataset == "synthetic" else "dataset.scene"
    cfg = compose([*chosen, f"{scene}=../../../escape", f"paths.store={tmp_path / 'scratch' / 'x' / 'store'}",
                   f"paths.outputs={tmp_path / 'outputs'}"])
    with pytest.raises(ValueError, match=re.escape("'../../../escape'")):
        reconstruct(cfg, str(tmp_path / "out"))
    assert sorted((tmp_path / "scratch").rglob("*")) == before  # no step folder, no store
