"""The ego vehicle's odometry in Cityscapes' own layout, and the action of one forecast step.

Real Cityscapes ships one JSON file per frame of every snippet,

    {root}/vehicle_sequence/{split}/{city}/{city}_{seq:06d}_{frame:06d}_vehicle.json

with the keys ``gpsHeading``, ``gpsLatitude``, ``gpsLongitude``, ``outsideTemperature``, ``speed`` (m/s) and
``yawRate`` (rad/s). The synthetic world writes the same files for its camera (df3.data.synthetic.write).

The action of one forecast step (frame ``a`` to frame ``b``, a stride of 2, 3 or 4 frames) is what the ego does
over the frames that step spans, ``a .. b - 1``: the forward displacement ``sum(speed_f) / fps`` (metres) and the
heading change ``sum(yawRate_f) / fps`` (radians), fps = Cityscapes' 17. Displacement rather than speed, so that
a stride-4 step at 10 m/s and a stride-3 step at 13.3 m/s are the same action: the model sees how far the camera
goes, whatever the frame rate. ``aggregate`` is the one place that does it.

For a stream (``df3-predict actions=...``): a folder of ``*_vehicle.json`` files or a CSV with one row per input
frame (columns at least ``speed`` and ``yawRate``), read by ``read_odometry``; ``stream_actions`` turns the rows
from the current frame on into one action per forecast step.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

FPS = 17.0  # Cityscapes' frame rate; the synthetic world runs at it too
VEHICLE_KEYS = ("gpsHeading", "gpsLatitude", "gpsLongitude", "outsideTemperature", "speed", "yawRate")
ODOMETRY_KEYS = ("speed", "yawRate")  # what an action is made of (m/s, rad/s)
ACTION_NAMES = ("displacement_m", "heading_change_rad")  # one action vector per forecast step
ACTION_DIM = len(ACTION_NAMES)
VEHICLE_DIR = "vehicle_sequence"


class OdometryError(ValueError):
    """A vehicle file or odometry table that does not hold what an action needs; names the file and the key."""


def vehicle_name(city: str, sequence: str, frame: int) -> str:
    return f"{city}_{sequence}_{frame:06d}_vehicle.json"


def vehicle_path(root: str | Path, split: str, city: str, sequence: str, frame: int) -> Path:
    return Path(root) / VEHICLE_DIR / split / city / vehicle_name(city, sequence, frame)


def read_vehicle(path: str | Path) -> tuple[float, float]:
    """(speed m/s, yawRate rad/s) of one ``*_vehicle.json``; a missing file, bad JSON or key raises naming it."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise OdometryError(f"vehicle file {path} does not exist (data.actions=true reads "
                            f"{VEHICLE_DIR}/<split>/<city>/<city>_<seq>_<frame>_vehicle.json for every frame a "
                            "forecast step spans)") from err
    except (OSError, json.JSONDecodeError) as err:
        raise OdometryError(f"vehicle file {path} is unreadable ({err})") from err
    return _odometry(record, f"vehicle file {path}")


def _odometry(record: Mapping, source: str) -> tuple[float, float]:
    values = []
    for key in ODOMETRY_KEYS:
        if key not in record:
            raise OdometryError(f"{source} has no key {key!r}; expected {list(ODOMETRY_KEYS)} (Cityscapes' "
                                f"vehicle keys {list(VEHICLE_KEYS)})")
        try:
            value = float(record[key])
        except (TypeError, ValueError) as err:
            raise OdometryError(f"{source}: {key}={record[key]!r} is not a number") from err
        if not math.isfinite(value):
            raise OdometryError(f"{source}: {key}={value} is not finite")
        values.append(value)
    return values[0], values[1]


def vehicle_record(speed: float, yaw_rate: float, constants: Mapping[str, float]) -> str:
    """The text of one ``*_vehicle.json`` (keys sorted, fixed float formatting: equal inputs, equal bytes)."""
    record = {**{k: float(v) for k, v in constants.items()}, "speed": float(speed), "yawRate": float(yaw_rate)}
    missing = sorted(set(VEHICLE_KEYS) - set(record))
    if missing:
        raise ValueError(f"vehicle_record: constants lack {missing}; a vehicle file holds {list(VEHICLE_KEYS)}")
    return json.dumps({k: round(record[k], 9) for k in VEHICLE_KEYS}, indent=2, sort_keys=True) + "\n"


