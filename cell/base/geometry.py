"""Frames and projections: rotation vectors, poses, pixel <-> robot base frame.

Conventions: camera frames are OpenCV optical frames (x right, y down, z forward). A camera's
extrinsics are its optical frame's pose in the robot base frame (`T_base_cam`). A tool pointing
straight down with yaw θ about the base z axis has rotation Rz(θ)·Rx(π).
"""

from __future__ import annotations

import math

import numpy as np

from cell.base.hal import Intrinsics, Pose


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    rotvec = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def matrix_to_rotvec(rot: np.ndarray) -> np.ndarray:
    rot = np.asarray(rot, dtype=float)
    cos_angle = float(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos_angle)
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:
        # Near 180°: the axis is the dominant column of (R + I) / 2.
        sym = (rot + np.eye(3)) / 2.0
        axis = sym[:, int(np.argmax(np.diag(sym)))]
        axis = axis / np.linalg.norm(axis)
        return axis * angle
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return axis / (2.0 * math.sin(angle)) * angle


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # Rx(pi)


def pose_from_xyz_yaw(x: float, y: float, z: float, yaw_rad: float) -> Pose:
    """A tool-down pose at (x, y, z) with the gripper's closing axis rotated `yaw_rad` about z.

    Closed form of `matrix_to_rotvec(rot_z(yaw) @ Rx(pi))`: that product is a half turn about
    the horizontal axis at yaw / 2, signed as `matrix_to_rotvec` signs it (the dominant column of
    (R + I) / 2, i.e. (1 + cos, sin) or (sin, 1 - cos)); equal to it within a few ulp.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a, b = (1.0 + c, s) if c >= 0.0 else (s, 1.0 - c)
    n = math.hypot(a, b)
    return Pose(x, y, z, math.pi * a / n, math.pi * b / n, 0.0)


def yaw_of_pose(pose: Pose) -> float:
    """The yaw about base z of a tool-down pose (inverse of `pose_from_xyz_yaw`)."""
    rot = rotvec_to_matrix(pose.rotvec) @ _TOOL_DOWN.T
    return math.atan2(rot[1, 0], rot[0, 0])


def tool_tilt_rad(pose: Pose) -> float:
    """Angle between the tool z axis and straight down."""
    tool_z = rotvec_to_matrix(pose.rotvec)[:, 2]
    return math.acos(float(np.clip(-tool_z[2], -1.0, 1.0)))


def wrap_angle(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def pose_matrix(pose: Pose) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotvec_to_matrix(pose.rotvec)
    t[:3, 3] = pose.position_m
    return t


def project_points(points_base_m: np.ndarray, intr: Intrinsics, t_base_cam: np.ndarray) -> np.ndarray:
    """Project N×3 base-frame points to N×2 pixel coordinates (u, v) and return N×3 (u, v, depth)."""
    pts = np.atleast_2d(np.asarray(points_base_m, dtype=float))
    t_cam_base = np.linalg.inv(t_base_cam)
    cam = pts @ t_cam_base[:3, :3].T + t_cam_base[:3, 3]
    z = cam[:, 2]
    u = intr.fx * cam[:, 0] / z + intr.cx
    v = intr.fy * cam[:, 1] / z + intr.cy
    return np.stack([u, v, z], axis=1)


def deproject_pixels(uvd: np.ndarray, intr: Intrinsics, t_base_cam: np.ndarray) -> np.ndarray:
    """Back-project N×3 (u, v, depth_m) to N×3 base-frame points."""
    uvd = np.atleast_2d(np.asarray(uvd, dtype=float))
    z = uvd[:, 2]
    x = (uvd[:, 0] - intr.cx) / intr.fx * z
    y = (uvd[:, 1] - intr.cy) / intr.fy * z
    cam = np.stack([x, y, z], axis=1)
    return cam @ t_base_cam[:3, :3].T + t_base_cam[:3, 3]


def pixel_to_plane(
    u: float, v: float, plane_z_m: float, intr: Intrinsics, t_base_cam: np.ndarray
) -> np.ndarray:
    """Intersect the ray through pixel (u, v) with the horizontal plane z = `plane_z_m`."""
    # Scalar arithmetic (called per part and per grasp): the same products and sums as
    # `R @ ray`, in the same order.
    rx, ry = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
    (r00, r01, r02, ox), (r10, r11, r12, oy), (r20, r21, r22, oz) = t_base_cam[:3].tolist()
    ray_z = r20 * rx + r21 * ry + r22
    if abs(ray_z) < 1e-9:
        raise ValueError("the pixel's ray is parallel to the plane")
    s = (plane_z_m - oz) / ray_z
    x = ox + s * (r00 * rx + r01 * ry + r02)
    y = oy + s * (r10 * rx + r11 * ry + r12)
    return np.array([x, y, oz + s * ray_z])


def image_angle_to_base_yaw(theta_img_rad: float, t_base_cam: np.ndarray) -> float:
    """A direction at angle θ in the image plane (from +u towards +v) as a yaw in the base frame."""
    c, s = math.cos(theta_img_rad), math.sin(theta_img_rad)
    (r00, r01, _), (r10, r11, _) = t_base_cam[:2, :3].tolist()
    return math.atan2(r10 * c + r11 * s, r00 * c + r01 * s)
