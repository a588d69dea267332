"""Node cores without a ROS graph: state-step gating, missing cameras, drops, MPC faults."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from c3jepa_ros.runtime.encoder_pipeline import EncoderPipeline
from c3jepa_ros.runtime.mpc_pipeline import Fault, MpcPipeline

NS = 1_000_000_000
CAMS = ["front", "right", "bottom", "rear"]


class RecordingEncoder:
    """Test double with the encoder's step() contract; records what it was given."""

    def __init__(self) -> None:
        self.calls: list[np.ndarray] = []
        self.inits = 0

    def init_state(self):
        self.inits += 1
        return 0

    def step(self, images, present, state):
        self.calls.append(np.asarray(present).copy())
        v = images.shape[0]
        return np.full((5, 128), state, np.float32), np.zeros((2, v), np.float32), None, state + 1


def feed(pipe, t_ns, cams=range(4)):
    frame = np.zeros((8, 8, 3), np.uint8)
    for i in cams:
        pipe.add_image(i, t_ns, frame)


def drain(pipe):
    outs = []
    while (out := pipe.process_next()) is not None:
        outs.append(out)
    return outs


def test_one_state_per_step_from_faster_cameras():
    enc = RecordingEncoder()
    pipe = EncoderPipeline(enc, CAMS, state_dt=0.25, backlog=100)
    for k in range(40):  # cameras at 10 Hz for 4 s -> 16 state steps
        feed(pipe, k * NS // 10)
    outs = drain(pipe)
    stamps = np.array([o.stamp_ns for o in outs]) / NS
    assert 14 <= len(outs) <= 17
    assert np.all(np.diff(stamps) >= 0.75 * 0.25 - 1e-9)
    assert pipe.counts["skipped"] > 0 and pipe.counts["dropped"] == 0
    assert all(not o.degraded for o in outs)


def test_unplugged_camera_degrades_but_keeps_publishing():
    enc = RecordingEncoder()
    pipe = EncoderPipeline(enc, CAMS, state_dt=0.25, backlog=100)
    for k in range(8):
        feed(pipe, k * NS // 4)
    for k in range(8, 24):  # rear camera unplugged
        feed(pipe, k * NS // 4, cams=range(3))
    outs = drain(pipe)
    assert len(outs) >= 18
    late = [o for o in outs if o.stamp_ns > 9 * NS // 4]
    assert late and all(o.degraded and not o.present[3] and o.present[:3].all() for o in late)
    assert pipe.sync.stats.missing[3] > 0


def test_backlog_overflow_is_counted_not_silent():
    enc = RecordingEncoder()
    pipe = EncoderPipeline(enc, CAMS, state_dt=0.25, backlog=2)
    for k in range(10):
        feed(pipe, k * NS // 4)
    outs = drain(pipe)
    assert len(outs) == 2
    assert pipe.counts["dropped"] >= 6  # every accepted set is either encoded or counted


def test_gap_and_clock_jump_reset_the_slots():
    enc = RecordingEncoder()
    pipe = EncoderPipeline(enc, CAMS, state_dt=0.25, backlog=100)
    for k in range(4):
        feed(pipe, 100 * NS + k * NS // 4)
    drain(pipe)
    for k in range(4):  # clock jumps back by 100 s (looping replay)
        feed(pipe, k * NS // 4)
    outs = drain(pipe)
    assert outs, "states must resume after a backwards clock jump"
    assert pipe.counts["clock_resets"] >= 1 or pipe.sync.stats.resets >= 1
    assert pipe.counts["slot_resets"] >= 1 and enc.inits >= 2


class FakePlanner:
    def __init__(self):
        self.calls = []

    def plan(self, states, controls, current_cmd, goal, deadline_s):
        self.calls.append((states.shape, controls.copy(), current_cmd.copy()))
        return SimpleNamespace(deadline_overrun=False, setpoint_status="ok", latency_s=0.01)


def make_mpc():
    planner = FakePlanner()
    pipe = MpcPipeline(planner, "enc123", state_dt=0.25, stale_after=1.0)
    pipe.set_goal(np.zeros((5, 128), np.float32), "test")
    return planner, pipe


def run_states(pipe, stamps, model_id="enc123", age=0.0):
    return [pipe.on_state(int(t * NS), np.ones((5, 128), np.float32), model_id, int((t + age) * NS))
            for t in stamps]


def test_plans_after_four_contiguous_states():
    planner, pipe = make_mpc()
    results = run_states(pipe, [0, 0.25, 0.5, 0.75, 1.0])
    assert [isinstance(r, Fault) for r in results] == [True, True, True, False, False]
    assert planner.calls[0][0] == (4, 5, 128)


def test_stale_state_gives_no_setpoint():
    planner, pipe = make_mpc()
    results = run_states(pipe, [0, 0.25, 0.5, 0.75], age=3.0)
    assert all(isinstance(r, Fault) and r.reason == "stale_state" for r in results)
    assert not planner.calls


def test_history_gap_restarts_history():
    planner, pipe = make_mpc()
    run_states(pipe, [0, 0.25, 0.5, 0.75])
    gap = run_states(pipe, [2.0])[0]
    assert isinstance(gap, Fault) and gap.reason == "history_gap"
    assert isinstance(run_states(pipe, [2.25])[0], Fault)
    assert len(planner.calls) == 1


def test_model_id_mismatch_is_refused():
    planner, pipe = make_mpc()
    results = run_states(pipe, [0, 0.25, 0.5, 0.75, 1.0], model_id="other")
    assert all(isinstance(r, Fault) and r.reason == "model_mismatch" for r in results)
    assert not planner.calls


@pytest.mark.parametrize("bad", [[float("nan")] * 12, [0.0] * 11])
def test_bad_commands_are_rejected_and_previous_held(bad):
    _, pipe = make_mpc()
    assert pipe.on_command("thrusters", [0.5] * 12) is None
    assert pipe.on_command("thrusters", bad) is not None
    assert np.allclose(pipe.command[:12], 0.5)
    assert pipe.counts["commands_rejected_nan"] + pipe.counts["commands_bad_length"] == 1


def test_out_of_range_commands_are_clipped_and_counted():
    planner, pipe = make_mpc()
    assert "clipped" in pipe.on_command("gripper", [3.0, -2.0, 0, 0, 0, 0])
    assert pipe.command[12] == 1.0 and pipe.command[13] == -1.0
    run_states(pipe, [0, 0.25, 0.5, 0.75])
    assert planner.calls[0][1][-1, 12] == 1.0  # the clipped command is what the history holds
    assert pipe.counts["commands_clipped"] == 1


def test_bad_command_blocks_plans_until_a_valid_one():
    planner, pipe = make_mpc()
    run_states(pipe, [0, 0.25, 0.5, 0.75])
    assert len(planner.calls) == 1
    pipe.on_command("thrusters", [float("nan")] * 12)
    faults = run_states(pipe, [1.0, 1.25])
    assert all(isinstance(r, Fault) and r.reason == "bad_command" and "non-finite" in r.detail for r in faults)
    assert len(planner.calls) == 1 and len(pipe.history) == 0  # history held unknown commands
    assert pipe.on_command("thrusters", [0.2] * 12) is None
    results = run_states(pipe, [1.5, 1.75, 2.0, 2.25])
    assert [isinstance(r, Fault) for r in results] == [True, True, True, False]
    assert "after bad_command" in results[0].detail and results[0].cause.startswith("bad_command")
    assert np.allclose(planner.calls[-1][1][:, :12], 0.2)


def test_reject_policy_refuses_out_of_range_commands():
    planner = FakePlanner()
    pipe = MpcPipeline(planner, "enc123", out_of_range="reject")
    pipe.set_goal(np.zeros((5, 128), np.float32), "test")
    assert "rejected" in pipe.on_command("gripper", [3.0, 0, 0, 0, 0, 0])
    assert pipe.command[12] == 0.0 and pipe.counts["commands_rejected_range"] == 1
    results = run_states(pipe, [0, 0.25, 0.5, 0.75])
    assert all(r.reason == "bad_command" for r in results) and not planner.calls
    with pytest.raises(ValueError, match="out_of_range"):
        MpcPipeline(planner, "enc123", out_of_range="ignore")


def test_failed_setpoint_qp_is_a_fault_but_ranking_is_returned():
    planner, pipe = make_mpc()
    planner.plan = lambda *a, **k: SimpleNamespace(deadline_overrun=False, setpoint_status="infeasible",
                                                   solver_status="primal infeasible", latency_s=0.01)
    results = run_states(pipe, [0, 0.25, 0.5, 0.75])
    result = results[-1]
    assert not isinstance(result, Fault) and not MpcPipeline.setpoint_ok(result)
    assert pipe.last_fault.reason == "setpoint_infeasible" and "primal infeasible" in pipe.last_fault.detail
    assert pipe.counts["qp_fallbacks"] == 1


def test_add_state_snapshots_and_every_state_enters_the_history():
    planner, pipe = make_mpc()
    reqs = [pipe.add_state(int(t * NS), np.full((5, 128), t, np.float32), "enc123", int(t * NS))
            for t in (0, 0.25, 0.5, 0.75, 1.0)]
    assert [isinstance(r, Fault) for r in reqs] == [True, True, True, False, False]
    assert not planner.calls  # add_state never plans
    np.testing.assert_allclose(reqs[-1].states[:, 0, 0], [0.25, 0.5, 0.75, 1.0])
    pipe.plan(reqs[-1])
    assert planner.calls[0][0] == (4, 5, 128)
