"""Depth and surface normals beside the labels, in the formats df3 reads: one place for the file names, the
encodings and their checks, used by the readers and by the synthetic world's writer.

Depth, Cityscapes' official stereo (real Cityscapes, and the synthetic world):

    {root}/disparity/{split}/{city}/{city}_{seq}_{frame}_disparity.png    16-bit: d = (p - 1) / 256 px for p > 0,
                                                                           p = 0 invalid
    {root}/camera/{split}/{city}/{city}_{seq}_{frame}_camera.json         extrinsic.baseline (m), intrinsic.fx (px)

    depth = baseline * fx / d  (metres, along the optical axis)

Pseudo-labels a user precomputes with a model of their choice (DINO-Foresight's route), beside ``gtFine``:

    {root}/depth/{split}/{city}/{city}_{seq}_{frame}_depth.png      16-bit: depth = p / 256 m (PSEUDO_DEPTH_SCALE),
                                                                     p = 0 invalid; relative depth is scored
                                                                     after an alignment (df3.eval.depth)
    {root}/normals/{split}/{city}/{city}_{seq}_{frame}_normals.png  8-bit RGB: n = 2 c / 255 - 1 per channel, in
                                                                     the camera frame (x right, y down, z forward,
                                                                     OpenCV's), pointing towards the camera;
                                                                     (0, 0, 0) invalid

The ``_sequence`` trees (``disparity_sequence/``, ``camera_sequence/``, ``normals_sequence/``) hold every frame of a
snippet where a world writes ``gtFine_sequence/``. Depth is valid up to ``DEPTH_CAP_M`` (the metrics' cap).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from df3.data.errors import DatasetError

DISPARITY_DIR, CAMERA_DIR, DEPTH_DIR, NORMALS_DIR = "disparity", "camera", "depth", "normals"
DENSE_TARGETS = ("depth", "normals")  # data.targets
DEPTH_SOURCES = ("disparity", "pseudo")  # data.depth_source
DEPTH_ALIGNMENTS = (None, "median", "lstsq")  # data.depth_alignment: none (metric), or per sample before scoring
SEQUENCE = "_sequence"  # disparity_sequence/, camera_sequence/, normals_sequence/: every frame
DEPTH_CAP_M = 80.0  # depth beyond is invalid: the range depth is written up to and scored in
PSEUDO_DEPTH_SCALE = 256.0  # depth/ pseudo-labels: depth (m) = p / 256
DISPARITY_SCALE = 256.0  # Cityscapes: d (px) = (p - 1) / 256


def disparity_name(city: str, sequence: str, frame: int) -> str:
    return f"{city}_{sequence}_{frame:06d}_disparity.png"


def camera_name(city: str, sequence: str, frame: int) -> str:
    return f"{city}_{sequence}_{frame:06d}_camera.json"


def depth_name(city: str, sequence: str, frame: int) -> str:
    return f"{city}_{sequence}_{frame:06d}_depth.png"


def normals_name(city: str, sequence: str, frame: int) -> str:
    return f"{city}_{sequence}_{frame:06d}_normals.png"


# --- depth as disparity ------------------------------------------------------------------------------------
def encode_disparity(depth: np.ndarray, baseline: float, fx: float, cap: float = DEPTH_CAP_M) -> np.ndarray:
    """depth [H, W] metres (inf, nan or <= 0: invalid) -> the official 16-bit disparity PNG's values, 0 where
    invalid or beyond ``cap``. The 1/256-px quantisation gives depth back within ``disparity_tolerance``."""
    depth = np.asarray(depth, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0) & (depth <= cap)
        p = np.where(valid, np.round(baseline * fx / np.where(valid, depth, 1.0) * DISPARITY_SCALE) + 1, 0)
    if (p > 65535).any():
        near = float(baseline * fx * DISPARITY_SCALE / 65534)
        raise ValueError(f"encode_disparity: depth nearer than {near:.3f} m does not fit 16 bits at baseline "
                         f"{baseline} m, fx {fx} px")
    return p.astype(np.uint16)


def decode_disparity(p: np.ndarray, baseline: float, fx: float) -> np.ndarray:
    """The official disparity PNG's values [H, W] uint16 -> depth [H, W] float32 metres, 0 where invalid."""
    p = np.asarray(p).astype(np.float64)
    d = np.where(p > 0, (p - 1) / DISPARITY_SCALE, 0.0)
    with np.errstate(divide="ignore"):
        return np.where(d > 0, baseline * fx / np.where(d > 0, d, 1.0), 0.0).astype(np.float32)


def disparity_tolerance(depth: np.ndarray, baseline: float, fx: float) -> np.ndarray:
    """The largest depth error (m) the quantisation to 1/256 px allows at ``depth``: half a step of disparity,
    d = baseline * fx / depth, so |delta depth| <= depth^2 / (baseline * fx) * (0.5 / 256) (to first order, with
    a margin of 1 %)."""
    return 1.01 * np.asarray(depth, np.float64) ** 2 / (baseline * fx) * (0.5 / DISPARITY_SCALE)


