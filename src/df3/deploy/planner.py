"""An example planner hook: image-space cost maps from the current and forecast segmentations.

The paper couples DF³ to a planner (ViPlanner in MATRiX) through its forecast features; this is the smallest
stand-in that shows the interface (``df3.deploy.stream.PlannerHook``). Each pixel gets a traversal cost from its class:
free space (road, sidewalk) 0, obstacles (the moving-object classes) 1, everything else ``other_cost``; the cost
map is that cost pooled over a coarse grid of image cells (``mean``: the share of a cell that is blocked;
``max``: a cell is as bad as its worst pixel). A planner would read ``costs[3]`` to route around where the
cars will be, rather than where they are.

    planner = CostMapPlanner(grid=(8, 16))
    stream = StreamingForecaster.from_checkpoint("outputs/demo/checkpoints", hooks=[planner])
    result = stream.push(frame)
    result.hooks["cost_map"]   # {0: [8, 16], 1: [8, 16], 3: [8, 16]} (only 0 while warming up)

Imagine before acting (an action-conditioned forecaster, docs/actions.md): push K candidate actions with a frame,
``stream.push(frame, action, candidates=[K, steps, 2])``; the stream forecasts all K from one shared context pass
(``ActionConditionedForecaster.forecast_candidates``), and the hook prices each candidate's forecasts, one batch of
K maps:

    result.hooks["cost_map"]["candidates"]   # {"costs": {1: [K, 8, 16], 3: [K, 8, 16]}, "score": [K], "best": k}

``python -m df3.cli.planner --checkpoint outputs/demo/checkpoints --out docs/figures/planner_cost_maps.png``
streams a synthetic snippet through it and draws the figure in docs/deployment.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from df3.data.cityscapes import CLASS_NAMES, MOVING_CLASS_IDS, NUM_CLASSES

FREE_CLASSES = ("road", "sidewalk")
REDUCTIONS = {"mean": F.adaptive_avg_pool2d, "max": F.adaptive_max_pool2d}


class CostMapPlanner:
    """A ``PlannerHook``: per-horizon cost maps [gh, gw] in [0, 1] on a coarse image grid.

    Args:
        grid: (rows, cols) of image cells.
        free_classes, obstacle_classes: class names (or trainIds) of cost 0 and cost 1.
        other_cost: the cost of every other class.
        reduce: how a cell pools its pixels' costs: ``mean`` or ``max``.

    Called with a ``StreamResult``, it returns ``{0: now, h: forecast at t+h for each horizon}`` (only ``0``
    while the stream warms up) and keeps it in ``last``; a result with imagined candidates adds
    ``"candidates": score_candidates(result)``.
    """

    name = "cost_map"

    def __init__(self, grid: Sequence[int] = (8, 16), free_classes: Sequence[str | int] = FREE_CLASSES,
                 obstacle_classes: Sequence[str | int] = MOVING_CLASS_IDS, other_cost: float = 0.5,
                 reduce: str = "mean"):
        if len(grid) != 2 or min(int(g) for g in grid) < 1:
            raise ValueError(f"planner grid={list(grid)}; expected (rows, cols) >= 1")
        if reduce not in REDUCTIONS:
            raise ValueError(f"planner reduce={reduce!r}; expected one of {sorted(REDUCTIONS)}")
        self.grid = (int(grid[0]), int(grid[1]))
        self.reduce = reduce
        free, blocked = _class_ids(free_classes), _class_ids(obstacle_classes)
        if set(free) & set(blocked):
            raise ValueError(f"classes {sorted(set(free) & set(blocked))} are both free and obstacles")
        # cost of each trainId, then one entry for ids outside the classes (255 = ignore)
        self.class_cost = torch.full((NUM_CLASSES + 1,), float(other_cost))
        self.class_cost[list(free)] = 0.0
        self.class_cost[list(blocked)] = 1.0
        self.last: dict[int, torch.Tensor] = {}

    def pixel_cost(self, class_map: torch.Tensor) -> torch.Tensor:
        """[H, W] trainIds -> [H, W] cost (ids outside the classes, e.g. 255, cost ``other_cost``)."""
        ids = class_map.long().clamp(0, NUM_CLASSES)
        return self.class_cost.to(class_map.device)[ids]

    def cost_map(self, class_map: torch.Tensor) -> torch.Tensor:
        """[H, W] trainIds -> [rows, cols] cost of each image cell; [K, H, W] -> [K, rows, cols] (one batch)."""
        cost = self.pixel_cost(class_map)
        pooled = REDUCTIONS[self.reduce](cost.reshape(-1, 1, *cost.shape[-2:]), self.grid)  # [K, 1, rows, cols]
        return pooled.reshape(*cost.shape[:-2], *self.grid)

    def score_candidates(self, result) -> dict:
        """Price K imagined candidate actions: their cost maps per horizon {h: [K, rows, cols]}, a score per
        candidate [K] (the mean cell cost over the cells and horizons: lower is better) and the best one."""
        costs = {h: self.cost_map(m) for h, m in result.imagined_segmentations.items()}
        score = torch.stack([c.flatten(1).mean(1) for c in costs.values()]).mean(0)
        return {"costs": costs, "score": score, "best": int(score.argmin())}

    def __call__(self, result) -> dict:
        maps = {0: result.segmentation, **result.forecast_segmentations}
        self.last = {h: self.cost_map(m) for h, m in maps.items()}
        if getattr(result, "imagined_segmentations", None):
            return {**self.last, "candidates": self.score_candidates(result)}
        return self.last


def _class_ids(classes: Sequence[str | int]) -> tuple[int, ...]:
    ids = []
    for c in classes:
        if isinstance(c, str):
            if c not in CLASS_NAMES:
                raise ValueError(f"unknown class {c!r}; expected one of {CLASS_NAMES}")
            ids.append(CLASS_NAMES.index(c))
        elif 0 <= int(c) < NUM_CLASSES:
            ids.append(int(c))
        else:
            raise ValueError(f"class id {c}; expected 0..{NUM_CLASSES - 1}")
    return tuple(ids)
