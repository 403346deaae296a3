"""`rord train`: resumable training runs (checkpoints written atomically, exact resume).

A run folder holds config.json, checkpoint.pt (weights, optimiser, step, RNG), log.jsonl and,
at the end, model.safetensors (loadable with ``--weights``). Pairs are a function of (seed, step), so
a killed run resumed from its last checkpoint continues with exactly the data it would have seen.

This module is one piece: the configuration's check, the starting model, the loop, its checkpoints and the
export share one run state (config, network, optimiser, step, RNG) that exact resume depends on.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from rord.conf import atomic_write_json, merge_conf
from rord.errors import RordError
from rord.extractors.dense import DenseExtractor
from rord.extractors.registry import NETWORKS
from rord.geometry.homography import warp_points
from rord.io.images import write_image
from rord.matching import mutual_nn
from rord.nets.compact import CompactNet
from rord.nets.equivariant import EquivariantNet
from rord.nets.weights import load_model_file, save_model
from rord.presets import bundled_file, is_preset
from rord.presets import kind as preset_kind
from rord.presets import names as preset_names
from rord.train.distill import DISTILL_CONF, Teacher, check_distill_conf, distill_loss
from rord.train.loss import d2_loss, sample_map
from rord.train.megadepth import MegaDepthPairs, pair_target
from rord.train.pairs import MODES, batch_pairs, list_images, load_gray_images, make_pair
from rord.train.run import (
    RunLock,
    checkpoint_settings,
    claim,
    clean_temporary,
    flag,
    load_checkpoint,
    lr_at,
    note,
    read_config_json,
    restore_checkpoint,
    resume_settings,
    run_folder,
    save_checkpoint,
    trim_log,
)
from rord.train.sfm import SfmPairs

TRAIN_CONF = {
    "data": [],
    # scene-info root (D2-Net MegaDepth layout): depth/pose pairs, the whole batch, or half of it
    # when "data" is given too
    "megadepth": None,
    "scene_info": None,  # folder of the pickle-free scene info files (default: <megadepth>/scene_info)
    # COLMAP sparse model(s) at or under this folder: real multi-view correspondences (tracks)
    "sfm": None,
    "sfm_images": None,  # the models' image folder (default: COLMAP's layout beside the model)
    "sfm_share": 0.5,  # share of each head's pairs from --sfm when --data is given too
    "sfm_min_shared": 100,  # image pairs sharing at least this many 3D points
    "point_weights": "uniform",  # sparse matches: 'uniform' or 'scores' (D2-Net's weighting)
    "out": "runs/default",
    "arch": "compact",  # 'compact' | 'c4' (exactly 90°-equivariant, rord.nets.equivariant)
    "width": [32, 64, 128, 128],
    "descriptor_dim": 128,
    "init": None,  # shipped network or preset (default, rord-compact …), .safetensors file or run folder
    "mode": "standard",  # 'standard' | 'rord' | 'rot45' | 'combined'
    "train_head": "vanilla",  # 'vanilla' | 'rord' | 'both' (vanilla on standard, rord on --mode)
    "freeze_backbone": False,  # the RoRD recipe: True, train only the head's last layer
    "train_blocks": None,  # train only the last N backbone blocks (None: all, unless frozen)
    "copy_head_from": None,  # e.g. 'vanilla': the rord head starts as a copy (as RoRD from D2-Net)
    "steps": 2000,
    "batch": 4,
    "crop": 256,
    "lr": 1e-3,
    "min_lr": 1e-4,
    "warmup": 50,
    "clip": 5.0,
    "margin": 1.0,
    "safe_radius": 4,
    "max_corr": 1024,
    "ckpt_every": 100,
    "val_every": 250,
    "val_pairs": 8,
    "holdout_every": 20,  # every n-th image is kept out of training for validation
    "seed": 0,
    "threads": None,
    "bf16": True,
    "plot_every": 0,
}
# --distill: a teacher's relational KL on the vanilla head (rord.train.distill)
TRAIN_CONF |= DISTILL_CONF


def new_net(conf: dict) -> CompactNet | EquivariantNet:
    cls = EquivariantNet if conf.get("arch", "compact") == "c4" else CompactNet
    return cls(("vanilla", "rord"), tuple(conf["width"]), conf["descriptor_dim"])


def resolve_init(value: str | Path) -> Path:
    """``--init``: a shipped network (``default``, ``sfm``, ``compact``), a preset on one of them
    (``rord-compact``, ``rord-ce-sfm`` … see ``rord models``), a .safetensors file or a run
    folder."""
    name = str(value)
    bundled = [*NETWORKS, *(n for n in preset_names() if preset_kind(n) == "bundled")]
    if name in NETWORKS or is_preset(name):
        file = NETWORKS.get(name) or bundled_file(name)
        if file is None:
            raise RordError(
                f"--init {name}: not one of rord's bundled models ({', '.join(bundled)})"
            )
        if not file.is_file():
            raise RordError(f"--init {name}: its weights {file} are missing from this install")
        return file
    p = Path(value)
    if p.is_dir():
        if not (p / "model.safetensors").is_file():
            raise RordError(
                f"--init {p}: a folder without model.safetensors (run `rord export {p}` first)"
            )
        return p / "model.safetensors"
    if p.is_file():
        return p
    raise RordError(
        f"--init {name}: no such model file, run folder or bundled model ({', '.join(bundled)})"
    )


# the network's shape; with --init it comes from the starting model unless given
NET_KEYS = ("arch", "width", "descriptor_dim")


def load_init(conf: dict, given: dict) -> tuple[Any, dict]:
    """The starting model of ``conf['init']``, and ``conf`` with its architecture adopted.

    An architecture given explicitly that differs from the model's is a one-line error.
    """
    path = resolve_init(conf["init"])
    src, _ = load_model_file(path)
    cfg = src.config()
    if cfg.get("arch") not in ("compact", "c4"):
        raise RordError(
            f"--init {conf['init']}: a {cfg.get('arch')} network; rord train trains compact or c4"
        )
    conf = dict(conf)
    for k in NET_KEYS:
        theirs = cfg[k]
        if k in given and json.dumps(given[k]) != json.dumps(theirs):
            raise RordError(
                f"--init {conf['init']} has {k} {theirs}, not {given[k]} (drop {flag(k)})"
            )
        conf[k] = theirs
    return src, conf


def build_net(conf: dict, src: Any = None) -> CompactNet | EquivariantNet:
    """A new network for ``conf``, started from ``src`` (or ``conf['init']``) when given."""
    net = new_net(conf)
    if src is None and conf.get("init"):
        src, _ = load_model_file(resolve_init(conf["init"]))
    if src is not None:
        try:
            missing, unexpected = net.load_state_dict(src.state_dict(), strict=False)
        except RuntimeError as e:
            raise RordError(f"--init {conf['init']}: {str(e).splitlines()[-1].strip()}") from None
        if missing or unexpected:
            raise RordError(
                f"--init {conf['init']}: missing {missing[:3]}, unexpected {unexpected[:3]}"
            )
    if conf["copy_head_from"]:
        net.heads[conf["train_head"]].load_state_dict(
            net.heads[conf["copy_head_from"]].state_dict()
        )
    return net


def trained_heads(conf: dict) -> list[str]:
    return ["vanilla", "rord"] if conf["train_head"] == "both" else [conf["train_head"]]


def head_modes(conf: dict) -> dict[str, list[str]]:
    """The homography modes each trained head's pairs are drawn in."""
    modes = ["standard", "rord"] if conf["mode"] == "combined" else [conf["mode"]]
    if conf["train_head"] == "both":
        return {"vanilla": ["standard"], "rord": modes}
    return {conf["train_head"]: modes}


