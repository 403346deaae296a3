"""Match pictures: the title bar's layout, the line cap, inliers-only by default, the size cap."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rord.cli import main
from rord.errors import RordError
from rord.io.images import read_image
from rord.viz import (
    BAR,
    LINE_HEIGHT,
    PAD,
    VIZ_CONF,
    draw_matches,
    select_lines,
    title_bar,
    title_bar_height,
)

GREY = 100


def test_title_bar_sits_above_the_images_with_its_text_drawn_once():
    img0 = np.full((200, 320, 3), GREY, np.uint8)
    img1 = np.full((240, 300, 3), GREY, np.uint8)
    pic = draw_matches(img0, img1, np.zeros((0, 2)), np.zeros((0, 2)), title="rord-ce: 5 of 7")
    bar_h = title_bar_height(2)  # the title and the "showing ..." line
    assert bar_h == 2 * PAD + 2 * LINE_HEIGHT == 56
    assert pic.shape == (bar_h + 240, 620, 3)
    # below the bar: exactly the two images side by side (no text strays into them)
    below = np.zeros((240, 620, 3), np.uint8)
    below[:200, :320] = GREY
    below[:, 320:] = GREY
    assert np.array_equal(pic[bar_h:], below)
    bar = pic[:bar_h].astype(int)
    # one text colour blended over one background: every bar pixel is a grey between the two
    # (the old picture drew a black outline and a yellow text at different advances)
    assert (bar[..., 0] == bar[..., 1]).all() and (bar[..., 1] == bar[..., 2]).all()
    assert bar.min() == BAR[0]
    text = bar[..., 0] > 128
    for line in range(2):  # each line has its own text, inside its own band
        band = text[PAD + line * LINE_HEIGHT : PAD + (line + 1) * LINE_HEIGHT]
        assert band.sum() > 150, (line, band.sum())
    assert not text[:PAD].any() and not text[bar_h - PAD + 2 :].any()  # margins stay clear
    assert not text[:, :6].any()  # left margin
    # the bar alone is the same strip
    one = title_bar(["rord-ce: 5 of 7", ""], 620)  # empty lines take no room
    assert one.shape[0] == title_bar_height(1)
    assert np.array_equal(one[: PAD + LINE_HEIGHT], pic[: PAD + LINE_HEIGHT])


def test_non_ascii_titles_are_spelled_out():
    assert np.array_equal(title_bar(["45° view, 2×2"], 300), title_bar(["45 deg view, 2x2"], 300))


def test_a_long_title_is_shortened_to_fit():
    bar = title_bar(["x" * 400], 200)
    assert bar.shape == (title_bar_height(1), 200, 3)
    assert not (bar[:, -8:, 0] > 128).any()  # nothing drawn past the right margin


def lines_pair(n: int = 90, n_inliers: int = 60):
    """Black images and n horizontal matches 4 px apart; a seeded mask of n_inliers inliers."""
    img = np.zeros((400, 200, 3), np.uint8)
    y = 5 + 4 * np.arange(n)
    p = np.stack([np.full(n, 20.0), y], 1)
    inl = np.zeros(n, bool)
    inl[np.random.default_rng(1).permutation(n)[:n_inliers]] = True
    return img, p, inl


def drawn_lines(pic: np.ndarray, height: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the matches drawn green and red, read from the column x = 120 of image 0."""
    col = pic[pic.shape[0] - height :, 120].astype(int)
    green = np.flatnonzero((col[:, 1] > 128) & (col[:, 0] < 128))
    red = np.flatnonzero((col[:, 0] > 128) & (col[:, 1] < 128))
    assert ((np.r_[green, red] - 5) % 4 == 0).all()  # each line on its own row
    return (green - 5) // 4, (red - 5) // 4


