"""BOP results CSV: one row per estimate, as the BOP toolkit reads it.

    scene_id,im_id,obj_id,score,R,t,time

R: 9 numbers row-major, t: 3 numbers in millimetres, each field's numbers
separated by spaces; time: seconds spent on the whole image (the same on
every row of that image), -1 when unknown.
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import IO

import numpy as np

HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def format_row(scene_id: int, im_id: int, obj_id: int, score: float, R: np.ndarray, t_m: np.ndarray,
               time_s: float) -> list[str]:
    """One CSV row; t_m in metres is written in millimetres."""
    R = np.asarray(R, np.float64).reshape(9)
    t_mm = np.asarray(t_m, np.float64).reshape(3) * 1000.0
    return [str(int(scene_id)), str(int(im_id)), str(int(obj_id)), f"{float(score):.6f}",
            " ".join(f"{x:.8f}" for x in R), " ".join(f"{x:.4f}" for x in t_mm), f"{float(time_s):.6f}"]


class ResultsWriter:
    """Write estimates to a BOP results CSV; flushes every row, so a crash loses nothing.

    An existing file is refused (FileExistsError) unless overwrite.
    """

    def __init__(self, path: str | Path, overwrite: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] = open(self.path, "w" if overwrite else "x", newline="")
        self._w = csv.writer(self._f, lineterminator="\n")
        self._w.writerow(HEADER)
        self.rows = 0

    def add(self, scene_id: int, im_id: int, obj_id: int, score: float, R, t_m, time_s: float) -> None:
        self._w.writerow(format_row(scene_id, im_id, obj_id, score, R, t_m, time_s))
        self._f.flush()
        self.rows += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_results(path: str | Path) -> list[dict]:
    """Parse a BOP results CSV back: dicts with R (3,3), t (3,) metres and the other fields."""
    out = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            out.append({"scene_id": int(row["scene_id"]), "im_id": int(row["im_id"]),
                        "obj_id": int(row["obj_id"]), "score": float(row["score"]),
                        "R": np.array(row["R"].split(), np.float64).reshape(3, 3),
                        "t": np.array(row["t"].split(), np.float64) / 1000.0,
                        "time": float(row["time"])})
    return out