def trained_modules(net: CompactNet, conf: dict) -> list[torch.nn.Module]:
    mods: list[torch.nn.Module] = [net.heads[h] for h in trained_heads(conf)]
    if not conf["freeze_backbone"]:
        blocks = list(net.backbone.children())
        n = conf.get("train_blocks")
        mods += blocks if n is None else blocks[len(blocks) - n :] if n else []
    return mods


def trainable_parameters(net: CompactNet, conf: dict) -> list[torch.nn.Parameter]:
    for p in net.parameters():
        p.requires_grad_(False)
    params = [p for m in trained_modules(net, conf) for p in m.parameters()]
    for p in params:
        p.requires_grad_(True)
    return params


def set_train_mode(net: CompactNet, conf: dict) -> None:
    net.eval()  # frozen parts keep their BatchNorm statistics
    for m in trained_modules(net, conf):
        m.train()


def _to_tensor(imgs: list[np.ndarray]) -> torch.Tensor:
    x = np.stack(imgs).astype(np.float32)
    mean = x.mean(axis=(1, 2), keepdims=True)
    std = x.std(axis=(1, 2), keepdims=True) + 1e-3
    t = torch.from_numpy((x - mean) / std)[:, None]
    return t.contiguous(memory_format=torch.channels_last)


def validation_mma(
    net: CompactNet, head: str, images: list[np.ndarray], conf: dict, mode: str
) -> float:
    """MMA@3 of MNN matches on seeded held-out pairs (384 px crops; smaller images: their short side)."""
    if not images:
        return float("nan")
    ex = DenseExtractor(net, {"heads": [head], "max_keypoints": 1024, "device": "cpu"})
    rng = np.random.default_rng(12345)
    correct = total = 0
    for k in range(conf["val_pairs"]):
        img = images[k % len(images)]
        pair = make_pair(img, rng, min(384, *img.shape[:2]), mode)
        fa = ex.extract(pair.a)[head]
        fb = ex.extract(pair.b)[head]
        i0, i1, _ = mutual_nn(fa.descriptors, fb.descriptors)
        if len(i0):
            err = np.linalg.norm(warp_points(pair.H, fa.xy[i0]) - fb.xy[i1], axis=1)
            correct += int((err <= 3).sum())
            total += len(i0)
    return correct / max(total, 1)


