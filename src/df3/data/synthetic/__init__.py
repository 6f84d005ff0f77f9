"""A synthetic moving city written in the Cityscapes layout: a miniature of the paper's regime, so the real
reader and the whole pipeline run on machines without Cityscapes.

The ego camera drives down a street (a pinhole camera at 1.5 m, vanishing point near the middle of the frame):
the whole image expands around the vanishing point as it moves, thin poles, signs and facade edges move
everywhere, yet predictably. Cars drive ahead in the ego lane, come the other way or are parked; cyclists ride
near the kerbs; pedestrians walk along the sidewalks or cross the road. The ego brakes, stops or speeds up
within some snippets. Sizes and speeds are set in metres so that, measured in patches of the shipped backbone
(16x16 cells of 8 px on 128x128 frames), motion per context step and object sizes resemble Cityscapes at the
paper's 48x48-patch windows (docs/data.md; ``df3-synth`` prints the statistics).

- ``config``: SyntheticCityConfig (everything that decides the bytes) and the world's folder name;
- ``plan``: street layout, ego path and object trajectories in metres (cheap; separate random streams);
- ``geometry``: camera, ray casting, billboards, the true flow between two frames, motion statistics;
- ``render``: textures, sprites, frames; ``write``: the Cityscapes-layout tree (with the camera's odometry as
  Cityscapes' vehicle files), atomic and deterministic;
- ``counterfactual``: the val snippets driven another way after their context (stop, twice the speed).
"""

from df3.data.synthetic.config import (
    FORMAT_VERSION,
    OBJECT_CLASSES,
    SyntheticCityConfig,
    default_config,
    world_dir_name,
    world_id,
)
from df3.data.synthetic.counterfactual import (
    ALTERNATIVES,
    alternative_speed,
    counterfactual_root,
    divergence_frame,
    write_counterfactuals,
)
from df3.data.synthetic.geometry import (
    Camera,
    box_geometry,
    format_statistics,
    motion_statistics,
    seen_before,
    true_flow,
)
from df3.data.synthetic.plan import (
    ANNOTATED_INDEX,
    SNIPPET_LENGTH,
    Billboard,
    SnippetPlan,
    all_sequences,
    plan_of,
)
from df3.data.synthetic.render import SnippetRenderer, render_snippet, renderer_of
from df3.data.synthetic.write import MARKER, ensure_synthetic, generate, snippet_location, world_at

__all__ = [
    "ALTERNATIVES", "alternative_speed", "counterfactual_root", "divergence_frame", "write_counterfactuals",
    "ANNOTATED_INDEX", "FORMAT_VERSION", "MARKER", "OBJECT_CLASSES", "SNIPPET_LENGTH", "Billboard", "Camera",
    "SnippetPlan", "SnippetRenderer", "SyntheticCityConfig", "all_sequences", "box_geometry", "default_config",
    "ensure_synthetic", "format_statistics", "generate", "motion_statistics", "plan_of", "render_snippet",
    "renderer_of", "seen_before", "snippet_location", "true_flow", "world_at", "world_dir_name", "world_id",
]  # fmt: skip
