"""Pretraining checkpoints and their settings key (decoder_pretrain/checkpoints.py); resuming
with them through the training loop is tested in test_train.py."""

from dataclasses import replace

import pytest
import torch

from nicepipe.decoder_pretrain.checkpoints import (
    checkpoint_header,
    checkpoint_path,
    key_digest,
    level_key,
    load_checkpoint,
    middle_checkpoint_remake_step,
    save_checkpoint,
)
from nicepipe.decoder_pretrain.settings import TrainConfig
from nicepipe.errors import NicepipeError
from nicepipe.pipeline.decoders import default_weights_dir, read_decoder_metadata


def test_shipped_weights_carry_the_default_recipes_config_key():
    """``load_frozen_middle`` compares these keys: a settings change that alters them (a new field
    not marked KEY_OPTIONAL) would make the shipped middle.pt unusable for ``--level fine``."""
    config = TrainConfig()
    for level in ("coarse", "middle", "fine"):
        assert read_decoder_metadata(default_weights_dir() / f"{level}.pt")["config_key"] == key_digest(config, level)


def test_the_fine_key_holds_the_middle_settings_and_no_other_level_does():
    """The fine residual is trained on the middle level, so a middle change must refuse fine
    checkpoints; a coarse change must refuse neither."""
    config = TrainConfig()
    mid, coarse = config.levels["middle"], config.levels["coarse"]
    other_mid = replace(config, levels={**config.levels, "middle": replace(mid, iterations=mid.iterations + 1)})
    other_coarse = replace(config, levels={**config.levels, "coarse": replace(coarse, iterations=coarse.iterations + 1)})
    assert set(level_key(config, "fine")) == {"seed", "data", "encoder", "fine", "middle"}
    assert set(level_key(config, "middle")) == {"seed", "data", "encoder", "middle"}
    assert key_digest(other_mid, "fine") != key_digest(config, "fine")
    assert key_digest(other_mid, "middle") != key_digest(config, "middle")
    assert key_digest(other_coarse, "middle") == key_digest(config, "middle")
    assert key_digest(other_coarse, "fine") == key_digest(config, "fine")
    assert len(key_digest(config, "coarse")) == 16 and key_digest(replace(config, seed=1), "coarse") != key_digest(config, "coarse")


def test_a_checkpoint_loads_only_as_its_level_with_its_settings(tmp_path):
    config = TrainConfig()
    path = checkpoint_path(tmp_path, "middle")
    save_checkpoint(path, {**checkpoint_header("middle", 7, config), "losses": [1.0]})
    assert load_checkpoint(path, "middle", config)["iteration"] == 7
    with pytest.raises(NicepipeError, match=r"middle\.ckpt is not a pretraining checkpoint of the 'fine' level"):
        load_checkpoint(path, "fine", config)
    with pytest.raises(NicepipeError, match=r"made with other settings \(seed differ\); delete it or run without --resume"):
        load_checkpoint(path, "middle", replace(config, seed=1))
    with pytest.raises(NicepipeError, match="other settings.*; retrain"):
        load_checkpoint(path, "middle", replace(config, seed=1), remedy="retrain")
    torch.save({"format": "something else"}, path)
    with pytest.raises(NicepipeError, match="is not a pretraining checkpoint"):
        load_checkpoint(path, "middle", config)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(NicepipeError, match=r"middle\.ckpt is not readable \("):
        load_checkpoint(path, "middle", config)


def test_no_remake_without_a_readable_middle_pt_of_these_settings(tmp_path):
    out, ckpt = tmp_path / "out", tmp_path / "ckpt"
    assert middle_checkpoint_remake_step(ckpt, out, TrainConfig()) is None  # no middle.pt at all
    out.mkdir()
    (out / "middle.pt").write_bytes(b"not weights")
    assert middle_checkpoint_remake_step(ckpt, out, TrainConfig()) is None
    assert middle_checkpoint_remake_step(ckpt, default_weights_dir(), TrainConfig()) == 0  # the shipped one, no checkpoint
    assert middle_checkpoint_remake_step(ckpt, default_weights_dir(), TrainConfig(seed=1)) is None