def validation_sfm(net: CompactNet, head: str, sfm: SfmPairs, conf: dict, mode: str) -> float:
    """Share of held-out SfM track points whose mutual nearest neighbour (among the pair's track
    points, descriptors sampled where the extractor would) is their own match within 3 px."""
    if not sfm.val_pairs:
        return float("nan")
    rng = np.random.default_rng(12345)
    correct = total = 0
    was = net.training
    net.eval()
    with torch.no_grad():
        for k in range(conf["val_pairs"]):
            pair = sfm.make(sfm.val_pairs[k % len(sfm.val_pairs)], rng, mode, False, jitter=False)
            if pair is None or len(pair.pts_a) < 2:
                continue
            f = net(_to_tensor([pair.a, pair.b]), [head])[head].float()
            desc = []
            for fm, pts in ((f[0], pair.pts_a), (f[1], pair.pts_b)):
                ij = (torch.from_numpy(pts[:, ::-1].copy()).float() - net.offset) / net.stride
                ij[:, 0] = ij[:, 0].clamp(0, fm.shape[1] - 1)
                ij[:, 1] = ij[:, 1].clamp(0, fm.shape[2] - 1)
                desc.append(torch.nn.functional.normalize(sample_map(fm, ij), dim=1).numpy())
            i0, i1, _ = mutual_nn(desc[0], desc[1])
            err = np.linalg.norm(pair.pts_b[i1] - pair.pts_b[i0], axis=1)
            correct += int((err <= 3).sum())
            total += len(pair.pts_a)
    net.train(was)
    return correct / max(total, 1)


