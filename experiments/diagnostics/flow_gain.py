"""How far an action-conditioned, anchored DF³ moves the scene against the exact ego flow, on its synthetic world's
counterfactual drives (a diagnostic behind docs/actions.md, *Fifth run*; not part of the package).

    python experiments/diagnostics/flow_gain.py <forecaster.ckpt>

For each drive (logged, double; the world's counterfactual set, written by df3-actions) and horizon (t+1 on the
short protocol, t+3 on the mid one): the flow the rollout applies to the last observed frame (the warp anchor's
composed flow, model.rollout_warp=anchor), and at t+1 its parts, the constant-velocity prior P(d_hist) and the
ego-flow field times the action (model.action=flow). Printed per flow: its projection gain on the world's exact
ego flow, sum(f . e) / sum(e . e) (1 = it moves the static scene by the camera's motion, 0 = not at all), and its
mean length against the ego flow's, in cells.
"""
import argparse

import torch
from torch.utils.data import DataLoader

from df3.actions.measure import counterfactual_spec, ego_flows
from df3.data import synthetic
from df3.data.cityscapes import CityscapesSequences
from df3.data.datamodule import collate
from df3.eval.ceiling import snippet_index
from df3.lit.build import load_forecasting


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    args = parser.parse_args()
    module = load_forecasting(args.checkpoint)[0].eval()
    fc = module.forecaster
    if fc.action != "flow" or fc.rollout_warp != "anchor" or fc.fusion.warp.prior is None:
        raise SystemExit(f"{args.checkpoint}: expected model.action=flow, model.rollout_warp=anchor and a flow prior")
    data = module.run_config["data"]
    world = synthetic.SyntheticCityConfig.from_dict(data["synthetic"])
    spec, snippets, patch = counterfactual_spec(data["root"]), snippet_index(world), module.backbone.patch_size
    parts, anchors = {}, []

    def keep(branch, inputs, kwargs, out):  # the step's prior and field, [B, hw, 2]
        parts.setdefault("prior", branch.prior(inputs[2] if len(inputs) > 2 else kwargs["motion"]))
        parts.setdefault("field", kwargs["ego_flow"])

    fc.fusion.warp.register_forward_hook(keep, with_kwargs=True)
    new_anchor = fc.new_anchor
    fc.new_anchor = lambda: anchors.append(new_anchor()) or anchors[-1]
    kwargs = dict(image_size=data["image_size"], num_context=data["num_context"], eval_stride=data["eval_stride"],
                  augment=False, actions=True)
    for horizon, label in (("short", "t+1"), ("mid", "t+3")):
        d = spec["divergence"][horizon]
        for drive in ("logged", "double"):
            def speed(split, index, drive=drive, d=d):
                return synthetic.alternative_speed(synthetic.plan_of(world, split, index).ego_speed, drive, d,
                                                   spec["decel"])
            speed = None if drive == "logged" else speed
            ds = CityscapesSequences(synthetic.counterfactual_root(data["root"], horizon, drive), spec["split"], "eval",
                                     horizon=horizon, **kwargs)
            sums: dict[str, list[float]] = {}
            with torch.no_grad():
                for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
                    context, _ = module.encode_clip(batch, "frames")
                    parts.clear()
                    module.rollout_batch(batch, context, 1)
                    flows = {"applied": anchors[-1].flow, **(parts if horizon == "short" else {})}
                    ego = ego_flows(batch, world, snippets, patch, speed).flatten(2).transpose(1, 2)  # [B, hw, 2]
                    for name, f in flows.items():
                        s = sums.setdefault(name, [0.0, 0.0, 0.0, 0.0])
                        s[0] += float((f * ego).sum())
                        s[1] += float((ego * ego).sum())
                        s[2] += float(f.norm(dim=-1).sum())
                        s[3] += float(ego.norm(dim=-1).sum())
            cells = len(ds) * ego.shape[1]
            print(f"{label} {drive}: " + "; ".join(f"{n} gain {s[0] / s[1]:.2f}, |flow| {s[2] / cells:.2f} cells"
                                                  for n, s in sums.items())
                  + f" (|ego| {next(iter(sums.values()))[3] / cells:.2f} cells)")


if __name__ == "__main__":
    main()
