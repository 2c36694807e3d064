"""The inputs of a calibration, saved so that its result can be recomputed (``--from-recording DIR``).

A recording is a folder with ``manifest.json`` (version 1), the images (PNG, lossless) and, for the F/T,
``samples.npz``; the command adds ``result.json``. One can also be written by hand for a cell the command
cannot drive (joint positions in radians, transforms as 4×4 nested lists, base frame, metres)::

    intrinsics  {"pbvic_calibration": 1, "kind": "intrinsics", "board": "checkerboard:10x7:30",
                 "distortion": "standard", "images": ["images/view_00.png", ...]}
    extrinsics  {"pbvic_calibration": 1, "kind": "extrinsics", "board": ..., "gripper_frame": "flange",
                 "camera": {"width": 640, "height": 480, "fx": ..., "fy": ..., "cx": ..., "cy": ...,
                            "distortion": [k1, k2, p1, p2, k3]},
                 "views": [{"name": "pose_000", "image": "images/pose_000.png", "q": [6 joint positions]}
                           or {..., "base_T_gripper": 4×4}, ...]}
    ft          {"pbvic_calibration": 1, "kind": "ft", "sensor_frame": "ft_site", "gravity": [0, 0, -9.81],
                 "samples": "samples.npz", "poses": [{"name": "pose_000", "q": [...]} or
                                                     {..., "R_base_sensor": 3×3}, ...]}
                 samples.npz: ``force`` and ``torque``, poses × samples × 3, sensor frame, as read

``camera`` is optional for the extrinsics (``--intrinsics`` or the deployment's ``[camera]`` give it).
"""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path

import cv2
import numpy as np

from . import CalibrationError

__all__ = ["Recording", "default_recording_dir", "VERSION"]

VERSION = 1
KINDS = ("intrinsics", "extrinsics", "ft")


def default_recording_dir(kind: str) -> Path:
    return Path("calibration") / f"{kind}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"


class Recording:
    """A recording folder: ``manifest`` (a dict) and the files beside it."""

    def __init__(self, path: Path, manifest: dict):
        self.path = Path(path)
        self.manifest = manifest

    @classmethod
    def create(cls, path, kind: str, **fields) -> "Recording":
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise CalibrationError(f"--record {path}: exists and is not an empty folder: choose a new one "
                                   "(recordings are never overwritten)")
        path.mkdir(parents=True, exist_ok=True)
        rec = cls(path, {"pbvic_calibration": VERSION, "kind": kind,
                         "created": _dt.datetime.now().astimezone().isoformat(timespec="seconds"), **fields})
        rec.save()
        return rec

    @classmethod
    def open(cls, path, kind: str) -> "Recording":
        path = Path(path)
        mf = path / "manifest.json"
        if not mf.is_file():
            raise CalibrationError(f"--from-recording {path}: no manifest.json there (see pbvic.calibration.recording)")
        try:
            manifest = json.loads(mf.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"{mf}: not readable JSON ({exc})") from None
        if not isinstance(manifest, dict) or manifest.get("pbvic_calibration") != VERSION:
            raise CalibrationError(f"{mf}: not a version {VERSION} calibration recording "
                                   "(expected \"pbvic_calibration\": 1)")
        if manifest.get("kind") != kind:
            raise CalibrationError(f"{mf}: a recording of {manifest.get('kind')!r}, not of {kind!r}: "
                                   f"use `pbvic calibrate {manifest.get('kind')}`")
        return cls(path, manifest)

    def save(self) -> None:
        (self.path / "manifest.json").write_text(json.dumps(self.manifest, indent=2) + "\n")

    def write_result(self, result: dict) -> Path:
        p = self.path / "result.json"
        p.write_text(json.dumps(result, indent=2) + "\n")
        return p

    # --- fields -------------------------------------------------------------------------------------------
    def field(self, key: str, kind=None):
        if key not in self.manifest:
            raise CalibrationError(f"{self.path / 'manifest.json'}: missing {key!r}")
        v = self.manifest[key]
        if kind is not None and not isinstance(v, kind):
            raise CalibrationError(f"{self.path / 'manifest.json'}: {key!r} should be a {kind.__name__}")
        return v

    def matrix(self, value, shape: tuple, where: str) -> np.ndarray:
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != shape or not np.all(np.isfinite(a)):
            raise CalibrationError(f"{self.path / 'manifest.json'}: {where}: expected finite numbers of shape {shape}")
        return a

    # --- images -------------------------------------------------------------------------------------------
    def add_image(self, name: str, gray: np.ndarray) -> str:
        rel = f"images/{name}.png"
        (self.path / "images").mkdir(exist_ok=True)
        if not cv2.imwrite(str(self.path / rel), np.asarray(gray)):
            raise CalibrationError(f"cannot write {self.path / rel}")
        return rel

    def load_image(self, rel: str) -> np.ndarray:
        p = self.path / str(rel)
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"{p}: missing or not an image (listed in {self.path / 'manifest.json'})")
        return img

    # --- arrays -------------------------------------------------------------------------------------------
    def save_arrays(self, rel: str, **arrays) -> None:
        np.savez_compressed(self.path / rel, **arrays)

    def load_arrays(self, rel: str, *keys: str) -> dict:
        p = self.path / str(rel)
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: np.array(z[k], dtype=float) for k in keys}
        except (OSError, ValueError, KeyError) as exc:
            raise CalibrationError(f"{p}: expected an npz file with arrays {', '.join(keys)} ({exc})") from None


def load_image_file(path) -> np.ndarray:
    """A grey image from a file (any format OpenCV reads)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"{path}: missing or not an image OpenCV can read")
    return img
