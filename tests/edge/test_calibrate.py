"""`rcvpose-edge calibrate` end to end on rendered ChArUco views.

The board image comes from cv2 (CharucoBoard.generateImage) and is warped into
a 640x480 camera (known K, and lens distortion for eye-to-hand) by the exact
board-plane homography of a known T_cam_board, per output pixel (undistorted
ray -> board plane -> board-image pixel, cv2.remap), onto a grey background,
with pixel noise. The flange poses follow from a ground-truth hand-eye
transform and get a little noise (0.2 mm, 0.02 deg per axis) before they go
into the CSV. Nothing is mocked: the command reads the files it would read
on a real cell.
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge.calibrate import main
from firmware_bridge.transform import CameraToBase, TransformError

ROOT = Path(__file__).resolve().parents[2]
W, H = 640, 480
K = np.array([[620.0, 0.0, 322.0], [0.0, 618.0, 236.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.08, 0.03, 0.0005, -0.0004, 0.0])
SQX, SQY, SQ, MK, DICT = 7, 5, 0.04, 0.03, "DICT_4X4_50"
PX_PER_M, MARGIN_PX = 2000.0, 40  # the board image: 2000 px per metre, a 2 cm white border
N_VIEWS = 14
FLANGE_NOISE_M, FLANGE_NOISE_DEG, PIXEL_NOISE = 0.2e-3, 0.02, 2.0
TOL_MM, TOL_DEG = 2.0, 0.2
BOARD_FLAGS = ["--squares-x", str(SQX), "--squares-y", str(SQY), "--square-length", str(SQ),
               "--marker-length", str(MK), "--dictionary", DICT]


def T_of(rotvec, t) -> np.ndarray:
    """4x4 from a rotation vector (rad) and a translation (m)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R.T, -R.T @ t
    return out


def errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) of T against T_true."""
    dt = 1000.0 * np.linalg.norm(T[:3, 3] - T_true[:3, 3])
    dR = np.degrees(Rotation.from_matrix(T_true[:3, :3].T @ T[:3, :3]).magnitude())
    return float(dt), float(dR)


# -- rendering ---------------------------------------------------------------------------------

def board_image() -> np.ndarray:
    """The board as printed: generateImage at PX_PER_M, slightly blurred so the warp does not alias."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICT))
    board = cv2.aruco.CharucoBoard((SQX, SQY), SQ, MK, d)
    size = (int(SQX * SQ * PX_PER_M) + 2 * MARGIN_PX, int(SQY * SQ * PX_PER_M) + 2 * MARGIN_PX)
    return cv2.GaussianBlur(board.generateImage(size, marginSize=MARGIN_PX), (0, 0), 1.0)


def camera_rays(dist: np.ndarray) -> np.ndarray:
    """(H*W, 3) undistorted normalised rays (x, y, 1) of every pixel centre of the 640x480 camera."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)
    xy = cv2.undistortPoints(pix, K, dist, None, None, criteria=crit).reshape(-1, 2)
    return np.hstack([xy, np.ones((len(xy), 1))])


def render(board_img: np.ndarray, rays: np.ndarray, T_cam_board: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The camera's view of the board at T_cam_board: each pixel's ray meets the plane z_board = 0 at
    (X, Y) = Hn^-1 ray, Hn = [r1 r2 t]; that point is board-image pixel (X s + m - 0.5, Y s + m - 0.5)."""
    Hn = np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]])
    p = rays @ np.linalg.inv(Hn).T
    ok = p[:, 2] > 1e-9  # rays that meet the plane in front of the camera
    X = np.where(ok, p[:, 0] / np.where(ok, p[:, 2], 1), -1e3)
    Y = np.where(ok, p[:, 1] / np.where(ok, p[:, 2], 1), -1e3)
    map_x = (X * PX_PER_M + MARGIN_PX - 0.5).reshape(H, W).astype(np.float32)
    map_y = (Y * PX_PER_M + MARGIN_PX - 0.5).reshape(H, W).astype(np.float32)
    img = cv2.remap(board_img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    noisy = img.astype(np.float64) + rng.normal(0.0, PIXEL_NOISE, img.shape)
    return cv2.cvtColor(np.clip(noisy, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def board_poses(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """T_cam_board for n views: centre 0.45-0.6 m ahead, tilted 12-35 deg about varied axes, rolled +-40 deg."""
    centre = np.array([SQX * SQ / 2, SQY * SQ / 2, 0.0])
    out = []
    for _ in range(n):
        phi = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(12, 35)) * np.array([np.cos(phi), np.sin(phi), 0.0])
        roll = Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-40, 40))])
        R = (Rotation.from_rotvec(tilt) * roll).as_matrix()
        p = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.45, 0.6)])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p - R @ centre
        out.append(T)
    return out


