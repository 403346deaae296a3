"""`rord train` on hostile and broken inputs: nothing runs from data files, every failure is one
line (exit 2, nothing written), resumed runs keep their settings, logs and folders stay clean."""

import io
import json
import pickle
import subprocess
import sys
import time
import zipfile

import cv2
import numpy as np
import pytest
import torch

from rord.cli import build_parser, main
from rord.extractors.registry import COMPACT_WEIGHTS
from rord.nets.weights import load_model_file
from rord.presets import bundled_file
from rord.train.run import LOCK_NAME
from rord.train.trainer import train
from tests.conftest import REPO, image_folder

torch.set_num_threads(1)


class Payload:
    """Unpickling this creates ``marker`` (as a crafted file's code would run)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def run_cli(capsys, *args):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc, err, *needles):
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rord: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def tiny_conf(data, out, steps, **kw):
    return {
        "data": [str(data)],
        "out": str(out),
        "width": [8, 8, 16, 16],
        "descriptor_dim": 16,
        "steps": steps,
        "batch": 2,
        "crop": 64,
        "ckpt_every": 2,
        "val_every": 0,
        "holdout_every": 0,
        "warmup": 2,
        "seed": 7,
        "bf16": False,
    } | kw


@pytest.fixture
def data(tmp_path):
    return image_folder(tmp_path / "data", 3)


def log_steps(run):
    return [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]


def weights(run):
    return torch.load(run / "checkpoint.pt", weights_only=True)["model"]


def same_weights(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------- 1. no code runs from data files


def d2net_scene(root, image_paths):
    """A scene info file in D2-Net's layout (object arrays, i.e. pickles)."""
    (root / "scene_info").mkdir(parents=True, exist_ok=True)
    n = len(image_paths)
    np.savez(
        root / "scene_info" / "evil.npz",
        image_paths=np.array(image_paths, dtype=object),
        depth_paths=np.array(["d0.h5", "d1.h5"], dtype=object),
        intrinsics=np.array([np.eye(3), np.eye(3)], dtype=object),
        poses=np.stack([np.eye(4)] * n),
        overlap_matrix=np.full((n, n), 0.8),
        scale_ratio_matrix=np.ones((n, n)),
    )
    return root / "scene_info"


def test_crafted_scene_info_runs_no_code_in_training_or_conversion(tmp_path, capsys):
    marker = tmp_path / "PWNED"
    md = tmp_path / "md"
    src = d2net_scene(md, [Payload(marker), "b.png"])
    # training refuses any pickle, crafted or not
    rc, _, err = run_cli(capsys, "train", "--megadepth", md, "--out", tmp_path / "run")
    assert_one_line_error(rc, err, "pickled", "convert-megadepth")
    assert not marker.exists() and not (tmp_path / "run").exists()
    # the conversion reads pickles restricted to numpy arrays: the payload is refused, not run
    rc, _, err = run_cli(capsys, "convert-megadepth", src, tmp_path / "safe")
    assert_one_line_error(rc, err, "refused to unpickle", "io.open")
    assert not marker.exists() and not (tmp_path / "safe").exists()
    # ... also when the payload hides inside a nested array (intrinsics of D2-Net are arrays)
    np.savez(
        src / "evil.npz",
        image_paths=np.array(["a.png", "b.png"], dtype=object),
        depth_paths=np.array(["d0.h5", "d1.h5"], dtype=object),
        intrinsics=np.array([np.eye(3), np.array([Payload(marker)], dtype=object)], dtype=object),
        poses=np.stack([np.eye(4)] * 2),
        overlap_matrix=np.full((2, 2), 0.8),
        scale_ratio_matrix=np.ones((2, 2)),
    )
    rc, _, err = run_cli(capsys, "convert-megadepth", src, tmp_path / "safe")
    assert_one_line_error(rc, err, "refused to unpickle")
    assert not marker.exists() and not (tmp_path / "safe").exists()


