"""eval probe on the synthetic control-driven system: it must see control-driven change where
the tokens carry it, and lose it when the commands are taken from another recording."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from c3jepa_ros.data.token_windows import synthetic_recordings
from c3jepa_ros.eval.probe import change_samples, r2_score, ridge_probe, run_probe


@pytest.fixture(scope="module")
def recs():
    return synthetic_recordings(n=20, length=60, seed=3)


def test_change_samples_align_commands_with_the_horizon(recs):
    rec = recs[0]
    d = change_samples([rec], horizon=5, history=4, stride=7)
    z = rec.tokens.reshape(rec.num_states, -1)
    anchors = list(range(3, rec.num_states - 5, 7))
    assert d["state"].shape == (len(anchors), z.shape[1]) and d["controls"].shape == (len(anchors), 5 * 18)
    t = anchors[1]
    np.testing.assert_allclose(d["dz"][1], z[t + 5] - z[t], rtol=1e-6)
    np.testing.assert_allclose(d["velocity"][1], z[t] - z[t - 3], rtol=1e-6)
    np.testing.assert_allclose(d["controls"][1], rec.controls[t:t + 5].ravel())
    np.testing.assert_allclose(d["dr"][1], rec.rel_pos[t + 5] - rec.rel_pos[t], rtol=1e-6)


def test_probe_sees_control_driven_change_and_loses_it_with_foreign_commands(recs):
    res = run_probe(recs, horizon=8, history=4, stride=2, mlp_epochs=3)
    gain = res["change"]["tokens"]["control_gain_r2"]
    assert gain > 0.1, res["change"]["tokens"]
    assert res["change"]["relative_position"]["control_gain_r2"] > 0.1
    assert res["readout_m"]["ridge"]["test_rmse"] < 0.5 * res["readout_m"]["constant_test_rmse"]
    # Same tokens, commands of another recording: the commands no longer explain the change.
    rolled = [dataclasses.replace(r, controls=recs[(i + 1) % len(recs)].controls) for i, r in enumerate(recs)]
    shuffled = run_probe(rolled, horizon=8, history=4, stride=2, mlp_epochs=1)
    assert shuffled["change"]["tokens"]["control_gain_r2"] < gain / 3, shuffled["change"]["tokens"]


def test_channel_groups_select_the_commands_the_probe_sees(recs):
    rec = recs[0]
    d = change_samples([rec], horizon=5, history=4, stride=7, channels="thrusters")
    t = list(range(3, rec.num_states - 5, 7))[1]
    assert d["controls"].shape[1] == 5 * 12
    np.testing.assert_allclose(d["controls"][1], rec.controls[t:t + 5, :12].ravel())
    # In the synthetic system only the thrusters move the relative position.
    thr = run_probe(recs, horizon=8, history=4, stride=2, mlp_epochs=1, channels="thrusters")
    grip = run_probe(recs, horizon=8, history=4, stride=2, mlp_epochs=1, channels="gripper")
    assert thr["channels"] == "thrusters"
    assert thr["change"]["relative_position"]["control_gain_r2"] > 0.1
    assert grip["change"]["relative_position"]["control_gain_r2"] < 0.05
    with pytest.raises(ValueError, match="channels"):
        run_probe(recs, channels="rudder")


def test_ridge_probe_picks_alpha_on_val_and_scores_test():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 10))
    Y = X[:, :2] @ np.array([[1.0, 0.0], [0.5, 2.0]]) + 0.01 * rng.normal(size=(300, 2))
    out = ridge_probe((X[:200], Y[:200]), (X[200:250], Y[200:250]), (X[250:], Y[250:]))
    assert out["test_r2"] > 0.99 and out["alpha"] <= 10.0
    assert r2_score(np.zeros_like(Y) + Y.mean(0), Y) == pytest.approx(0.0, abs=1e-9)
