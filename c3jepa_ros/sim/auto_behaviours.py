"""Privileged automatic behaviours: controllers that read privileged state (PD + allocation)."""

from __future__ import annotations

import numpy as np

from c3jepa_ros.sim.behaviour_base import Behaviour
from c3jepa_ros.sim.control import rotation, wrap, yaw_of

class WanderNearTarget(Behaviour):
    name = "wander_near_target"

    def start(self) -> None:
        self.set_phase("wander")
        self._new_waypoint()

    def _new_waypoint(self) -> None:
        tp, _ = self.target()
        r, a = self.rng.uniform(1.2, 3.5), self.rng.uniform(-np.pi, np.pi)
        self.wp = np.r_[tp[:2] + r * np.array([np.cos(a), np.sin(a)]), self.rng.uniform(1.2, 2.8)]
        self.wp_yaw_noise = self.rng.normal(0, 0.35)
        self.t_wp = self.t
        if self.rng.random() < 0.5:  # occasionally move the gripper as well
            self.grip_goal = np.r_[self.rng.uniform(-1, 1, 2), self.rng.choice([-1.0, 1.0], 2), self.rng.uniform(-1, 1, 2)]

    def thrusters(self) -> np.ndarray:
        v = self.w.poses()["vehicle"][:3]
        if np.linalg.norm(v - self.wp) < 0.3 or self.t - self.t_wp > 7.0:
            self.event("waypoint")
            self._new_waypoint()
        tp, _ = self.target()
        return self.pc.command(self.w, self.wp, self.facing(tp[:2]) + self.wp_yaw_noise, 0.6)


class BlindTouching(Behaviour):
    """Descend onto random points of the target until the fingers touch, then back off."""

    name = "blind_touching"

    def start(self) -> None:
        self._pick()
        self.set_phase("approach")

    def _pick(self) -> None:
        tp, tyaw = self.target()
        hl = self.w.config.target_half_length
        along = self.rng.uniform(-0.7, 0.7) * hl
        self.point = tp + rotation(self.w.poses()["target"][3:]) @ np.array([along, self.rng.normal(0, 0.08), 0])
        self.yaw = self.aligned_yaw(tyaw) + self.rng.normal(0, 0.3)
        self.grip_goal = np.r_[self.rng.uniform(0, 1), self.rng.normal(0, 0.2), self.rng.uniform(-1, 0, 2), self.rng.uniform(-1, 1), 0]
        self.touched = False

    def thrusters(self) -> np.ndarray:
        top = self.point[2] + self.w.config.target_radius
        if self.phase == "approach":
            goal = np.r_[self.point[:2], top + 0.6]
            if np.linalg.norm(self.w.poses()["gripper"][:3] - goal) < 0.15 or self.in_phase > 8:
                self.set_phase("descend")
            return self.palm_to(goal, self.yaw)
        if self.phase == "descend":
            if self.w.finger_target_contacts() > 0 and not self.touched:
                self.touched = True
                self.event("contact")
                self.set_phase("touch")
            elif self.in_phase > 5:
                self.set_phase("retreat")
            return self.palm_to(np.r_[self.point[:2], top - 0.1], self.yaw, 0.25)
        if self.phase == "touch":
            if self.in_phase > 0.8:
                self.set_phase("retreat")
            return self.palm_to(np.r_[self.point[:2], top + 0.05], self.yaw, 0.2)
        if self.in_phase > 2.0:  # retreat done: next point
            self._pick()
            self.set_phase("approach")
        return self.palm_to(np.r_[self.point[:2], top + 0.9], self.yaw, 0.4)


