"""Rotations as unit quaternions and the camera-to-robot-base target frame.

Quaternions are (w, x, y, z), unit norm, w >= 0 (canonical sign). A pose
maps model points into the camera: x_cam = R x_model + t. With the hand-eye
transform T_base_cam (4x4), the pose in the robot base frame is
R_base = R_bc R, t_base = R_bc t + t_bc. A Pose says which one it is in
(Pose.frame: TargetFrame.CAMERA from pose_from_rt, BASE after CameraToBase.apply).
message_from_result turns an estimator result into the POSE or STATUS the link sends.
"""
from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import stat
from pathlib import Path
from typing import Sequence

import numpy as np

from .protocol import ObjectStatus, Pose, Status, TargetFrame

ROTATION_TOLERANCE = 1e-4  # max |R^T R - I| entry and |det R - 1| accepted
# |t_bc| above this is not a camera on or beside a robot: most likely millimetres
# written as metres. 100 m also keeps every base-frame t far inside float32.
MAX_TRANSLATION_M = 100.0
MAX_FILE_BYTES = 1 << 20  # a 4x4 is < 1 KiB in .json or .npy


class TransformError(ValueError):
    """A rotation or 4x4 transform that is not a proper rigid transform."""


def check_rotation(R: np.ndarray, name: str = "R", tol: float = ROTATION_TOLERANCE) -> np.ndarray:
    """Return R as float64 (3,3) or raise TransformError: finite, R^T R = I, det R = +1 (within tol)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise TransformError(f"{name} must be 3x3, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise TransformError(f"{name} has non-finite entries")
    ortho = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if ortho > tol:
        raise TransformError(f"{name} is not orthonormal: max |R^T R - I| = {ortho:.3g} > {tol:g}")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        raise TransformError(f"{name} has det {det:.6f}, expected +1 (a reflection?)")
    return R


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) -> unit quaternion (4,) (w, x, y, z), w >= 0.

    Shepperd's method: solve for the largest of 4w^2 = 1 + tr R,
    4x^2 = 1 + 2 R00 - tr R, ... and take the other components from the
    off-diagonal sums/differences, so no division by a small number occurs
    (robust near 180 degrees, where w -> 0).
    """
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = (tr, R[0, 0], R[1, 1], R[2, 2])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + 2 * R[0, 0] - tr, 0.0))
        q = ((R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 + 2 * R[1, 1] - tr, 0.0))
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + 2 * R[2, 2] - tr, 0.0))
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s)
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def matrix_from_quat(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix (3,3) (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Hamilton product a * b (rotation b first, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def pose_from_rt(obj_id: int, R: np.ndarray, t: Sequence[float], status: Status = Status.OK,
                 confidence: float = 1.0, frame_seq: int = 0, capture_ts_us: int = 0,
                 latency_us: int = 0, frame: TargetFrame = TargetFrame.CAMERA, instance: int = 0) -> Pose:
    """Build a Pose from a model-to-camera R (3,3) and t (3,) metres.

    R is checked (orthonormal, det +1, within ROTATION_TOLERANCE) and turned
    into a unit quaternion with quat_from_matrix; raises TransformError.
    frame: the frame R, t are in (default CAMERA; a PoseStreamer with
    camera_to_base moves CAMERA poses to BASE itself).
    instance: which pose of obj_id in this camera frame (0..254, protocol v3).
    """
    R = check_rotation(R)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise TransformError(f"t must be 3 finite values, got {t}")
    return Pose(obj_id=int(obj_id), status=Status(status), confidence=float(confidence),
                frame_seq=int(frame_seq), capture_ts_us=int(capture_ts_us), latency_us=int(latency_us),
                t=tuple(t), q=tuple(quat_from_matrix(R)), frame=TargetFrame(frame), instance=int(instance))


def message_from_result(result, frame_seq: int = 0, capture_ts_us: int = 0,
                        latency_us: int = 0) -> Pose | ObjectStatus:
    """One estimator result (edge.estimator.PoseResult or alike) -> the POSE or STATUS to send.

    result needs obj_id, status (a Status or its name in any case, "low_confidence"),
    confidence, R, t and has_pose; a result with a pose becomes a Pose (confidence
    clipped to [0, 1]), one without a STATUS. instance is getattr(result, "instance", 0),
    so results from before multi-instance estimation go out as instance 0.
    Raises TransformError / ValueError as pose_from_rt and the codec do (KeyError for an
    unknown status name).
    """
    status = result.status if isinstance(result.status, Status) else Status[str(result.status).upper()]
    instance = int(getattr(result, "instance", 0))
    if result.has_pose:
        return pose_from_rt(result.obj_id, result.R, result.t, status, min(max(float(result.confidence), 0.0), 1.0),
                            frame_seq, capture_ts_us, latency_us, instance=instance)
    return ObjectStatus(obj_id=int(result.obj_id), status=status, confidence=0.0, frame_seq=int(frame_seq),
                        capture_ts_us=int(capture_ts_us), instance=instance)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _read_small_file(path: Path) -> bytes:
    """The bytes of a regular file of at most MAX_FILE_BYTES; OSError / ValueError otherwise.

    stat first: opening a FIFO blocks and opening a tty can reset the device.
    The open is O_NONBLOCK and re-checked with fstat, in case the path changed.
    """
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise ValueError("not a regular file")
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise ValueError("not a regular file")
        data = f.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise ValueError(f"larger than {MAX_FILE_BYTES} bytes (a 4x4 needs < 1 KiB)")
    return data


class CameraToBase:
    """The hand-eye result T_base_cam (4x4): camera frame -> robot base frame.

    Checked on construction: shape (4,4), finite, last row (0, 0, 0, 1),
    translation |t| <= MAX_TRANSLATION_M metres, rotation orthonormal with
    det +1 (within ROTATION_TOLERANCE); the rotation is then projected onto
    SO(3) (SVD) so rounding in a saved file does not accumulate.
    """

    def __init__(self, T: np.ndarray | Sequence[Sequence[float]]):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise TransformError(f"camera_to_base must be 4x4, got shape {T.shape}")
        bad = np.argwhere(~np.isfinite(T))
        if len(bad):
            i, j = bad[0]
            raise TransformError(f"camera_to_base has non-finite entries: [{i}][{j}] = {T[i, j]} "
                                 f"({len(bad)} of 16)")
        if np.max(np.abs(T[3] - (0, 0, 0, 1))) > 1e-9:
            raise TransformError(f"camera_to_base last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        dist = float(np.linalg.norm(T[:3, 3]))
        if dist > MAX_TRANSLATION_M:
            raise TransformError(f"camera_to_base translation {T[:3, 3].tolist()}: |t| = {dist:.6g} m is beyond "
                                 f"{MAX_TRANSLATION_M:g} m (metres expected, not millimetres)")
        R = check_rotation(T[:3, :3], "camera_to_base rotation")
        U, _, Vt = np.linalg.svd(R)
        self.R = U @ Vt
        self.t = T[:3, 3].copy()
        self.q = quat_from_matrix(self.R)

    @classmethod
    def load(cls, path: str | Path) -> "CameraToBase":
        """Read a 4x4 from .npy, or .json (a 4x4 list, or {"camera_to_base": 4x4}).

        Only a regular file of at most MAX_FILE_BYTES is read (a FIFO or a
        device is refused before it is opened, so nothing blocks). Every
        problem is one TransformError line naming the file.
        """
        path = Path(path)
        try:
            data = _read_small_file(path)
            if path.suffix == ".npy":
                T = np.load(io.BytesIO(data), allow_pickle=False)
            else:
                doc = json.loads(data)
                if isinstance(doc, dict) and "camera_to_base" not in doc:
                    raise ValueError(f"no \"camera_to_base\" key (keys: {sorted(doc)[:8]})")
                T = doc["camera_to_base"] if isinstance(doc, dict) else doc
        except RecursionError:
            raise TransformError(f"cannot read camera_to_base from {path}: JSON nested too deeply") from None
        except (OSError, ValueError, TypeError) as exc:
            raise TransformError(f"cannot read camera_to_base from {path}: {_one_line(exc)}") from None
        try:
            return cls(T)
        except TransformError as exc:
            raise TransformError(f"{path}: {exc}") from None
        except (ValueError, TypeError, OverflowError, RecursionError) as exc:
            raise TransformError(f"{path}: camera_to_base is not a 4x4 of numbers ({_one_line(exc)})") from None

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def apply(self, pose: Pose) -> Pose:
        """The pose in the base frame: q_base = q_bc * q, t_base = R_bc t + t_bc, frame BASE.

        Raises TransformError for a pose not in the camera frame (applying twice).
        """
        if pose.frame != TargetFrame.CAMERA:
            raise TransformError(f"obj {pose.obj_id}: pose is in frame {getattr(pose.frame, 'name', pose.frame)}, not CAMERA: "
                                 f"camera_to_base applies to camera-frame poses only (not twice)")
        t = self.R @ np.asarray(pose.t) + self.t
        q = quat_multiply(self.q, pose.q)
        q /= np.linalg.norm(q)
        if q[0] < 0:
            q = -q
        return dataclasses.replace(pose, t=tuple(t), q=tuple(q), frame=TargetFrame.BASE)  # instance etc. kept
