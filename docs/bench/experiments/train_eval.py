"""One measurement of the exp12 table: train one model with recipe switches at a fixed budget on the
fixed split, then abs_rel on the test scenes (0.1-0.5, 0.5-2, 0.1-2 m; no +pp, no median scaling).
    nice -n 5 .venv/bin/python tools/experiments/train_eval.py --model single_wide --epochs 10 \
        --switches full_res_loss,init_depth_m=1.0 --out /tmp/exp12runs/NAME
Data: tools/experiments/make_data.py (/tmp/exp12data/so, split so_split.json). Budget: ResNet-18,
128x256, batch 4, heads sized to 0.15 m (the bench's --near-m), 1 thread. Writes RESULT.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from mbrig.train.config import LossConfig

torch.set_num_threads(1)
from mbrig.train.config import ModelConfig
from mbrig.train.recipe import Recipe
from mbrig.train.config_for_data import config_for_data
from mbrig.train.train_config import DataConfig, OptimConfig, TrainConfig
from mbrig.train.run_options import TrainOptions
from mbrig.train.trainer import train

DATA = Path("/tmp/exp12data/so")
SPLIT = Path("/tmp/exp12data/so_split.json")


def parse_switches(text: str) -> Recipe:
    if text == "fast":
        return Recipe.fast()
    kw = {}
    for item in filter(None, text.split(",")):
        k, _, v = item.partition("=")
        default = getattr(Recipe(), k)
        kw[k] = True if not v else type(default)(float(v) if isinstance(default, (int, float)) and not isinstance(default, bool) else v)
    return Recipe(**kw)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="single_wide")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--switches", default="")
    ap.add_argument("--scales", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    kind, pair = ("multi", "wide") if a.model == "multi" else ("single", a.model.split("_")[1])
    cfg = TrainConfig(model=ModelConfig(kind=kind, pair=pair, encoder="resnet18"),
                      loss=LossConfig(num_scales=a.scales),
                      data=DataConfig(height=128, width=256, workers=0, val_fraction=0.0, test_fraction=0.0),
                      optim=OptimConfig(epochs=a.epochs, batch_size=a.batch, lr=a.lr),
                      recipe=parse_switches(a.switches), threads=1, log_every_steps=5)
    cfg = config_for_data(cfg, [str(DATA)], near_m=0.15)
    t0 = time.time()
    s = train(cfg, [str(DATA)], a.out, TrainOptions(split_file=SPLIT, progress=False))
    secs = time.time() - t0
    from tools_eval import evaluate_run  # noqa: E402  (same folder)
    res = evaluate_run(Path(a.out), a.model)
    res.update(model=a.model, switches=a.switches, scales=a.scales, lr=a.lr, images=s.images_seen, steps=s.steps,
               train_s=secs, recipe=cfg.recipe.to_dict())
    Path(a.out, "RESULT.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res))


if __name__ == "__main__":
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    main()
