"""`rcvpose-edge calibrate`: hand-eye calibration from ChArUco views -> extrinsic JSON.

Notation: T_a_b (4x4, metres) maps b-frame points into frame a, x_a = T_a_b x_b.
Frames: base (robot base, as the controller reports poses), flange (the frame
whose pose the CSV gives), cam (OpenCV axes), board (ChArUco: origin at the
outer top-left chessboard corner, x along squares_x, y along squares_y, z into
the board).

Two set-ups (--mode); per view i, T_base_flange_i comes from the CSV and
T_cam_board_i from the detected ChArUco corners (PnP):
  eye-to-hand  camera fixed, board on the gripper. Unknowns H = T_base_cam
               ("camera_to_base", what `run --extrinsic` reads) and G = T_flange_board:
                   H T_cam_board_i = T_base_flange_i G        (board pose in base, two ways)
  eye-in-hand  camera on the arm, board fixed in the cell. Unknowns H = T_flange_cam
               ("camera_to_flange") and G = T_base_board:
                   T_base_flange_i H T_cam_board_i = G        (board pose in base, two ways)

Solving: every closed form OpenCV offers is tried (cv2.calibrateHandEye: TSAI,
PARK, HORAUD, ANDREFF, DANIILIDIS; cv2.calibrateRobotWorldHandEye: SHAH, LI) and
the one with the lowest chain reprojection residual is kept: the RMS distance
(px) between the detected corners and the corners projected through the chain
robot pose + H + G (not through each view's own PnP pose, which would hide a
wrong H). One number that weighs translation and rotation errors by how far
they move the board in the image at the working distance, instead of an
arbitrary mm-per-degree weight. There is no further least-squares refinement
on that residual: it would treat the robot's poses as exact, and with pixel
noise far below the robot's (0.06 px PnP rms against ~0.3 px from 0.2 mm /
0.02 deg of flange noise, on the rendered test set) it fits the robot's noise:
the residual fell below the ground truth's while the rotation error grew from
~0.03 to ~0.2 deg. The report also gives the consistency of the board pose
across views (in flange for eye-to-hand, in base for eye-in-hand) in mm
(board centre) and degrees.

Exit codes: 0 written; 2 refused input (options, board, intrinsics, CSV, too few
views or degenerate motion in the CSV, output path); 3 not enough usable views
after the views without a board were skipped; 6 the output could not be written.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path, PurePath
from typing import Any, Sequence

import cv2
import numpy as np

from edge import files
from edge.geometry import is_pinhole, rotation_angle_deg
from edge.exitcodes import ExitCode
from edge.outputs import OutputError, check_output_file
from edge.sources.bop_scene import read_image  # header size-checked before decoding, regular files only

PROG = "rcvpose-edge calibrate"
EYE_TO_HAND = "eye-to-hand"
EYE_IN_HAND = "eye-in-hand"
MIN_VIEWS = 3  # two motions (three poses) about different axes make AX = XB solvable
TOO_FEW_VIEWS = 3  # exit code: not enough usable views (after skipping), same number as ExitCode.NO_FRAMES
MAX_CSV_BYTES = 4 << 20
MAX_CSV_ROWS = 10_000
MAX_JSON_BYTES = 64 << 20  # a whole BOP scene_camera.json of a long recording
MAX_SIDE = 8192  # px per image side, checked from the header before decoding
# |t_base_flange| beyond this is no robot pose in metres: most likely millimetres
MAX_FLANGE_DISTANCE_M = 10.0
UNIT_SCALE = {"m": 1.0, "mm": 1e-3}
DIST_LENGTHS = (4, 5, 8, 12, 14)  # the distortion vectors OpenCV accepts
QUAT_TOLERANCE = 1e-3  # | |q| - 1 | accepted: controllers print 4-6 decimals
HAND_EYE_METHODS = {"TSAI": cv2.CALIB_HAND_EYE_TSAI, "PARK": cv2.CALIB_HAND_EYE_PARK,
                    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD, "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
                    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD_METHODS = {"SHAH": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "LI": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


class Refused(ValueError):
    """An input that cannot be used; str() is the one line to print, naming the file and the field."""


# -- rigid transforms ---------------------------------------------------------------------

def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 from R (3,3) and t (3,) or (3,1)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """T_b_a from T_a_b: [R^T, -R^T t]."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def project_so3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest M (3,3) in Frobenius norm: U diag(1, 1, det) V^T of M's SVD."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def mean_transform(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal mean: R = SO(3) projection of sum R_i, t = mean t_i."""
    return make_T(project_so3(sum(T[:3, :3] for T in Ts)), np.mean([T[:3, 3] for T in Ts], axis=0))


# -- board ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares_x by squares_y squares of square_m metres, markers of marker_m."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str
    legacy: bool = False

    def centre(self) -> np.ndarray:
        """The board centre (3,) in the board frame (metres): where position errors are measured."""
        return np.array([self.squares_x * self.square_m / 2, self.squares_y * self.square_m / 2, 0.0])


def make_board(spec: BoardSpec) -> "cv2.aruco.CharucoBoard":
    """The cv2.aruco board for spec (OpenCV >= 4.7 API: CharucoBoard / CharucoDetector); Refused if impossible."""
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise Refused(f"this OpenCV ({cv2.__version__}) has no cv2.aruco.CharucoDetector (needs >= 4.7)")
    if not (2 <= spec.squares_x <= 100 and 2 <= spec.squares_y <= 100):
        raise Refused(f"--squares-x/--squares-y must be 2..100, got {spec.squares_x} x {spec.squares_y}")
    if not (0.001 <= spec.square_m <= 1.0):
        raise Refused(f"--square-length {spec.square_m:g} m is outside 0.001..1 m (metres expected, not mm)")
    if not (0.0 < spec.marker_m < spec.square_m):
        raise Refused(f"--marker-length must be > 0 and smaller than --square-length, got {spec.marker_m:g} m "
                      f"for squares of {spec.square_m:g} m")
    name = spec.dictionary.upper()
    if not name.startswith("DICT_") or not isinstance(getattr(cv2.aruco, name, None), int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise Refused(f"--dictionary {spec.dictionary!r} is not an ArUco dictionary; e.g. {', '.join(known[:6])}, ...")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    needed = spec.squares_x * spec.squares_y // 2  # markers sit on every other square
    if needed > dictionary.bytesList.shape[0]:
        raise Refused(f"a {spec.squares_x}x{spec.squares_y} board needs {needed} markers; {name} has "
                      f"{dictionary.bytesList.shape[0]}")
    board = cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_m, spec.marker_m, dictionary)
    # boards printed by OpenCV < 4.6 (and some generators) start the pattern differently when squares_y is even
    board.setLegacyPattern(spec.legacy)
    return board


# -- intrinsics -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Intrinsics:
    """Pinhole K (3,3), OpenCV distortion (n,) (zeros when none), image size (w, h) when the file gives it."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int] | None = None


def _read_regular(path: Path, what: str, max_bytes: int) -> bytes:
    """Bytes of a regular file of at most max_bytes (edge.files); Refused otherwise."""
    try:
        return files.read_regular(path, f"{what} {path}", max_bytes)
    except files.FileRefused as e:
        raise Refused(str(e)) from None


def _reals(value: Any, n: int, where: str) -> np.ndarray:
    """value as n finite floats (a flat or nested list); Refused otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (ValueError, TypeError):
        raise Refused(f"{where}: expected {n} numbers") from None
    if arr.size != n or not np.all(np.isfinite(arr)) or isinstance(value, (str, bytes)):
        raise Refused(f"{where}: expected {n} finite numbers, got {str(value)[:80]}")
    return arr


def _pinhole(K: np.ndarray, where: str) -> np.ndarray:
    K = K.reshape(3, 3)
    if not is_pinhole(K):
        raise Refused(f"{where}: not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Camera intrinsics from JSON, one of:

    - {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (or 9 numbers), "dist": [k1, k2, p1, p2(, k3, ...)]
      (optional, OpenCV order, 4/5/8/12/14 values), "width": W, "height": H (optional, px)};
    - one BOP scene_camera.json entry {"cam_K": [9], ...} (no distortion: BOP images are undistorted);
    - a whole BOP scene_camera.json {"0": {"cam_K": ...}, ...} (what `rcvpose-edge record` writes):
      every entry must have the same cam_K.
    """
    path = Path(path)
    where = f"--intrinsics {path}"
    try:
        doc = files.read_json(path, where, MAX_JSON_BYTES)
    except files.FileRefused as e:
        raise Refused(str(e)) from None
    if not isinstance(doc, dict):
        raise Refused(f"{where}: expected a JSON object with \"K\" or \"cam_K\"")
    if "K" in doc:
        K = _pinhole(_reals(doc["K"], 9, f"{where} K"), f"{where} K")
        dist = np.asarray(doc.get("dist") or [], dtype=object)
        if dist.size:
            if dist.size not in DIST_LENGTHS:
                raise Refused(f"{where} dist: {dist.size} values; OpenCV takes {', '.join(map(str, DIST_LENGTHS))}")
            dist = _reals(doc["dist"], dist.size, f"{where} dist")
        size = None
        if "width" in doc or "height" in doc:
            w, h = doc.get("width"), doc.get("height")
            if not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_SIDE for v in (w, h)):
                raise Refused(f"{where}: width and height must both be integers 1..{MAX_SIDE} (px), got {w!r}, {h!r}")
            size = (w, h)
        return Intrinsics(K, np.asarray(dist, dtype=np.float64).reshape(-1) if dist.size else np.zeros(5), size)
    if "cam_K" in doc:
        return Intrinsics(_pinhole(_reals(doc["cam_K"], 9, f"{where} cam_K"), f"{where} cam_K"), np.zeros(5))
    entries = [(k, v) for k, v in doc.items() if isinstance(v, dict) and "cam_K" in v]
    if not entries or len(entries) != len(doc):
        raise Refused(f"{where}: no \"K\" nor \"cam_K\" (keys: {sorted(doc)[:6]})")
    Ks = [_reals(v["cam_K"], 9, f"{where} entry {k!r} cam_K") for k, v in entries]
    if any(np.max(np.abs(K - Ks[0])) > 1e-9 for K in Ks):
        raise Refused(f"{where}: the scene_camera.json entries have different cam_K; give one entry")
    return Intrinsics(_pinhole(Ks[0], f"{where} entry {entries[0][0]!r} cam_K"), np.zeros(5))


