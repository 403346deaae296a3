"""The validation MMA@3 `rord train` logs (held-out images of a run, seeded pairs), for any
networks: e.g. the starting network of a run, which its log has no record of.

    python training/val_mma.py training/runs/distill/config.json sfm training/runs/distill
"""

from __future__ import annotations

import json
import sys

import torch

from rord.nets.weights import load_model_file
from rord.train.pairs import list_images, load_gray_images
from rord.train.trainer import head_modes, resolve_init, validation_mma


def main(config: str, models: list[str]) -> None:
    torch.set_num_threads(1)
    with open(config, encoding="utf-8") as f:
        conf = json.load(f)
    images = load_gray_images(list_images(conf["data"]), progress=False, min_side=conf["crop"])
    val = images[:: conf["holdout_every"]]
    modes = head_modes(conf)
    for model in models:
        net, _ = load_model_file(resolve_init(model))
        net.eval()
        res = {h: validation_mma(net, h, val, conf, modes[h][-1]) for h in modes}
        print(model, f"{len(val)} held-out images", *(f"{h} {v:.3f}" for h, v in res.items()))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
