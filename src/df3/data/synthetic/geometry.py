"""Where things are in the image: the pinhole camera, the street's surfaces by ray casting, billboards, and the
true motion between two frames (used by the renderer, the motion statistics and the warp ceilings).

Pixel (i, j) has its centre at (u, v) = (j + 0.5, i + 0.5). A flow is given at the destination pixel: the content
there came from (u - dx, v - dy) of the source frame (df3.fusion.warp's convention, in pixels here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from df3.data.synthetic.config import SyntheticCityConfig
from df3.data.synthetic.plan import (
    EGO_LANE_X,
    FACADE,
    NEAR,
    SNIPPET_LENGTH,
    Billboard,
    SnippetPlan,
    all_sequences,
    plan_of,
)

# surface codes of a geometry map
GROUND, FACADE_SURFACE, SKY, HOOD = 0, 1, 2, 3
BILLBOARD = 4  # a pole, tree or object: its index is in `billboard`
GROUND_HALF = 40.0  # the ground is modelled up to this far to the side (seen through cross streets), m


@dataclass(frozen=True)
class Camera:
    f: float  # focal length, px
    cx: float
    cy: float  # the vanishing point's row
    height: float  # m above the road
    x: float  # lateral position, m
    size: tuple[int, int]  # (H, W) px
    hood_row: int  # rows from here down show the ego vehicle

    @classmethod
    def of(cls, cfg: SyntheticCityConfig, scale: int = 1) -> Camera:
        H, W = (scale * s for s in cfg.image_size)
        return cls(cfg.focal * W, W / 2.0, cfg.horizon * H, cfg.camera_height, EGO_LANE_X, (H, W),
                   int(round((1.0 - cfg.hood) * H)))  # fmt: skip

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel ray slopes (a, b): a ray hits (x + a * d, height + b * d) at depth d. -> 2 x [H, W]."""
        H, W = self.size
        a = ((np.arange(W) + 0.5 - self.cx) / self.f)[None, :].repeat(H, 0)
        b = ((self.cy - (np.arange(H) + 0.5)) / self.f)[:, None].repeat(W, 1)
        return a, b

    def box(self, obj: Billboard, t: int, camera_z: float) -> tuple[float, float, float, float, float] | None:
        """(left, top, right, bottom, depth) in pixels of a billboard at frame t, or None when behind NEAR."""
        d = obj.z[t] - camera_z
        if d < NEAR:
            return None
        s = self.f / d
        left = self.cx + s * (obj.x[t] - obj.width / 2 - self.x)
        return left, self.cy + s * (self.height - obj.height), left + s * obj.width, self.cy + s * self.height, d


def ray_cast(cam: Camera, plan: SnippetPlan, t: int) -> dict[str, np.ndarray]:
    """The street's surfaces (ground, facades, sky) seen at frame t, before billboards and hood.

    -> surface [H, W] int8, depth [H, W] (inf on sky), and the hit's world coordinates: x (lateral), y (height),
    z (along the street); facade side in `side` (-1, +1, 0 elsewhere); facade kind (0 building, 1 vegetation).
    """
    a, b = cam.rays()
    with np.errstate(divide="ignore", invalid="ignore"):
        d_ground = np.where(b < 0, cam.height / -b, np.inf)
        side = np.sign(a).astype(np.int8)
        d_facade = np.where(a != 0, (side * FACADE - cam.x) / a, np.inf)
    z_facade = plan.camera_z[t] + d_facade
    kind, top = np.zeros(a.shape, np.int8), np.zeros(a.shape)
    for s in (-1, 1):
        seg = plan.street.segments[s]
        on = side == s
        idx = np.clip(np.searchsorted(seg[:, 1], z_facade[on]), 0, len(seg) - 1)
        kind[on], top[on] = seg[idx, 2], seg[idx, 3]
    y_facade = cam.height + b * d_facade
    facade = (d_facade < d_ground) & (y_facade <= top) & (kind != 2)
    beyond = np.abs(cam.x + a * d_ground) > GROUND_HALF
    ground = ~facade & np.isfinite(d_ground) & ((d_ground <= d_facade) | (kind == 2)) & ~beyond
    surface = np.full(a.shape, SKY, np.int8)
    surface[ground], surface[facade] = GROUND, FACADE_SURFACE
    depth = np.where(ground, d_ground, np.where(facade, d_facade, np.inf))
    with np.errstate(invalid="ignore"):
        return {"surface": surface, "depth": depth, "x": cam.x + a * depth, "y": cam.height + b * depth,
                "z": plan.camera_z[t] + depth, "side": np.where(facade, side, 0), "kind": kind}


