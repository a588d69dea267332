"""Teleoperation-like behaviours flown by an emulated pilot.

The pilot perceives the target with a drifting error, reacts 0.2-0.4 s late, moves
smoothed joysticks with deadband and noise, lets go of the sticks now and then, and
relies on roll/pitch auto-levelling, as ROV pilots do.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from c3jepa_ros.sim.behaviour_base import Behaviour
from c3jepa_ros.sim.control import joystick_wrench, rotation, wrap, yaw_of

class Pilot:
    """Emulated operator: perception error, reaction delay, joystick dynamics."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.delay = deque([np.zeros(4)] * int(rng.integers(4, 9)))  # 0.2-0.4 s
        self.bias = rng.normal(0, 0.12, 3)  # m, perceived-position error (drifts)
        self.axes = np.zeros(4)
        self.gain = rng.uniform(0.6, 1.1)
        self.release_until = -1.0

    def perceive(self, xyz: np.ndarray) -> np.ndarray:
        self.bias = 0.995 * self.bias + self.rng.normal(0, 0.01, 3)
        return np.asarray(xyz) + self.bias

    def axes_towards(self, world, goal_xyz: np.ndarray, goal_yaw: float, speed: float = 0.6) -> np.ndarray:
        """Joystick axes [surge, sway, heave, yaw] a pilot would hold to reach the goal."""
        p = world.poses()["vehicle"]
        vw, om = world.vehicle_velocity()
        R = rotation(p[3:])
        err_b = R.T @ (np.asarray(goal_xyz) - p[:3])
        vel_b = R.T @ vw
        want = np.clip(self.gain * 0.9 * err_b, -speed, speed)  # desired body velocity
        lin = np.clip(1.6 * (want - vel_b), -1, 1)
        yaw = np.clip(self.gain * 1.2 * wrap(goal_yaw - yaw_of(p[3:])) - 1.5 * om[2], -1, 1)
        raw = np.r_[lin, yaw]
        raw[np.abs(raw) < 0.06] = 0.0  # stick deadband
        raw += self.rng.normal(0, 0.05, 4)
        return raw

    def command(self, world, raw_axes: np.ndarray) -> np.ndarray:
        self.delay.append(raw_axes)
        delayed = self.delay.popleft()
        t = float(world.data.time)
        if t < self.release_until:
            delayed = np.zeros(4)
        elif self.rng.random() < 0.01:  # pilot lets go of the sticks briefly
            self.release_until = t + self.rng.uniform(0.3, 1.2)
        self.axes += 0.35 * (delayed - self.axes)  # stick smoothing
        return joystick_wrench(world, self.axes)


class TeleopBehaviour(Behaviour):
    def __init__(self, world, rng, duration) -> None:
        super().__init__(world, rng, duration)
        self.pilot = Pilot(rng)
        self.cmd_noise = 0.0  # the pilot model carries the noise
        self.grip_rate = np.full(6, 0.8)

    def fly(self, goal_xyz, goal_yaw, speed=0.6) -> np.ndarray:
        return self.pilot.command(self.w, self.pilot.axes_towards(self.w, goal_xyz, goal_yaw, speed))

    def fly_palm(self, palm_xyz, yaw, speed=0.4) -> np.ndarray:
        return self.fly(np.asarray(palm_xyz) - self.palm_offset(), yaw, speed)


class TeleopWander(TeleopBehaviour):
    name = "teleop_wander"

    def start(self) -> None:
        self.set_phase("wander")
        self._next()

    def _next(self) -> None:
        tp, _ = self.target()
        self.goal = np.r_[tp[:2] + self.rng.uniform(-6, 6, 2), self.rng.uniform(1.0, 3.5)]
        self.goal_yaw = self.rng.uniform(-np.pi, np.pi)
        self.t_goal = self.t

    def thrusters(self) -> np.ndarray:
        v = self.w.poses()["vehicle"][:3]
        if np.linalg.norm(v - self.goal) < 0.5 or self.t - self.t_goal > 8:
            self.event("waypoint")
            self._next()
        return self.fly(self.goal, self.goal_yaw, 0.8)


class GripperMotion(TeleopBehaviour):
    """Hover near the target while exercising the gripper channels."""

    name = "gripper_motion"

    def start(self) -> None:
        tp, tyaw = self.target()
        self.hover = np.r_[tp[:2] + self.rng.normal(0, 0.4, 2), self.rng.uniform(1.4, 2.2)]
        self.yaw = tyaw + self.rng.normal(0, 0.4)
        self.w.set_vehicle_pose(self.hover, self.yaw)
        self.set_phase("gripper_motion")
        self._next()

    def _next(self) -> None:
        ch = self.rng.choice(6, size=int(self.rng.integers(1, 4)), replace=False)
        self.grip_goal = self.grip_goal.copy()
        self.grip_goal[ch] = self.rng.uniform(-1, 1, len(ch))
        self.grip_goal[[2, 3]] = np.where(np.isin([2, 3], ch), np.sign(self.grip_goal[[2, 3]]), self.grip_goal[[2, 3]])
        self.t_next = self.t + self.rng.uniform(1.0, 3.0)
        self.event("gripper_goal")

    def thrusters(self) -> np.ndarray:
        if self.t > self.t_next:
            self._next()
        return self.fly(self.pilot.perceive(self.hover), self.yaw, 0.3)