def aggregate(odometry: np.ndarray, fps: float = FPS) -> np.ndarray:
    """The action of one step from the odometry of the frames it spans: [F, 2] (speed m/s, yawRate rad/s) ->
    [2] (displacement m = sum speed / fps, heading change rad = sum yawRate / fps)."""
    odometry = np.asarray(odometry, dtype=np.float64).reshape(-1, 2)
    return odometry.sum(0) / float(fps)


def step_actions(odometry: Mapping[int, tuple[float, float]], frame_ids: Sequence[int],
                 fps: float = FPS) -> torch.Tensor:
    """One action per step between consecutive ``frame_ids`` (absolute frame numbers, increasing).

    odometry: frame -> (speed, yawRate) for every frame from ``frame_ids[0]`` to ``frame_ids[-1] - 1``.
    -> [len(frame_ids) - 1, 2] float32: step j spans frames ``frame_ids[j] .. frame_ids[j + 1] - 1``.
    """
    rows = []
    for a, b in zip(frame_ids[:-1], frame_ids[1:]):
        if b <= a:
            raise ValueError(f"step_actions: frame ids must increase, got {list(frame_ids)}")
        rows.append(aggregate(np.array([odometry[f] for f in range(a, b)]), fps))
    return torch.from_numpy(np.array(rows, dtype=np.float32).reshape(-1, ACTION_DIM))


def spanned_frames(frame_ids: Sequence[int]) -> range:
    """The frames whose odometry the steps between ``frame_ids`` read: first .. last - 1."""
    return range(int(frame_ids[0]), int(frame_ids[-1]))


# ---------------------------------------------------------------------------------------------------------
# odometry of a stream (df3-predict actions=...)
# ---------------------------------------------------------------------------------------------------------
def read_odometry(path: str | Path) -> np.ndarray:
    """[F, 2] (speed m/s, yawRate rad/s), one row per input frame, from a folder of ``*_vehicle.json`` files
    (sorted by name, as the frames are) or a CSV whose header names at least ``speed`` and ``yawRate``."""
    path = Path(path).expanduser()
    if path.is_dir():
        files = sorted(path.glob("*_vehicle.json")) or sorted(path.glob("*.json"))
        if not files:
            raise OdometryError(f"actions={str(path)!r} is a folder with no *_vehicle.json files")
        return np.array([read_vehicle(f) for f in files], dtype=np.float64)
    if not path.is_file():
        raise OdometryError(f"actions={str(path)!r} does not exist (expected a folder of *_vehicle.json files or "
                            "a CSV with columns speed, yawRate)")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [k for k in ODOMETRY_KEYS if k not in (reader.fieldnames or [])]
        if missing:
            raise OdometryError(f"actions={str(path)!r}: the CSV header {reader.fieldnames} lacks {missing}; "
                                f"expected one row per frame with columns {list(ODOMETRY_KEYS)} (m/s, rad/s)")
        rows = [_odometry(row, f"actions={str(path)!r} row {i + 2}") for i, row in enumerate(reader)]
    if not rows:
        raise OdometryError(f"actions={str(path)!r}: the CSV has a header but no rows")
    return np.array(rows, dtype=np.float64)


def stream_actions(odometry: np.ndarray, frame: int, steps: int, dt: float) -> torch.Tensor:
    """The actions of the ``steps`` forecast steps after input frame ``frame``: step k (k = 0..steps-1) goes from
    frame ``frame + k`` to ``frame + k + 1``, dt seconds, and spans that one input frame's odometry. Past the last
    row the last command is held. odometry: [F, 2] -> [steps, 2] float32."""
    if dt <= 0:
        raise ValueError(f"action_dt={dt}: expected the seconds between two input frames (> 0)")
    rows = [odometry[min(frame + k, len(odometry) - 1)] for k in range(steps)]
    return torch.tensor(np.array([aggregate(r[None], 1.0 / dt) for r in rows]), dtype=torch.float32)
