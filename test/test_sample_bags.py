"""The committed sample recordings: what the main job and the docs rely on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from c3jepa_ros.data.recording import load_recording

BAGS = Path(__file__).resolve().parents[1] / "bags"
MANIFEST = json.loads((BAGS / "manifest.json").read_text())


def test_sample_is_small_and_covers_approach_and_grasp():
    total = sum(f.stat().st_size for f in BAGS.rglob("*") if f.is_file())
    assert total <= 15 * 2**20
    behaviours = {r["behaviour"] for r in MANIFEST["recordings"]}
    assert "auto_grasp" in behaviours


@pytest.mark.parametrize("record", MANIFEST["recordings"], ids=lambda r: r["id"])
def test_sample_loads_with_privileged_masks(record):
    rec = load_recording(BAGS / record["path"])
    t, v = rec.images.shape[:2]
    assert v == 4 and t >= 60
    assert rec.present.all(), rec.stats
    assert rec.masks is not None and rec.mask_present.all()
    assert np.isfinite(rec.controls).all() and np.abs(rec.controls).max() <= 1.0
    # The gripper is in view of some camera in every state; the frame label is always there.
    assert ((rec.masks == 2).reshape(t, -1).any(axis=1)).all()
    assert ((rec.masks == 3).reshape(t, -1).any(axis=1)).all()
    # The demo report counts states against the recording's camera sets (one per state step).
    from c3jepa_ros.eval.run_report import camera_sets_in

    assert camera_sets_in(BAGS / record["path"]) == t


def test_auto_grasp_sample_has_approach_and_grasp_phases():
    record = next(r for r in MANIFEST["recordings"] if r["behaviour"] == "auto_grasp")
    rec = load_recording(BAGS / record["path"])
    assert {"approach", "enveloping_contact", "lift_hold"} <= set(rec.phases)


def test_sample_bags_open_with_the_mcap_reader():
    from mcap_ros2.reader import read_ros2_messages

    path = next((BAGS / MANIFEST["recordings"][0]["path"]).glob("*.mcap"))
    topics = {m.channel.topic for m in read_ros2_messages(str(path))}
    assert "/rov/thrusters/command" in topics and any("camera/rear" in t for t in topics)