def check_conf(conf: dict) -> None:
    """Settings a run cannot work with: one line naming the option."""

    def bad(k: str, why: str) -> RordError:
        return RordError(f"{flag(k)} {conf[k]!r}: {why}")

    for k, lo in (("steps", 1), ("batch", 1), ("crop", 32), ("ckpt_every", 1)):
        if not isinstance(conf[k], int) or isinstance(conf[k], bool) or conf[k] < lo:
            raise bad(k, f"must be a whole number ≥ {lo}")
    for k in ("val_every", "val_pairs", "plot_every", "holdout_every", "seed", "warmup"):
        if not isinstance(conf[k], int) or isinstance(conf[k], bool) or conf[k] < 0:
            raise bad(k, "must be a whole number ≥ 0")
    if conf["threads"] is not None and (
        not isinstance(conf["threads"], int) or conf["threads"] < 1
    ):
        raise bad("threads", "must be a whole number ≥ 1")
    if conf["train_blocks"] is not None and (
        not isinstance(conf["train_blocks"], int)
        or isinstance(conf["train_blocks"], bool)
        or conf["train_blocks"] < 0
    ):
        raise bad("train_blocks", "must be a whole number ≥ 0")
    v = conf["sfm_share"]
    if not isinstance(v, int | float) or isinstance(v, bool) or not 0 <= v <= 1:
        raise bad("sfm_share", "must be a number in [0, 1]")
    if not isinstance(conf["sfm_min_shared"], int) or conf["sfm_min_shared"] < 8:
        raise bad("sfm_min_shared", "must be a whole number ≥ 8")
    if conf["point_weights"] not in ("uniform", "scores"):
        raise bad("point_weights", "not uniform or scores")
    for k in ("lr", "min_lr", "clip", "margin"):
        v = conf[k]
        if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise bad(k, "must be a positive number")
    if conf["mode"] not in (*MODES, "combined"):
        raise bad("mode", f"not one of {', '.join((*MODES, 'combined'))}")
    if conf["arch"] not in ("compact", "c4"):
        raise bad("arch", "not compact or c4")
    if conf["train_head"] not in ("vanilla", "rord", "both"):
        raise bad("train_head", "not vanilla, rord or both")
    if conf["copy_head_from"] not in ("vanilla", "rord", None):
        raise bad("copy_head_from", "not vanilla or rord")
    if conf["copy_head_from"] and conf["train_head"] == "both":
        raise bad("copy_head_from", "cannot be used with --train-head both")
    if conf["megadepth"] and conf["train_head"] == "both":
        raise bad("megadepth", "not with --train-head both (use one head per run)")
    if conf["distill"] and "vanilla" not in trained_heads(conf):
        raise bad("distill", "distils into the vanilla head: use --train-head vanilla or both")
    check_distill_conf(conf)


def train(user_conf: dict, progress: bool = True, stop_at: int | None = None) -> Path | None:
    """Run (or resume) a training run; returns the path of the exported model.

    Everything that can be checked (settings, a resumed run's checkpoint, the data, the starting
    model) is checked before the run folder is written; one process at a time owns a folder.
    ``stop_at`` ends the process early after that step, as a kill would (used by tests).
    """
    user_conf, out = run_folder(user_conf, TRAIN_CONF["out"])
    lock = RunLock()
    try:
        if out.is_dir():  # an existing run: own it before reading it
            lock.acquire(out)
        return _train(out, user_conf, lock, progress, stop_at)
    finally:
        lock.release()


