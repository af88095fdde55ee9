"""The network's inference steps in the flow (flows/network_steps.py): artifacts, outputs, scores,
what a change recomputes, the 3D-only checkpoint. Runs the SMALL scene once and reuses its store."""

import numpy as np
import pytest
import torch

from flows.config import compose
from flows.reconstruct import reconstruct, summary_lines
from flows.store import ArtifactStore
from tasks.segmentation.label_fusion import read_labels_txt
from tasks.nn.checkpoints import save_checkpoint
from tasks.nn.network_config import network_config
from tasks.nn.sp_block import SemanticReconNet
from tests.flows.conftest import SMALL

GEOMETRY_AND_SEMANTIC = ("frames", "poses", "tsdf", "score", "segment", "masks", "mask_score", "labels", "mask_agreement")
NETWORK_2D = ("net_inputs", "pyramid", "projection", "dot", "decode", "net_score")


def random_checkpoint(path, preset: str, seed: int = 0):
    torch.manual_seed(seed)
    return str(save_checkpoint(path, SemanticReconNet(network_config(preset)), preset, {"seed": seed}))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A store with one run of the SMALL scene and a random tiny network."""
    root = tmp_path_factory.mktemp("network_flow")
    ckpt = random_checkpoint(root / "tiny.pt", "tiny")

    def cfg(*overrides, checkpoint=ckpt):
        return compose([*SMALL, f"paths.store={root / 'store'}", f"paths.outputs={root / 'outputs'}",
                        "runner.orchestrator=none", "keyframes=every_n", "keyframes.every_n=4",  # 4 keyframes: masks differ
                        f"network.checkpoint={checkpoint}", *overrides])

    first = reconstruct(cfg(), str(root / "run"))
    return {"root": root, "cfg": cfg, "first": first, "checkpoint": ckpt}


def computed(metrics) -> set:
    return {k for k, v in metrics["steps"].items() if not v["cached"]}


def test_network_steps_run_after_the_semantic_steps_and_store_their_stages(scene):
    m = scene["first"].metrics
    assert list(m["steps"]) == [*GEOMETRY_AND_SEMANTIC, *NETWORK_2D]
    store = ArtifactStore(scene["cfg"]().paths.store)
    art = {k: store.open(o.ref) for k, o in scene["first"].outcomes.items()}
    ni, dec = art["net_inputs"], art["decode"]
    n = ni["coords"].shape[0]
    assert ni["feats"].shape == (n, 3) and ni["point_to_voxel"].shape == (m["mesh_vertices"],)
    assert m["num_keyframes"] == 4 and ni["view_labels"].shape == (4, 48, 64)  # tiny's image size
    for lvl in (4, 3, 2, 1):  # encoder level l holds pyramid level L(5 - l)
        assert art["pyramid"][f"features_l{lvl}"].shape[0] == ni["view_labels"].shape[0]
        rows = art["projection"][f"rows_l{lvl}"][:]
        assert art["projection"][f"feats_l{lvl}"].shape[0] == len(rows)
        assert art["dot"][f"pooled_l{lvl}"].shape[0] > rows.max(initial=-1)
    assert sum(art["projection"].attrs["pairs"].values()) > 0  # some voxels are seen
    assert dec["logits"].shape == (n, 20)
    assert set(np.unique(dec["vertex_labels"][:])) <= {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28,
                                                         33, 34, 36, 39}  # fmt: skip
    assert art["net_score"]["gt_confusion"].shape == (20, 21)


def test_the_networks_labels_are_the_final_output_and_label_fusions_the_baseline(scene):
    m, out = scene["first"].metrics, scene["root"] / "run"
    outcomes = scene["first"].outcomes
    store = ArtifactStore(scene["cfg"]().paths.store)
    network = store.open(outcomes["decode"].ref)["vertex_labels"][:]
    fusion = store.open(outcomes["labels"].ref)["vertex_labels"][:]
    np.testing.assert_array_equal(read_labels_txt(out / "labels.txt"), network)
    np.testing.assert_array_equal(read_labels_txt(out / "labels_labelfusion.txt"), fusion)
    for name in ("semantic_mesh.ply", "semantic_mesh_labelfusion.ply", "instances.json"):
        assert (out / name).stat().st_size > 0, name
    for key in ("miou", "macc", "miou_all", "macc_all", "miou_reconstructed", "macc_reconstructed", "labelfusion_miou"):
        assert 0 <= m[key] <= 1, key
    assert "network" not in m["skipped_steps"]
    assert any('"miou"' in line and '"labelfusion_miou"' in line for line in summary_lines(m, str(out)))


def test_changing_the_views_source_recomputes_only_the_network_steps(scene):
    for source in ("raw", "oracle"):
        m = reconstruct(scene["cfg"](f"network.masks={source}"), str(scene["root"] / source)).metrics
        assert computed(m) == set(NETWORK_2D), source
        assert 0 <= m["miou"] <= 1


def test_coverage_views_see_the_most_voxels(scene):
    """network.view_selection=coverage: with one view, the keyframe that sees the most voxels
    (label fusion's depth-tested visibility), at least as many as the spread choice; only the
    network steps rerun."""
    from flows.artifacts import read_camera
    from tasks.segmentation.label_fusion import FusionParams, visible_pixels

    store = ArtifactStore(scene["cfg"]().paths.store)
    chosen = {}
    for mode in ("spread", "coverage"):
        run = reconstruct(scene["cfg"]("network.num_views=1", f"network.view_selection={mode}"), str(scene["root"] / mode))
        assert computed(run.metrics) <= set(NETWORK_2D), mode
        chosen[mode] = store.open(run.outcomes["net_inputs"].ref)["view_frames"][:]
    art = {k: store.open(run.outcomes[k].ref) for k in ("frames", "poses", "tsdf", "segment", "net_inputs")}
    fr, poses, vertices = art["frames"], art["poses"]["poses"][:], art["tsdf"]["vertices"][:]
    point_to_voxel = art["net_inputs"]["point_to_voxel"][:]

    def voxels_seen(frame):
        vid = visible_pixels(vertices, fr["depth"][int(frame)], poses[int(frame)], read_camera(fr), FusionParams())[0]
        return len(np.unique(point_to_voxel[vid]))

    best = max(voxels_seen(k) for k in art["segment"]["keyframes"][:])
    assert chosen["coverage"].shape == chosen["spread"].shape == (1,)
    assert voxels_seen(chosen["coverage"][0]) == best >= voxels_seen(chosen["spread"][0])


def test_the_classes_the_views_show_bound_the_labels(scene):
    """network.classes=views: each voxel takes its best class among those the views' masks show;
    the logits are the network's own, and only decode and its score rerun."""
    from tasks.nn.scene_inputs import classes_in_views, nyu40_to_train_ids

    store = ArtifactStore(scene["cfg"]().paths.store)
    run = reconstruct(scene["cfg"]("network.classes=views"), str(scene["root"] / "classes"))
    assert computed(run.metrics) == {"decode", "net_score"}
    ni, dec = store.open(run.outcomes["net_inputs"].ref), store.open(run.outcomes["decode"].ref)
    before = store.open(scene["first"].outcomes["decode"].ref)
    np.testing.assert_array_equal(dec["logits"][:], before["logits"][:])
    shown = classes_in_views(ni["view_labels"][:])
    assert shown.any() and not shown.all()
    labels = nyu40_to_train_ids(dec["voxel_labels"][:])
    assert shown[labels].all()
    expected = np.where(shown, dec["logits"][:], -np.inf).argmax(axis=1)
    np.testing.assert_array_equal(labels, expected)


def test_new_weights_recompute_the_weight_dependent_steps_only(scene):
    other = random_checkpoint(scene["root"] / "tiny_seed1.pt", "tiny", seed=1)
    m = reconstruct(scene["cfg"](checkpoint=other), str(scene["root"] / "seed1")).metrics
    assert computed(m) == {"pyramid", "projection", "dot", "decode", "net_score"}  # net_inputs reused
    # the path is not in the keys: a copy of the same file reuses everything
    copy = scene["root"] / "copy.pt"
    copy.write_bytes(open(scene["checkpoint"], "rb").read())
    assert computed(reconstruct(scene["cfg"](checkpoint=copy), str(scene["root"] / "copy")).metrics) == set()


def test_a_3d_only_checkpoint_skips_the_2d_stages(scene):
    ckpt = random_checkpoint(scene["root"] / "tiny3d.pt", "tiny-3d")
    m = reconstruct(scene["cfg"](checkpoint=ckpt), str(scene["root"] / "3d")).metrics
    assert [k for k in m["steps"] if k not in GEOMETRY_AND_SEMANTIC] == ["net_inputs", "decode", "net_score"]
    assert computed(m) == {"net_inputs", "decode", "net_score"}
    assert 0 <= m["miou"] <= 1
    # it reads no views: another mask source gives the same inputs, so decode is reused
    m2 = reconstruct(scene["cfg"]("network.masks=raw", checkpoint=ckpt), str(scene["root"] / "3d_raw")).metrics
    assert computed(m2) <= {"net_inputs"}


def test_without_a_checkpoint_the_network_does_not_run_and_the_summary_says_so(scene):
    m = reconstruct(scene["cfg"](checkpoint="null"), str(scene["root"] / "none")).metrics
    assert not set(NETWORK_2D) & set(m["steps"]) and computed(m) == set()
    assert m["skipped_steps"]["network"] == "network.checkpoint=null"
    assert "not run: network: network.checkpoint=null" in summary_lines(m, "x")
    assert (scene["root"] / "none" / "labels.txt").exists()  # label fusion's, as before


def test_a_missing_checkpoint_fails_before_any_step_naming_the_file(scene, tmp_path):
    cfg = scene["cfg"](checkpoint=str(tmp_path / "no_such.pt"))
    with pytest.raises(FileNotFoundError, match="no_such.pt"):
        reconstruct(cfg, str(tmp_path / "run"))
    assert not (tmp_path / "run").exists()


def test_the_cached_stages_give_the_networks_forward_pass(scene):
    """decode's logits, made stage by stage through the store, are the model's forward() on the
    stored inputs (so storing and reading back the stages loses nothing)."""
    from flows.network_steps import _views, _voxels
    from tasks.nn.checkpoints import load_model

    model, _ = load_model(scene["checkpoint"])
    store = ArtifactStore(scene["cfg"]().paths.store)
    ni = store.open(scene["first"].outcomes["net_inputs"].ref)
    x, origin = _voxels(ni, "cpu")
    with torch.no_grad():
        whole = model(x, _views(ni, model.config, "cpu"), origin).feats.numpy()
    staged = store.open(scene["first"].outcomes["decode"].ref)["logits"][:]
    np.testing.assert_allclose(staged, whole, atol=1e-5)


def test_the_default_run_uses_the_shipped_checkpoint_and_scores_its_labels(scene):
    """A fresh clone's `semrecon run` ends in the network's labelled mesh: the default config
    names the checkpoint that ships in checkpoints/, and it runs on the SMALL scene."""
    from omegaconf import OmegaConf

    default = OmegaConf.select(compose([]), "network.checkpoint")
    assert default is not None and default.endswith("checkpoints/synthetic_small.pt")
    m = reconstruct(scene["cfg"](checkpoint=default), str(scene["root"] / "shipped")).metrics
    assert set(NETWORK_2D) <= set(m["steps"])
    assert 0 <= m["miou"] <= 1 and 0 <= m["macc"] <= 1
    labels = read_labels_txt(str(scene["root"] / "shipped" / "labels.txt"))
    assert len(labels) == m["mesh_vertices"] and (labels > 0).any()


@pytest.mark.parametrize("sampling", ["centre", "points"])
def test_a_fine_route_checkpoint_stores_level_0_and_its_stages_give_forward(scene, sampling):
    """A checkpoint with the finest-level route (SPBlockConfig.fine_route) runs the same steps;
    projection and dot hold its level 0 and decode's logits are the model's forward(); with
    fine_sampling="points" net_inputs keeps the mesh vertices the route reads."""
    from dataclasses import replace

    from flows.network_steps import _surface, _views, _voxels
    from tasks.nn.checkpoints import load_model

    tiny = network_config("tiny")
    cfg = replace(tiny, name=f"tiny-fine-{sampling}",
                  sp_block=replace(tiny.sp_block, fine_route="head", fine_init=4.0, fine_sampling=sampling))
    torch.manual_seed(0)
    ckpt = str(save_checkpoint(scene["root"] / f"tiny_fine_{sampling}.pt", SemanticReconNet(cfg), cfg))
    run = reconstruct(scene["cfg"](checkpoint=ckpt), str(scene["root"] / f"fine_{sampling}"))
    assert computed(run.metrics) == set(NETWORK_2D)  # a new network config: new inputs too
    store = ArtifactStore(scene["cfg"]().paths.store)
    art = {k: store.open(run.outcomes[k].ref) for k in ("net_inputs", "projection", "dot", "decode")}
    ni = art["net_inputs"]
    n = ni["coords"].shape[0]
    assert art["projection"]["feats_l0"].shape[1] == 42 and art["dot"]["pooled_l0"].shape == (n, 85)
    assert ("surface_points" in ni) == (sampling == "points")
    if sampling == "points":  # the mesh vertices, one per point_to_voxel row
        assert ni["surface_points"].shape == (run.metrics["mesh_vertices"], 3)
    model, _ = load_model(ckpt)
    x, origin = _voxels(ni, "cpu")
    with torch.no_grad():
        whole = model(x, _views(ni, model.config, "cpu"), origin, _surface(ni, "cpu")).feats.numpy()
    np.testing.assert_allclose(art["decode"]["logits"][:], whole, atol=1e-5)
