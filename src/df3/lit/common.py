"""What every df3 LightningModule shares: the run config in its checkpoints, the paper's schedule, frozen-backbone
checkpoints, the NaN guard, windows over clips, and the feature cache."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import hydra
import lightning as L
import torch
from torch import nn
from torchmetrics import CatMetric, MeanMetric, SumMetric

from df3.attention import ContextKV
from df3.backbone import FrozenViT
from df3.data.cityscapes import HORIZONS
from df3.data.windows import clip_windows
from df3.eval.dense import DEPTH_STATS, NORMAL_STATS, SCORES, bootstrap_dense_difference, dense_stats
from df3.eval.metrics import SegmentationMetrics, bootstrap_mean_difference
from df3.lit.checkpoint import CONFIG_VERSION, VERSION_KEY


def build_datamodule(cfg: Mapping, backbone, **overrides):
    """The shared DataModule, normalising with the backbone's own pixel mean/std."""
    return hydra.utils.instantiate(cfg["data"], mean=list(backbone.mean), std=list(backbone.std), _convert_="all",
                                   **overrides)


def build_backbone(cfg: Mapping) -> FrozenViT:
    return hydra.utils.instantiate(cfg["backbone"], _convert_="all")


def window_of(cfg: Mapping) -> tuple[tuple[int, int], tuple[int, int]]:
    """(window size, window stride) the models run at; defaults to the whole data image."""
    image = tuple(int(v) for v in cfg["data"]["image_size"])
    win = cfg.get("window") or {}
    size = tuple(int(v) for v in (win.get("size") or image))
    stride = tuple(int(v) for v in (win.get("stride") or size))
    return size, stride