def surface_normals(surface: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Unit normals [H, W, 3] in the camera frame (x right, y down, z forward: OpenCV's; the camera never turns,
    so its axes are the world's with y flipped), pointing towards the camera: the road (0, -1, 0), the facades
    (-side, 0, 0) (the left facade faces +x), a billboard (0, 0, -1) (it faces the camera); (0, 0, 0) on the sky
    and the hood. surface, side: the renderer's maps [H, W]."""
    n = np.zeros((*surface.shape, 3), np.float32)
    n[surface == GROUND] = (0.0, -1.0, 0.0)
    facade = surface == FACADE_SURFACE
    n[facade, 0] = -side[facade]
    n[surface == BILLBOARD] = (0.0, 0.0, -1.0)
    return n


def billboards(plan: SnippetPlan) -> list[Billboard]:
    """Static billboards then objects: index i < len(statics) is static, the rest are plan.objects in order."""
    return [*plan.street.statics, *plan.objects]


def draw_order(cam: Camera, plan: SnippetPlan, t: int) -> list[tuple[int, tuple]]:
    """(billboard index, box) of every billboard in view at frame t, far to near (the painter's order)."""
    H, W = cam.size
    out = []
    for i, obj in enumerate(billboards(plan)):
        box = cam.box(obj, t, plan.camera_z[t])
        if box is not None and box[2] > 0 and box[0] < W and box[3] > 0 and box[1] < H:
            out.append((i, box))
    return sorted(out, key=lambda ib: -ib[1][4])


def box_geometry(cam: Camera, plan: SnippetPlan, t: int) -> dict[str, np.ndarray]:
    """Surface, depth and billboard index maps at frame t, billboards drawn as their full boxes (statistics)."""
    g = ray_cast(cam, plan, t)
    billboard = np.full(cam.size, -1, np.int32)
    for i, (left, top, right, bottom, d) in draw_order(cam, plan, t):
        r0, r1 = max(0, int(round(top))), min(cam.size[0], int(round(bottom)))
        c0, c1 = max(0, int(round(left))), min(cam.size[1], int(round(right)))
        g["surface"][r0:r1, c0:c1], g["depth"][r0:r1, c0:c1], billboard[r0:r1, c0:c1] = BILLBOARD, d, i
    g["surface"][cam.hood_row:] = HOOD
    g["billboard"] = billboard
    return g


def true_flow(cam: Camera, plan: SnippetPlan, geometry: dict, to_t: int, from_t: int,
              ego_only: bool = False) -> np.ndarray:  # fmt: skip
    """Pixel flow [2, H, W] (dx, dy) at frame ``to_t``: where each pixel's content was at frame ``from_t``.

    geometry: surface / depth / billboard maps of frame ``to_t`` (box_geometry, or the renderer's own). Static
    surfaces and static billboards move only with the camera; a moving object's pixels also move with it
    (``ego_only``: as if they were static); sky (at infinity) and the hood do not move.
    """
    a, b = cam.rays()
    depth = np.where(np.isfinite(geometry["depth"]), geometry["depth"], 1e6)  # sky: at infinity, does not move
    x, y, z = cam.x + a * depth, cam.height + b * depth, plan.camera_z[to_t] + depth
    if not ego_only:
        statics, objs = len(plan.street.statics), billboards(plan)
        for i in np.unique(geometry["billboard"]):
            if i >= statics:
                on = geometry["billboard"] == i
                x[on] += objs[i].x[from_t] - objs[i].x[to_t]
                z[on] += objs[i].z[from_t] - objs[i].z[to_t]
    d = np.maximum(z - plan.camera_z[from_t], 0.25)  # content now beside the camera came from just in front of it
    u_from, v_from = cam.cx + cam.f * (x - cam.x) / d, cam.cy + cam.f * (cam.height - y) / d
    u, v = cam.cx + cam.f * a, cam.cy - cam.f * b
    still = np.isin(geometry["surface"], (SKY, HOOD))
    flow = np.stack([u - u_from, v - v_from]).astype(np.float32)
    flow[:, still] = 0.0
    return flow


def seen_before(geometry_to: dict, geometry_from: dict, flow: np.ndarray, hood_row: int) -> np.ndarray:
    """Which pixels of the destination frame show content that was visible in the source frame: the flow's
    source point lies inside the source frame (above the hood) and shows the same surface there (the same
    billboard, or the same street surface). False where the content was out of view, or hidden behind something
    nearer (disoccluded): no warp of the source frame can bring it back.

    geometry_*: surface / billboard maps ([H, W]) of the two frames; flow: [2, H, W] px (at the destination).
    -> [H, W] bool."""
    H, W = geometry_to["surface"].shape
    u = (np.arange(W) + 0.5)[None, :] - flow[0]
    v = (np.arange(H) + 0.5)[:, None] - flow[1]
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < hood_row)
    j, i = np.clip(np.floor(u).astype(np.int64), 0, W - 1), np.clip(np.floor(v).astype(np.int64), 0, H - 1)

    def identity(g):  # surface code, and which billboard for billboards
        return g["surface"].astype(np.int64) * 100_000 + np.where(g["surface"] == BILLBOARD, g["billboard"], 0)

    return inside & (identity(geometry_from)[i, j] == identity(geometry_to))


# ---------------------------------------------------------------------------------------------------------
# Motion statistics in patch units (what df3-synth prints)
# ---------------------------------------------------------------------------------------------------------
def _summary(values: list[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "share_gt_2": float((v > 2).mean()),
            "share_gt_4": float((v > 4).mean()), "share_gt_8": float((v > 8).mean())}  # fmt: skip


def motion_statistics(cfg: SyntheticCityConfig, patch_size: int = 8, context_stride: int = 3,
                      snippets: list[tuple[str, int]] | None = None) -> dict:  # fmt: skip
    """Per-cell displacement per context step, object sizes and how much of the future was in view, in cells.

    For every snippet and every protocol context step (frame pairs t -> t + context_stride from frame 1 up to
    the annotated frame), the true flow is averaged over each patch cell of the destination frame; a cell counts
    as a moving-object cell when most of its pixels show a moving object, as static when most show the static
    world (sky and the ego hood excluded). Computed from the plans' geometry (boxes), without rendering.
    """
    cam = Camera.of(cfg)
    H, W = cfg.image_size
    h, w = H // patch_size, W // patch_size
    disp = {"static": [], "objects": []}
    in_view, visible, seen_pixels, steps, entered_or_left = 0, 0, 0, 0, 0
    sizes: dict[str, list[tuple[float, float]]] = {}
    crop = (slice(None), slice(0, h * patch_size), slice(0, w * patch_size))

    def share(mask):  # [H, W] bool -> [h, w] share of each cell's pixels
        return mask[crop[1:]].reshape(h, patch_size, w, patch_size).mean((1, 3))

    pairs = [(s, s + context_stride) for s in range(1, SNIPPET_LENGTH - context_stride, context_stride)]
    for split, index in snippets or list(all_sequences(cfg)):
        plan = plan_of(cfg, split, index)
        statics = len(plan.street.statics)
        for s, t in pairs:
            g = box_geometry(cam, plan, t)
            flow = true_flow(cam, plan, g, t, s)  # [2, H, W] px
            cells = flow[crop].reshape(2, h, patch_size, w, patch_size).mean((2, 4))
            mag = np.hypot(cells[0], cells[1]) / patch_size

            scene = ~np.isin(g["surface"], (SKY, HOOD))
            disp["objects"] += mag[share(g["billboard"] >= statics) > 0.5].tolist()
            disp["static"] += mag[share(scene & (g["billboard"] < statics)) > 0.5].tolist()
            # how much of the future was in view: scene pixels whose content was inside the source frame
            src_u = (np.arange(W) + 0.5)[None, :] - flow[0]
            src_v = (np.arange(H) + 0.5)[:, None] - flow[1]
            ok = (src_u >= 0) & (src_u < W) & (src_v >= 0) & (src_v < cam.hood_row)
            in_view += int((ok & scene).sum())
            visible += int((seen_before(g, box_geometry(cam, plan, s), flow, cam.hood_row) & scene).sum())
            seen_pixels += int(scene.sum())
            for obj in plan.objects:
                vis = [_visible(cam, obj, k, plan.camera_z[k]) for k in (s, t)]
                if any(vis):
                    steps += 1
                    entered_or_left += vis[0] != vis[1]
                if vis[1]:
                    left, top, right, bottom, _ = cam.box(obj, t, plan.camera_z[t])
                    sizes.setdefault(obj.kind, []).append(((right - left) / patch_size, (bottom - top) / patch_size))
    size_stats = {k: {"median_width": float(np.median([s[0] for s in v])),
                      "median_height": float(np.median([s[1] for s in v])), "count": len(v)}
                  for k, v in sorted(sizes.items())}  # fmt: skip
    return {"patch_size": patch_size, "grid": [h, w], "context_stride": context_stride,
            "static": _summary(disp["static"]), "objects": _summary(disp["objects"]),
            "object_steps": steps, "enter_or_leave_share": entered_or_left / max(steps, 1),
            "in_view_share": in_view / max(seen_pixels, 1), "visible_share": visible / max(seen_pixels, 1),
            "object_size_cells": size_stats}  # fmt: skip


def _visible(cam: Camera, obj: Billboard, t: int, camera_z: float) -> bool:
    """At least a quarter of the billboard's box is inside the frame above the hood."""
    box = cam.box(obj, t, camera_z)
    if box is None:
        return False
    left, top, right, bottom, _ = box
    W = cam.size[1]
    inside = max(0.0, min(right, W) - max(left, 0)) * max(0.0, min(bottom, cam.hood_row) - max(top, 0))
    return inside >= 0.25 * (right - left) * (bottom - top)


def format_statistics(stats: dict) -> str:
    def row(name, s):
        if not s.get("count"):
            return f"  {name}: no cells"
        return (f"  {name:<14} median {s['median']:.2f}  p90 {s['p90']:.2f}  p99 {s['p99']:.2f}  max {s['max']:.1f}"
                f"  | > 2: {100 * s['share_gt_2']:.1f}%  > 4: {100 * s['share_gt_4']:.1f}%"
                f"  > 8: {100 * s['share_gt_8']:.2f}%"
                f"  ({s['count']} cells)")  # fmt: skip

    h, w = stats["grid"]
    sizes = ", ".join(f"{k} {v['median_width']:.1f}x{v['median_height']:.1f}"
                      for k, v in stats["object_size_cells"].items())  # fmt: skip
    return "\n".join([
        f"per-cell displacement per context step (stride {stats['context_stride']}), in patches of "
        f"{stats['patch_size']} px on a {h}x{w} grid:",
        row("static world", stats["static"]), row("moving objects", stats["objects"]),
        f"  object steps with an object entering or leaving the view: {100 * stats['enter_or_leave_share']:.1f}% "
        f"of {stats['object_steps']}",
        f"  share of the next context frame's scene pixels that were in view: {100 * stats['in_view_share']:.1f}%; "
        f"visible (in view and not hidden behind something nearer): "
        f"{100 * stats.get('visible_share', float('nan')):.1f}%",
        f"  median visible object size (width x height, cells): {sizes}",
    ])  # fmt: skip


__all__ = ["Camera", "ray_cast", "box_geometry", "true_flow", "seen_before", "motion_statistics", "format_statistics",
           "draw_order", "billboards", "surface_normals", "SNIPPET_LENGTH"]  # fmt: skip
