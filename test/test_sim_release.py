"""Release: bags, manifest, splits, determinism; recorder topics; preview."""

from __future__ import annotations

import json

import numpy as np
import pytest

from c3jepa_ros.data.bag import BagReader
from c3jepa_ros.data.manifest import load_manifest
from c3jepa_ros.data.recording import load_recording
from c3jepa_ros.sim.release import plan, run_release, stratified_splits


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    out = tmp_path_factory.mktemp("rel")
    run_release(out, 3, seed=5, duration=2.0, workers=1, behaviours=("auto_grasp", "interaction", "teleop_wander"),
                progress=False)
    return out


def test_manifest_and_bags(release):
    m = load_manifest(release / "manifest.json", check_files=True)
    assert len(m.recordings) == 3 and m.state_dt == 0.25 and m.cameras == ["front", "right", "bottom", "rear"]
    r = m.recordings[0]
    assert r.behaviour == "auto_grasp" and r.family == "privileged_automatic" and r.annotation == "weak_degraded"
    assert set(r.calibration) == set(m.cameras) and np.asarray(r.calibration["rear"].K).shape == (3, 3)
    assert (release / "READY").is_file()
    rec = load_recording(release / r.path)
    assert rec.images.shape == (8, 4, 96, 96, 3) and rec.present.all()
    assert rec.masks is not None and rec.phases[0] == "acquisition" and rec.behaviour == "auto_grasp"
    assert rec.controls.shape == (8, 18) and np.abs(rec.controls).max() <= 1.0
    with BagReader(release / r.path) as bag:
        topics = bag.topics()
        assert topics["/rov/thrusters/command"].count == 40  # 20 Hz
        assert topics["/rov/camera/rear/image_raw/compressed"].count == 8  # 4 Hz
        for topic, t_ns, msg in bag.messages(["/sim/target/pose", "/sim/camera/front/label_mask"]):
            assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t_ns  # stamp == log time
        events = [json.loads(msg.data) for _, _, msg in bag.messages(["/sim/events"])]
    assert {"t", "behaviour", "phase", "event"} <= set(events[0])


def test_same_seed_same_release(release, tmp_path):
    run_release(tmp_path, 3, seed=5, duration=2.0, workers=1, behaviours=("auto_grasp", "interaction", "teleop_wander"),
                progress=False)
    for rid in ("rec_0001_interaction",):
        with BagReader(release / "recordings" / rid) as a, BagReader(tmp_path / "recordings" / rid) as b:
            for (ta, _, ka, da), (tb, _, kb, db) in zip(a.raw_messages(), b.raw_messages(), strict=True):
                assert (ta, ka) == (tb, kb) and bytes(da) == bytes(db), ta


def test_splits_are_stratified_and_disjoint():
    entries = plan(7, 80)
    splits = stratified_splits(entries, 7)
    assert set(splits) == {e["id"] for e in entries}
    for b in {e["behaviour"] for e in entries}:
        got = [splits[e["id"]] for e in entries if e["behaviour"] == b]
        assert set(got) == {"train", "val", "test"}, (b, got)
    assert plan(7, 5) == plan(7, 5) and plan(7, 5) != plan(8, 5)


def test_preview_writes_png(release, tmp_path):
    import cv2

    from c3jepa_ros.sim.preview import preview

    info = preview(release / "recordings" / "rec_0000_auto_grasp", tmp_path / "p.png", rows=4)
    img = cv2.imread(str(tmp_path / "p.png"))
    assert info["masks"] and img is not None and img.shape[1] == 4 * 96 * 2