def _train(
    out: Path, user_conf: dict, lock: RunLock, progress: bool, stop_at: int | None
) -> Path | None:
    ck = load_checkpoint(out / "checkpoint.pt") if (out / "checkpoint.pt").is_file() else None
    resume = ck is not None
    if resume:
        conf = merge_conf(TRAIN_CONF, resume_settings(out, ck, user_conf, TRAIN_CONF))
    else:
        conf = merge_conf(TRAIN_CONF, user_conf)
    check_conf(conf)
    if not conf["data"] and not conf["megadepth"] and not conf["sfm"]:
        raise RordError("no training data given (--data FOLDER, --megadepth ROOT or --sfm MODEL)")
    if conf["threads"]:
        torch.set_num_threads(int(conf["threads"]))
    src = None
    if conf["init"] and not resume:
        src, conf = load_init(conf, user_conf)
    depth = (
        MegaDepthPairs(conf["megadepth"], crop=conf["crop"], scene_info=conf["scene_info"])
        if conf["megadepth"]
        else None
    )
    sfm = (
        SfmPairs(
            conf["sfm"],
            conf["sfm_images"],
            crop=conf["crop"],
            min_shared=conf["sfm_min_shared"],
            holdout_every=conf["holdout_every"],
        )
        if conf["sfm"]
        else None
    )
    images = (
        load_gray_images(list_images(conf["data"]), progress=progress, min_side=conf["crop"])
        if conf["data"]
        else []
    )
    n = conf["holdout_every"]
    val_images = images[::n] if n else []
    train_images = [im for i, im in enumerate(images) if not n or i % n] or images

    teacher = Teacher(conf["distill"]) if conf["distill"] else None
    torch.manual_seed(conf["seed"])
    net = build_net(conf | {"init": None, "copy_head_from": None} if resume else conf, src)
    params = trainable_parameters(net, conf)
    opt = torch.optim.Adam(params, lr=conf["lr"])
    if resume:
        restore_checkpoint(ck, net, opt, out / "checkpoint.pt")

    # everything checked: from here on the run folder is written
    claim(lock, out)
    step = int(ck["step"]) if resume else 0
    clean_temporary(out)
    dropped = trim_log(out / "log.jsonl", step)
    if resume:
        note(
            f"resuming {out} at step {step} of {conf['steps']}"
            + (f" ({dropped} log record(s) after the checkpoint dropped)" if dropped else "")
        )
    elif dropped:
        note(f"{out} had no checkpoint yet: starting at step 0 ({dropped} log record(s) dropped)")
    atomic_write_json(out / "config.json", conf)

    net = net.to(memory_format=torch.channels_last)
    modes_of = head_modes(conf)
    heads = trained_heads(conf)
    c4 = conf["arch"] == "c4"
    log = (out / "log.jsonl").open("a")
    bar = tqdm(
        total=conf["steps"], initial=step, desc=f"train {'+'.join(heads)}", disable=not progress
    )
    t_start = time.time()
    while step < conf["steps"]:
        set_train_mode(net, conf)
        per_head = []
        for hi, head in enumerate(heads):
            modes = modes_of[head]
            n = conf["batch"]
            n_sfm = 0 if sfm is None else round(n * conf["sfm_share"]) if images else n
            n_depth = 0 if depth is None else (n - n_sfm) // 2 if images else n - n_sfm
            seed = conf["seed"] + 7919 * hi  # the second head's pairs: their own stream
            pairs = (
                batch_pairs(train_images, seed, step, n - n_sfm - n_depth, conf["crop"], modes, c4)
                if n - n_sfm - n_depth
                else []
            )
            if n_depth:
                pairs += depth.batch(seed, step, n_depth)
            if n_sfm:
                pairs += sfm.batch(conf["seed"], step, n_sfm, modes[-1], c4, hi)
            per_head.append(pairs)
        pairs = [p for ps in per_head for p in ps]
        xa = _to_tensor([p.a for p in pairs])
        xb = _to_tensor([p.b for p in pairs])
        for g in opt.param_groups:
            g["lr"] = lr_at(step, conf)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=conf["bf16"]):
            shared = net.backbone(torch.cat([xa, xb]))
        sa, sb = shared.chunk(2)
        losses, stats_of, maps, k0 = [], {}, [], 0
        for hi, head in enumerate(heads):
            k1 = k0 + len(per_head[hi])
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=conf["bf16"]):
                f = net.heads[head](torch.cat([sa[k0:k1], sb[k0:k1]]))
            maps.append(f.detach())
            fa, fb = f.float().chunk(2)
            rng = np.random.default_rng([conf["seed"], step, 1] + ([hi] if hi else []))
            loss_h, stats_h = d2_loss(
                fa,
                fb,
                [pair_target(p) for p in per_head[hi]],
                net.stride,
                net.offset,
                rng,
                conf["margin"],
                conf["safe_radius"],
                conf["max_corr"],
                conf["point_weights"],
                torch.bfloat16 if conf["bf16"] else torch.float32,  # --fp32: the search too
            )
            stats_of[head] = stats_h | {"loss": float(loss_h.detach())}
            if teacher is not None and head == "vanilla":
                rng_t = np.random.default_rng([conf["seed"], step, 2])
                kl = distill_loss(
                    teacher, fa, fb, per_head[hi], net.stride, net.offset, rng_t, conf
                )
                if kl is not None:
                    loss_h = loss_h + conf["distill_weight"] * kl
                    stats_of[head]["distill"] = float(kl.detach())
            losses.append(loss_h)
            k0 = k1
        loss = torch.stack(losses).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, conf["clip"])
        opt.step()
        step += 1
        zero_share = float(np.mean([float((f == 0).float().mean()) for f in maps]))
        rec = {
            "step": step,
            "loss": float(loss.detach()),
            "acc": float(np.mean([st["acc"] for st in stats_of.values()])),
            "zeros": zero_share,
            "lr": lr_at(step - 1, conf),
            "time": time.time() - t_start,
        }
        for h, st in stats_of.items():
            sfx = f"_{h}" if len(heads) > 1 else ""
            if len(heads) > 1:
                rec[f"loss{sfx}"], rec[f"acc{sfx}"] = st["loss"], st["acc"]
            if "distill" in st:
                rec["distill"] = st["distill"]
            if "acc_points" in st:  # the SfM pairs on their own
                rec[f"loss_sfm{sfx}"], rec[f"acc_sfm{sfx}"] = st["loss_points"], st["acc_points"]
        if conf["val_every"] and step % conf["val_every"] == 0:
            for head in heads:
                sfx = f"_{head}" if len(heads) > 1 else ""
                rec[f"val_mma3{sfx}"] = validation_mma(
                    net, head, val_images, conf, modes_of[head][-1]
                )
                if sfm is not None:
                    rec[f"val_sfm{sfx}"] = validation_sfm(net, head, sfm, conf, modes_of[head][-1])
        log.write(json.dumps(rec) + "\n")
        log.flush()
        bar.update(1)
        bar.set_postfix(
            loss=f"{rec['loss']:.3f}", acc=f"{rec['acc']:.2f}", zeros=f"{zero_share:.2f}"
        )
        if step % conf["ckpt_every"] == 0 or step == conf["steps"]:
            save_checkpoint(out / "checkpoint.pt", net, opt, step, conf)
        if conf["plot_every"] and step % conf["plot_every"] == 0 and hasattr(pairs[0], "H"):
            plot_pair(pairs[0], net, out / f"pair_{step:06d}.png")
        if stop_at is not None and step >= stop_at:
            bar.close()
            log.close()
            return None
    bar.close()
    log.close()
    return export(out)