def test_conversion_keeps_every_field_and_training_reads_the_result(tmp_path, capsys):
    from rord.train.scene_info import read_scene_info

    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = (1, 2, 3)
    n = 3
    ov = np.array([[-1, 0.7, 0.2], [0.7, -1, 0.0], [0.2, 0.0, -1]])
    arrays = {
        "image_paths": np.array(["Undistorted_SfM/0015/images/a.jpg", None, b"x/c.jpg"], object),
        "depth_paths": np.array(["phoenix/a.h5", None, "phoenix/c.h5"], dtype=object),
        "intrinsics": np.array([K, None, K * 2], dtype=object),
        "poses": np.array([T.ravel(), None, T.ravel()], dtype=object),  # D2-Net: flat 4×4
        "overlap_matrix": ov,
        "scale_ratio_matrix": np.ones((n, n)),
        "points3D_id_to_2D": np.array([{1: [2, 3]}, {}, {}], dtype=object),  # never read
    }
    (tmp_path / "d2").mkdir()
    np.savez(tmp_path / "d2" / "0015.npz", **arrays)
    rc, out, err = run_cli(capsys, "convert-megadepth", tmp_path / "d2", tmp_path / "safe")
    assert rc == 0, err
    assert "converted 1 scene info file(s)" in out
    info = read_scene_info(tmp_path / "safe" / "0015.npz")
    assert info["image_paths"].tolist() == ["Undistorted_SfM/0015/images/a.jpg", "", "x/c.jpg"]
    assert info["depth_paths"].tolist() == ["phoenix/a.h5", "", "phoenix/c.h5"]
    np.testing.assert_array_equal(info["intrinsics"][[0, 2]], [K, 2 * K])
    np.testing.assert_array_equal(info["poses"][2], T)
    assert np.isnan(info["intrinsics"][1]).all() and np.isnan(info["poses"][1]).all()
    np.testing.assert_array_equal(info["overlap_matrix"], ov)
    with np.load(tmp_path / "safe" / "0015.npz", allow_pickle=False) as z:  # no object arrays
        assert all(z[k].dtype != object for k in z.files)
    # files written by numpy 1.x (as D2-Net's are) name numpy.core, not numpy._core
    with zipfile.ZipFile(tmp_path / "d2" / "old.npz", "w") as zf:
        for k, a in arrays.items():
            buf = io.BytesIO()
            if a.dtype != object:
                np.lib.format.write_array(buf, a)
            else:
                header = {"descr": "|O", "fortran_order": False, "shape": a.shape}
                np.lib.format.write_array_header_1_0(buf, header)
                pickled = pickle.dumps(a, protocol=3)
                assert b"numpy._core.multiarray" in pickled
                buf.write(pickled.replace(b"numpy._core.multiarray", b"numpy.core.multiarray"))
            zf.writestr(f"{k}.npy", buf.getvalue())
    rc, _, err = run_cli(capsys, "convert-megadepth", tmp_path / "d2" / "old.npz", tmp_path / "o")
    assert rc == 0, err
    old = read_scene_info(tmp_path / "o" / "old.npz")
    assert all(
        np.array_equal(old[k], info[k], equal_nan=k in ("intrinsics", "poses")) for k in info
    )
    # converting into the input folder would destroy the original: refused
    rc, _, err = run_cli(capsys, "convert-megadepth", tmp_path / "d2", tmp_path / "d2")
    assert_one_line_error(rc, err, "the input itself")
    # a path leaving the root is refused when training reads the file
    bad = dict(np.load(tmp_path / "safe" / "0015.npz"))
    bad["image_paths"] = np.array(["../../etc/passwd", "", "x/c.jpg"])
    np.savez(tmp_path / "safe" / "0015.npz", **bad)
    with pytest.raises(Exception, match="leaves the MegaDepth root"):
        read_scene_info(tmp_path / "safe" / "0015.npz")


def broken_scene_files(d):
    """Scene info files that are not what they claim: text, truncated, a garbage pickle member."""
    d.mkdir(parents=True)
    good = d / "good.npz"
    np.savez(
        good,
        image_paths=np.array(["a.png", None], dtype=object),
        depth_paths=np.array(["a.h5", "b.h5"]),
        intrinsics=np.stack([np.eye(3)] * 2),
        poses=np.stack([np.eye(4)] * 2),
        overlap_matrix=np.ones((2, 2)),
        scale_ratio_matrix=np.ones((2, 2)),
    )
    (d / "text.npz").write_text("hello")
    (d / "truncated.npz").write_bytes(good.read_bytes()[:300])
    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        member, {"descr": "|O", "fortran_order": False, "shape": (2,)}
    )
    member.write(b"\x80\x03garbage")
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(d / "garbage.npz", "w") as dst:
        for n in src.namelist():
            dst.writestr(n, member.getvalue() if n == "image_paths.npy" else src.read(n))
    good.unlink()
    return {
        "text": ("not an .npz archive", "cannot read scene info"),
        "truncated": ("cannot read scene info", "cannot read scene info"),
        "garbage": ("pickled object arrays", "refused to unpickle"),
    }