def test_line_cap_and_inliers_only_by_default():
    img, p, inl = lines_pair()
    green, red = drawn_lines(draw_matches(img, img, p, p, inl, max_lines=50))
    assert len(green) == 50 and len(red) == 0 and inl[green].all()
    green, red = drawn_lines(draw_matches(img, img, p, p, inl, max_lines=1000))
    assert np.array_equal(green, np.flatnonzero(inl)) and len(red) == 0
    green, red = drawn_lines(draw_matches(img, img, p, p, inl, max_lines=50, outliers=True))
    assert len(green) + len(red) == 50 and inl[green].all() and not inl[red].any()
    assert len(red) > 5  # a random subset of all matches: about a third are outliers
    green, red = drawn_lines(draw_matches(img, img, p, p, inl, max_lines=1000, outliers=True))
    assert len(green) == 60 and len(red) == 30
    green, red = drawn_lines(draw_matches(img, img, p, p, inl, max_lines=0))
    assert len(green) == len(red) == 0
    # seeded: the same subset every time, another one for another seed
    a = draw_matches(img, img, p, p, inl, max_lines=20)
    assert np.array_equal(a, draw_matches(img, img, p, p, inl, max_lines=20))
    assert not np.array_equal(a, draw_matches(img, img, p, p, inl, max_lines=20, seed=1))


def test_the_legend_says_what_is_shown():
    _, _, inl = lines_pair()
    idx, legend = select_lines(inl, 90, 50, outliers=False)
    assert (
        len(idx) == 50 and legend == "showing a random 50 of 60 inliers (green); 30 outliers hidden"
    )
    idx, legend = select_lines(inl, 90, 50, outliers=True)
    g = int(inl[idx].sum())
    assert (
        legend == f"showing a random 50 of 90 matches: {g} inliers (green), {50 - g} outliers (red)"
    )
    assert inl[idx[:g]].all() and not inl[idx[g:]].any()  # outliers drawn last, on top
    assert select_lines(inl, 90, 100, False)[1].startswith("showing all 60 inliers")
    assert select_lines(None, 90, 10, False)[1] == "showing a random 10 of 90 matches (unverified)"
    with pytest.raises(RordError):
        select_lines(inl, 91, 10, False)


def test_size_cap():
    assert VIZ_CONF["max_size"] == 2000
    big = np.zeros((3000, 4000, 3), np.uint8)  # a 12 MP pair: 8000×3000 side by side
    p = np.array([[1000.0, 2000.0]])
    pic = draw_matches(big, big, p, p, np.array([True]))
    bar_h = title_bar_height(1)
    assert max(pic.shape[:2]) <= 2000 and pic.shape[1] == 2000
    s = 2000 / 8000
    assert pic.shape[0] == bar_h + round(3000 * s)
    # the match endpoints are scaled with the images
    assert pic[bar_h + int(2000 * s), int(1000 * s), 1] > 128
    assert pic[bar_h + int(2000 * s), int((4000 + 1000) * s), 1] > 128
    full = draw_matches(big[:300, :400], big[:300, :400], p / 10, p / 10, max_size=0)
    assert full.shape == (title_bar_height(1) + 300, 800, 3)
    with pytest.raises(RordError):
        draw_matches(big, big, p, p, max_size=50)


def test_cli_viz_options(tmp_path, real_photo, capsys):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), real_photo[:, :, ::-1])
    cv2.imwrite(str(b), cv2.rotate(real_photo, cv2.ROTATE_90_CLOCKWISE)[:, :, ::-1])
    viz = tmp_path / "m.png"
    base = ["match", str(a), str(b), "--model", "sift", "--viz", str(viz)]
    assert main([*base, "--viz-max-size", "600"]) == 0
    pic = read_image(viz)
    assert max(pic.shape[:2]) == 600 and pic.shape[1] == 600
    assert main([*base, "--viz-max-size", "0", "--viz-outliers", "--viz-max-lines", "10"]) == 0
    pic = read_image(viz)
    assert pic.shape == (title_bar_height(2) + 640, 480 + 640, 3)
    capsys.readouterr()
    viz.unlink()
    for bad in (["--viz-max-lines", "-1"], ["--viz-max-size", "20"]):
        assert main([*base, *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("rord: error:") and "\n" not in err and bad[0] in err
        assert not viz.exists()