class Interaction(TeleopBehaviour):
    """Approach, push and nudge the target with the gripper, partial closures, retreat."""

    name = "interaction"

    def start(self) -> None:
        self.set_phase("approach")
        self._pick()

    def _pick(self) -> None:
        tp, tyaw = self.target()
        self.yaw = self.aligned_yaw(tyaw) + self.rng.normal(0, 0.5)
        self.side = self.rng.normal(0, 0.15, 2)
        self.push = self.rng.normal(0, 0.5, 2)
        self.grip_goal = np.r_[self.rng.uniform(0.3, 1), self.rng.normal(0, 0.3), self.rng.uniform(-1, 0.3, 2), self.rng.uniform(-1, 1), 0]

    def thrusters(self) -> np.ndarray:
        tp, _ = self.target()
        top = tp[2] + self.w.config.target_radius
        seen = self.pilot.perceive(tp)
        if self.phase == "approach":
            goal = np.r_[seen[:2] + self.side, top + 0.6]
            if np.linalg.norm(self.w.poses()["gripper"][:3] - goal) < 0.3 or self.in_phase > 9:
                self.set_phase("contact")
            return self.fly_palm(goal, self.yaw, 0.5)
        if self.phase == "contact":
            goal = np.r_[seen[:2] + self.side + min(self.in_phase / 4, 1) * self.push, top - 0.05]
            if self.w.finger_target_contacts() > 0 and not getattr(self, "_touch", False):
                self._touch = True
                self.event("contact")
            if self.in_phase > 1.5 and self.rng.random() < 0.02:
                self.grip_goal[2:4] = self.rng.uniform(-1, 0.6, 2)  # partial squeeze / release
            if self.in_phase > 5:
                self.set_phase("retreat")
            return self.fly_palm(goal, self.yaw, 0.3)
        if self.in_phase > 2.5:
            self._touch = False
            self._pick()
            self.set_phase("approach")
        self.grip_goal[2:4] = -1
        return self.fly_palm(np.r_[seen[:2], top + 1.0], self.yaw, 0.4)


class Grasping(TeleopBehaviour):
    """Pilot-flown grasp: line up, extend, descend, close, lift; retry after a miss."""

    name = "grasping"

    def start(self) -> None:
        tp, _ = self.target()
        a, r = self.rng.uniform(-np.pi, np.pi), self.rng.uniform(1.5, 3.0)
        self.w.set_vehicle_pose(np.r_[tp[:2] + r * np.array([np.cos(a), np.sin(a)]), self.rng.uniform(1.6, 2.4)],
                                wrap(a + np.pi + self.rng.normal(0, 0.4)))
        self.z0 = tp[2]
        self.set_phase("approach")

    def thrusters(self) -> np.ndarray:
        tp, tyaw = self.target()
        r = self.w.config.target_radius
        seen = self.pilot.perceive(tp)
        if not hasattr(self, "yaw") or self.phase == "approach":
            self.yaw = self.aligned_yaw(tyaw) + self.rng.normal(0, 0.02)
        if self.phase == "approach":
            self.grip_goal = np.r_[1.0, 0.0, -1.0, -1.0, self.spacing_cmd(), 0.0]
            goal = np.r_[seen[:2], 2 * r + 0.5]
            if np.linalg.norm(self.w.poses()["gripper"][:3] - goal) < 0.12 or self.in_phase > 10:
                self.set_phase("descend")
            return self.fly_palm(goal, self.yaw, 0.5)
        if self.phase == "descend":
            goal = np.r_[seen[:2], 2 * r + 0.12]
            if self.w.poses()["gripper"][2] < goal[2] + 0.05 or self.in_phase > 5:
                self.set_phase("close")
            return self.fly_palm(goal, self.yaw, 0.2)
        if self.phase == "close":
            self.grip_goal[2:4] = 1.0
            if self.w.finger_target_contacts() > 0 and not getattr(self, "_contact", False):
                self._contact = True
                self.event("contact")
            if self.in_phase > 3.0:
                self.set_phase("lift")
            return self.fly_palm(np.r_[seen[:2], 2 * r + 0.12], self.yaw, 0.1)
        if self.phase == "lift":
            if self.in_phase > 3.5:
                held = tp[2] > self.z0 + 0.3
                self.event("grasp_verified" if held else "grasp_failed")
                self.set_phase("hold" if held else "retry")
            return self.fly(self.w.poses()["vehicle"][:3] + np.array([0, 0, 0.6]), self.yaw, 0.3)
        if self.phase == "retry":  # open and back off, then try again
            self.grip_goal[2:4] = -1.0
            self._contact = False
            if self.in_phase > 2.0:
                self.set_phase("approach")
            return self.fly_palm(np.r_[seen[:2], 2 * r + 0.8], self.yaw, 0.3)
        return self.fly(self.pilot.perceive(self.w.poses()["vehicle"][:3]), self.yaw, 0.1)  # hold
