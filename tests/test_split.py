"""The validation splits: whole styles held out (the default of new runs), and the random split
that the shipped model was trained on, still reproducible."""
from __future__ import annotations

import pytest

from model.config import ModelConfig
from model.data import list_bvh_files
from model.split import (
    DEFAULT_VAL_STYLES,
    Label,
    make_split,
    parse_label,
    parse_styles,
    split_files,
    style_of,
)


def test_labels_come_from_the_dataset_file_names():
    assert parse_label("x/dataset-1_walk-back_not-confident_007.bvh.gz") == Label("dataset-1", "walk-back", "not-confident")
    assert parse_label("dataset-2_raise-up-both-hands_elderly_012.bvh") == Label(
        "dataset-2", "raise-up-both-hands", "elderly")
    assert style_of("/d/dataset-1_kick_old_001.bvh.gz#mirror") == "dataset-1_old"
    assert parse_label("my_take.bvh") is None and style_of("capture 3.bvh") == "other"
    assert parse_styles(" dataset-1_old, dataset-2_Elderly ") == ("dataset-1_old", "dataset-2_elderly")
    for bad in ("old", "", "dataset-1 old"):
        with pytest.raises(ValueError, match="style"):
            parse_styles(bad)


def test_style_split_of_the_bundled_clips(bundled_data_dir):
    files = list_bvh_files(bundled_data_dir)
    s = make_split(files, "style", ("dataset-2_active", "dataset-1_sad"))
    assert s.val and {style_of(f) for f in s.val} == {"dataset-2_active"}
    assert "dataset-2_active" not in {style_of(f) for f in s.train}
    assert sorted(s.train + s.val) == sorted(files) and s.missing == ("dataset-1_sad",)
    again = make_split(list(reversed(files)), "style", ("dataset-2_active", "dataset-1_sad"))
    assert again.hash == s.hash and sorted(again.val) == sorted(s.val)
    assert make_split(files, "random").hash != s.hash
    with pytest.raises(ValueError, match="unknown split"):
        make_split(files, "content")


def test_the_held_out_styles_of_the_shared_data(data_dir):
    files = list_bvh_files(data_dir)
    s = make_split(files, "style")
    assert s.styles == DEFAULT_VAL_STYLES and not s.missing
    counts = {k: sum(style_of(f) == k for f in s.val) for k in DEFAULT_VAL_STYLES}
    assert counts == {"dataset-1_old": 11, "dataset-1_chimpira": 11, "dataset-2_elderly": 282}
    assert not {style_of(f) for f in s.train} & set(DEFAULT_VAL_STYLES)
    assert len(s.train) + len(s.val) == len(files)


def test_the_style_split_is_the_shipped_models(data_dir, onnx_model):
    """The shipped model (style_v8) trained on the default style split: its held-out numbers are on
    exactly these files. The random split is the model of 12 Dec's, reproduced to its hash."""
    from model.checkpoint import load_checkpoint

    files = list_bvh_files(data_dir)
    s = make_split(files, "style")
    ck = load_checkpoint(onnx_model["checkpoint"])
    assert s.hash == ck.split_hash  # the split of its numbers, reproduced
    assert ck.config.split == "style" and tuple(ck.config.val_styles) == DEFAULT_VAL_STYLES
    assert (len(s.train), len(s.val)) == (ck.raw["split"]["n_train_files"], ck.raw["n_val_files"])
    r = make_split(files, "random")
    assert (r.train, r.val) == split_files(files)
    assert r.hash == "fc507f889437676f"  # the model of 12 Dec's split (git show bb91eaa:model/default/checkpoint.pt)


def test_config_keeps_the_split_and_the_levers():
    cfg = ModelConfig()
    assert cfg.split == "style" and cfg.val_styles == DEFAULT_VAL_STYLES
    cfg.override(["val_styles=dataset-1_happy,dataset-2_normal", "balance=1", "time_warp=1.1"])
    back = ModelConfig.from_dict(cfg.to_dict())
    assert back.val_styles == ("dataset-1_happy", "dataset-2_normal") and back.balance == 1.0
    assert back.time_warp == 1.1 and back == cfg
    # a config saved before the options existed meant: random split, no balance, warp or noise
    old = {k: v for k, v in ModelConfig().to_dict().items()
           if k not in ("split", "val_styles", "balance", "time_warp", "noise_pos_cm", "noise_rot_deg")}
    legacy = ModelConfig.from_dict(old)
    assert (legacy.split, legacy.balance, legacy.time_warp, legacy.noise_pos_cm) == ("random", 0.0, 1.0, 0.0)