class AutoGrasp(Behaviour):
    """Staged privileged grasp mission."""

    name = "auto_grasp"
    PHASES = ("acquisition", "approach", "alignment", "enveloping_contact", "lift_hold", "verification", "put_down")

    def start(self) -> None:
        tp, _ = self.target()
        # start 2.5-4.5 m away, roughly facing the target, so the mission fits 20 s recordings
        a, r = self.rng.uniform(-np.pi, np.pi), self.rng.uniform(2.0, 3.5)
        xy = tp[:2] + r * np.array([np.cos(a), np.sin(a)])
        self.w.set_vehicle_pose(np.r_[xy, self.rng.uniform(1.8, 2.6)], wrap(a + np.pi + self.rng.normal(0, 0.6)))
        self.z0 = tp[2]
        self.set_phase("acquisition")
        self.cmd_noise = 0.01

    def thrusters(self) -> np.ndarray:
        tp, tyaw = self.target()
        w = self.w
        r = w.config.target_radius
        vpos = w.poses()["vehicle"][:3]
        if self.phase == "acquisition":  # turn to face the target, hold depth
            yaw = self.facing(tp[:2])
            if abs(wrap(yaw - yaw_of(w.poses()["vehicle"][3:]))) < 0.35 and self.in_phase > 0.5 or self.in_phase > 2.5:
                self.event("target_acquired")
                self.set_phase("approach")
            return self.pc.command(w, vpos, yaw)
        if self.phase == "approach":  # fly to above the target
            self.yaw = self.aligned_yaw(tyaw)
            goal = np.r_[tp[:2], 2 * r + 0.7]
            if np.linalg.norm(w.poses()["gripper"][:3] - goal) < 0.3 or self.in_phase > 9:
                self.set_phase("alignment")
            return self.palm_to(goal, self.facing(tp[:2]) if np.linalg.norm(vpos[:2] - tp[:2]) > 1.0 else self.yaw, 1.0)
        if self.phase == "alignment":  # heading along the target axis, gripper extended and open
            self.yaw = self.aligned_yaw(tyaw)
            self.grip_goal = np.r_[1.0, 0.0, -1.0, -1.0, self.spacing_cmd(), 0.0]
            goal = np.r_[tp[:2], 2 * r + 0.45]
            err = np.linalg.norm(w.poses()["gripper"][:3] - goal)
            yerr = abs(wrap(self.yaw - yaw_of(w.poses()["vehicle"][3:])))
            if (err < 0.1 and yerr < 0.1 and self.in_phase > 0.8) or self.in_phase > 4:
                self.set_phase("enveloping_contact")
            return self.palm_to(goal, self.yaw, 0.4)
        if self.phase == "enveloping_contact":  # descend over the hull, then close both grippers
            goal = np.r_[tp[:2], 2 * r + 0.12]
            low = w.poses()["gripper"][2] < goal[2] + 0.06
            if low or self.in_phase > 4:
                if self.grip_goal[2] < 1:
                    self.event("closing")
                self.grip_goal = np.r_[1.0, 0.0, 1.0, 1.0, self.spacing_cmd(), 0.0]
            if w.finger_target_contacts() > 0 and not getattr(self, "_contact", False):
                self._contact = True
                self.event("contact")
            if self.grip[2] >= 1.0 and self.in_phase > 1.5:
                self.t_closed = getattr(self, "t_closed", self.t)
                if self.t - self.t_closed > 0.8:
                    self.event("closed")
                    self.set_phase("lift_hold")
            return self.palm_to(goal, self.yaw, 0.25)
        if self.phase == "lift_hold":
            goal = np.r_[self.lift_xy(), 2 * r + 1.2]
            if self.in_phase > 4.0:
                self.set_phase("verification")
            return self.palm_to(goal, self.yaw, 0.3)
        if self.phase == "verification":
            if not getattr(self, "_verified", False):
                self._verified = True
                held = tp[2] > self.z0 + 0.3 and w.finger_target_contacts() > 0
                self.event("grasp_verified" if held else "grasp_failed")
            # long recordings go on to put the target down once it has been held for a while
            if self.in_phase > 4.0 and self.duration - self.t > 9.0:
                self.set_phase("put_down")
            return self.palm_to(np.r_[self.lift_xy(), 2 * r + 1.2], self.yaw, 0.3)
        if self.phase == "put_down":  # lower to the seabed, open, back off
            if self.in_phase < 4.0:
                return self.palm_to(np.r_[self.lift_xy(), 2 * r + 0.14], self.yaw, 0.3)
            if self.grip_goal[2] > -1:
                self.event("released")
            self.grip_goal = np.r_[1.0, 0.0, -1.0, -1.0, self.grip_goal[4], 0.0]
            if self.in_phase > 5.5:
                self.grip_goal[0] = -1.0
                return self.palm_to(np.r_[self.lift_xy(), 2 * r + 1.4], self.yaw, 0.4)
            return self.palm_to(np.r_[self.lift_xy(), 2 * r + 0.14], self.yaw, 0.3)
        raise RuntimeError(f"unknown phase {self.phase}")

    def lift_xy(self) -> np.ndarray:
        if not hasattr(self, "_lift_xy"):
            self._lift_xy = self.w.poses()["gripper"][:2].copy()
        return self._lift_xy
