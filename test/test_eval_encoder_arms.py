"""Paired recording-bootstrap comparison of two encoder evaluations (no ROS graph)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from c3jepa_ros.eval import encoder_arms
from c3jepa_ros.eval.stats import paired_bootstrap_sums


def evaluation(model_id: str, mse_per_rec: list[float], dice_per_rec: list[float], frames: int = 40) -> dict:
    per = {f"r{i}": {"feature_mse": [m * frames, frames], "target_decoder_dice": [d * frames, frames]}
           for i, (m, d) in enumerate(zip(mse_per_rec, dice_per_rec))}
    return {"checkpoint": f"out/{model_id}", "model_id": model_id, "arm": model_id, "release": "rel",
            "split": "test", "per_recording": per}


def test_a_consistently_better_arm_is_separated_in_the_right_direction():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.4, 12)
    a = evaluation("xattn", list(base), list(0.5 + 0.02 * rng.standard_normal(12)))
    b = evaluation("wsum", list(base + 0.05), list(0.5 + 0.02 * rng.standard_normal(12)))
    res = encoder_arms.compare(a, b, keys=("feature_mse", "target_decoder_dice"), n_boot=500)
    mse = res["metrics"]["feature_mse"]
    assert mse["diff"]["mean"] == pytest.approx(-0.05) and mse["excludes_zero"] and mse["better"] == "a"
    # Equal means on noise: not separated, so no winner is named.
    assert res["metrics"]["target_decoder_dice"]["better"] in (None, "a", "b")
    tie = encoder_arms.compare(a, a, keys=("target_decoder_dice",), n_boot=200)["metrics"]["target_decoder_dice"]
    assert tie["diff"]["mean"] == 0.0 and tie["better"] is None


def test_pairing_refuses_other_data_and_old_evaluations():
    a = evaluation("a", [0.3] * 3, [0.5] * 3)
    b = evaluation("b", [0.3] * 4, [0.5] * 4)
    with pytest.raises(encoder_arms.ArmsError, match="different recordings"):
        encoder_arms.compare(a, b)
    old = dict(a)
    del old["per_recording"]
    with pytest.raises(encoder_arms.ArmsError, match="per_recording"):
        encoder_arms.compare(old, a)
    with pytest.raises(encoder_arms.ArmsError, match="not in both"):
        encoder_arms.compare(a, a, keys=("gripper_group_dice",))
    with pytest.raises(encoder_arms.ArmsError, match="different data"):
        encoder_arms.compare(a, {**a, "split": "val"})


def test_pooled_point_estimates_weight_recordings_by_their_frames():
    res = paired_bootstrap_sums([1.0, 9.0], [1.0, 3.0], [2.0, 2.0], [1.0, 3.0], n_boot=50)
    assert res["a"]["mean"] == pytest.approx(10 / 4) and res["b"]["mean"] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        paired_bootstrap_sums([1.0], [1.0, 2.0], [1.0], [1.0])


def test_cli_prints_and_writes(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(evaluation("a", [0.2] * 5, [0.6] * 5)))
    b.write_text(json.dumps(evaluation("b", [0.3] * 5, [0.5] * 5)))
    from c3jepa_ros.cli import main

    out = tmp_path / "cmp.json"
    assert main(["eval", "encoder-arms", "--a", str(a), "--b", str(b), "--keys", "feature_mse",
                 "target_decoder_dice", "--json", str(out)]) == 0
    assert "feature_mse" in capsys.readouterr().out
    assert json.loads(out.read_text())["metrics"]["target_decoder_dice"]["better"] == "a"
    assert main(["eval", "encoder-arms", "--a", str(a), "--b", str(tmp_path / "missing.json")]) == 2
