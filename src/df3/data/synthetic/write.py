"""Writing a world in the Cityscapes layout, safely: the tree is built in ``<root>.tmp-<pid>`` with its
completion marker ``df3_synthetic.json`` and renamed into place; PNGs with a fixed compression level, so equal
configs give identical bytes.

The camera's odometry is written as Cityscapes writes its vehicle's, one ``vehicle_sequence/.../*_vehicle.json``
per frame (df3.data.vehicle): ``speed`` in m/s at the world's 17 fps (``ego_speed`` [m/frame] x 17: the camera's
motion from this frame to the next), ``yawRate`` 0 (the street is straight, the camera never turns), the GPS and
temperature keys constant. A finished world of the same format written before df3 wrote these files gets them
added by ``generate`` (one more folder, renamed into place)."""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from df3.data.cityscapes import frame_name, label_name
from df3.data.depth_normals import (
    CAMERA_DIR,
    DISPARITY_DIR,
    NORMALS_DIR,
    SEQUENCE,
    camera_name,
    camera_record,
    disparity_name,
    encode_disparity,
    encode_normals,
    normals_name,
    write_png,
)
from df3.data.errors import DatasetError
from df3.data.synthetic.config import FORMAT_VERSION, SyntheticCityConfig
from df3.data.synthetic.geometry import HOOD, SKY, Camera, motion_statistics, surface_normals
from df3.data.synthetic.plan import ANNOTATED_INDEX, SNIPPET_LENGTH, all_sequences, plan_of
from df3.data.synthetic.render import renderer_of
from df3.data.vehicle import FPS, VEHICLE_DIR, vehicle_name, vehicle_record

log = logging.getLogger(__name__)

MARKER = "df3_synthetic.json"
BASELINE_M = 0.209313  # the stereo baseline the world's camera files state: Cityscapes' own
# the vehicle keys that do not describe the camera's motion: constant (a straight street, no GPS, a mild day)
VEHICLE_CONSTANTS = {"gpsHeading": 0.0, "gpsLatitude": 0.0, "gpsLongitude": 0.0, "outsideTemperature": 15.0}


def snippet_location(cfg: SyntheticCityConfig, split: str, index: int) -> tuple[str, str, int]:
    """(city, sequence, first frame number): cities take snippets in turn; a continuous city is one long run
    under sequence 000000 whose frame numbers keep counting, as real frankfurt is."""
    cities = cfg.cities[split]
    city, k = cities[index % len(cities)], index // len(cities)
    if city in cfg.continuous_cities:
        return city, "000000", 7 + 41 * k
    return city, f"{k:06d}", 0


def _write_png(path: Path, image: np.ndarray, level: int) -> None:
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise OSError(f"cannot encode {path}")
    path.write_bytes(data.tobytes())


def write_vehicles(cfg: SyntheticCityConfig, split: str, index: int, root: Path,
                   ego_speed: np.ndarray | None = None) -> None:
    """The 30 ``*_vehicle.json`` files of one snippet under ``root/vehicle_sequence/{split}/{city}/``: the logged
    drive, or the drive of ``ego_speed`` ([30] m/frame, a counterfactual)."""
    city, seq, start = snippet_location(cfg, split, index)
    folder = root / VEHICLE_DIR / split / city
    folder.mkdir(parents=True, exist_ok=True)
    speed = plan_of(cfg, split, index, ego_speed).ego_speed  # [30] m/frame
    for t in range(SNIPPET_LENGTH):
        (folder / vehicle_name(city, seq, start + t)).write_text(vehicle_record(speed[t] * FPS, 0.0,
                                                                               VEHICLE_CONSTANTS))