def test_broken_scene_info_files_are_one_line_errors(tmp_path, capsys):
    cases = broken_scene_files(tmp_path / "files")
    for name, (train_msg, convert_msg) in cases.items():
        md = tmp_path / name
        (md / "scene_info").mkdir(parents=True)
        (md / "scene_info" / "s.npz").write_bytes((tmp_path / "files" / f"{name}.npz").read_bytes())
        rc, _, err = run_cli(capsys, "train", "--megadepth", md, "--out", tmp_path / "run")
        assert_one_line_error(rc, err, train_msg)
        rc, _, err = run_cli(
            capsys, "convert-megadepth", tmp_path / "files" / f"{name}.npz", tmp_path / "out"
        )
        assert_one_line_error(rc, err, convert_msg)
    assert not (tmp_path / "run").exists() and not (tmp_path / "out").exists()


def test_crafted_checkpoint_runs_no_code_on_resume_or_export(tmp_path, capsys, data):
    marker = tmp_path / "PWNED"
    run = tmp_path / "run"
    run.mkdir()
    torch.save(
        {"model": Payload(marker), "optim": {}, "step": 2, "torch_rng": 0}, run / "checkpoint.pt"
    )
    rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run)
    assert_one_line_error(rc, err, "cannot resume from")
    rc, _, err = run_cli(capsys, "export", run)
    assert_one_line_error(rc, err, "cannot resume from")
    assert not marker.exists() and not (run / "config.json").exists()


def test_other_readers_of_user_files_refuse_pickles(tmp_path):
    """Every np.load of a user file passes allow_pickle=False (see T_notes audit)."""
    from rord.errors import RordError
    from rord.io.camera import read_depth
    from rord.io.features import load_heads, load_npz
    from rord.io.homography import load_homography

    marker = tmp_path / "PWNED"
    evil = np.array([Payload(marker)], dtype=object)
    np.save(tmp_path / "h.npy", evil)
    np.save(tmp_path / "d.npy", evil)
    np.savez(tmp_path / "f.npz", keypoints=evil, descriptors=evil, scores=evil)
    for read, path in [
        (load_homography, tmp_path / "h.npy"),
        (read_depth, tmp_path / "d.npy"),
        (load_npz, tmp_path / "f.npz"),
        (lambda p: load_heads(p, "vanilla"), tmp_path / "f.npz"),
    ]:
        with pytest.raises(RordError):
            read(path)
    assert not marker.exists()


# ---------------------------------------------------------------- 8. broken inputs, one line


def test_images_smaller_than_the_crop_are_skipped_or_one_error(tmp_path, capsys, data):
    tiny = tmp_path / "tiny"
    tiny.mkdir()
    for k in range(2):
        cv2.imwrite(str(tiny / f"t{k}.png"), np.full((10, 10), 128, np.uint8))
    rc, _, err = run_cli(capsys, "train", "--data", tiny, "--out", tmp_path / "r0", "--steps", 1)
    assert_one_line_error(rc, err, "none of the 2 training image(s) is usable", "t0.png 10×10")
    assert not (tmp_path / "r0").exists()
    for k in range(2):
        cv2.imwrite(str(data / f"t{k}.png"), np.full((10, 10), 128, np.uint8))
    (data / "junk.jpg").write_bytes(b"not an image")
    assert train(tiny_conf(data, tmp_path / "r1", 2), progress=False).is_file()
    err = capsys.readouterr().err
    assert "note: skipped 3 of 6 training images: 1 unreadable (junk.jpg); 2 with a side" in err


def test_no_images_writes_nothing(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "run"
    rc, _, err = run_cli(capsys, "train", "--data", tmp_path / "empty", "--out", out)
    assert_one_line_error(rc, err, "no images found")
    assert not out.exists()
    out.mkdir()  # an existing, empty run folder: still nothing but the lock file
    rc, _, err = run_cli(capsys, "train", "--data", tmp_path / "empty", "--out", out)
    assert_one_line_error(rc, err, "no images found")
    assert [p.name for p in out.iterdir()] == [LOCK_NAME]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--mode", "rord"], "--mode standard (now rord)"),
        (["--lr", "0.01"], "--lr 0.001 (now 0.01)"),
        (["--train-head", "rord"], "--train-head vanilla (now rord)"),
        (["--freeze-backbone"], "--freeze-backbone False (now True)"),
        (["--seed", "3"], "--seed 7 (now 3)"),
    ],
)
def test_resume_refuses_changed_settings(tmp_path, capsys, data, args, needle):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 4, lr=1e-3), progress=False, stop_at=2)
    before = (run / "config.json").read_bytes(), (run / "log.jsonl").read_bytes()
    rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run, *args)
    assert_one_line_error(rc, err, needle, "only --steps")
    assert ((run / "config.json").read_bytes(), (run / "log.jsonl").read_bytes()) == before


