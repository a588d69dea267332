"""Manifest dataclasses: load/save/validate and the stratified, recording-disjoint splits."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from c3jepa_ros.data.manifest import (
    CameraCalibration,
    Manifest,
    ManifestError,
    RecordEntry,
    assign_splits,
    load_manifest,
    manifest_to_dict,
    records_for,
    save_manifest,
    validate,
)

CAMS = ["front", "right", "bottom", "rear"]


def calib() -> dict[str, CameraCalibration]:
    K = [[50.0, 0.0, 48.0], [0.0, 50.0, 48.0], [0.0, 0.0, 1.0]]
    T = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    return {c: CameraCalibration(K=K, T_body_cam=T, width=96, height=96) for c in CAMS}


def record(i: int, behaviour: str = "pick", split: str = "train") -> RecordEntry:
    return RecordEntry(id=f"{behaviour}_{i:03d}", path=f"recordings/{behaviour}_{i:03d}", behaviour=behaviour,
                       family="privileged_automatic", duration_s=30.0, seed=i, cameras=list(CAMS),
                       calibration=calib(), annotation="privileged_exact", split=split)


def manifest(records) -> Manifest:
    return Manifest(seed=7, state_dt=0.25, cameras=list(CAMS), image_size=[96, 96], recordings=list(records))


def test_save_load_roundtrip(tmp_path):
    m = manifest([record(0), record(1, "inspect", "val")])
    save_manifest(m, tmp_path / "manifest.json")
    data = json.loads((tmp_path / "manifest.json").read_text())
    assert data["version"] == 1 and data["recordings"][1]["split"] == "val"
    assert data["recordings"][0]["calibration"]["rear"]["K"][0][0] == 50.0
    loaded = load_manifest(tmp_path / "manifest.json")
    assert loaded == m


def test_check_files(tmp_path):
    save_manifest(manifest([record(0)]), tmp_path / "manifest.json")
    with pytest.raises(ManifestError, match=r"do not exist: \['recordings/pick_000'\]"):
        load_manifest(tmp_path / "manifest.json", check_files=True)
    (tmp_path / "recordings" / "pick_000").mkdir(parents=True)
    load_manifest(tmp_path / "manifest.json", check_files=True)


def test_every_problem_is_listed(tmp_path):
    data = manifest_to_dict(manifest([record(0), record(1)]))
    bad = data["recordings"][1]
    bad["id"] = "pick_000"  # duplicate id
    bad["family"] = "hand_made"
    bad["split"] = "holdout"
    bad["calibration"]["rear"]["K"] = [[1, 2], [3, 4]]
    del bad["calibration"]["front"]
    data["recordings"][0]["cameras"].append("left")
    (tmp_path / "m.json").write_text(json.dumps(data))
    with pytest.raises(ManifestError) as info:
        load_manifest(tmp_path / "m.json")
    text = str(info.value)
    for expected in ("duplicate id", "family 'hand_made'", "split 'holdout'", "calibration.rear.K: expected a 3x3",
                     "no calibration for camera 'front'", "camera(s) ['left'] not in the manifest cameras"):
        assert expected in text, expected


def test_structural_errors(tmp_path):
    (tmp_path / "a.json").write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        load_manifest(tmp_path / "a.json")
    (tmp_path / "b.json").write_text(json.dumps({"version": 1, "seed": 1}))
    with pytest.raises(ManifestError, match=r"missing top-level field\(s\) \['state_dt', 'cameras'"):
        load_manifest(tmp_path / "b.json")
    data = manifest_to_dict(manifest([record(0)]))
    del data["recordings"][0]["duration_s"]
    (tmp_path / "c.json").write_text(json.dumps(data))
    with pytest.raises(ManifestError, match=r"missing field\(s\) \['duration_s'\]"):
        load_manifest(tmp_path / "c.json")
    with pytest.raises(ManifestError, match="does not exist"):
        load_manifest(tmp_path / "nope.json")
    m = manifest([record(0)])
    m.recordings[0].path = "/abs/path"
    m.image_size = [64, 64]
    with pytest.raises(ManifestError, match="must be relative") as info:
        validate(m)
    assert "calibration of 'front' is 96x96 (WxH), image_size is 64x64" in str(info.value)
    with pytest.raises(ManifestError, match="refusing to save"):
        save_manifest(m, tmp_path / "x.json")


def test_assign_splits_stratified_disjoint_deterministic():
    records = [record(i, b) for b in ("pick", "inspect", "tow") for i in range(20)]
    split = assign_splits(records, seed=3)
    assert [r.id for r in split] == [r.id for r in records]  # same order, one split each
    for b in ("pick", "inspect", "tow"):
        counts = Counter(r.split for r in split if r.behaviour == b)
        assert counts == {"train": 14, "val": 3, "test": 3}, b
    again = assign_splits(list(reversed(records)), seed=3)
    assert {r.id: r.split for r in again} == {r.id: r.split for r in split}  # order independent
    other = assign_splits(records, seed=4)
    assert {r.id: r.split for r in other} != {r.id: r.split for r in split}
    assert all(r.split == "train" for r in records)  # inputs untouched


def test_small_behaviours_still_reach_every_split():
    records = [record(i, "rare") for i in range(3)] + [record(i, "single") for i in range(1)]
    split = assign_splits(records, seed=0)
    assert Counter(r.split for r in split if r.behaviour == "rare") == {"train": 1, "val": 1, "test": 1}
    assert [r.split for r in split if r.behaviour == "single"] == ["train"]


def test_assign_splits_errors_and_records_for():
    with pytest.raises(ValueError, match="duplicate recording id"):
        assign_splits([record(0), record(0)], seed=0)
    with pytest.raises(ValueError, match="summing to 1"):
        assign_splits([record(0)], seed=0, fractions=(0.5, 0.2, 0.2))
    m = manifest(assign_splits([record(i) for i in range(10)], seed=1))
    validate(m)
    parts = {s: records_for(m, s) for s in ("train", "val", "test")}
    ids = [r.id for rs in parts.values() for r in rs]
    assert sorted(ids) == sorted(r.id for r in m.recordings) and len(set(ids)) == 10
    assert len(parts["train"]) == 7
    with pytest.raises(ValueError, match="split 'dev'"):
        records_for(m, "dev")
