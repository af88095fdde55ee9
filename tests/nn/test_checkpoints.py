"""Network checkpoints (tasks/nn/checkpoints.py): a path alone selects the model."""

import os

import pytest
import torch

from tasks.nn.checkpoints import (CheckpointError, config_from_dict, config_to_dict, file_digest,
                                  load_model, save_checkpoint)
from tasks.nn.network_config import network_config
from tasks.nn.sp_block import SemanticReconNet


def tiny(name="tiny", seed=0) -> SemanticReconNet:
    torch.manual_seed(seed)
    return SemanticReconNet(network_config(name))


@pytest.mark.parametrize("name", ["tiny", "tiny-3d", "paper", "small-fine", "small-const-3d",
                                  "small-fine-pts-const", "small-fine-pts-h-3d"])
def test_config_round_trips_through_plain_dicts(name):
    cfg = network_config(name)
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_const_presets_add_the_constant_channel_and_keep_it_in_the_file(tmp_path):
    cfg = network_config("small-const-3d")
    assert cfg.minkunet.constant_input and not network_config("small-3d").minkunet.constant_input
    assert config_to_dict(cfg)["minkunet"]["constant_input"] is True  # not dropped as a later default
    torch.manual_seed(0)
    loaded, meta = load_model(save_checkpoint(tmp_path / "c.pt", SemanticReconNet(cfg)))
    assert meta["config"] == cfg and loaded.unet.conv0p1s1.kernel.shape[1] == 4


def test_the_height_preset_adds_a_height_channel_and_older_configs_keep_their_dicts(tmp_path):
    cfg = network_config("small-fine-pts-h-3d")
    assert cfg.minkunet.height_input == 0.05
    assert config_to_dict(cfg)["minkunet"]["height_input"] == 0.05
    assert "height_input" not in config_to_dict(network_config("small-fine-pts"))["minkunet"]
    torch.manual_seed(0)
    loaded, meta = load_model(save_checkpoint(tmp_path / "h.pt", SemanticReconNet(cfg)))
    assert meta["config"] == cfg and loaded.unet.conv0p1s1.kernel.shape[1] == 4


def test_saved_model_loads_with_its_config_and_weights(tmp_path):
    model = tiny()
    path = save_checkpoint(tmp_path / "net.pt", model, "tiny", extra={"epoch": 3, "miou": 0.41})
    loaded, meta = load_model(path)
    assert meta["config"] == model.config and meta["extra"] == {"epoch": 3, "miou": 0.41}
    assert not loaded.training  # ready for inference
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    assert meta["digest"] == file_digest(path) and len(meta["digest"]) == 32


def test_3d_only_checkpoint_has_no_sp_block(tmp_path):
    loaded, meta = load_model(save_checkpoint(tmp_path / "3d.pt", tiny("tiny-3d")))
    assert loaded.sp_block is None and meta["config"].use_2d is False


def test_digest_follows_the_weights(tmp_path):
    a = save_checkpoint(tmp_path / "a.pt", tiny(seed=0))
    b = save_checkpoint(tmp_path / "b.pt", tiny(seed=1))
    assert file_digest(a) != file_digest(b)


def test_write_is_atomic_and_leaves_no_temporary(tmp_path):
    save_checkpoint(tmp_path / "net.pt", tiny())
    save_checkpoint(tmp_path / "net.pt", tiny(seed=2))  # overwrite in place
    assert os.listdir(tmp_path) == ["net.pt"]


def test_config_must_be_the_models(tmp_path):
    with pytest.raises(ValueError, match="not the one the model was built with"):
        save_checkpoint(tmp_path / "x.pt", tiny(), "tiny-3d")


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_model(tmp_path / "nope.pt")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        file_digest(tmp_path / "nope.pt")


def test_corrupt_or_foreign_files_are_named(tmp_path):
    path = save_checkpoint(tmp_path / "net.pt", tiny())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_model(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt.*not a semrecon network checkpoint"):
        load_model(foreign)


def test_weights_of_another_network_are_refused(tmp_path):
    payload = torch.load(save_checkpoint(tmp_path / "net.pt", tiny()), weights_only=True)
    payload["network_config"] = config_to_dict(network_config("tiny-3d"))  # weights keep the SP-Block
    bad = tmp_path / "mismatch.pt"
    torch.save(payload, bad)
    with pytest.raises(CheckpointError, match="mismatch.pt.*do not fit"):
        load_model(bad)