def export(run: str | Path, dest: str | Path | None = None) -> Path:
    """A run's weights → model.safetensors with its config and provenance.

    ``dest``: the file to write (default ``<run>/model.safetensors``); an existing folder gets
    ``model.safetensors`` inside it.
    """
    run = Path(run)
    if not (run / "checkpoint.pt").is_file():
        raise RordError(f"{run} is not a training run (no checkpoint.pt)")
    ck = load_checkpoint(run / "checkpoint.pt")
    saved = checkpoint_settings(ck)
    if saved is None:
        saved = read_config_json(run / "config.json")
        if saved is None:
            raise RordError(f"cannot export {run}: no settings in checkpoint.pt or config.json")
    conf = merge_conf(TRAIN_CONF, saved, strict=False)
    net = new_net(conf)
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError as e:
        first = (str(e).strip().splitlines() or ["mismatch"])[0]
        raise RordError(
            f"cannot export {run}: its weights do not fit its settings ({first})"
        ) from None
    dest = Path(dest) if dest else run / "model.safetensors"
    if dest.is_dir():
        dest = dest / "model.safetensors"
    meta = {
        "training": conf,
        "steps": int(ck["step"]),
        "preprocessing": "gray, per-image normalised",
    }
    save_model(net, dest, meta)
    return dest


def plot_pair(pair, net, path: Path) -> None:
    """Picture of a training pair with a sample of its ground-truth correspondences."""
    s = pair.a.shape[0]
    canvas = np.concatenate([pair.a, pair.b], 1)
    canvas = cv2.cvtColor(canvas, cv2.COLOR_GRAY2RGB)
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, s, (30, 2))
    q = warp_points(pair.H, pts)
    for p, r in zip(pts, q):
        if np.all(np.isfinite(r)) and 0 <= r[0] < s and 0 <= r[1] < s:
            cv2.line(canvas, (int(p[0]), int(p[1])), (int(r[0] + s), int(r[1])), (0, 255, 0), 1)
    write_image(path, canvas)