def noisy_flange(T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """T_base_flange as a controller reports it: 0.2 mm and 0.02 deg (per axis) of noise."""
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.radians(rng.normal(0, FLANGE_NOISE_DEG, 3))).as_matrix()
    out[:3, 3] += rng.normal(0, FLANGE_NOISE_M, 3)
    return out


def write_csv(path: Path, names: list[str], flanges: list[np.ndarray], rotation: str = "quat") -> None:
    """The documented CSV: image,x,y,z,qw,qx,qy,qz (or rx,ry,rz radians), metres."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "x", "y", "z"] + (["qw", "qx", "qy", "qz"] if rotation == "quat" else ["rx", "ry", "rz"]))
        for name, T in zip(names, flanges):
            r = Rotation.from_matrix(T[:3, :3])
            rot = list(np.roll(r.as_quat(), 1)) if rotation == "quat" else list(r.as_rotvec())
            w.writerow([name] + [f"{v:.9f}" for v in list(T[:3, 3]) + rot])


def make_cell(tmp: Path, mode: str, seed: int) -> dict:
    """Render a calibration set; returns paths, the truth and the flange poses (noisy, as in the CSV)."""
    rng = np.random.default_rng(seed)
    tmp.mkdir(parents=True)
    (tmp / "images").mkdir()
    if mode == "eye-to-hand":  # H = T_base_cam, G = T_flange_board
        H_true = T_of([2.2, -0.3, 0.4], [0.95, 0.15, 0.75])
        G_true = T_of([0.1, -0.2, 1.3], [0.02, -0.03, 0.07])
        dist = DIST
        (tmp / "camera.json").write_text(json.dumps({"K": K.tolist(), "dist": dist.tolist(), "width": W, "height": H}))
    else:  # H = T_flange_cam, G = T_base_board; intrinsics as a BOP scene_camera.json (undistorted images)
        H_true = T_of([0.05, -0.1, 1.6], [0.06, -0.035, 0.09])
        G_true = T_of([3.0, 0.2, -0.1], [0.55, -0.1, 0.02])
        dist = np.zeros(5)
        (tmp / "camera.json").write_text(json.dumps({"0": {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}}))
    rays, img = camera_rays(dist), board_image()
    names, flanges = [], []
    for i, T_cb in enumerate(board_poses(rng, N_VIEWS)):
        if mode == "eye-to-hand":  # H T_cam_board = T_base_flange G
            T_bf = H_true @ T_cb @ inv(G_true)
        else:  # T_base_flange H T_cam_board = G
            T_bf = G_true @ inv(T_cb) @ inv(H_true)
        name = f"view_{i:02d}.png"
        cv2.imwrite(str(tmp / "images" / name), render(img, rays, T_cb, rng))
        names.append(name)
        flanges.append(noisy_flange(T_bf, rng))
    return {"dir": tmp, "H": H_true, "G": G_true, "names": names, "flanges": flanges}


def args(cell: dict, mode: str, out: Path, csv_name: str = "poses.csv") -> list[str]:
    d = cell["dir"]
    return ["--mode", mode, "--images", str(d / "images"), "--poses", str(d / csv_name),
            "--intrinsics", str(d / "camera.json"), *BOARD_FLAGS, "--output", str(out)]


@pytest.fixture(scope="module")
def eye_to_hand(tmp_path_factory) -> dict:
    cell = make_cell(tmp_path_factory.mktemp("cal") / "e2h", "eye-to-hand", seed=1)
    # one view without the board: reported by name and skipped
    cv2.imwrite(str(cell["dir"] / "images" / "empty.png"), np.full((H, W, 3), 128, np.uint8))
    write_csv(cell["dir"] / "poses.csv", cell["names"] + ["empty.png"], cell["flanges"] + [cell["flanges"][0]])
    return cell


@pytest.fixture(scope="module")
def eye_in_hand(tmp_path_factory) -> dict:
    cell = make_cell(tmp_path_factory.mktemp("cal") / "eih", "eye-in-hand", seed=2)
    write_csv(cell["dir"] / "poses.csv", cell["names"], cell["flanges"], rotation="rotvec")
    return cell


# -- tests ---------------------------------------------------------------------------------------

def test_eye_to_hand_in_process(eye_to_hand, tmp_path, capsys):
    out = tmp_path / "camera_to_base.json"
    assert main(args(eye_to_hand, "eye-to-hand", out)) == 0
    cap = capsys.readouterr()
    assert "skipping empty.png: board not found" in cap.err
    assert f"{N_VIEWS + 1} views" in cap.out and f"{N_VIEWS} usable, 1 skipped" in cap.out
    assert "--extrinsic" in cap.out
    T = CameraToBase.load(out).matrix()  # exactly what `run --extrinsic` reads
    dt, dR = errors(T, eye_to_hand["H"])
    assert dt < TOL_MM and dR < TOL_DEG, (dt, dR, cap.out)
    doc = json.loads(out.read_text())
    assert doc["calibration"]["views_skipped"] == ["empty.png"]
    assert errors(np.array(doc["calibration"]["board_to_flange"]), eye_to_hand["G"])[0] < TOL_MM
    assert doc["calibration"]["board_consistency_rms_mm"] < 1.0

    # an existing output is refused without --overwrite, replaced with it
    assert main(args(eye_to_hand, "eye-to-hand", out)) == 2
    assert "exists (pass --overwrite" in capsys.readouterr().err
    assert main(args(eye_to_hand, "eye-to-hand", out) + ["--overwrite"]) == 0
    assert np.allclose(CameraToBase.load(out).matrix(), T)


def test_eye_in_hand_subprocess(eye_in_hand, tmp_path):
    out = tmp_path / "camera_to_flange.json"
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    p = subprocess.run([sys.executable, "-m", "edge.cli", "calibrate", *args(eye_in_hand, "eye-in-hand", out)],
                       capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert "NOT usable by `run --extrinsic`" in p.stdout
    doc = json.loads(out.read_text())
    dt, dR = errors(np.array(doc["camera_to_flange"]), eye_in_hand["H"])
    assert dt < TOL_MM and dR < TOL_DEG, (dt, dR, p.stdout)
    assert errors(np.array(doc["calibration"]["board_to_base"]), eye_in_hand["G"])[0] < TOL_MM
    with pytest.raises(TransformError, match="no \"camera_to_base\" key"):
        CameraToBase.load(out)  # `run --extrinsic` refuses it rather than treating the flange as the base


def test_degenerate_motion_refused(eye_to_hand, tmp_path, capsys):
    names = eye_to_hand["names"]
    R0 = Rotation.from_rotvec([0.3, 2.0, 0.1]).as_matrix()
    one_axis = [np.block([[Rotation.from_rotvec([0, 0, np.radians(a)]).as_matrix() @ R0, np.c_[[0.5, 0.1 * k, 0.3]]],
                          [np.zeros((1, 3)), np.ones((1, 1))]]) for k, a in enumerate((0, 20, 40, 60, 80))]
    write_csv(eye_to_hand["dir"] / "one_axis.csv", names[:5], one_axis)
    out = tmp_path / "x.json"
    assert main(args(eye_to_hand, "eye-to-hand", out, "one_axis.csv")) == 2
    err = capsys.readouterr().err
    assert "degenerate motion" in err and "nearly one axis" in err and len(err.strip().splitlines()) == 1

    write_csv(eye_to_hand["dir"] / "two.csv", names[:2], eye_to_hand["flanges"][:2])
    assert main(args(eye_to_hand, "eye-in-hand", out, "two.csv")) == 2
    err = capsys.readouterr().err
    assert "2 views" in err and "at least 3" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_too_few_usable_views(eye_to_hand, tmp_path, capsys):
    # 4 rows with enough motion, but 2 of them show no board: 2 usable views -> 3
    names = eye_to_hand["names"][:2] + ["empty.png", "missing.png"]
    write_csv(eye_to_hand["dir"] / "few.csv", names, eye_to_hand["flanges"][:4])
    assert main(args(eye_to_hand, "eye-to-hand", tmp_path / "x.json", "few.csv")) == 3
    err = capsys.readouterr().err
    assert "skipping empty.png: board not found" in err and "skipping missing.png: " in err and "no such file" in err
    assert "not enough usable views" in err
    assert not (tmp_path / "x.json").exists()


def test_bad_csv_refused(eye_to_hand, tmp_path, capsys):
    d = eye_to_hand["dir"]
    (d / "mm.csv").write_text("image,x,y,z,qw,qx,qy,qz\n" + "".join(
        f"{n},450.0,120.0,300.0,1,0,0,0\n" for n in eye_to_hand["names"][:3]))
    assert main(args(eye_to_hand, "eye-to-hand", tmp_path / "x.json", "mm.csv")) == 2
    assert "--csv-units mm" in capsys.readouterr().err
    (d / "hdr.csv").write_text("image,x,y,z,a,b,c\nview_00.png,0,0,0,0,0,0\n")
    assert main(args(eye_to_hand, "eye-to-hand", tmp_path / "x.json", "hdr.csv")) == 2
    assert "qw,qx,qy,qz or rx,ry,rz" in capsys.readouterr().err
