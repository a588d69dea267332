"""Scripted behaviours of the paper's taxonomy (Sec. IV-A), run at the 20 Hz command rate.

privileged_automatic (controllers read privileged state; PD station keeping + allocation):
  ``wander_near_target``, ``blind_touching``, ``auto_grasp`` (staged mission: acquisition,
  approach, alignment, enveloping_contact, lift_hold, verification).
teleoperation (an emulated pilot: perceived target with drifting error, 0.2-0.4 s reaction
delay, joystick smoothing/deadband/noise, stick releases, roll/pitch auto-levelling):
  ``teleop_wander``, ``gripper_motion``, ``interaction``, ``grasping``.
excitation (open-loop, outside the paper's taxonomy; see sim/excitation.py):
  ``pulse_excitation``: random thrust pulses between rests, timing independent of the state.

Each behaviour returns the 18-channel command it *commands* (what is logged) and keeps its
current ``phase``; phase starts and task events go to ``events`` as CONVENTIONS.md dicts.
"""

from __future__ import annotations

import numpy as np

from c3jepa_ros.sim.auto_behaviours import AutoGrasp, BlindTouching, WanderNearTarget
from c3jepa_ros.sim.behaviour_base import CMD_DT, FAMILIES, GRIP_OPEN, Behaviour
from c3jepa_ros.sim.excitation import PulseExcitation
from c3jepa_ros.sim.teleop import Grasping, GripperMotion, Interaction, Pilot, TeleopWander

__all__ = ["BEHAVIOURS", "CMD_DT", "FAMILIES", "GRIP_OPEN", "RELEASE_CYCLE", "Behaviour", "Pilot", "make_behaviour"]

BEHAVIOURS: dict[str, type[Behaviour]] = {c.name: c for c in (
    WanderNearTarget, BlindTouching, AutoGrasp, TeleopWander, GripperMotion, Interaction, Grasping,
    PulseExcitation)}

# release mix: one cycle of 8 (auto-grasp twice, as the paper's release is grasp-heavy)
RELEASE_CYCLE = ("auto_grasp", "wander_near_target", "blind_touching", "teleop_wander",
                 "auto_grasp", "gripper_motion", "interaction", "grasping")


def make_behaviour(name: str, world, seed: int, duration: float) -> Behaviour:
    if name not in BEHAVIOURS:
        raise ValueError(f"unknown behaviour {name!r}; known: {sorted(BEHAVIOURS)}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 29]))
    return BEHAVIOURS[name](world, rng, duration)