# -- the robot's poses ----------------------------------------------------------------------

@dataclass(frozen=True)
class PoseRow:
    """One CSV row: an image name and the flange pose T_base_flange (4x4, metres) when it was taken."""

    image: str
    T_base_flange: np.ndarray
    line: int


def _rotation_columns(header: list[str], where: str) -> str:
    """'quat' (qw,qx,qy,qz) or 'rotvec' (rx,ry,rz): exactly one set must be present."""
    quat = {"qw", "qx", "qy", "qz"} <= set(header)
    rotvec = {"rx", "ry", "rz"} <= set(header)
    if quat == rotvec:
        raise Refused(f"{where}: the header needs image,x,y,z and either qw,qx,qy,qz or rx,ry,rz "
                      f"({'both' if quat else 'neither'} given; header: {','.join(header)[:120]})")
    return "quat" if quat else "rotvec"


def _flange_rotation(values: dict[str, float], kind: str, at: str) -> np.ndarray:
    """R_base_flange from a unit quaternion (w, x, y, z) or a rotation vector (axis * angle, radians)."""
    if kind == "quat":
        q = np.array([values["qw"], values["qx"], values["qy"], values["qz"]])
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > QUAT_TOLERANCE:
            raise Refused(f"{at}: quaternion norm {n:.6g}, expected 1 (order is qw,qx,qy,qz)")
        w, x, y, z = q / n
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
    rv = np.array([values["rx"], values["ry"], values["rz"]])
    if np.linalg.norm(rv) > 2 * math.pi + 1e-6:
        raise Refused(f"{at}: rotation vector |r| = {np.linalg.norm(rv):.4g} > 2 pi: radians expected, not degrees")
    return cv2.Rodrigues(rv)[0]


