"""The feature loss: cosine + Huber on patch and prefix parts, InfoNCE over locations."""

import hydra
import pytest
import torch
from hydra import compose, initialize_config_dir

from df3.config import CONF_DIR
from df3.losses import FeatureLoss

P = 3


def features(b=2, n=P + 20, c=16, seed=0):
    return torch.randn(b, n, c, generator=torch.Generator().manual_seed(seed))


def test_perfect_forecast_has_no_cosine_or_huber_loss():
    loss = FeatureLoss(P)
    target = features()
    out = loss(target.clone(), target)
    assert set(out) == {"loss", "cos", "huber", "nce"}
    assert out["cos"].abs() < 1e-6 and out["huber"] == 0
    assert torch.allclose(out["loss"], 0.5 * out["nce"])


def test_nce_prefers_the_right_locations():
    loss = FeatureLoss(P)
    target = features()
    pred = target + 0.3 * features(seed=1)
    shuffled = torch.cat([pred[:, :P], pred[:, P:][:, torch.randperm(20)]], 1)
    right, wrong = loss(pred, target)["nce"], loss(shuffled, target)["nce"]
    assert right < wrong - 1.0


def test_patch_and_prefix_parts_weigh_the_same():
    loss = FeatureLoss(P, lambda_huber=0.0, lambda_nce=0.0)
    target = features()
    pred = target.clone()
    pred[:, :P] = -target[:, :P]  # only the 3 prefix tokens are wrong (cos = -1), the 20 patches are right
    assert torch.allclose(loss(pred, target)["cos"], torch.tensor(1.0), atol=1e-6)  # (0 + 2) / 2
    assert torch.allclose(FeatureLoss(0)(pred, target)["cos"], (1 - torch.nn.functional.cosine_similarity(
        pred, target, dim=-1)).mean(), atol=1e-6)  # no prefix: the patch part alone


def test_huber_value_and_weights():
    loss = FeatureLoss(P, lambda_huber=0.5, lambda_nce=0.0, huber_delta=1.0)
    target = features()
    out = loss(target + 0.5, target)  # quadratic zone: 0.5 * 0.5^2 per element
    assert torch.allclose(out["huber"], torch.tensor(0.125))
    assert torch.allclose(out["loss"], out["cos"] + 0.5 * 0.125)
    far = loss(target + 3.0, target)["huber"]  # linear zone: delta * (|d| - delta / 2)
    assert torch.allclose(far, torch.tensor(2.5))


def test_several_steps_are_flattened():
    loss = FeatureLoss(P)
    pred, target = features(b=6, seed=2).unflatten(0, (2, 3)), features(b=6, seed=3).unflatten(0, (2, 3))
    stacked, flat = loss(pred, target), loss(pred.flatten(0, 1), target.flatten(0, 1))
    for k in stacked:
        assert torch.allclose(stacked[k], flat[k])
    with pytest.raises(ValueError, match="must both be"):
        loss(pred, target[:, 0])


def test_loss_config_instantiates():
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):  # composed: the group starts from its schema
        cfg = compose("train").loss
    loss = hydra.utils.instantiate(cfg, num_prefix_tokens=5)
    assert isinstance(loss, FeatureLoss) and loss.num_prefix_tokens == 5 and loss.supervise == "last"
    assert (loss.lambda_huber, loss.lambda_nce) == (0.5, 0.5)
    with pytest.raises(ValueError, match="supervise='every'"):
        FeatureLoss(5, supervise="every")


def test_task_distillation_is_zero_on_the_teacher_and_pulls_the_student_towards_it():
    torch.manual_seed(0)
    teacher = torch.rand(2, 5, 4, 6)
    assert FeatureLoss.task_distillation(teacher, teacher).abs() < 1e-6
    student = torch.rand(2, 5, 4, 6, requires_grad=True)
    kl = FeatureLoss.task_distillation(student, teacher)
    kl.backward()
    assert kl > 0.01
    with torch.no_grad():  # a step against the gradient lowers the divergence
        assert FeatureLoss.task_distillation((student - 0.05 * student.grad).clamp(min=0), teacher) < kl
    with pytest.raises(ValueError, match="lambda_task=-1"):
        FeatureLoss(5, lambda_task=-1)