def write_dense(cfg: SyntheticCityConfig, root: Path, split: str, city: str, seq: str, frame: int,
                rendered: Mapping, sequence: bool = False) -> None:
    """A frame's exact depth and normals beside its label (df3.data.depth_normals' formats): depth as the
    official disparity and camera files of the world's own camera (``BASELINE_M``, fx = focal x width), invalid
    on the sky and the hood and beyond ``DEPTH_CAP_M``; normals in the pseudo-label layout. ``sequence``: the
    ``*_sequence`` trees (every frame) rather than the annotated frame's."""
    cam = Camera.of(cfg)
    tail = SEQUENCE if sequence else ""
    dirs = [root / f"{name}{tail}" / split / city for name in (DISPARITY_DIR, CAMERA_DIR, NORMALS_DIR)]
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    surface = rendered["surface"]
    depth = np.where(np.isin(surface, (SKY, HOOD)), np.inf, rendered["depth"])
    write_png(dirs[0] / disparity_name(city, seq, frame), encode_disparity(depth, BASELINE_M, cam.f),
              cfg.png_compression)  # fmt: skip
    record = camera_record(BASELINE_M, cam.f, cam.f, cam.cx, cam.cy, cfg.camera_height)
    (dirs[1] / camera_name(city, seq, frame)).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    write_png(dirs[2] / normals_name(city, seq, frame), encode_normals(surface_normals(surface, rendered["side"])),
              cfg.png_compression)  # fmt: skip


def write_snippet(cfg: SyntheticCityConfig, split: str, index: int, root: Path,
                  ego_speed: np.ndarray | None = None) -> None:
    """One snippet's frames, labels (with their depth and normals, ``write_dense``) and vehicle files under
    ``root`` in the Cityscapes layout; ``ego_speed`` ([30] m/frame) drives it another way among the same objects
    (df3.data.synthetic.counterfactual)."""
    city, seq, start = snippet_location(cfg, split, index)
    frames_dir = root / "leftImg8bit_sequence" / split / city
    labels_dir, all_labels_dir = root / "gtFine" / split / city, root / "gtFine_sequence" / split / city
    for d in (frames_dir, labels_dir) + ((all_labels_dir,) if cfg.label_all_frames else ()):
        d.mkdir(parents=True, exist_ok=True)
    renderer = renderer_of(cfg, split, index, ego_speed)
    for t in range(SNIPPET_LENGTH):
        f, frame = renderer.frame(t), start + t
        _write_png(frames_dir / frame_name(city, seq, frame), cv2.cvtColor(f["rgb"], cv2.COLOR_RGB2BGR),
                   cfg.png_compression)  # fmt: skip
        if t == ANNOTATED_INDEX:
            _write_png(labels_dir / label_name(city, seq, frame), f["label"], cfg.png_compression)
            write_dense(cfg, root, split, city, seq, frame, f)
        if cfg.label_all_frames:
            _write_png(all_labels_dir / label_name(city, seq, frame), f["label"], cfg.png_compression)
            write_dense(cfg, root, split, city, seq, frame, f, sequence=True)
    write_vehicles(cfg, split, index, root, ego_speed)


def _add_vehicles(cfg: SyntheticCityConfig, root: Path, verbose: bool) -> None:
    """Give a finished world written before df3 wrote odometry its ``vehicle_sequence/``, atomically: built in
    ``vehicle_sequence.tmp-<pid>`` and renamed into place (the same bytes a fresh world holds)."""
    _clean_leftovers(root / VEHICLE_DIR)
    tmp = root / f"{VEHICLE_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for split, index in all_sequences(cfg):
            write_vehicles(cfg, split, index, tmp)
        (tmp / VEHICLE_DIR).mkdir(exist_ok=True)  # a world without snippets still gets the folder
        try:
            os.replace(tmp / VEHICLE_DIR, root / VEHICLE_DIR)
        except OSError:
            if not (root / VEHICLE_DIR).is_dir():  # another process finished first
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        print(f"added {VEHICLE_DIR}/ (the camera's odometry) to {root}")


def _read_marker(root: Path) -> dict | None:
    path = root / MARKER
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(
            f"completion marker {path} is unreadable ({err}); delete {root} to regenerate"
        ) from err


def world_at(root: str | Path) -> SyntheticCityConfig:
    """The config of the finished world at ``root``, read from its completion marker (data describing the world
    there, checked like any config); raises DatasetError naming the root when it holds none."""
    root = Path(root).expanduser()
    marker = _read_marker(root)
    if marker is None or marker.get("format") != FORMAT_VERSION:
        found = "no synthetic world" if marker is None else f"a world of format {marker.get('format')!r}"
        raise DatasetError(f"{root} holds {found} (expected {MARKER} of format {FORMAT_VERSION}); write one with "
                           f"`df3-synth root={root}`")
    return SyntheticCityConfig.from_dict(marker.get("config"))


def _differences(old: dict, new: dict) -> list[str]:
    return [f"{k}: {old.get(k)!r} (on disk) != {new.get(k)!r} (requested)"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]  # fmt: skip