def _image_name(name: str, at: str) -> str:
    """A relative path inside --images (no absolute path, no '..'): the CSV must not point elsewhere."""
    p = PurePath(name)
    if not name or p.is_absolute() or ".." in p.parts or "\\" in name or "\x00" in name:
        raise Refused(f"{at}: image {name!r} must be a file name relative to --images")
    if p.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise Refused(f"{at}: image {name!r} is not .png, .jpg or .jpeg")
    return name


def load_poses_csv(path: str | Path, units: str = "m") -> list[PoseRow]:
    """The CSV of flange poses, one row per view (see docs/calibration.md).

    Header (names, any order, extra columns ignored): image,x,y,z then qw,qx,qy,qz (unit quaternion,
    w first) or rx,ry,rz (rotation vector, radians). x,y,z is the flange origin in the base frame in
    `units` (m or mm); the rotation is R_base_flange. Blank lines and lines starting with '#' are skipped.
    """
    path = Path(path)
    where = f"--poses {path}"
    try:
        text = _read_regular(path, "--poses", MAX_CSV_BYTES).decode("utf-8-sig")
    except UnicodeDecodeError:
        raise Refused(f"{where}: not UTF-8 text") from None
    lines = [(n, ln) for n, ln in enumerate(text.splitlines(), 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise Refused(f"{where}: empty (expected a header image,x,y,z,qw,qx,qy,qz and one row per view)")
    rows_in = list(csv.reader(io.StringIO("\n".join(ln for _, ln in lines))))
    header = [h.strip().lower() for h in rows_in[0]]
    missing = [c for c in ("image", "x", "y", "z") if c not in header]
    if missing or len(set(header)) != len(header):
        why = f"missing {','.join(missing)}" if missing else "a column is repeated"
        if missing and ";" in lines[0][1] and "," not in lines[0][1]:
            why += "; the file uses ';', comma-separated expected"
        raise Refused(f"{where} line {lines[0][0]}: header needs image,x,y,z once each ({why})")
    kind = _rotation_columns(header, f"{where} line {lines[0][0]}")
    numeric = ["x", "y", "z"] + (["qw", "qx", "qy", "qz"] if kind == "quat" else ["rx", "ry", "rz"])
    if len(rows_in) - 1 > MAX_CSV_ROWS:
        raise Refused(f"{where}: {len(rows_in) - 1} rows, over the {MAX_CSV_ROWS}-row cap")
    out: list[PoseRow] = []
    seen: dict[str, int] = {}
    for (line_no, _), row in zip(lines[1:], rows_in[1:]):
        at = f"{where} line {line_no}"
        if len(row) != len(header):
            raise Refused(f"{at}: {len(row)} fields, the header has {len(header)}")
        cells = dict(zip(header, (c.strip() for c in row)))
        image = _image_name(cells["image"], at)
        if image in seen:
            raise Refused(f"{at}: image {image!r} already on line {seen[image]}")
        seen[image] = line_no
        try:
            values = {c: float(cells[c]) for c in numeric}
        except ValueError:
            bad = next(c for c in numeric if not _is_float(cells[c]))
            raise Refused(f"{at}: {bad} = {cells[bad][:40]!r} is not a number") from None
        if not all(math.isfinite(v) for v in values.values()):
            raise Refused(f"{at}: non-finite value")
        t = np.array([values["x"], values["y"], values["z"]]) * UNIT_SCALE[units]
        if np.linalg.norm(t) > MAX_FLANGE_DISTANCE_M:
            hint = " (millimetres? pass --csv-units mm)" if units == "m" else ""
            raise Refused(f"{at}: flange {np.linalg.norm(t):.4g} m from the base, beyond "
                          f"{MAX_FLANGE_DISTANCE_M:g} m{hint}")
        out.append(PoseRow(image, make_T(_flange_rotation(values, kind, at), t), line_no))
    return out


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# -- motion check -----------------------------------------------------------------------------

@dataclass(frozen=True)
class MotionSpread:
    """How much the flange rotates between views: the largest relative angle, and how far the axes
    of the relative rotations of at least min_rotation_deg spread from their principal direction."""

    max_rotation_deg: float
    axis_spread_deg: float
    pairs: int  # relative rotations of at least min_rotation_deg


def motion_spread(T_base_flange: Sequence[np.ndarray], mode: str, min_rotation_deg: float) -> MotionSpread:
    """Relative rotations between every two views, as the solvers see them.

    eye-in-hand: R_ij = R_i^T R_j (the flange's motion in the flange frame, A in AX = XB);
    eye-to-hand: R_ij = R_i R_j^T (the same motion seen from the flange, in the base frame).
    Axes are lines (a ~ -a): their principal direction is the top eigenvector e of sum a a^T, and the
    spread is max arccos |a . e| (if two axes are d apart, one of them is at least d/2 from e).
    """
    Rs = [T[:3, :3] for T in T_base_flange]
    axes, max_angle = [], 0.0
    for i in range(len(Rs)):
        for j in range(i + 1, len(Rs)):
            Rij = Rs[i].T @ Rs[j] if mode == EYE_IN_HAND else Rs[i] @ Rs[j].T
            rv = cv2.Rodrigues(Rij)[0].ravel()
            angle = math.degrees(float(np.linalg.norm(rv)))
            max_angle = max(max_angle, angle)
            if angle >= min_rotation_deg:
                axes.append(rv / np.linalg.norm(rv))
    if len(axes) < 2:
        return MotionSpread(max_angle, 0.0, len(axes))
    A = np.array(axes)
    e = np.linalg.eigh(A.T @ A)[1][:, -1]
    spread = math.degrees(math.acos(float(np.clip(np.min(np.abs(A @ e)), 0.0, 1.0))))
    return MotionSpread(max_angle, spread, len(axes))


def check_motion(T_base_flange: Sequence[np.ndarray], mode: str, min_rotation_deg: float,
                 min_axis_spread_deg: float) -> MotionSpread:
    """Refused (one line) for fewer than MIN_VIEWS views or a motion set that leaves the solution
    undetermined: AX = XB needs rotations about at least two different axes (about one axis only,
    the translation along that axis is unobservable)."""
    n = len(T_base_flange)
    if n < MIN_VIEWS:
        raise Refused(f"{n} view{'s' if n != 1 else ''}: hand-eye calibration needs at least {MIN_VIEWS} views "
                      f"with rotations about at least two different axes (10-20 views recommended)")
    m = motion_spread(T_base_flange, mode, min_rotation_deg)
    if m.pairs == 0:
        raise Refused(f"degenerate motion: the flange rotates by at most {m.max_rotation_deg:.2f} deg between views "
                      f"(need >= {min_rotation_deg:g} deg, about at least two axes; 20-40 deg recommended)")
    if m.pairs == 1:
        raise Refused(f"degenerate motion: only one pair of views differs by >= {min_rotation_deg:g} deg in "
                      "rotation; tilt the flange about at least two different axes")
    if m.axis_spread_deg < min_axis_spread_deg:
        raise Refused(f"degenerate motion: the rotations between views are all about nearly one axis (axes "
                      f"spread {m.axis_spread_deg:.2f} deg < {min_axis_spread_deg:g} deg); tilt the flange "
                      f"about at least two different axes")
    return m


# -- detection --------------------------------------------------------------------------------

@dataclass
class View:
    """A usable view: the board's corners, the PnP pose T_cam_board and the robot's T_base_flange."""

    image: str
    obj: np.ndarray  # (n,3) corners in the board frame, metres
    img: np.ndarray  # (n,2) detected corners, px
    T_cam_board: np.ndarray
    T_base_flange: np.ndarray
    pnp_rms_px: float


def _gray(img: np.ndarray) -> np.ndarray | None:
    """8-bit grey from 8-bit grey, BGR or BGRA as stored; None for anything else (16-bit, 2 channels)."""
    if img.dtype != np.uint8:
        return None
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return None


def board_pose(gray: np.ndarray, board: "cv2.aruco.CharucoBoard", detector: "cv2.aruco.CharucoDetector",
               intr: Intrinsics, min_corners: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | str:
    """(obj (n,3), img (n,2), T_cam_board, PnP rms px) of the board in a grey image, or why not (a str).

    PnP: IPPE (made for planar targets; the better of its two solutions) then Levenberg-Marquardt.
    """
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    n_corners = 0 if ids is None else len(ids)
    if n_corners < min_corners:
        return (f"board not found ({n_markers} markers, {n_corners} ChArUco corners; need {min_corners} corners)"
                if n_markers else "board not found (no marker of the dictionary)")
    if board.checkCharucoCornersCollinear(ids):
        return f"board corners collinear ({n_corners} corners on one line): the pose is undetermined"
    obj, img = board.matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    ok, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, intr.K, intr.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return "board found but PnP failed"
    k = int(np.argmin(np.asarray(errs).ravel()))
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intr.K, intr.dist, rvecs[k].copy(), tvecs[k].copy())
    proj = cv2.projectPoints(obj, rvec, tvec, intr.K, intr.dist)[0].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))))
    T = make_T(cv2.Rodrigues(rvec)[0], tvec)
    if T[2, 3] <= 0:
        return "board pose behind the camera (wrong intrinsics?)"
    return obj, img, T, rms


