"""Session checks of training and evaluation: a message that fits the split when no scene has
ground truth; a warning when rig.json changed after the session was rectified."""

from __future__ import annotations

import json
import logging

import pytest

from mbrig.train.errors import DatasetError
from mbrig.fileio import sha256_file
from mbrig.train.data import read_rig_info
from mbrig.train.evaluate import select_scenes
from mbrig.train.virtual_sets import write_layered_set


def test_no_ground_truth_message_fits_the_split(tmp_path):
    session = write_layered_set(tmp_path / "lab", 3, size=(64, 32))
    for depth in (session / "rectified").glob("*/depth.png"):
        depth.unlink()
    with pytest.raises(DatasetError) as exc:
        select_scenes([session], split="all")
    msg = str(exc.value)
    assert msg.startswith("no scene with ground truth") and "--split all" not in msg
    with pytest.raises(DatasetError) as exc:
        select_scenes([session], split="test")
    assert str(exc.value).startswith("no test scene with ground truth") and "--split all" in str(exc.value)


def test_a_rig_newer_than_the_rectification_is_warned_about(tmp_path, caplog):
    session = write_layered_set(tmp_path / "lab", 1, size=(64, 32))
    stamp = session / "rectified" / "rectify.json"
    stamp.write_text(json.dumps({"rig_sha256": sha256_file(session / "rig.json")}))
    with caplog.at_level(logging.WARNING, logger="mbrig.train.data"):
        read_rig_info(session)
    assert "changed since" not in caplog.text
    stamp.write_text(json.dumps({"rig_sha256": "0" * 64}))  # rectified with another rig.json
    with caplog.at_level(logging.WARNING, logger="mbrig.train.data"):
        read_rig_info(session)
        read_rig_info(session)
    assert caplog.text.count("rig.json changed since `mbrig rectify` ran") == 1


def test_an_empty_split_is_named_as_such(tmp_path):
    session = write_layered_set(tmp_path / "lab", 2, size=(64, 32))  # too few scenes for a test split
    with pytest.raises(DatasetError, match=r"the test split of .* holds no scene \(2 scene\(s\) in all"):
        select_scenes([session], split="test")
    assert len(select_scenes([session], split="all")) == 2