def test_resume_refuses_other_data_but_accepts_the_same_folder_spelled_differently(
    tmp_path, capsys, data, monkeypatch
):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 4), progress=False, stop_at=2)
    other = image_folder(tmp_path / "other", 3)
    rc, _, err = run_cli(capsys, "train", "--data", other, "--out", run)
    assert_one_line_error(rc, err, "--data", "(now ")
    monkeypatch.chdir(tmp_path)  # 'data' relative to the new cwd: the same folder
    assert train(tiny_conf("data", run, 4), progress=False).is_file()
    assert log_steps(run) == [1, 2, 3, 4]


def test_steps_may_change_on_resume(tmp_path, data):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 4), progress=False)
    train(tiny_conf(data, run, 6), progress=False)  # extend
    assert log_steps(run) == [1, 2, 3, 4, 5, 6]
    assert json.loads((run / "config.json").read_text())["steps"] == 6
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 6


def test_resume_without_config_json_or_with_a_corrupt_one(tmp_path, capsys, data):
    full = tmp_path / "full"
    train(tiny_conf(data, full, 6), progress=False)
    for broken in ("missing", "corrupt"):
        run = tmp_path / broken
        train(tiny_conf(data, run, 6), progress=False, stop_at=3)
        if broken == "missing":
            (run / "config.json").unlink()
        else:
            (run / "config.json").write_text('{"data": [')
        capsys.readouterr()
        assert train(tiny_conf(data, run, 6), progress=False).is_file()
        err = capsys.readouterr().err
        assert f"is {'missing' if broken == 'missing' else 'unreadable'}: the run's settings" in err
        assert same_weights(weights(full), weights(run))
        assert json.loads((run / "config.json").read_text())["seed"] == 7  # restored


def test_resume_refuses_edited_config_json_and_broken_checkpoints(tmp_path, capsys, data):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 4), progress=False, stop_at=2)
    conf = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(conf | {"margin": 0.5}))
    rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run)
    assert_one_line_error(rc, err, "disagrees with checkpoint.pt", "--margin 1.0 (now 0.5)")
    (run / "config.json").write_text(json.dumps(conf))
    ck = run / "checkpoint.pt"
    good = ck.read_bytes()
    for bad in (good[: len(good) // 2], b"", b"hello"):
        ck.write_bytes(bad)
        rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run)
        assert_one_line_error(rc, err, "cannot resume from")
    ck.write_bytes(good)
    d = torch.load(ck, weights_only=True)
    torch.save(d | {"model": {"backbone.0.weight": torch.zeros(1)}}, ck)  # weights of another net
    rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run)
    assert_one_line_error(rc, err, "does not fit the run's settings")
    assert (run / "config.json").read_text() == json.dumps(conf)  # nothing rewritten
    # a checkpoint without its settings, and no config.json: nothing to resume with
    del d["config"]
    torch.save(d, ck)
    (run / "config.json").unlink()
    rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run)
    assert_one_line_error(rc, err, "config.json is missing or unreadable and checkpoint.pt")


def test_killed_run_resumes_with_a_trimmed_log_and_no_temporary_files(tmp_path, data):
    full = tmp_path / "full"
    train(tiny_conf(data, full, 6), progress=False)
    part = tmp_path / "part"
    train(tiny_conf(data, part, 6), progress=False, stop_at=5)  # "killed" during step 5
    assert log_steps(part) == [1, 2, 3, 4, 5]  # step 5 logged, checkpoint at step 4
    with (part / "log.jsonl").open("a") as f:
        f.write('{"step": 6, "lo')  # torn by the kill
    for name in ("checkpoint.pt", "config.json", "log.jsonl"):  # what a kill mid-write leaves
        (part / f".{name}.k3j_x9.tmp").write_bytes(b"partial")
    train(tiny_conf(data, part, 6), progress=False)
    assert log_steps(part) == [1, 2, 3, 4, 5, 6]
    assert not list(part.glob(".*.tmp"))
    assert same_weights(weights(full), weights(part))
    full_log = [json.loads(x) for x in (full / "log.jsonl").read_text().splitlines()]
    part_log = [json.loads(x) for x in (part / "log.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in full_log] == [r["loss"] for r in part_log]


def test_a_run_killed_before_its_first_checkpoint_restarts_cleanly(tmp_path, data):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 4, ckpt_every=3), progress=False, stop_at=2)
    assert not (run / "checkpoint.pt").exists() and log_steps(run) == [1, 2]
    train(tiny_conf(data, run, 4, ckpt_every=3), progress=False)
    assert log_steps(run) == [1, 2, 3, 4]