def detect_views(rows: Sequence[PoseRow], images_dir: Path, board: "cv2.aruco.CharucoBoard", intr: Intrinsics,
                 min_corners: int, max_view_rms: float) -> tuple[list[View], list[tuple[str, str]]]:
    """The usable views, and (image, reason) for each skipped one."""
    detector = cv2.aruco.CharucoDetector(board)
    views: list[View] = []
    skipped: list[tuple[str, str]] = []
    size = intr.size
    for row in rows:
        try:
            img = read_image(images_dir / row.image, row.image, MAX_SIDE, "calibration")
        except ValueError as e:  # its message starts with the image name
            skipped.append((row.image, str(e).split(": ", 1)[-1]))
            continue
        gray = _gray(img)
        if gray is None:
            skipped.append((row.image, f"{img.dtype} {img.shape} image: 8-bit grey, BGR or BGRA expected"))
            continue
        h, w = gray.shape
        if size is None:  # without a size in the intrinsics, the first readable image sets it
            size = (w, h)
        if (w, h) != size:
            skipped.append((row.image, f"image is {w}x{h} px, the intrinsics are for {size[0]}x{size[1]}"))
            continue
        cx, cy = intr.K[0, 2], intr.K[1, 2]
        if not (0 < cx < w and 0 < cy < h):
            skipped.append((row.image, f"principal point ({cx:.0f}, {cy:.0f}) outside the {w}x{h} image: "
                                       "intrinsics for another resolution?"))
            continue
        found = board_pose(gray, board, detector, intr, min_corners)
        if isinstance(found, str):
            skipped.append((row.image, found))
            continue
        obj, pts, T, rms = found
        if rms > max_view_rms:
            skipped.append((row.image, f"PnP reprojection rms {rms:.2f} px > --max-view-rms {max_view_rms:g} "
                                       "(blur? wrong intrinsics or board flags?)"))
            continue
        views.append(View(row.image, obj, pts, T, row.T_base_flange, rms))
    return views, skipped


