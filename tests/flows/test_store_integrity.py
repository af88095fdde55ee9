"""Corrupt artifacts are found, named and repaired: a CRC-32C on every chunk, a cached artifact
with a damaged chunk recomputed with a warning naming it, a damaged input named when a step reads
it, and ``semrecon store verify`` finding truncated and swapped chunks against the stored digests."""

import glob
import logging
import os
import shutil

import numpy as np
import pytest
import zarr
from zarr.codecs import Crc32cCodec

from flows import store as store_mod
from flows.cli import main as cli_main
from flows.reconstruct import reconstruct
from flows.pipeline import GEOMETRY
from flows.steps import SceneContext, run_step
from flows.store import ArtifactStore
from flows.store_integrity import CorruptArtifactError, damaged_chunks, verify_store


def _chunk(store, ref, array, index="0"):
    """The chunk file of ``array`` whose first index is ``index`` (the other indices 0)."""
    folder = os.path.join(store.path(ref.dataset, ref.scene, ref.step, ref.key), array, "c")
    files = sorted(f for f in glob.glob(os.path.join(folder, index, "**"), recursive=True) if os.path.isfile(f))
    assert files, f"no chunk {index} under {folder}"
    return files[0]


def _truncate(path):
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)


def _frames_artifact(store, n=6):
    rng = np.random.default_rng(0)
    with store.writer("synthetic", "room0000", "frames", "k1") as w:
        w.create("depth", (n, 8, 10), np.float32)
        for i in range(n):
            w.append("depth", i, rng.random((8, 10), dtype=np.float32) + 0.5)
        w.put("valid", np.ones(n, bool))
        w.attrs["num_frames"] = n
    return w.ref


def test_every_array_the_store_writes_ends_with_a_crc32c_codec(tmp_path):
    store = ArtifactStore(str(tmp_path))
    ref = _frames_artifact(store)
    group = store.open(ref)
    for name in ("depth", "valid"):
        codecs = group[name].metadata.codecs
        assert isinstance(codecs[-1], Crc32cCodec), (name, codecs)
    assert damaged_chunks(store, ref) == []


def test_a_truncated_chunk_is_found_without_decompressing_and_named(tmp_path):
    store = ArtifactStore(str(tmp_path))
    ref = _frames_artifact(store)
    _truncate(_chunk(store, ref, "depth", "3"))
    problems = damaged_chunks(store, ref)
    assert len(problems) == 1 and "'depth' chunk c/3/0/0: checksum mismatch" in problems[0]
    with pytest.raises(ValueError, match="checksum"):  # zarr itself refuses it too, rather than decoding garbage
        store.open(ref)["depth"][3]


def test_verify_finds_a_truncated_and_a_swapped_chunk_and_removes_them(tmp_path, capsys):
    store = ArtifactStore(str(tmp_path))
    truncated = _frames_artifact(store)
    with store.writer("synthetic", "room0001", "frames", "k2") as w:  # another scene, for the swap
        w.create("depth", (6, 8, 10), np.float32)
        for i in range(6):
            w.append("depth", i, np.full((8, 10), i + 1.0, np.float32))
    swapped = w.ref
    intact = store.write("synthetic", "room0002", "tsdf", "k3", {"vertices": np.arange(12.0).reshape(4, 3)}, {"n": 4})
    _truncate(_chunk(store, truncated, "depth", "2"))
    # A valid chunk of frame 1 copied over frame 4's: its checksum passes, its content is wrong.
    shutil.copyfile(_chunk(store, swapped, "depth", "1"), _chunk(store, swapped, "depth", "4"))
    assert damaged_chunks(store, swapped) == []

    findings = {f.ref.scene: f for f in verify_store(store)}
    assert findings["room0000"].status == "damaged" and "'depth' chunk c/2/0/0" in findings["room0000"].detail
    assert findings["room0001"].status == "differs" and swapped.digest in findings["room0001"].detail
    assert findings["room0002"].status == "ok"
    assert len(store.list()) == 3  # a report removes nothing

    with pytest.raises(SystemExit) as exit_report:
        cli_main(["store", "verify", f"paths.store={tmp_path}"])
    out = capsys.readouterr().out
    assert exit_report.value.code == 1
    assert f"DAMAGED synthetic/room0000/frames/k1 ({truncated.uri})" in out
    assert f"DIFFERS synthetic/room0001/frames/k2 ({swapped.uri})" in out
    assert "3 artifacts" in out and "1 ok, 1 damaged, 1 differs" in out

    with pytest.raises(SystemExit) as exit_remove:
        cli_main(["store", "verify", f"paths.store={tmp_path}", "--remove"])
    assert exit_remove.value.code == 0 and "2 removed" in capsys.readouterr().out
    assert [r.scene for r in store.list()] == ["room0002"]
    assert not os.path.exists(truncated.uri) and not os.path.exists(swapped.uri)

    with pytest.raises(SystemExit) as exit_clean:
        cli_main(["store", "verify", f"paths.store={tmp_path}", "store.remove=true"])
    assert exit_clean.value.code == 0 and "1 ok, 0 damaged, 0 differs" in capsys.readouterr().out


def test_an_fsspec_store_is_checked_and_verified_too():
    store = ArtifactStore("memory://integrity-test/store")
    ref = _frames_artifact(store)
    chunk = store.path(ref.dataset, ref.scene, ref.step, ref.key) + "/depth/c/2/0/0"
    store.fs.pipe_file(chunk, store.fs.cat_file(chunk)[:-3])
    assert damaged_chunks(store, ref) == [f"array 'depth' chunk c/2/0/0: checksum mismatch ({len(store.fs.cat_file(chunk))} bytes)"]
    assert [f.status for f in verify_store(store, remove=True)] == ["damaged"] and store.list() == []


