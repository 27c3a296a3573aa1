"""Files the real cell reads at start: the hand-eye calibration result (JSON).

The hand-eye file is written by ``activescrew calibrate hand-eye`` and read by the arm adapters. It
holds ``T_flange_camera`` (4x4, m) so that a later change of the TCP offset does not invalidate it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.transforms import check_transform

FloatArray = NDArray[np.float64]

HAND_EYE_FORMAT = "activescrew.hand_eye/1"
# a camera on a flange bracket sits well within this of the flange; more is a unit mistake (mm, cm), m
MAX_CAMERA_OFFSET_M = 1.0


@dataclass(frozen=True)
class HandEyeCalibration:
    """A hand-eye calibration: where the camera's optical frame sits on the tool flange."""

    T_flange_camera: tuple[tuple[float, ...], ...]  # 4x4 rows, m (required)
    method: str = "unknown"  # cv2.calibrateHandEye method chosen (TSAI, PARK, ...)
    date: str = ""  # ISO 8601 time of the calibration
    errors: dict[str, float] = field(default_factory=dict)  # agreement/reprojection figures (mm, deg, px)
    extra: dict[str, Any] = field(default_factory=dict)  # anything else recorded (per-method results, poses)

    def __post_init__(self) -> None:
        T = check_transform(self.T_flange_camera, "T_flange_camera")
        object.__setattr__(self, "T_flange_camera", tuple(tuple(float(v) for v in row) for row in T))

    @property
    def matrix(self) -> FloatArray:
        """T_flange_camera as a 4x4 float64 array."""
        return np.array(self.T_flange_camera, dtype=float)

    @classmethod
    def from_matrix(cls, T_flange_camera: ArrayLike, **kwargs: Any) -> HandEyeCalibration:
        T = check_transform(T_flange_camera, "T_flange_camera")
        return cls(T_flange_camera=tuple(tuple(float(v) for v in row) for row in T), **kwargs)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": HAND_EYE_FORMAT,
            "T_flange_camera": [list(row) for row in self.T_flange_camera],
            "method": self.method,
            "date": self.date,
            "errors": dict(self.errors),
            **({"extra": self.extra} if self.extra else {}),
        }


def save_hand_eye(path: str | Path, calibration: HandEyeCalibration) -> Path:
    """Write the calibration as JSON; returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(calibration.to_dict(), indent=2) + "\n", encoding="utf-8")
    return p


def load_hand_eye(path: str | Path) -> HandEyeCalibration:
    """Read a hand-eye JSON file; raises ValueError naming the file and the bad field."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"cannot read hand-eye file {p}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a JSON object")
    if data.get("format", HAND_EYE_FORMAT) != HAND_EYE_FORMAT:
        raise ValueError(f"{p}: format {data.get('format')!r} is not {HAND_EYE_FORMAT!r}")
    known = {"format", "T_flange_camera", "method", "date", "errors", "extra"}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{p}: unknown field {sorted(unknown)[0]!r}")
    if "T_flange_camera" not in data:
        raise ValueError(f"{p}: missing field 'T_flange_camera'")
    try:
        matrix = np.asarray(data["T_flange_camera"], dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{p}: T_flange_camera must be a 4x4 array of numbers: {exc}") from exc
    raw_errors = data.get("errors", {})
    if not isinstance(raw_errors, dict):
        raise ValueError(f"{p}: errors must be an object of numbers, got {raw_errors!r}")
    errors: dict[str, float] = {}
    for key, value in raw_errors.items():
        try:
            errors[str(key)] = float(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{p}: errors.{key} must be a number, got {value!r}") from exc
    extra = data.get("extra", {})
    if not isinstance(extra, dict):
        raise ValueError(f"{p}: extra must be an object, got {extra!r}")
    try:
        calibration = HandEyeCalibration.from_matrix(
            matrix,
            method=str(data.get("method", "unknown")),
            date=str(data.get("date", "")),
            errors=errors,
            extra=dict(extra),
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{p}: bad field: {exc}") from exc
    offset_m = float(np.linalg.norm(calibration.matrix[:3, 3]))
    if offset_m > MAX_CAMERA_OFFSET_M:
        raise ValueError(
            f"{p}: T_flange_camera translation {calibration.matrix[:3, 3].tolist()} is {offset_m:.3g} m from the "
            f"flange (more than {MAX_CAMERA_OFFSET_M} m): the file must hold metres, not mm or cm"
        )
    return calibration