def test_two_runs_on_one_folder(tmp_path, capsys, data):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 2), progress=False, stop_at=1)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from rord.train.run import RunLock; "
            "lock = RunLock(); lock.acquire(Path(sys.argv[1])); print('locked', flush=True); "
            "time.sleep(60)",
            str(run),
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = sorted((p.name, p.stat().st_mtime_ns) for p in run.iterdir())
        rc, _, err = run_cli(capsys, "train", "--data", data, "--out", run, "--steps", 2)
        assert_one_line_error(rc, err, "another `rord train` is running on")
        assert sorted((p.name, p.stat().st_mtime_ns) for p in run.iterdir()) == before
    finally:
        holder.kill()
        holder.wait()
    t0 = time.time()
    assert train(tiny_conf(data, run, 2), progress=False).is_file()  # the lock died with it
    assert time.time() - t0 < 60


# ---------------------------------------------------------------- 9. flags, --init by name


def test_every_train_flag_says_what_it_does_and_its_default():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for cmd in ("train", "export", "convert-megadepth"):
        for a in sub.choices[cmd]._actions:
            if a.dest == "help":
                continue
            assert a.help, (cmd, a.dest)
            if cmd == "train" and a.option_strings and not a.required:
                assert "default" in a.help, a.dest


def test_docs_train_command_parses_and_names_its_init_model():
    text = (REPO / "docs" / "cli.md").read_text()
    start = text.index("rord train --data")
    line = text[start : text.index("```", start)].replace("\\\n", " ").split("\n")[0]
    cmd = line.split("#")[0].split()
    args = build_parser().parse_args(cmd[1:])
    assert args.steps is not None  # the default (2000 steps) is not what a reader expects
    assert bundled_file(args.init) is not None  # a preset on a shipped network


def test_init_by_bundled_name_adopts_its_network(tmp_path, capsys, data):
    run = tmp_path / "run"
    conf = tiny_conf(data, run, 1, init="rord-compact", freeze_backbone=True)
    del conf["width"], conf["descriptor_dim"]
    train(conf | {"train_head": "rord", "copy_head_from": "vanilla"}, progress=False)
    saved = json.loads((run / "config.json").read_text())
    assert saved["init"] == "rord-compact" and saved["width"] == [32, 64, 128, 128]
    src, _ = load_model_file(COMPACT_WEIGHTS)
    got = weights(run)
    backbone = [k for k in got if k.startswith("backbone.")]
    assert backbone and all(  # frozen: exactly the bundled model's
        torch.equal(got[k], src.state_dict()[k].float()) for k in backbone
    )
    # a c4 model into a compact net, a model that is not rord's, a missing path: one line each
    for init, extra, needle in [
        ("rord-ce", ["--arch", "compact"], "has arch c4, not compact"),
        ("sift", [], "not one of rord's bundled models"),
        (str(tmp_path / "nope.safetensors"), [], "no such model file, run folder or bundled"),
    ]:
        out = tmp_path / f"r_{init[-4:]}"
        rc, _, err = run_cli(capsys, "train", "--data", data, "--out", out, "--init", init, *extra)
        assert_one_line_error(rc, err, needle)
        assert not out.exists()


def test_export_out_may_name_a_folder(tmp_path, capsys, data):
    run = tmp_path / "run"
    train(tiny_conf(data, run, 2), progress=False)
    (tmp_path / "models").mkdir()
    rc, out, err = run_cli(capsys, "export", run, "--out", tmp_path / "models")
    assert rc == 0, err
    net, meta = load_model_file(tmp_path / "models" / "model.safetensors")
    assert meta and net.config()["width"] == [8, 8, 16, 16]
    rc, _, err = run_cli(capsys, "export", tmp_path / "models")
    assert_one_line_error(rc, err, "is not a training run")
