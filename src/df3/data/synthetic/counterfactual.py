"""Counterfactual ground truth: every val snippet driven another way after its context, with the same street,
objects, textures and sprites (the plan's random streams do not depend on the camera's path: ``plan_of``).

For each horizon of the evaluation protocol the drive diverges after the last context frame ``d`` (plan index 16
at t+1, 10 at t+3, with stride 3 and T = 4): the camera's speed ``v[t]`` (m/frame, the motion from frame t to
t + 1) is kept for t < d, so frames 0..d and their vehicle files are the logged ones, byte for byte, and from
frame d on it is

- ``logged``: the logged speed (a re-render of the world's own snippet);
- ``stop``: braking from the speed the camera arrived with, ``v[d-1]``, at the world's hardest deceleration
  (``ego_accel[1]``, the rate its own stops use), down to a standstill;
- ``double``: twice the logged speed.

Each (horizon, alternative) is a whole Cityscapes-layout tree of the val split, frames, labels (annotated and,
with ``label_all_frames``, every frame) and vehicle files, so the one reader reads it (``data.actions=true``):

    <world>/counterfactual/{short,mid}/{logged,stop,double}/{leftImg8bit_sequence,gtFine,gtFine_sequence,
        vehicle_sequence}/val/<city>/...
    <world>/counterfactual/df3_counterfactual.json     (what was written: divergence frames, alternatives)

written in ``counterfactual.tmp-<pid>`` and renamed into place (``df3-synth counterfactual=true``).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from df3.data.cityscapes import HORIZONS, protocol_frame_ids
from df3.data.errors import DatasetError
from df3.data.synthetic.config import SyntheticCityConfig, world_id
from df3.data.synthetic.plan import ANNOTATED_INDEX, plan_of
from df3.data.synthetic.write import _check_existing, _clean_leftovers, write_snippet

ALTERNATIVES = ("logged", "stop", "double")
COUNTERFACTUAL_DIR = "counterfactual"
COUNTERFACTUAL_MARKER = "df3_counterfactual.json"
COUNTERFACTUAL_FORMAT = 1


def divergence_frame(horizon: str, stride: int = 3, num_context: int = 4) -> int:
    """Plan index of the last context frame of ``horizon``'s protocol: the drive changes after it."""
    context, _ = protocol_frame_ids(ANNOTATED_INDEX, horizon, stride, num_context)
    return context[-1]


def alternative_speed(logged: np.ndarray, alternative: str, diverge: int, decel: float) -> np.ndarray:
    """[30] m/frame: ``logged`` up to frame ``diverge``, then ``alternative`` (module doc)."""
    if alternative not in ALTERNATIVES:
        raise ValueError(f"counterfactual alternative {alternative!r}; expected one of {ALTERNATIVES}")
    if not 1 <= diverge < len(logged):
        raise ValueError(f"counterfactual divergence frame {diverge}: expected 1..{len(logged) - 1}")
    v = np.array(logged, dtype=np.float64)
    if alternative == "double":
        v[diverge:] = 2.0 * v[diverge:]
    elif alternative == "stop":
        steps = np.arange(1, len(v) - diverge + 1)
        v[diverge:] = np.maximum(0.0, v[diverge - 1] - decel * steps)
    return v


def counterfactual_root(world_root: str | Path, horizon: str, alternative: str) -> Path:
    """The Cityscapes-layout tree of one (horizon, alternative)."""
    return Path(world_root) / COUNTERFACTUAL_DIR / horizon / alternative


def counterfactual_spec(cfg: SyntheticCityConfig, horizons: Sequence[str], alternatives: Sequence[str],
                        split: str, stride: int, num_context: int) -> dict:
    """What a counterfactual set holds (its marker): equal specs, identical bytes."""
    bad = [h for h in horizons if h not in HORIZONS] + [a for a in alternatives if a not in ALTERNATIVES]
    if bad:
        raise ValueError(f"counterfactual horizons/alternatives {bad}: expected horizons from {sorted(HORIZONS)} "
                         f"and alternatives from {ALTERNATIVES}")
    return {"format": COUNTERFACTUAL_FORMAT, "world": world_id(cfg), "split": split, "stride": int(stride),
            "num_context": int(num_context), "alternatives": list(alternatives), "decel": float(cfg.ego_accel[1]),
            "divergence": {h: divergence_frame(h, stride, num_context) for h in horizons}}


def write_counterfactuals(cfg: SyntheticCityConfig, root: str | Path, horizons: Sequence[str] = ("short", "mid"),
                          alternatives: Sequence[str] = ALTERNATIVES, split: str = "val", stride: int = 3,
                          num_context: int = 4, verbose: bool = False) -> Path:
    """Write the counterfactual set of the world at ``root`` (which must hold that world); idempotent: a finished
    set with the same spec is kept, one with another raises naming the difference."""
    cfg = SyntheticCityConfig.from_dict(cfg)
    root = Path(root).expanduser().absolute()
    if not _check_existing(root, cfg):
        raise DatasetError(f"{root} holds no synthetic world; write the world first (df3-synth root={root})")
    spec = counterfactual_spec(cfg, horizons, alternatives, split, stride, num_context)
    out = root / COUNTERFACTUAL_DIR
    marker = out / COUNTERFACTUAL_MARKER
    if marker.is_file():
        held = json.loads(marker.read_text())
        if held == spec:
            if verbose:
                print(f"{out} already holds this counterfactual set; nothing to do")
            return out
        diff = [f"{k}: {held.get(k)!r} (on disk) != {spec.get(k)!r} (requested)" for k in sorted(set(held) | set(spec))
                if held.get(k) != spec.get(k)]
        raise DatasetError(f"{out} holds another counterfactual set ({'; '.join(diff)}); delete {out} to rewrite it")
    if out.exists():
        raise DatasetError(f"{out} exists without its marker {COUNTERFACTUAL_MARKER}: not a finished set; delete it")
    _clean_leftovers(out)
    tmp = root / f"{COUNTERFACTUAL_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for horizon, diverge in spec["divergence"].items():
            for alternative in alternatives:
                tree = tmp / horizon / alternative
                for index in range(cfg.num_sequences.get(split, 0)):
                    logged = plan_of(cfg, split, index).ego_speed
                    speed = alternative_speed(logged, alternative, diverge, spec["decel"])
                    write_snippet(cfg, split, index, tree, ego_speed=speed)
        (tmp / COUNTERFACTUAL_MARKER).write_text(json.dumps(spec, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, out)  # the single commit point
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        n = cfg.num_sequences.get(split, 0)
        print(f"wrote the counterfactual set of {n} {split} snippets x {len(alternatives)} drives "
              f"({', '.join(alternatives)}) x horizons {spec['divergence']} (divergence frames) to {out}")
    return out