# -- solving ----------------------------------------------------------------------------------

def board_in_fixed_frame(mode: str, H: np.ndarray, T_base_flange: np.ndarray, T_cam_board: np.ndarray) -> np.ndarray:
    """G_i, one view's estimate of G through the camera chain.

    eye-to-hand: T_flange_board_i = T_base_flange_i^-1 H T_cam_board_i   (H = T_base_cam)
    eye-in-hand: T_base_board_i   = T_base_flange_i H T_cam_board_i      (H = T_flange_cam)
    """
    if mode == EYE_TO_HAND:
        return inv_T(T_base_flange) @ H @ T_cam_board
    return T_base_flange @ H @ T_cam_board


def predicted_cam_board(mode: str, H: np.ndarray, G: np.ndarray, T_base_flange: np.ndarray) -> np.ndarray:
    """T_cam_board predicted from the robot's pose and the unknowns (no image involved).

    eye-to-hand: H^-1 T_base_flange G;   eye-in-hand: (T_base_flange H)^-1 G.
    """
    if mode == EYE_TO_HAND:
        return inv_T(H) @ T_base_flange @ G
    return inv_T(T_base_flange @ H) @ G


def chain_residuals(mode: str, H: np.ndarray, G: np.ndarray, views: Sequence[View], intr: Intrinsics) -> np.ndarray:
    """(sum n_i * 2,) projected minus detected corners (px), the board posed by predicted_cam_board."""
    res = []
    for v in views:
        T = predicted_cam_board(mode, H, G, v.T_base_flange)
        rvec = cv2.Rodrigues(T[:3, :3])[0]
        proj = cv2.projectPoints(v.obj, rvec, T[:3, 3], intr.K, intr.dist)[0].reshape(-1, 2)
        res.append((proj - v.img).ravel())
    return np.concatenate(res)


