"""Collection orientation (rord.pipelines.rotation.orient, .sync): the synchronisation on synthetic
graphs, the orientation file, the pipeline's bookkeeping with a stand-in estimator, the real
estimator on turned copies of the HPatches graffiti frames (ground-truth homographies), and
`rord orient`."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rord.cli import main
from rord.errors import RordError
from rord.io.images import read_image
from rord.io.orientation import read_orientation, write_orientation
from rord.pipelines.pairs import exhaustive, sequential
from rord.pipelines.rotation import orient as orient_mod
from rord.pipelines.rotation.estimate import homography_rotation, wrap_deg
from rord.pipelines.rotation.frontend import turn_image
from rord.pipelines.rotation.orient import ImageOrientation, orient_collection
from rord.pipelines.rotation.sync import choose_offset, synchronise, turn_for
from tests.conftest import FREIBURG, HPATCHES


def after_offset(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|est − truth| after the one common offset (the circular median of the differences)."""
    d = wrap_deg(np.asarray(est, float) - np.asarray(truth, float))
    spread = np.abs(wrap_deg(d[:, None] - d[None, :])).sum(1)
    return np.abs(wrap_deg(d - d[np.argmin(spread)]))


def graph(phi: np.ndarray, edges: list, noise: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    theta = np.array([phi[j] - phi[i] for i, j in edges]) + rng.normal(0, noise, len(edges))
    return np.array(edges), wrap_deg(theta)


# -- synchronisation ------------------------------------------------------------------------------
@pytest.mark.parametrize("plan", ["exhaustive", "ring"])
def test_exact_relative_angles_are_recovered_exactly(plan):
    n = 12
    phi = np.random.default_rng(1).uniform(-180, 180, n)
    idx = list(range(n))
    edges = exhaustive(idx) if plan == "exhaustive" else sequential(idx, 2) + [(0, n - 1)]
    e, th = graph(phi, edges)
    s = synchronise(n, e, th)
    assert s.kept.all() and (s.component == 0).all()
    assert after_offset(s.phi, phi).max() < 1e-6
    assert np.abs(s.residual).max() < 1e-6


@pytest.mark.parametrize("n_bad, outlier_conf", [(15, 0.35), (8, 1.0)])
def test_wrong_pairs_are_rejected_whatever_their_confidence(n_bad, outlier_conf):
    """Of 66 pairs, 15 wrong by 90–180° with a low weight (as the low-confidence estimates
    measured on real data were), or 8 as confident as the best right ones: all dropped, the rest
    kept, every image oriented."""
    n = 12
    rng = np.random.default_rng(2)
    phi = rng.uniform(-180, 180, n)
    e, th = graph(phi, exhaustive(list(range(n))), noise=1.0, seed=3)
    w = rng.uniform(0.5, 1.0, len(e))
    bad = rng.choice(len(e), n_bad, replace=False)
    th[bad] = wrap_deg(th[bad] + rng.uniform(90, 180, len(bad)) * rng.choice([-1, 1], len(bad)))
    w[bad] = outlier_conf
    s = synchronise(n, e, th, w)
    assert not s.kept[bad].any()
    good = np.setdiff1d(np.arange(len(e)), bad)
    assert s.kept[good].all() and (s.component == 0).all()
    assert after_offset(s.phi, phi).max() < 2.0


def test_a_confident_wrong_pair_on_a_sparse_graph_is_rejected():
    n = 10
    phi = np.random.default_rng(4).uniform(-180, 180, n)
    e, th = graph(phi, sequential(list(range(n)), 2), noise=0.5)
    th[5] = wrap_deg(th[5] + 135.0)
    s = synchronise(n, e, th, np.ones(len(e)))
    assert not s.kept[5] and s.kept.sum() == len(e) - 1
    assert after_offset(s.phi, phi).max() < 1.5


def test_components_are_solved_apart_and_a_lone_image_is_unsolved():
    phi = np.random.default_rng(5).uniform(-180, 180, 9)
    edges = exhaustive([0, 1, 2, 3]) + exhaustive([4, 5, 6, 7])  # node 8: no pair
    e, th = graph(phi, edges)
    s = synchronise(9, e, th)
    assert list(s.component) == [0, 0, 0, 0, 1, 1, 1, 1, -1]
    assert np.isnan(s.phi[8])
    for nodes in ([0, 1, 2, 3], [4, 5, 6, 7]):
        assert after_offset(s.phi[nodes], phi[nodes]).max() < 1e-6
    # a pair of weight 0 (not confident) joins nothing
    s = synchronise(9, np.r_[e, [[3, 4]]], np.r_[th, 10.0], np.r_[np.ones(len(e)), 0.0])
    assert s.component.max() == 1 and not s.kept[-1]


def test_unrelated_groups_are_not_joined_by_wrong_pairs():
    """Two scenes and a lone image, with every pair between them estimated: wrong estimates of
    random angles with vote margins up to 0.65 (as measured between unrelated strecha scenes);
    they agree by chance in small clusters, never as a whole."""
    rng = np.random.default_rng(7)
    n = 15  # scene A: 0–6, scene B: 7–13, lone image 14
    phi = rng.uniform(-180, 180, n)
    inside = exhaustive(list(range(7))) + exhaustive(list(range(7, 14)))
    e, th = graph(phi, inside, noise=1.0)
    w = rng.uniform(0.7, 1.0, len(e))
    cross = [(i, j) for i in range(14) for j in range(i + 1, n) if (i < 7) != (j < 7) or j == 14]
    e = np.r_[e, cross]
    th = np.r_[th, rng.uniform(-180, 180, len(cross))]
    w = np.r_[w, rng.uniform(0.3, 0.65, len(cross))]
    s = synchronise(n, e, th, w)
    assert len(set(s.component[:7])) == 1 and len(set(s.component[7:14])) == 1
    assert s.component[0] != s.component[7] and s.component[14] == -1
    assert (
        after_offset(s.phi[:7], phi[:7]).max() < 3
        and after_offset(s.phi[7:14], phi[7:14]).max() < 3
    )
    # the same wrong pairs without the check merge the scenes
    assert len(set(synchronise(n, e, th, w, min_margin=None).component[:14])) == 1


def test_the_offset_keeps_most_images_as_shot():
    # 6 images shot upright (a few degrees of roll), 3 turned by 90°, 2 by 200°; φ in some frame
    shot = np.array([0, 2, -3, 1, 4, -1, 90, 91, 88, 200, 199], float)
    phi = wrap_deg(shot + 37.0)  # the solution's frame is arbitrary
    o = choose_offset(phi)
    upright = wrap_deg(o - phi)
    assert np.abs(upright[:6]).max() <= 4.0 and abs(np.median(upright[:6])) < 1.0
    assert np.allclose(upright[6:9], -(shot[6:9] - np.median(shot[:6])), atol=1e-9)
    # no two images agree: the circular median (here the middle one) stays as shot
    phi = np.array([10.0, 100.0, 130.0])
    assert abs(wrap_deg(choose_offset(phi) - 100.0)) < 1e-9
    assert choose_offset(np.array([np.nan])) == 0.0


def test_turn_for_never_turns_what_upright_matchers_tolerate():
    assert turn_for(12.0, "quarter") == 0.0 and turn_for(-24.9, "continuous") == 0.0
    assert turn_for(30.0, "continuous") == 30.0 and turn_for(30.0, "quarter") == 0.0
    assert turn_for(80.0, "quarter") == 90.0 and turn_for(-100.0, "quarter") == -90.0
    assert turn_for(-170.0, "quarter") == 180.0 and turn_for(190.0, "continuous") == -170.0
    assert turn_for(math.nan) == 0.0 and turn_for(None) == 0.0
    assert turn_for(30.0, "continuous", keep_deg=40.0) == 0.0
    with pytest.raises(RordError, match="turn mode"):
        turn_for(30.0, "eighth")
    assert [ImageOrientation("a", a).quarter for a in (0, 89, -91, 179, -135.1)] == [0, 1, 3, 2, 2]
    assert ImageOrientation("a").quarter is None


# -- the orientation file ---------------------------------------------------------------------------
def test_orientation_file_round_trip(tmp_path):
    path = tmp_path / "o.txt"
    rows = [("a.jpg", 12.3456, 0.9), ("my  photo 2.png", -90.0, 1.0), ("lost.jpg", None, 0.0)]
    write_orientation(path, rows + [("b.jpg", -1e-9, 1.0)], ["a comment"])
    text = path.read_text()
    assert "\nb.jpg 0.000 1.000\n" in text and "lost.jpg nan 0.000" in text
    assert text.startswith("#") and "# a comment" in text
    got = read_orientation(path)
    assert list(got) == ["a.jpg", "my  photo 2.png", "lost.jpg", "b.jpg"]
    assert got["a.jpg"] == pytest.approx(12.346) and got["my  photo 2.png"] == -90.0
    assert math.isnan(got["lost.jpg"])
    assert not list(tmp_path.glob(".*.tmp"))  # atomic: no temporary left


@pytest.mark.parametrize(
    "content, message",
    [
        ("a.jpg 10 0.5\nb.jpg ten 0.5\n", r"o\.txt:2: angle and confidence must be numbers"),
        ("# c\n\na.jpg 10\n", r"o\.txt:3: expected 'name angle confidence'"),
        ("a.jpg 10 0.5\na.jpg 20 0.5\n", r"o\.txt:2: image 'a\.jpg' appears twice"),
        ("a.jpg inf 0.5\n", r"o\.txt:1: angle must be finite or nan"),
        ("a.jpg 10 1.5\n", r"o\.txt:1: confidence must be in \[0, 1\]"),
        ("# only a comment\n", r"no images in orientation file .*o\.txt"),
    ],
)
def test_bad_orientation_files_are_one_line_errors(tmp_path, content, message):
    path = tmp_path / "o.txt"
    path.write_text(content)
    with pytest.raises(RordError, match=message) as e:
        read_orientation(path)
    assert "\n" not in str(e.value)


def test_missing_orientation_file_and_unwritable_names(tmp_path):
    with pytest.raises(RordError, match=r"orientation file not found: .*nope\.txt"):
        read_orientation(tmp_path / "nope.txt")
    for name in ("tab\tname", " lead", "#hash", ""):
        with pytest.raises(RordError, match="cannot go into an orientation file"):
            write_orientation(tmp_path / "x.txt", [(name, 0.0, 1.0)])
    with pytest.raises(RordError, match="appears twice"):
        write_orientation(tmp_path / "x.txt", [("a", 0.0, 1.0), ("a", 1.0, 1.0)])
    assert not (tmp_path / "x.txt").exists()


# -- the pipeline, with a stand-in estimator ---------------------------------------------------------
class CodedEstimator:
    """Reads each image's (scene, turn) from its first pixel: pairs of one scene get the exact
    relative turn and confidence 0.9, pairs across scenes confidence 0. Counts the describes."""

    conf = {"max_edge": 480}
    retry_estimator = None

    def __init__(self, conf: dict | None = None) -> None:
        self.described = 0

    def features(self, image: np.ndarray) -> dict:
        self.described += 1
        return {"scene": int(image[0, 0, 0]), "turn": 2.0 * int(image[0, 0, 1])}

    def estimate_features(self, f0: dict, f1: dict):
        if f0["scene"] != f1["scene"]:
            return 0.0, 0.0, {"inliers": 3, "second": 3, "confident": False}
        angle = float(wrap_deg(f1["turn"] - f0["turn"]))
        return angle, 0.9, {"inliers": 100, "second": 10, "confident": True}


def coded(scene: int, turn: float, weak: bool = False) -> np.ndarray:
    img = np.full((32, 32, 3), 128, np.uint8)
    img[0, 0] = (scene, round(turn / 2.0) % 180, int(weak))
    return img


class WeakFirstPass(CodedEstimator):
    """Pairs with a 'weak' image get 0.6 at the first pass (kept, but too weak to join an image
    alone) and 0.95 at the retry pass, as a higher resolution does on hard pairs."""

    def __init__(self, conf: dict | None = None, first: bool = True) -> None:
        super().__init__(conf)
        self.first = first
        self.retry = None if not first else WeakFirstPass(first=False)

    @property
    def retry_estimator(self):
        return self.retry

    def features(self, image: np.ndarray) -> dict:
        return super().features(image) | {"weak": bool(image[0, 0, 2])}

    def estimate_features(self, f0: dict, f1: dict):
        angle, conf, info = super().estimate_features(f0, f1)
        if f0["weak"] or f1["weak"]:
            conf = 0.6 if self.first else 0.95
        return angle, conf, info


def test_the_second_pass_estimates_only_the_pairs_that_leave_images_apart():
    """'w' overlaps one image, through a pair too weak to join it alone at the first pass."""
    images = {"a": coded(1, 0), "b": coded(1, 90), "c": coded(1, 0), "w": coded(1, 120, True)}
    plan = [("a", "b"), ("a", "c"), ("b", "c"), ("c", "w")]
    est = WeakFirstPass()
    o = orient_collection(images, plan, {"retry": "never"}, progress=False, estimator=est)
    assert o.not_oriented == ["w"] and "too weak" in o["w"].reason
    est = WeakFirstPass()
    o = orient_collection(images, plan, progress=False, estimator=est)
    assert o.not_oriented == [] and o["w"].angle == pytest.approx(-120.0)
    assert est.retry.described == 2  # w and its partner, once each
    assert [(p["name0"], p["name1"]) for p in o.pairs if p["pass"] == 2] == [("c", "w")]


def test_each_image_is_described_once_and_groups_are_reported():
    turns = {"a": 0, "b": 90, "c": 180, "h": 0, "d": 40, "e": 0, "f": 270, "g": 10}
    scene = {"a": 1, "b": 1, "c": 1, "h": 1, "d": 2, "e": 2, "f": 2, "g": 3}
    images = {k: coded(scene[k], t) for k, t in turns.items()}
    est = CodedEstimator()
    o = orient_collection(images, conf={"retry": "never"}, progress=False, estimator=est)
    assert est.described == 8 and len(o.pairs) == 28
    assert o.components == 2 and o.not_oriented == ["g"]
    assert o["g"].reason.startswith("no confident pair") and o["g"].component == -1
    assert any("2 groups of images" in p for p in o.problems)
    assert any(p.startswith("not oriented: g") for p in o.problems)
    # each group in its own frame, the offset keeps the image shot upright upright
    assert [o[k].angle for k in "abch"] == pytest.approx([0.0, -90.0, 180.0, 0.0], abs=1e-6)
    assert [o[k].angle for k in "def"] == pytest.approx([-40.0, 0.0, 90.0], abs=1e-6)
    assert [o[k].quarter for k in "abcdef"] == [0, 3, 2, 0, 0, 1]
    assert o["a"].confidence == pytest.approx(1 - 0.1**3) and o["a"].pairs == 3


def test_unreadable_images_are_named_and_the_rest_oriented(tmp_path):
    for k, t in enumerate([0, 90, 180]):
        cv2.imwrite(str(tmp_path / f"{k}.png"), coded(1, t)[:, :, ::-1])
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    o = orient_collection(tmp_path, progress=False, estimator=CodedEstimator())
    assert o.oriented == ["0.png", "1.png", "2.png"]
    assert o["broken.png"].reason == "unreadable"
    assert any("broken.png" in p for p in o.problems)
    with pytest.raises(RordError, match="names an image that is not in the collection"):
        orient_collection(
            tmp_path, [("0.png", "x.png")], progress=False, estimator=CodedEstimator()
        )
    with pytest.raises(RordError, match="unknown option 'nope'"):
        orient_collection(tmp_path, conf={"nope": 1}, estimator=CodedEstimator())


def test_sequential_pairs_bound_the_estimates_per_image():
    images = {f"{k:02d}": coded(1, 30 * k) for k in range(12)}
    o = orient_collection(
        images, conf={"exhaustive_max": 10, "window": 2}, progress=False, estimator=CodedEstimator()
    )
    per_image = {n: sum(n in (p["name0"], p["name1"]) for p in o.pairs) for n in images}
    assert max(per_image.values()) <= 4 and len(o.pairs) == 21
    assert after_offset([o[n].angle for n in images], [-30 * k for k in range(12)]).max() < 1e-6


def _write_coded(folder, turns: dict) -> None:
    folder.mkdir(exist_ok=True)
    for name, t in turns.items():
        cv2.imwrite(str(folder / name), coded(1, t)[:, :, ::-1])


def test_a_rerun_takes_the_logged_estimates_and_estimates_only_the_rest(tmp_path):
    """The log of pairwise estimates: a rerun describes nothing, a run killed midway (its last line
    cut) redoes only the pairs it lacked, a changed image only its own pairs, and other estimator
    settings refuse in one line."""
    src, log = tmp_path / "imgs", tmp_path / "estimates.jsonl"
    turns = {f"{k}.png": 30.0 * k for k in range(6)}
    _write_coded(src, turns)
    truth = [-30.0 * k for k in range(6)]
    names = list(turns)

    def run(conf_edge: int = 480):
        est = CodedEstimator()
        est.conf = {"max_edge": conf_edge}
        o = orient_collection(src, "exhaustive", progress=False, estimator=est, resume=log)
        return o, est.described

    o, described = run()
    assert described == 6 and len(o.pairs) == 15
    assert after_offset([o[n].angle for n in names], truth).max() < 1e-6
    lines = log.read_text().splitlines()
    assert len(lines) == 1 + 15  # the header, then one line per estimate
    o2, described = run()
    assert described == 0 and [o2[n].angle for n in names] == [o[n].angle for n in names]
    # killed after 5 estimates, in the middle of the 6th line
    log.write_text("\n".join(lines[:6]) + "\n" + lines[6][:20])
    o3, described = run()
    assert [o3[n].angle for n in names] == pytest.approx([o[n].angle for n in names])
    assert len(log.read_text().splitlines()) == 16 and described == 5  # images 1-5
    # one image replaced: its 5 pairs again (itself and its 5 partners described)
    _write_coded(src, {"3.png": 200.0})
    o4, described = run()
    assert described == 6 and len(log.read_text().splitlines()) == 16 + 5
    truth[3] = -200.0
    assert after_offset([o4[n].angle for n in names], truth).max() < 1e-6
    with pytest.raises(RordError, match="other settings .*max_edge"):
        run(400)
    log.write_text("not json\n")
    with pytest.raises(RordError, match="not an orientation estimates log"):
        run()


def test_pairs_given_by_a_model_are_not_estimated_and_set_the_frame():
    """Cameras of a model give the pairs among its images (no estimate); the estimator runs only
    on the pairs of the images the model lacks, and every image lands in the one frame."""
    from rord.eval.collections import turn_rotation
    from rord.pipelines.rotation.orient import camera_pair_angles

    rng = np.random.default_rng(3)
    turns = {f"{k}": float(t) for k, t in enumerate([0, 90, 200, 30, 0, 270])}
    base, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    base *= np.sign(np.linalg.det(base))
    # image k, turned counter-clockwise by turns[k], is the camera base turned about its axis
    rotations = {k: turn_rotation(t) @ base for k, t in turns.items() if k in "0123"}
    model = camera_pair_angles(rotations, exhaustive(list("0123")))
    assert model[("0", "2")] == pytest.approx(200.0 - 360.0) and len(model) == 6
    # a camera that orbits upright (about its own y axis) has no twist: angle 0
    orbit = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    assert camera_pair_angles({"a": base, "b": orbit @ base}, [("a", "b")])[("a", "b")] == (
        pytest.approx(0.0, abs=1e-9)
    )
    images = {k: coded(1, t) for k, t in turns.items()}
    est = CodedEstimator()
    plan = [("4", "0"), ("4", "1"), ("5", "2"), ("5", "3")]
    o = orient_collection(images, plan, progress=False, estimator=est, given=model)
    assert est.described == 6  # the images of the 4 pairs, once each; none between 0-3
    assert sorted((p["name0"], p["name1"]) for p in o.pairs if p["pass"] == 0) == sorted(model)
    assert o.not_oriented == [] and o.components == 1
    assert after_offset([o[k].angle for k in turns], [-t for t in turns.values()]).max() < 1e-6
    # every pair given: nothing estimated, no estimator needed
    o = orient_collection({k: images[k] for k in "0123"}, [], progress=False, given=model)
    assert o.not_oriented == [] and o.timings["describe"] == 0.0


# -- the real estimator -------------------------------------------------------------------------------
GRAFFITI_TURNS = [0.0, 270.0, 117.3, 90.0, 231.8]  # frames 1–4 (quarter and arbitrary), TUM frame


@pytest.fixture(scope="module")
def graffiti_orientation():
    """HPatches graffiti frames 1–4 (half size) and one TUM frame (another scene), each turned by
    a seeded angle, oriented by the real estimator; the truth from the homographies H_1_k."""
    seq = HPATCHES / "v_graffiti"
    paths = [seq / "1.ppm", seq / "2.jpg", seq / "3.jpg", seq / "4.jpg"]
    paths.append(sorted(FREIBURG.glob("*.png"))[0])
    imgs = {p.name: turn_image(read_image(p), t)[0] for p, t in zip(paths, GRAFFITI_TURNS)}
    h, w = read_image(paths[0]).shape[:2]
    rho = [0.0] + [
        homography_rotation(np.loadtxt(seq / f"H_1_{k}"), w / 2, h / 2) for k in (2, 3, 4)
    ]
    truth = -(np.array(rho) + GRAFFITI_TURNS[:4])  # the turn that makes frame k upright
    conf = {"retry": "never", "estimate": {"max_edge": 400}}
    return orient_collection(imgs, conf=conf, progress=False), truth


@pytest.mark.slow
def test_turned_real_frames_are_oriented_within_5_degrees(graffiti_orientation):
    o, truth = graffiti_orientation
    names = ["1.ppm", "2.jpg", "3.jpg", "4.jpg"]
    est = np.array([o[n].angle for n in names])
    err = after_offset(est, truth)
    assert np.isfinite(est).all() and err.max() <= 5.0, err
    assert (err > 45.0).sum() == 0  # no wrong quarter
    assert len({o[n].component for n in names}) == 1
    assert all(o[n].confidence >= 0.5 and o[n].residual <= 5.0 for n in names)


def test_a_frame_of_another_scene_is_not_oriented_and_named(graffiti_orientation):
    o, _ = graffiti_orientation
    tum = sorted(FREIBURG.glob("*.png"))[0].name
    assert o.not_oriented == [tum]
    assert any(p.startswith(f"not oriented: {tum}") for p in o.problems)
    assert len(o.pairs) == 10 and not any(
        tum in (p["name0"], p["name1"]) and p["kept"] for p in o.pairs
    )


# -- rord orient ----------------------------------------------------------------------------------------
@pytest.fixture
def coded_cli(monkeypatch):
    monkeypatch.setattr(orient_mod, "RotationEstimator", CodedEstimator)


def test_cli_writes_the_file_and_the_sheet(tmp_path, capsys, coded_cli):
    src = tmp_path / "imgs"
    src.mkdir()
    for k, (s, t) in enumerate([(1, 0), (1, 90), (1, 200), (1, 0), (2, 0), (2, 180), (3, 0)]):
        img = cv2.resize(coded(s, t), (64, 48))
        img[0, 0] = coded(s, t)[0, 0]
        cv2.imwrite(str(src / f"{k}.png"), img[:, :, ::-1])
    (src / "bad.png").write_bytes(b"junk")
    out, sheet = tmp_path / "o.txt", tmp_path / "sheet.png"
    rc = main(["orient", str(src), "--out", str(out), "--viz", str(sheet), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0
    got = read_orientation(out)
    assert list(got) == [f"{k}.png" for k in range(7)] + ["bad.png"]
    assert [got[f"{k}.png"] for k in range(6)] == pytest.approx([0, -90, 160, 0, 0, 180])
    assert math.isnan(got["6.png"]) and math.isnan(got["bad.png"])
    assert "oriented 6 of 8 images in 2 groups" in cap.out
    warnings = [ln for ln in cap.err.splitlines() if ln.startswith("rord: warning:")]
    assert len(warnings) == len(cap.err.splitlines()) == 3  # unreadable, 2 groups, not oriented
    assert any("bad.png" in w for w in warnings) and any("6.png" in w for w in warnings)
    pic = cv2.imread(str(sheet))
    assert pic is not None and pic.shape[0] > 100 and pic.shape[1] > 400
    assert not (tmp_path / "o.txt.estimates.jsonl").exists()  # the resume log, gone when done


def test_cli_bad_input_is_one_line_and_nonzero(tmp_path, capsys, coded_cli):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["orient", str(empty), "--out", str(tmp_path / "o.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rord: error: no images")
    # nothing could be oriented: one image, and a broken one
    cv2.imwrite(str(tmp_path / "a.png"), coded(1, 0))
    (tmp_path / "b.png").write_bytes(b"junk")
    out = str(tmp_path / "o.txt")
    rc = main(["orient", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--out", out])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("rord: error: no image could be oriented")
    assert not (tmp_path / "o.txt").exists()
    assert (
        main(
            [
                "orient",
                str(tmp_path / "a.png"),
                "--out",
                str(tmp_path / "o.txt"),
                "--pairs-mode",
                "radius",
            ]
        )
        == 2
    )
    assert capsys.readouterr().err.strip() == (
        "rord: error: --pairs-mode radius needs --positions FILE and --radius R"
    )
    a = str(tmp_path / "a.png")
    assert main(["orient", a, "--out", out, "--window", "3", "--pairs-mode", "exhaustive"]) == 2
    assert capsys.readouterr().err.strip() == (
        "rord: error: --window applies only with --pairs-mode sequential or auto"
    )
    assert main(["orient", a, "--out", out, "--workers", "0"]) == 2
    assert capsys.readouterr().err.strip() == "rord: error: --workers must be at least 1 (got 0)"
    assert main(["orient", a, "--out", out, "--scheduler", "nowhere"]) == 2
    assert "--scheduler must be 'local' or an address" in capsys.readouterr().err