def test_verify_re_hashes_an_artifact_written_before_checksums_and_row_records(tmp_path, monkeypatch):
    monkeypatch.setattr(store_mod, "CHUNK_CHECKSUMS", False)
    store = ArtifactStore(str(tmp_path))
    ref = _frames_artifact(store)
    group = zarr.open_group(ref.uri, mode="r+")
    del group.attrs["rows"]  # as the store wrote it before the streamed rows were recorded
    assert [f.status for f in verify_store(store)] == ["ok"]
    shutil.copyfile(_chunk(store, ref, "depth", "1"), _chunk(store, ref, "depth", "4"))
    assert [f.status for f in verify_store(store)] == ["unverifiable"]
    _truncate(_chunk(store, ref, "depth", "2"))
    assert [f.status for f in verify_store(store)] == ["damaged"]  # zstd fails: no checksum, still found


def test_an_artifact_written_at_the_earlier_zstd_level_keeps_its_digest_and_verifies(tmp_path, monkeypatch):
    from zarr.codecs import ZstdCodec

    now = _frames_artifact(ArtifactStore(str(tmp_path / "now")))
    monkeypatch.setattr(store_mod, "chunk_compressors", lambda: (ZstdCodec(level=0, checksum=False), Crc32cCodec()))
    store = ArtifactStore(str(tmp_path / "before"))
    before = _frames_artifact(store)  # as the store wrote it before level 1: zstd's default level
    monkeypatch.undo()
    assert store.open(before)["depth"].metadata.codecs[1].level == 0 and before.digest == now.digest
    assert store.lookup(*(before.dataset, before.scene, before.step, before.key)) == before  # still cached
    assert damaged_chunks(store, before) == [] and [f.status for f in verify_store(store)] == ["ok"]
    np.testing.assert_array_equal(store.open(before)["depth"][...], ArtifactStore(str(tmp_path / "now")).open(now)["depth"][...])


@pytest.fixture
def geometry_run(small_cfg, tmp_path):
    cfg = small_cfg("runner.orchestrator=none", "runner.report=false", "segmenter=none")
    first = reconstruct(cfg, str(tmp_path / "first"))
    return cfg, ArtifactStore(cfg.paths.store), first


def test_a_truncated_chunk_of_a_cached_tsdf_is_recomputed_with_a_warning_naming_it(geometry_run, tmp_path, caplog):
    cfg, store, first = geometry_run
    tsdf = first.outcomes["tsdf"].ref
    vertices = store.open(tsdf)["vertices"][:]
    _truncate(_chunk(store, tsdf, "vertices"))

    with caplog.at_level(logging.WARNING, logger="semrecon"):
        second = reconstruct(cfg, str(tmp_path / "second"))
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    named = [m for m in warnings if f"synthetic/room0000/tsdf/{tsdf.key} ({tsdf.uri}) is damaged" in m]
    assert named and "'vertices' chunk c/0/0: checksum mismatch" in named[0] and "recomputing" in named[0], warnings

    cached = {k: o.cached for k, o in second.outcomes.items()}
    assert cached["frames"] and cached["poses"] and not cached["tsdf"], cached
    again = second.outcomes["tsdf"].ref
    assert again.key == tsdf.key  # same config, same inputs: the same artifact, repaired in place
    assert damaged_chunks(store, again) == []
    got = store.open(again)["vertices"][:]
    assert got.shape == vertices.shape  # Open3D's hash map may reorder the vertices: compared sorted
    np.testing.assert_allclose(got[np.lexsort(got.T)], vertices[np.lexsort(vertices.T)], atol=1e-6)
    assert {f.status for f in verify_store(store)} == {"ok"}
    assert abs(second.metrics["recon_accuracy_m"] - first.metrics["recon_accuracy_m"]) < 1e-4 * first.metrics["recon_accuracy_m"]


def test_an_input_damaged_after_its_check_is_named_and_marked_incomplete(geometry_run, tmp_path):
    cfg, store, first = geometry_run
    frames, poses = first.outcomes["frames"].ref, first.outcomes["poses"].ref
    _truncate(_chunk(store, frames, "depth", "5"))
    shutil.rmtree(store.path(*(first.outcomes["tsdf"].ref.__dict__[k] for k in ("dataset", "scene", "step", "key"))))
    ctx = SceneContext(store, "synthetic", "room0000", cfg, progress=False)

    with pytest.raises(CorruptArtifactError, match=f"synthetic/room0000/frames/{frames.key} .* is damaged: array 'depth' chunk c/5/0/0") as e:
        run_step(GEOMETRY.steps[2], ctx, {"frames": frames, "poses": poses})  # the tsdf step reads every depth
    assert "rerun to recompute it" in str(e.value)
    assert store.lookup(frames.dataset, frames.scene, frames.step, frames.key) is None  # no longer trusted
    assert "checksum" in zarr.open_group(frames.uri, mode="r").attrs["damaged"]

    third = reconstruct(cfg, str(tmp_path / "third"))  # the rerun repairs it
    assert not third.outcomes["frames"].cached and third.outcomes["frames"].ref.digest == frames.digest
    assert {f.status for f in verify_store(store)} == {"ok"}