def camera_record(baseline: float, fx: float, fy: float, u0: float, v0: float, height: float = 0.0) -> dict:
    """A ``*_camera.json`` in Cityscapes' keys (extrinsic: baseline, pitch, roll, x, y, yaw, z; intrinsic: fx, fy,
    u0, v0)."""
    return {"extrinsic": {"baseline": float(baseline), "pitch": 0.0, "roll": 0.0, "x": 0.0, "y": 0.0, "yaw": 0.0,
                          "z": float(height)},
            "intrinsic": {"fx": float(fx), "fy": float(fy), "u0": float(u0), "v0": float(v0)}}


def read_camera(path: Path) -> tuple[float, float]:
    """(baseline m, fx px) of a ``*_camera.json``; a missing file, or one without a positive baseline or fx,
    raises naming the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"camera file {path} does not exist (expected beside the disparity: "
                           f"{CAMERA_DIR}/{{split}}/{{city}}/{{city}}_{{seq}}_{{frame}}_camera.json)")
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"camera file {path} is not JSON ({err})") from err
    values = {}
    for group, key in (("extrinsic", "baseline"), ("intrinsic", "fx")):
        value = (record.get(group) or {}).get(key) if isinstance(record, dict) else None
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
            raise DatasetError(f"camera file {path} has no positive {group}.{key} (got {value!r}); depth = "
                               "baseline * fx / disparity needs both")
        values[key] = float(value)
    return values["baseline"], values["fx"]


def read_uint16(path: Path, what: str) -> np.ndarray:
    """A 16-bit single-channel PNG [H, W] uint16; a missing file, or one of another bit depth, raises naming it."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        state = "does not exist" if not path.exists() else "is unreadable or not a valid image"
        raise DatasetError(f"cannot read {what} {path}: the file {state}")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise DatasetError(f"{what} {path} is {image.dtype} with {1 if image.ndim == 2 else image.shape[2]} "
                           "channel(s); expected a 16-bit single-channel PNG")
    return image


def read_disparity_depth(disparity: Path, camera: Path) -> np.ndarray:
    """Depth [H, W] float32 metres (0 invalid) from an official disparity PNG and its camera file."""
    baseline, fx = read_camera(camera)
    return decode_disparity(read_uint16(disparity, "disparity"), baseline, fx)


def read_pseudo_depth(path: Path) -> np.ndarray:
    """Depth [H, W] float32 (0 invalid) of a ``depth/`` pseudo-label, p / PSEUDO_DEPTH_SCALE."""
    return (read_uint16(path, "depth pseudo-label").astype(np.float32) / PSEUDO_DEPTH_SCALE).astype(np.float32)


# --- normals -----------------------------------------------------------------------------------------------
def encode_normals(normals: np.ndarray) -> np.ndarray:
    """normals [H, W, 3] unit vectors (camera frame), (0, 0, 0) where invalid -> RGB uint8 [H, W, 3],
    c = round((n + 1) / 2 * 255), (0, 0, 0) where invalid."""
    n = np.asarray(normals, np.float64)
    valid = np.linalg.norm(n, axis=-1) > 0.5
    c = np.clip(np.round((n + 1.0) / 2.0 * 255.0), 0, 255).astype(np.uint8)
    c[~valid] = 0
    return c


def decode_normals(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 [H, W, 3] -> normals [H, W, 3] float32, unit length, (0, 0, 0) where invalid."""
    c = np.asarray(rgb)
    n = c.astype(np.float32) * (2.0 / 255.0) - 1.0
    valid = c.any(axis=-1)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(valid[..., None], n / np.maximum(length, 1e-6), 0.0).astype(np.float32)


def read_normals(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Normals [H, W, 3] float32 (0 invalid) of a ``normals/`` PNG; a missing file, one that is not 8-bit RGB, or
    one of another size than ``size`` (H, W: its frame's) raises naming the file."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        state = "does not exist" if not path.exists() else "is unreadable or not a valid image"
        raise DatasetError(f"cannot read normals {path}: the file {state}")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise DatasetError(f"normals {path} is {image.dtype} of shape {image.shape}; expected 8-bit RGB")
    if size is not None and tuple(image.shape[:2]) != tuple(size):
        raise DatasetError(f"normals {path} is {image.shape[0]}x{image.shape[1]} (HxW), its frame "
                           f"{size[0]}x{size[1]}; a normals map has its frame's size")
    return decode_normals(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def write_png(path: Path, image: np.ndarray, level: int = 1) -> None:
    """A PNG at a fixed compression level (equal arrays, equal bytes); RGB [H, W, 3] is stored as the file's RGB."""
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buffer = cv2.imencode(".png", data, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise OSError(f"cannot encode {path}")
    path.write_bytes(buffer.tobytes())