def rms(res: np.ndarray) -> float:
    """RMS point distance (px) of stacked (dx, dy) residuals."""
    return float(np.sqrt(np.mean(res.reshape(-1, 2) ** 2) * 2))


def closed_forms(mode: str, views: Sequence[View]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{method: (H, G)} from every OpenCV closed form that returns a finite rigid transform.

    cv2.calibrateHandEye solves AX = XB for X = T_gripper_cam given T_base_gripper_i and T_cam_target_i;
    for eye-to-hand OpenCV's documented substitution passes T_gripper_base_i instead and gets T_base_cam.
    G is then the chordal mean of the per-view G_i (board_in_fixed_frame).
    cv2.calibrateRobotWorldHandEye solves A_i X = Z B_i with A_i = T_cam_board_i:
      eye-in-hand: B_i = T_flange_base_i, X = T_board_base,   Z = T_cam_flange;
      eye-to-hand: B_i = T_base_flange_i, X = T_board_flange, Z = T_cam_base   (robot base and
      flange swap roles: T_cam_board_i T_board_flange = T_cam_base T_base_flange_i);
    in both H = Z^-1 and G = X^-1.
    """
    R_cb = [v.T_cam_board[:3, :3] for v in views]
    t_cb = [v.T_cam_board[:3, 3].reshape(3, 1) for v in views]
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    robot = [v.T_base_flange if mode == EYE_IN_HAND else inv_T(v.T_base_flange) for v in views]
    for name, flag in HAND_EYE_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye([T[:3, :3] for T in robot], [T[:3, 3].reshape(3, 1) for T in robot],
                                        R_cb, t_cb, method=flag)
        except cv2.error:
            continue
        if np.all(np.isfinite(R)) and np.all(np.isfinite(t)):
            H = make_T(project_so3(R), t)
            out[name] = (H, mean_transform([board_in_fixed_frame(mode, H, v.T_base_flange, v.T_cam_board)
                                            for v in views]))
    B = [inv_T(v.T_base_flange) if mode == EYE_IN_HAND else v.T_base_flange for v in views]
    for name, flag in ROBOT_WORLD_METHODS.items():
        try:
            R_x, t_x, R_z, t_z = cv2.calibrateRobotWorldHandEye(
                R_cb, t_cb, [T[:3, :3] for T in B], [T[:3, 3].reshape(3, 1) for T in B], method=flag)
        except cv2.error:
            continue
        if all(np.all(np.isfinite(a)) for a in (R_x, t_x, R_z, t_z)):
            out[name] = (inv_T(make_T(project_so3(R_z), t_z)), inv_T(make_T(project_so3(R_x), t_x)))
    return out


@dataclass
class Consistency:
    """Per view, how far its G_i lies from G: board centre distance (mm) and rotation angle (deg)."""

    mm: np.ndarray
    deg: np.ndarray

    def line(self, names: Sequence[str]) -> str:
        i, j = int(np.argmax(self.mm)), int(np.argmax(self.deg))
        return (f"rms {math.sqrt(np.mean(self.mm ** 2)):.2f} mm / {math.sqrt(np.mean(self.deg ** 2)):.3f} deg, "
                f"max {self.mm[i]:.2f} mm ({names[i]}) / {self.deg[j]:.3f} deg ({names[j]})")


def consistency(mode: str, H: np.ndarray, G: np.ndarray, views: Sequence[View], centre: np.ndarray) -> Consistency:
    """|G_i c - G c| (mm) and angle(G_R^T G_i_R) (deg) for each view, c the board centre."""
    mm, deg = [], []
    c = np.append(centre, 1.0)
    for v in views:
        Gi = board_in_fixed_frame(mode, H, v.T_base_flange, v.T_cam_board)
        mm.append(1000.0 * float(np.linalg.norm((Gi @ c - G @ c)[:3])))
        deg.append(float(rotation_angle_deg(G[:3, :3].T @ Gi[:3, :3])))
    return Consistency(np.array(mm), np.array(deg))


@dataclass
class Solution:
    """The chosen H and G, the closed form that gave them, and its chain reprojection rms (px)."""

    H: np.ndarray
    G: np.ndarray
    method: str
    rms_px: float
    candidates: dict[str, float] = field(default_factory=dict)  # closed form -> chain rms px


def solve(mode: str, views: Sequence[View], intr: Intrinsics) -> Solution:
    """The closed form with the lowest chain reprojection rms (module docstring: why no refinement)."""
    forms = closed_forms(mode, views)
    if not forms:
        raise Refused("every OpenCV hand-eye solver failed on these views")
    scores = {name: rms(chain_residuals(mode, H, G, views, intr)) for name, (H, G) in forms.items()}
    best = min(scores, key=scores.get)
    return Solution(*forms[best], method=best, rms_px=scores[best], candidates=scores)


# -- output -------------------------------------------------------------------------------------

def _json_text(value: Any, indent: int = 0) -> str:
    """JSON with each list of numbers on one line (a 4x4 reads as four rows)."""
    pad = "  " * (indent + 1)
    if isinstance(value, dict):
        items = [f"{pad}{json.dumps(k)}: {_json_text(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        return "[\n" + ",\n".join(pad + _json_text(v, indent + 1) for v in value) + "\n" + "  " * indent + "]"
    return json.dumps(value)


def extrinsic_document(mode: str, sol: Solution, views: Sequence[View], skipped: Sequence[tuple[str, str]],
                       cons: Consistency, spec: BoardSpec) -> dict:
    """{"camera_to_base" | "camera_to_flange": 4x4 row-major (metres), "calibration": what produced it}."""
    key, other = (("camera_to_base", "board_to_flange") if mode == EYE_TO_HAND
                  else ("camera_to_flange", "board_to_base"))
    return {
        key: [[float(x) for x in row] for row in sol.H],
        "calibration": {
            "mode": mode,
            "method": sol.method,
            "views_used": len(views),
            "views_skipped": [name for name, _ in skipped],
            "chain_reprojection_rms_px": round(sol.rms_px, 4),
            "board_consistency_frame": "flange" if mode == EYE_TO_HAND else "base",
            "board_consistency_rms_mm": round(float(np.sqrt(np.mean(cons.mm ** 2))), 4),
            "board_consistency_max_mm": round(float(np.max(cons.mm)), 4),
            "board_consistency_rms_deg": round(float(np.sqrt(np.mean(cons.deg ** 2))), 5),
            "board_consistency_max_deg": round(float(np.max(cons.deg)), 5),
            "board": {"squares_x": spec.squares_x, "squares_y": spec.squares_y, "square_length_m": spec.square_m,
                      "marker_length_m": spec.marker_m, "dictionary": spec.dictionary.upper(),
                      "legacy_pattern": spec.legacy},
            other: [[float(x) for x in row] for row in sol.G],
        },
    }


def write_extrinsic(path: Path, doc: dict, mode: str) -> np.ndarray:
    """Write doc atomically (temp file + rename) after reading it back the way its user will.

    eye-to-hand: firmware_bridge.transform.CameraToBase.load (what `run --extrinsic` calls) must accept the
    file and return the matrix written; eye-in-hand: the same rigid-transform checks on camera_to_flange.
    Returns the 4x4 as read back. OSError when the folder cannot be written; TransformError when the
    result fails the checks (nothing is left behind).
    """
    from firmware_bridge.transform import CameraToBase

    key = "camera_to_base" if mode == EYE_TO_HAND else "camera_to_flange"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(_json_text(doc) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if mode == EYE_TO_HAND:
            back = CameraToBase.load(tmp).matrix()
        else:
            back = CameraToBase(json.loads(Path(tmp).read_text())[key]).matrix()
        if np.max(np.abs(back - np.asarray(doc[key]))) > 1e-9:
            raise OSError(f"{key} read back from {tmp} differs from what was written")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return back


# -- command ------------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                epilog="CSV: image,x,y,z,qw,qx,qy,qz (or rx,ry,rz radians), the flange pose in the "
                                       "robot base frame; see docs/calibration.md")
    p.add_argument("--mode", required=True, choices=(EYE_TO_HAND, EYE_IN_HAND),
                   help="eye-to-hand: camera fixed, board on the gripper; eye-in-hand: camera on the arm, board fixed")
    p.add_argument("--images", required=True, help="folder of the views (png/jpg) named in the CSV")
    p.add_argument("--poses", required=True, help="CSV: one row per view, image name + flange pose in the base frame")
    p.add_argument("--csv-units", choices=tuple(UNIT_SCALE), default="m", help="unit of x,y,z in the CSV (default m)")
    p.add_argument("--intrinsics", required=True,
                   help='JSON {"K": 3x3, "dist": [...]} or a BOP scene_camera.json (entry or file)')
    p.add_argument("--squares-x", type=int, required=True, help="board squares along x")
    p.add_argument("--squares-y", type=int, required=True, help="board squares along y")
    p.add_argument("--square-length", type=float, required=True, help="chessboard square side, metres")
    p.add_argument("--marker-length", type=float, required=True, help="ArUco marker side, metres")
    p.add_argument("--dictionary", required=True, help="ArUco dictionary, e.g. DICT_4X4_50, DICT_5X5_100")
    p.add_argument("--legacy-pattern", action="store_true",
                   help="board from OpenCV < 4.6 with an even --squares-y (first square pattern differs)")
    p.add_argument("--output", "-o", required=True, help="extrinsic JSON to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --output")
    p.add_argument("--min-corners", type=int, default=6, help="ChArUco corners a view needs (default 6)")
    p.add_argument("--max-view-rms", type=float, default=2.0,
                   help="skip a view whose own PnP reprojection rms exceeds this (px, default 2)")
    p.add_argument("--min-rotation-deg", type=float, default=5.0,
                   help="relative rotations smaller than this do not count as motion (default 5)")
    p.add_argument("--min-axis-spread-deg", type=float, default=10.0,
                   help="refuse when the rotation axes spread less than this (default 10)")
    return p


def _err(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr)


def _fmt_T(T: np.ndarray) -> str:
    rv = cv2.Rodrigues(T[:3, :3])[0].ravel()
    return (f"t = [{T[0, 3]:+.4f}, {T[1, 3]:+.4f}, {T[2, 3]:+.4f}] m, rotation {math.degrees(np.linalg.norm(rv)):.2f} "
            f"deg about [{', '.join(f'{x:+.3f}' for x in rv / (np.linalg.norm(rv) or 1.0))}]")


def main(argv: list[str]) -> int:
    """`rcvpose-edge calibrate ...`; returns the exit code (module docstring)."""
    try:
        a = _parser().parse_args(argv)
    except SystemExit as e:  # argparse: 2 after a usage error, 0 after --help
        return int(e.code or 0)
    spec = BoardSpec(a.squares_x, a.squares_y, a.square_length, a.marker_length, a.dictionary, a.legacy_pattern)
    images = Path(a.images)
    try:
        if a.min_corners < 4 or not a.max_view_rms > 0 or not a.min_rotation_deg > 0 or a.min_axis_spread_deg < 0:
            raise Refused("--min-corners must be >= 4, --max-view-rms and --min-rotation-deg > 0, "
                          "--min-axis-spread-deg >= 0")
        if Path(a.output).suffix.lower() != ".json":
            raise Refused(f"--output {a.output}: must end in .json (the extrinsic is read as JSON)")
        board = make_board(spec)
        intr = load_intrinsics(a.intrinsics)
        if not images.is_dir():
            raise Refused(f"--images {images}: not a folder")
        rows = load_poses_csv(a.poses, a.csv_units)
        check_motion([r.T_base_flange for r in rows], a.mode, a.min_rotation_deg, a.min_axis_spread_deg)
        inputs = [a.poses, a.intrinsics] + [images / r.image for r in rows]
        out = check_output_file("--output", a.output, inputs, a.overwrite)
    except (Refused, OutputError) as e:
        _err(f"refusing: {e}")
        return int(ExitCode.REFUSED)

    views, skipped = detect_views(rows, images, board, intr, a.min_corners, a.max_view_rms)
    for name, why in skipped:
        print(f"{PROG}: skipping {name}: {why}", file=sys.stderr)
    print(f"{len(rows)} views in {a.poses}: {len(views)} usable, {len(skipped)} skipped")
    try:
        check_motion([v.T_base_flange for v in views], a.mode, a.min_rotation_deg, a.min_axis_spread_deg)
    except Refused as e:
        _err(f"not enough usable views: {e}")
        return TOO_FEW_VIEWS
    try:
        sol = solve(a.mode, views, intr)
    except Refused as e:
        _err(f"not enough usable views: {e}")
        return TOO_FEW_VIEWS
    names = [v.image for v in views]
    cons = consistency(a.mode, sol.H, sol.G, views, spec.centre())
    frame = "flange" if a.mode == EYE_TO_HAND else "base"
    print("closed forms (chain reprojection rms px): "
          + ", ".join(f"{k} {v:.3f}" for k, v in sorted(sol.candidates.items(), key=lambda kv: kv[1])))
    print(f"kept: {sol.method} (lowest chain reprojection rms)")
    print(f"chain reprojection: rms {sol.rms_px:.3f} px over {len(views)} views "
          f"(per-view PnP alone: rms {math.sqrt(np.mean([v.pnp_rms_px ** 2 for v in views])):.3f} px)")
    print(f"board pose in {frame} across views: {cons.line(names)}")
    if np.max(cons.mm) > 5.0 or np.max(cons.deg) > 0.5:
        print(f"warning: a view is {np.max(cons.mm):.1f} mm / {np.max(cons.deg):.2f} deg off; check that CSV row "
              "(image order, units, tool frame), the board flags and the intrinsics")
    try:
        doc = extrinsic_document(a.mode, sol, views, skipped, cons, spec)
        T = write_extrinsic(out, doc, a.mode)
    except (OSError, ValueError) as e:
        _err(f"cannot write {out}: {' '.join(str(e).split())}")
        return int(ExitCode.OUTPUT_FAILED)
    if a.mode == EYE_TO_HAND:
        print(f"camera_to_base (T_base_cam): {_fmt_T(T)}")
        print(f"wrote {out}: use it with `rcvpose-edge run --extrinsic {out}`")
    else:
        print(f"camera_to_flange (T_flange_cam): {_fmt_T(T)}")
        print(f"wrote {out}: camera_to_flange, NOT usable by `run --extrinsic` (the camera moves with the arm: "
              "camera_to_base = T_base_flange(at capture) @ camera_to_flange needs the live flange pose)")
    return int(ExitCode.OK)