class StageModule(L.LightningModule):
    """What every df3 LightningModule shares: the run config kept in its checkpoints, and the optimiser and
    scheduler handed in as ``_partial_`` (``stage.module.optimizer`` / ``.scheduler``; lightning-hydra-template's
    ``configs/model/mnist.yaml``). The parts a module trains or reads are its constructor's other arguments
    (df3.lit.build). Subclasses say which parameters train (``parameters_to_train``)."""

    def __init__(self, optimizer, scheduler, config: Mapping):
        """optimizer: ``partial(torch.optim.AdamW, lr=..., ...)``, called with the parameters to train;
        scheduler: ``partial(warmup_cosine, warmup=...)``, called with the optimiser and the run's total steps;
        config: the resolved run config (what df3-eval and the stream rebuild from), with its schema version."""
        super().__init__()
        self.save_hyperparameters({"cfg": dict(config), VERSION_KEY: CONFIG_VERSION})
        self.run_config = dict(config)
        self.make_optimizer, self.make_scheduler = optimizer, scheduler

    def parameters_to_train(self):
        raise NotImplementedError

    def configure_optimizers(self):
        opt = self.make_optimizer([p for p in self.parameters_to_train() if p.requires_grad])
        sched = self.make_scheduler(opt, total_steps=max(1, int(self.trainer.estimated_stepping_batches)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def is_backbone_key(key: str) -> bool:
    return key.startswith("backbone.") or ".backbone." in key


class FrozenBackboneCheckpoint:
    """Mixin: checkpoints hold what was trained, not the frozen backbone (it loads from its own weights).

    Saving drops every backbone tensor; loading accepts exactly those as missing and names anything else.
    """

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items() if not is_backbone_key(k)}

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        result = super().load_state_dict(state_dict, strict=False, assign=assign)
        missing = [k for k in result.missing_keys if not is_backbone_key(k)]
        if strict and (missing or result.unexpected_keys):
            raise RuntimeError(
                f"checkpoint does not fit {type(self).__name__}: missing {missing[:5]} "
                f"({len(missing)} in all), unexpected {result.unexpected_keys[:5]} "
                f"({len(result.unexpected_keys)} in all). Was it written with another model/fusion config?"
            )
        return result


def export_part(module: L.LightningModule, name: str, path: str | Path, **card) -> Path:
    """A checkpoint of one trained part (``module.<name>``, e.g. stage 1's segmenter, the depth and normal read-out)
    without optimiser or loop state: its tensors under ``<name>.`` (the frozen backbone left out) and the run config,
    written atomically, with a JSON card of how it was made (``card`` adds keys to it). What stage 2's
    ``stage.<name>_ckpt`` reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {f"{name}.{k}": v.detach().cpu().clone() for k, v in getattr(module, name).state_dict().items()
             if not is_backbone_key(f"{name}.{k}")}  # fmt: skip
    tmp = path.with_suffix(".tmp")
    torch.save({"state_dict": state, "hyper_parameters": dict(module.hparams)}, tmp)
    tmp.replace(path)
    metrics = {k: float(v) for k, v in module.trainer.callback_metrics.items() if k.startswith("val/")}
    record = {"file": path.name, **card, "steps": module.trainer.global_step, "seed": module.run_config["seed"],
              "command": command_line(), "final_validation": metrics}
    path.with_suffix(".json").write_text(json.dumps(record, indent=2, default=str))
    return path


def command_line() -> str | None:
    """The df3-train command line of this run, as Hydra parsed it (for the cards of exported assets)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return " ".join(["df3-train", *HydraConfig.get().overrides.task])


def check_finite(loss: torch.Tensor, module: L.LightningModule) -> None:
    """Stop on a NaN/inf loss, naming the step; the last good checkpoint on disk is left as it was."""
    if not torch.isfinite(loss.detach()).all():
        raise FloatingPointError(
            f"non-finite loss ({loss.detach().float().item()}) at global step {module.global_step} "
            f"(epoch {module.current_epoch}); training stopped, checkpoints already written are untouched"
        )


def warmup_cosine(optimizer: torch.optim.Optimizer, total_steps: int, warmup: int | float = 0.05):
    """The paper's schedule: linear warm-up, then cosine to zero, stepped per optimiser step.

    ``total_steps``: the run's (Lightning's ``estimated_stepping_batches``, passed by ``StageModule``);
    ``warmup``: a fraction of them (< 1) or a step count."""
    total = max(1, int(total_steps))
    warm = int(warmup * total) if isinstance(warmup, float) and warmup < 1 else int(warmup)
    warm = min(max(warm, 0), total - 1)

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / (warm + 1)
        progress = (step - warm) / max(1, total - warm)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


class FeatureCache:
    """L1 features of frames, computed once: the backbone is frozen, so without augmentation a frame's
    features never change between epochs. Keys name the frame and window; values live in memory (CPU)."""

    def __init__(self) -> None:
        self.store: dict[str, torch.Tensor] = {}
        self.hits = self.misses = 0

    def encode(self, backbone: FrozenViT, images: torch.Tensor, keys: Sequence[str]) -> torch.Tensor:
        # images: [M, 3, h, w], keys: M names -> [M, N, C]
        todo = [i for i, k in enumerate(keys) if k not in self.store]
        self.hits += len(keys) - len(todo)
        self.misses += len(todo)
        if todo:
            fresh = backbone.encode(images[todo])
            for i, f in zip(todo, fresh):
                self.store[keys[i]] = f.detach().cpu()
        return torch.stack([self.store[k] for k in keys]).to(images.device)


class ContextCache:
    """Each context frame's keys/values at every terminal block, computed once (``stage.context_cache``).

    With frame-local context attention (``model.context_attention=frame``) a frame's keys/values depend on its own
    L1 tokens alone and the blocks are frozen, so, like the L1 features (``FeatureCache``, whose keys it shares),
    they never change between epochs: a training step is then the query rows, the fusion and their backward only.
    Values live in memory (CPU): per frame 2 x (terminal blocks) tensors the size of its L1 tokens.
    """

    def __init__(self) -> None:
        self.store: dict[str, list] = {}
        self.hits = self.misses = 0

    def context_kv(self, forecaster, context: torch.Tensor, keys: Sequence[str]) -> list[list]:
        # context: [B, T, N, C] L1 tokens, keys: B * T frame names (frame_keys' order)
        #   -> per frame t, per terminal block: ContextKV with k, v [B, H, N, D] (StreamingContext.kv's layout)
        flat = context.flatten(0, 1)
        todo = [i for i, k in enumerate(keys) if k not in self.store]
        self.hits += len(keys) - len(todo)
        self.misses += len(todo)
        if todo:
            with torch.no_grad():
                kvs, _ = forecaster.context_pass(flat[todo], 1, "frame")
            for j, i in enumerate(todo):
                self.store[keys[i]] = [(kv.k[j].clone().cpu(), kv.v[j].clone().cpu()) for kv in kvs]
        B, T = context.shape[:2]
        frames = [self.store[k] for k in keys]  # [B * T] x blocks x (k, v) [H, N, D]
        blocks = range(len(frames[0]))
        return [[ContextKV(*(torch.stack([frames[b * T + t][i][j] for b in range(B)]).to(context.device)
                             for j in (0, 1)))
                 for i in blocks] for t in range(T)]


def encode_frames(backbone: FrozenViT, cache: FeatureCache | None, batch: Mapping, window, stride):
    """L1 tokens of a batch of single labelled frames, window by window, through ``cache`` when there is one (stage 1
    and the depth and normal read-out). batch["frames"]: [B, 1, 3, H, W] -> ([B*nw, N, C], the window layout)."""
    windows, layout = clip_windows(batch["frames"], window, stride)
    images = windows[:, 0]
    if cache is not None:
        return cache.encode(backbone, images, frame_keys(batch, "context_frame_ids", layout.num_windows)), layout
    return backbone.encode(images), layout


def frame_keys(batch: Mapping, field: str, num_windows: int) -> list[str]:
    """Cache keys for ``batch[field]`` frames, laid out like ``clip_windows``: [B * nw * T]."""
    ids = batch[field]  # [B, T] absolute frame numbers
    keys = []
    for b in range(ids.shape[0]):
        for w in range(num_windows):
            for t in range(ids.shape[1]):
                keys.append(f"{batch['city'][b]}/{batch['sequence'][b]}/{int(ids[b, t])}/w{w}")
    return keys


class PaperRows(nn.Module):
    """The rows of the paper's tables for every horizon, scored on the same samples in one pass: feature cosine
    to the true target (every method but the oracle) and mIoU / MO-mIoU (when a read-out exists). torchmetrics
    keeps the states, so DDP processes are synced. ``methods[0]`` is the oracle, ``methods[1]`` copy-last.

    ``per_sample``: also keep per-sample feature values (``update_samples``: the cosine and the feature loss's terms)
    for the feature-level rows and their paired bootstrap (``compute_features``), and count the labelled samples:
    a horizon that saw none (a labelless set such as ``data=video``) has no mIoU in its rows."""

    def __init__(self, horizons, methods, scored: bool = True, per_sample: bool = False, dense_tasks=(),
                 depth_alignment: str | None = None):
        super().__init__()
        self.horizons, self.methods, self.scored = list(horizons), list(methods), scored
        # depth / normals (a read-out of df3.dense_readout): per-sample sums of each method's metric (df3.eval.dense),
        # for the rows and the paired bootstrap of each method against copy-last
        self.dense_tasks, self.depth_alignment = tuple(dense_tasks), depth_alignment
        self.dense = nn.ModuleDict({f"{h}_{m}_{t}": CatMetric(nan_strategy="disable") for h in self.horizons
                                    for m in self.methods for t in self.dense_tasks})
        self.dense_differences: list[dict] = []
        self.seg = nn.ModuleDict({f"{h}_{m}": SegmentationMetrics() for h in self.horizons for m in self.methods})
        self.label_size: list[int] | None = None  # the resolution scored at (data.score_at), for the results file
        self.cos = nn.ModuleDict({f"{h}_{m}": MeanMetric() for h in self.horizons for m in self.methods[1:]})
        self.per_sample = per_sample
        if per_sample:  # [S, D] per horizon, columns ``sample_columns``; CatMetric gathers the rows of every process
            self.samples = nn.ModuleDict({h: CatMetric(nan_strategy="disable") for h in self.horizons})
            self.labelled = nn.ModuleDict({h: SumMetric() for h in self.horizons})
        self.sample_columns: list[tuple[str, str]] | None = None  # (method, key) of each column of ``samples``

    def update_cosine(self, horizon: str, method: str, cosine: torch.Tensor, weight: int) -> None:
        self.cos[f"{horizon}_{method}"].update(cosine, weight)

    def update_segmentation(self, horizon: str, method: str, logits: torch.Tensor, label: torch.Tensor) -> None:
        # logits: [B, K, h, w] at the model's resolution (upsampled to the label's); label: [B, H, W]
        self.seg[f"{horizon}_{method}"].update(logits, label)
        self.label_size = list(label.shape[-2:])

    def update_dense(self, horizon: str, method: str, task: str, pred: torch.Tensor, target: torch.Tensor) -> None:
        """pred, target: depth [B, H, W] or normals [B, 3, H, W] at the label's size (0 = invalid target)."""
        stats = dense_stats(task, pred, target, alignment=self.depth_alignment)
        self.dense[f"{horizon}_{method}_{task}"].update(stats.float())

    def compute_dense(self, rows: list[dict], draws: int = 1000, seed: int = 0, level: float = 0.95) -> None:
        """Add each task's scores to ``rows`` (``depth_abs_rel``, ``depth_rmse``, ``depth_delta1``,
        ``normals_mean_angle``, ``normals_within_11_25``) and set ``dense_differences``: every method after copy-last
        against it, each metric with its paired bootstrap interval over the samples; resets."""
        self.dense_differences = []
        for h in self.horizons:
            stats = {}
            for m in self.methods:
                for t in self.dense_tasks:
                    value = self.dense[f"{h}_{m}_{t}"].compute()
                    self.dense[f"{h}_{m}_{t}"].reset()
                    if isinstance(value, torch.Tensor) and value.numel():
                        stats[m, t] = value.reshape(-1, len(DEPTH_STATS if t == "depth" else NORMAL_STATS)).cpu()
            for row in rows:
                if row["horizon"] != h:
                    continue
                for t in self.dense_tasks:
                    if (row["method"], t) in stats:
                        scores = SCORES[t](stats[row["method"], t].double().sum(0))
                        row.update({f"{t}_{k}": float(v) for k, v in scores.items()})
            baseline = self.methods[1]
            for m in self.methods[2:]:
                for t in self.dense_tasks:
                    if (m, t) not in stats or (baseline, t) not in stats:
                        continue
                    keys = SCORES[t](stats[m, t].double().sum(0)).keys()
                    self.dense_differences.append({
                        "method": m, "baseline": baseline, "horizon": h, "steps": HORIZONS[h], "task": t,
                        "samples": int(stats[m, t].shape[0]),
                        **{k: bootstrap_dense_difference(stats[m, t], stats[baseline, t], t, k, draws, seed, level)
                           for k in keys}})

    def update_samples(self, horizon: str, values: Mapping[str, Mapping[str, torch.Tensor]],
                       has_label: torch.Tensor) -> None:
        """values: {method: {key: [B]}} for every method but the oracle, one value per sample (``feature_cos`` and
        the feature loss's terms); has_label: [B] bool, whether each sample carries a label."""
        columns = [(m, k) for m in self.methods[1:] for k in values[m]]
        if self.sample_columns is None:
            self.sample_columns = columns
        elif columns != self.sample_columns:
            raise ValueError(f"PaperRows.update_samples: columns {columns} differ from the first batch's "
                             f"{self.sample_columns}")
        self.samples[horizon].update(torch.stack([values[m][k].detach().float() for m, k in columns], 1))
        self.labelled[horizon].update(has_label.sum())

    def compute(self, module: L.LightningModule, prog_bar_method: str) -> list[dict]:
        """Rows ``{method, horizon, feature_cos, miou, mo_miou}``; logs ``val/<horizon>/<method>/<key>``, resets."""
        rows = []
        for h in self.horizons:
            scored = self.scored
            if self.per_sample:  # no labelled sample at this horizon (over every process): nothing to score mIoU on
                scored = scored and float(self.labelled[h].compute()) > 0
                self.labelled[h].reset()
            for method in self.methods:
                row = {"method": method, "horizon": h}
                if method != self.methods[0]:
                    row["feature_cos"] = float(self.cos[f"{h}_{method}"].compute())
                    self.cos[f"{h}_{method}"].reset()
                if scored:
                    m = self.seg[f"{h}_{method}"].compute()
                    row.update(miou=float(m["miou"]), mo_miou=float(m["mo_miou"]), label_size=self.label_size)
                    self.seg[f"{h}_{method}"].reset()
                rows.append(row)
                for k in ("miou", "mo_miou", "feature_cos"):
                    if k in row:
                        module.log(f"val/{h}/{method}/{k}", row[k],
                                   prog_bar=(method == prog_bar_method and k != "mo_miou"))
        return rows

    def compute_features(self, draws: int = 1000, seed: int = 0, level: float = 0.95) -> dict | None:
        """The feature-level rows from ``update_samples`` (None without ``per_sample``), and every method after
        copy-last against it with the paired bootstrap interval of the difference over the samples; resets.

        -> {"rows": [{method, horizon, steps, samples, feature_cos, loss: {term: value}}], "differences": [{method,
        baseline, horizon, steps, samples, feature_cos: bootstrap, loss: {term: bootstrap}}]}: values are means over
        the samples (a sample's windows averaged first); a bootstrap is ``bootstrap_mean_difference``'s dict."""
        if not self.per_sample:
            return None
        rows, differences = [], []
        baseline = self.methods[1]
        for h in self.horizons:
            values = self.samples[h].compute()
            self.samples[h].reset()
            if not isinstance(values, torch.Tensor) or not values.numel():
                continue
            values = values.reshape(-1, len(self.sample_columns)).cpu()  # [S, D]
            column = {mk: values[:, i] for i, mk in enumerate(self.sample_columns)}
            terms = [k for m, k in self.sample_columns if m == baseline and k != "feature_cos"]
            info = {"horizon": h, "steps": HORIZONS[h], "samples": int(values.shape[0])}
            for method in self.methods[1:]:
                mean = {k: float(column[(method, k)].double().mean()) for k in ("feature_cos", *terms)}
                rows.append({"method": method, **info, "feature_cos": mean.pop("feature_cos"), "loss": mean})
            for method in self.methods[2:]:
                diff = {k: bootstrap_mean_difference(column[(method, k)], column[(baseline, k)], draws, seed, level)
                        for k in ("feature_cos", *terms)}
                differences.append({"method": method, "baseline": baseline, **info,
                                    "feature_cos": diff.pop("feature_cos"), "loss": diff})
        return {"rows": rows, "differences": differences}