def _check_existing(root: Path, cfg: SyntheticCityConfig) -> bool:
    """True when `root` already holds this world; raises when it holds anything else."""
    marker = _read_marker(root)
    if marker is not None:
        diff = _differences(marker.get("config", {}), cfg.to_dict())
        if marker.get("format") != FORMAT_VERSION:
            diff.insert(0, f"format: {marker.get('format')!r} (on disk) != {FORMAT_VERSION} (this df3)")
        if not diff:
            return True
        raise DatasetError(
            f"{root} already holds a synthetic world made with a different config ({'; '.join(diff)}). "
            f"Choose another root for this config, or delete {root} to regenerate it."
        )
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DatasetError(
            f"{root} exists but has no completion marker {MARKER}: it is not a finished synthetic world (an "
            f"interrupted run of an older df3, or another dataset). Delete it or choose another root."
        )
    return False


def rename_into_place(tmp: Path, root: Path, finished) -> None:
    """The single commit point of a tree built in ``tmp``: rename it to ``root`` (an empty ``root`` is replaced).
    When the rename fails, ``finished()`` says whether another process already put the same tree there."""
    if root.is_dir() and not any(root.iterdir()):
        root.rmdir()
    try:
        os.replace(tmp, root)
    except OSError:
        if not finished():
            raise


def _clean_leftovers(root: Path) -> None:
    """Remove temporary folders of killed runs (their process is gone); a live run's folder is left alone."""
    for tmp in root.parent.glob(f"{root.name}.tmp-*"):
        try:
            pid = int(tmp.name.rsplit("-", 1)[1])
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except (ValueError, ProcessLookupError):
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            log.info("removing leftover temporary folder %s", tmp)
            shutil.rmtree(tmp, ignore_errors=True)


def generate(cfg: SyntheticCityConfig | Mapping | None, root: str | Path, verbose: bool = False) -> Path:
    """Write the world of `cfg` at `root` (idempotent: a finished identical world is kept as is)."""
    cfg = SyntheticCityConfig.from_dict(cfg)
    root = Path(root).expanduser().absolute()
    if _check_existing(root, cfg):
        if not (root / VEHICLE_DIR).is_dir():
            _add_vehicles(cfg, root, verbose)
        elif verbose:
            print(f"{root} already holds this synthetic world ({MARKER} matches); nothing to do")
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    _clean_leftovers(root)
    tmp = root.parent / f"{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    threads = cv2.getNumThreads()
    # OpenCV's thread pool must not start in a process that later forks DataLoader workers (they would deadlock
    # in cv2.setNumThreads); rendering is single-threaded anyway, the writer is the bottleneck
    cv2.setNumThreads(0)
    try:
        counts = {}
        (tmp / VEHICLE_DIR).mkdir()
        for split, index in all_sequences(cfg):
            write_snippet(cfg, split, index, tmp)
            counts[split] = counts.get(split, 0) + 1
        stats = motion_statistics(cfg)
        marker = {"format": FORMAT_VERSION, "config": cfg.to_dict(), "sequences": counts, "motion": stats}
        # The marker is written inside the temporary tree, so the rename below is the single commit point.
        (tmp / MARKER).write_text(json.dumps(marker, indent=2, sort_keys=True) + "\n")
        rename_into_place(tmp, root, lambda: _check_existing(root, cfg))
    finally:
        cv2.setNumThreads(threads)
        shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        frames = sum(counts.values()) * SNIPPET_LENGTH
        print(f"wrote {sum(counts.values())} snippets ({counts}), {frames} frames of "
              f"{cfg.image_size[0]}x{cfg.image_size[1]} to {root}")  # fmt: skip
    return root


def ensure_synthetic(
    root: str | Path, cfg: SyntheticCityConfig | Mapping | None = None, verbose: bool = False, write: bool = True
) -> Path:
    """Generate the world at `root` unless that exact world is already there (used by prepare_data).
    ``write=False``: only check that `root` holds it (raises otherwise); nothing is written."""
    if write:
        return generate(cfg, root, verbose=verbose)
    root = Path(root).expanduser().absolute()
    if not _check_existing(root, SyntheticCityConfig.from_dict(cfg)):
        raise DatasetError(f"{root} holds no synthetic world ({MARKER} missing), and writing was not allowed")
    return root
