"""The training loss on one fixed batch is what it was before the refactors of the codebase (the
benchmark's arithmetic must not move): multi, single(small) and single(wide), the paper and the fast
recipe, loss and the sum of the gradient norms.

The expected values were computed with the code of commit 8eff965 (the last commit before the
multi-seed benchmark and the house-keeping refactors; its plain training step, the one that stayed
when the second, "fast" implementation was removed): a float64 network on a seeded random batch
(the loss itself is float32), 1 thread. A change of the loss, the networks, the warps, the SSIM or
the recipes changes them; float rounding between machines stays far inside the tolerance.
"""

from __future__ import annotations

import pytest
import torch

from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.losses import training_loss
from mbrig.train.models import build_model
from mbrig.train.recipe import Recipe

EXPECTED: dict[str, tuple[float, float]] = {
    "multi-wide-paper": (5.563208103179932, 76.00073711488797),
    "multi-wide-fast": (7.903583526611328, 80.0874625270842),
    "single-small-paper": (2.7770683765411377, 31.356971882340115),
    "single-small-fast": (3.7740113735198975, 37.10811635062372),
    "single-wide-paper": (3.663788318634033, 44.71520153793887),
    "single-wide-fast": (4.398473262786865, 44.86061776731014),
}


def _batch(b: int, h: int, w: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(b, 3, h, w, generator=g)
    return {"L": base, "R1": (base.roll(-1, 3) + 0.05 * torch.rand(b, 3, h, w, generator=g)).clamp(0, 1),
            "R2": (base.roll(-3, 3) + 0.05 * torch.rand(b, 3, h, w, generator=g)).clamp(0, 1)}


#: four of the cases, each model and each recipe at least once (each case builds a float64 ResNet-18)
CASES = ("multi-wide-paper", "multi-wide-fast", "single-small-paper", "single-wide-fast")


@pytest.mark.parametrize("case", CASES)
def test_the_loss_and_gradients_on_a_fixed_batch_are_unchanged(case):
    kind, pair, recipe_name = case.split("-")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        cfg = ModelConfig(kind=kind, pair=pair, encoder="resnet18")
        model = build_model(cfg).double().train()
        batch = {k: v.double() for k, v in _batch(2, 64, 128).items()}
        recipe = Recipe.fast() if recipe_name == "fast" else Recipe()
        loss, _ = training_loss(model, cfg, LossConfig(), batch, recipe=recipe)
        loss.backward()
    finally:
        torch.set_num_threads(threads)
    grad_norms = sum(float(p.grad.double().norm()) for p in model.parameters() if p.grad is not None)
    want_loss, want_grads = EXPECTED[case]
    assert float(loss.detach()) == pytest.approx(want_loss, rel=1e-6)
    assert grad_norms == pytest.approx(want_grads, rel=1e-6)
