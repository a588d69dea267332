"""Camera calibration from the MJCF: pinhole intrinsics and body-to-camera extrinsics.

Conventions (written to the manifest): ``K`` is the OpenCV 3x3 matrix with pixel centres at
integer coordinates (u = column index, v = row index); ``T_body_cam`` is the 4x4 pose of
the camera's optical frame (OpenCV: z forward, x right, y down) in the vehicle body frame,
so a point p_cam maps to the body as ``T_body_cam @ [p_cam, 1]``.
"""

from __future__ import annotations

import mujoco
import numpy as np

# MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def intrinsics(model: mujoco.MjModel, cam_id: int, height: int, width: int) -> np.ndarray:
    """3x3 K of camera ``cam_id`` rendered at ``height x width`` (square pixels, vertical fovy)."""
    fovy = np.deg2rad(float(model.cam_fovy[cam_id]))
    f = 0.5 * height / np.tan(0.5 * fovy)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def body_to_camera(model: mujoco.MjModel, cam_id: int) -> np.ndarray:
    """4x4 T_body_cam (optical frame) from the camera's fixed pose in its parent body."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.cam_quat[cam_id])
    T = np.eye(4)
    T[:3, :3] = rot.reshape(3, 3) @ _MJ_TO_CV
    T[:3, 3] = model.cam_pos[cam_id]
    return T


def calibration(model: mujoco.MjModel, cameras: tuple[str, ...], height: int, width: int) -> dict:
    """``{cam: {"K", "T_body_cam", "width", "height"}}`` as nested lists (manifest-ready)."""
    out = {}
    for name in cameras:
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise ValueError(f"camera {name!r} not in the model")
        if model.body(int(model.cam_bodyid[cid])).name != "rov":
            raise ValueError(f"camera {name!r} is not mounted on the vehicle body")
        out[name] = {"K": intrinsics(model, cid, height, width).tolist(),
                     "T_body_cam": body_to_camera(model, cid).tolist(),
                     "width": int(width), "height": int(height)}
    return out


def pose_matrix(pose7: np.ndarray) -> np.ndarray:
    """4x4 from (x, y, z, qw, qx, qy, qz)."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(pose7[3:7], float))
    T = np.eye(4)
    T[:3, :3] = rot.reshape(3, 3)
    T[:3, 3] = pose7[:3]
    return T


def project(points_world: np.ndarray, vehicle_pose7: np.ndarray, calib: dict) -> np.ndarray:
    """Pixel coordinates [N, 2] (u, v) of world points [N, 3]; NaN behind the camera."""
    K = np.asarray(calib["K"])
    T_world_cam = pose_matrix(vehicle_pose7) @ np.asarray(calib["T_body_cam"])
    T_cam_world = np.linalg.inv(T_world_cam)
    p = np.c_[points_world, np.ones(len(points_world))] @ T_cam_world.T  # [N, 4]
    uv = (p[:, :3] @ K.T)  # [N, 3]
    out = uv[:, :2] / uv[:, 2:3]
    out[p[:, 2] <= 1e-6] = np.nan
    return out
