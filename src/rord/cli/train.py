"""`rord train` (train or fine-tune a compact model; resumes) and `rord export` (run → model)."""

from __future__ import annotations

import argparse

from rord.train.trainer import export, train


def cmd_train(args: argparse.Namespace) -> int:
    conf = {
        k: v
        for k, v in {
            "data": args.data,
            "megadepth": args.megadepth,
            "out": args.out,
            "arch": args.arch,
            "mode": args.mode,
            "train_head": args.train_head,
            "freeze_backbone": args.freeze_backbone or None,
            "copy_head_from": args.copy_head_from,
            "init": args.init,
            "steps": args.steps,
            "batch": args.batch,
            "crop": args.crop,
            "lr": args.lr,
            "seed": args.seed,
            "threads": args.threads,
            "ckpt_every": args.ckpt_every,
            "val_every": args.val_every,
            "plot_every": args.plot_every,
        }.items()
        if v is not None
    }
    path = train(conf)
    print(f"exported {path}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    print(f"exported {export(args.run, args.out)}")
    return 0


def register_cli(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser(
        "train", help="train or fine-tune the compact model (resumes an existing run)"
    )
    t.add_argument("--data", action="append", default=None, help="image folder (repeatable)")
    t.add_argument(
        "--megadepth",
        default=None,
        help="D2-Net MegaDepth root (scene_info/*.npz): depth/pose pairs",
    )
    t.add_argument("--out", required=True, help="run folder (checkpoints, log, model)")
    t.add_argument("--mode", choices=["standard", "rord", "rot45", "combined"], default=None)
    t.add_argument("--arch", choices=["compact", "c4"], default=None)
    t.add_argument("--train-head", choices=["vanilla", "rord"], default=None)
    t.add_argument(
        "--freeze-backbone", action="store_true", help="train the head only (the RoRD recipe)"
    )
    t.add_argument("--copy-head-from", choices=["vanilla", "rord"], default=None)
    t.add_argument(
        "--init", default=None, help="start from a rord model (.safetensors) or run folder"
    )
    for name, typ in [
        ("steps", int),
        ("batch", int),
        ("crop", int),
        ("lr", float),
        ("seed", int),
        ("threads", int),
        ("ckpt-every", int),
        ("val-every", int),
        ("plot-every", int),
    ]:
        t.add_argument(f"--{name}", type=typ, default=None)
    t.set_defaults(func=cmd_train)

    x = sub.add_parser("export", help="turn a training run into a model file")
    x.add_argument("run")
    x.add_argument("--out", default=None)
    x.set_defaults(func=cmd_export)
