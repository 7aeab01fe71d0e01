"""The torch-free preprocessing shared by training and the robot: known answers for every function."""

import numpy as np
import pytest

from greenhouse_vision.preprocess import (
    MIN_POINTS,
    PLAUSIBLE_EXTENT_M,
    check_points,
    crop_indices,
    normalise_images,
    pad_crops,
    read_image,
    resample_points,
    square_resize,
    units_problem,
)


def test_crop_indices_known_answers():
    permutation = lambda n: np.arange(n)[::-1]  # a fixed "random" order
    assert crop_indices(10, 4, "repeat", permutation).tolist() == [9, 8, 7, 6]  # larger: the permutation's head
    assert crop_indices(10, 4, "mask", permutation).tolist() == [9, 8, 7, 6]
    assert crop_indices(3, 7, "repeat", permutation).tolist() == [0, 0, 0, 1, 1, 2, 2]  # ⌊7/3⌋ or ⌈7/3⌉ each
    assert crop_indices(3, 7, "mask", permutation).tolist() == [0, 1, 2]  # padded later, masked
    assert crop_indices(5, 5, "repeat", permutation).tolist() == [0, 1, 2, 3, 4]
    assert crop_indices(5, None, "repeat", permutation).tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="unknown padding 'zeros'"):
        crop_indices(5, 4, "zeros", permutation)


def test_pad_crops_known_answers():
    small = np.arange(9 * 3, dtype=np.float32).reshape(9, 3)
    large = np.arange(20 * 3, dtype=np.float32).reshape(20, 3) + 100
    points, mask = pad_crops([small, large], 12, np.random.default_rng(0), "mask")
    assert points.shape == (2, 12, 3) and mask.sum(1).tolist() == [9, 12]
    np.testing.assert_array_equal(points[0, :9], small)
    assert (points[0, 9:] == 0).all() and not mask[0, 9:].any()
    assert set(map(tuple, points[1].tolist())) <= set(map(tuple, large.tolist()))
    repeated, all_true = pad_crops([small], 18, np.random.default_rng(0), "repeat")
    assert all_true.all() and repeated.shape == (1, 18, 3)
    np.testing.assert_array_equal(repeated[0], np.repeat(small, 2, axis=0))
    np.testing.assert_array_equal(resample_points(small, 18, np.random.default_rng(0)), np.repeat(small, 2, axis=0))


def test_check_points_known_failures():
    good = np.zeros((MIN_POINTS, 3))
    assert check_points(good).dtype == np.float32
    with pytest.raises(ValueError, match=r"crop 3 must have shape \(N, 3\)"):
        check_points(np.zeros((10, 2)), "crop 3")
    with pytest.raises(ValueError, match="has 8 points; at least 9"):
        check_points(np.zeros((8, 3)))
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="1 points with NaN"):
        check_points(bad)


def test_units_problem_bounds():
    low, high = PLAUSIBLE_EXTENT_M
    cube = lambda side: np.repeat(np.array([[0, 0, 1.0], [side, side, 1.0 + side]]), 20, axis=0)
    assert units_problem(cube(0.06)) is None
    stray = np.array([[0.5, 0.4, 1.6], [-0.3, 0.2, 0.7]])  # two speckles far off: still a metre crop
    assert units_problem(np.concatenate([cube(0.06), stray])) is None
    assert units_problem(cube(high * 0.99)) is None and units_problem(cube(low * 1.01)) is None
    assert "millimetres" in units_problem(cube(60.0))
    assert "smaller than any fruit" in units_problem(cube(low * 0.5))
    assert units_problem(np.zeros((1, 3))) is None  # too few points to judge


def test_square_resize_and_normalise_known_pixels(tmp_path):
    import cv2

    image = np.zeros((4, 8, 3), np.uint8)
    image[:, 2:6] = (10, 20, 30)  # the central square
    square = square_resize(image, 4)
    assert square.shape == (4, 4, 3) and (square == (10, 20, 30)).all()  # centre-cropped, no resize needed
    assert square_resize(image, 2).shape == (2, 2, 3)
    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) RGB image"):
        square_resize(np.zeros((4, 4)), 2)
    out = normalise_images([square], (0.1, 0.2, 0.3), (0.5, 0.25, 0.125))
    expected = [(10 / 255 - 0.1) / 0.5, (20 / 255 - 0.2) / 0.25, (30 / 255 - 0.3) / 0.125]
    np.testing.assert_allclose(out[0, :, 0, 0], expected, rtol=1e-6)  # float32 arithmetic
    path = tmp_path / "x.png"
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(read_image(path), image)  # RGB back, not BGR
    with pytest.raises(ValueError, match="cannot read image"):
        read_image(tmp_path / "missing.png")


def test_edges_a_mutation_probe_found():
    # square_resize: portrait images are cropped top and bottom, and only 3 channels are accepted
    portrait = np.zeros((8, 4, 3), np.uint8)
    portrait[2:6] = 200
    assert (square_resize(portrait, 4) == 200).all()
    with pytest.raises(ValueError, match="RGB image"):
        square_resize(np.zeros((4, 4, 4), np.uint8), 2)
    # normalise keeps a non-square image's height and width
    assert normalise_images([np.zeros((2, 5, 3), np.uint8)], (0, 0, 0), (1, 1, 1)).shape == (1, 3, 2, 5)
    # check_points: more than the minimum is fine, a fourth coordinate is not
    assert check_points(np.zeros((MIN_POINTS + 1, 3))).shape == (MIN_POINTS + 1, 3)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        check_points(np.zeros((20, 4)))
    # units: a crop away from the origin, the bound itself, and each message
    low, high = PLAUSIBLE_EXTENT_M
    crop = lambda side: np.repeat(
        np.array([[0.2, 0.1, 0.9], [0.2 + side, 0.1 + side, 0.9 + side], [0.2, 0.1 + side, 0.9]]), 20, axis=0
    )
    assert units_problem(crop(0.05)) is None and units_problem(crop(high)) is None and units_problem(crop(low)) is None
    assert "look like millimetres" in units_problem(crop(60.0))
    # a box crop with the background behind its fruit can span 0.6 m: not a unit problem; 1.2 m is one
    assert units_problem(crop(0.6)) is None and "millimetres" in units_problem(crop(1.2))
    assert "micrometres or worse" in units_problem(crop(600_000.0))
    assert "kilometres" in units_problem(crop(1e-6))
    message = units_problem(crop(0.001))
    assert "1 mm" in message and "wrong scale" in message
    assert units_problem(np.zeros(3)) is None  # not a point array: nothing to say


def test_more_edges_for_the_second_mutation_run():
    # the NaN message counts rows, not coordinates
    bad = np.zeros((12, 3))
    bad[1] = np.nan
    bad[5, :2] = np.inf
    with pytest.raises(ValueError, match="has 2 points with NaN or infinite"):
        check_points(bad)
    # an odd size difference: the crop starts at ⌊(W − H) / 2⌋ (one more column dropped on the right)
    image = np.zeros((3, 6, 3), np.uint8)
    image[:, :, 0] = np.arange(6)
    square = square_resize(image, 3)
    assert square[0, :, 0].tolist() == [1, 2, 3]
    tall = np.zeros((6, 3, 3), np.uint8)
    tall[:, :, 1] = np.arange(6)[:, None]
    assert square_resize(tall, 3)[:, 0, 1].tolist() == [1, 2, 3]
    # enlarging: linear interpolation of a square (not area), shrinking: area (the mean of each 2×2 block)
    block = np.zeros((4, 4, 3), np.uint8)
    block[:2, :2] = 100
    assert square_resize(block, 2)[..., 0].tolist() == [[100, 0], [0, 0]]
    ramp = np.zeros((2, 2, 3), np.uint8)
    ramp[:, 1] = 200
    assert square_resize(ramp, 4)[0, :, 0].tolist() == [0, 50, 150, 200]
    # two points are enough to judge the units
    assert "millimetres" in units_problem(np.array([[0.0, 0.0, 0.0], [40.0, 40.0, 40.0]]))


def test_units_at_their_exact_bounds_and_odd_inputs():
    low, high = PLAUSIBLE_EXTENT_M
    # two points repeated: the 5–95 % side is exactly the spacing (x and y exact; z a rounding below)
    cube = lambda side: np.repeat(np.array([[0, 0, 1.0], [side, side, 1.0 + side]]), 20, axis=0)
    assert units_problem(cube(high)) is None and units_problem(cube(low)) is None  # the bounds are plausible
    assert "millimetres" in units_problem(cube(1.01))  # a metre-wide "fruit"
    assert units_problem(np.full((30, 3), 0.7)) is None  # all points identical: nothing to judge, no message
    # millimetres up to a 500 m extent, then micrometres
    for side, unit in ((600.0, "millimetres"), (499_700.0, "millimetres"), (500_000.0, "micrometres")):
        assert unit in units_problem(cube(side)), side
    for side in (500_400.0, 500_600.0):
        assert "micrometres" in units_problem(cube(side)), side
    assert "wrong scale" in units_problem(cube(5e-6)) and "kilometres" in units_problem(cube(4e-6))
    # NaN rows are dropped before judging; a 1-D array is not a crop
    with_nan = np.concatenate([cube(40.0), np.full((1, 3), np.nan)])
    assert "millimetres" in units_problem(with_nan)
    assert units_problem(np.array([0.0, 100.0, 200.0])) is None


def test_shapes_that_are_not_images_or_crops():
    with pytest.raises(ValueError, match="RGB image"):
        square_resize(np.zeros((4, 4, 3, 3), np.uint8), 2)
    for wrong in (np.zeros(3), np.zeros((20, 3, 3)), np.zeros((2, 3, 3))):
        with pytest.raises(ValueError, match=r"must have shape \(N, 3\)"):
            check_points(wrong)
    # shrinking by 3: area interpolation averages each 3×3 block (linear would sample its centre pixel)
    image = np.zeros((6, 6, 3), np.uint8)
    image[0, 0] = 90
    assert square_resize(image, 2)[..., 0].tolist() == [[10, 0], [0, 0]]


def test_what_the_second_runs_last_survivors_asked_for():
    # a padding name read from a config file is an equal string, not the same object
    repeat = "".join(["re", "peat"])
    np.testing.assert_array_equal(crop_indices(3, 6, repeat, np.random.default_rng(0).permutation), [0, 0, 1, 1, 2, 2])
    # a batch of crops is not one crop: no verdict on it, and no error
    assert units_problem(np.full((2, 20, 3), 40.0) * np.arange(20)[None, :, None] * [[[1.0]], [[2.0]]]) is None
    # the message gives the extent in millimetres
    tiny = np.repeat(np.array([[0, 0, 1.0], [0.001, 0.001, 1.001]]), 20, axis=0)
    assert units_problem(tiny).startswith("median extent 1 mm is smaller")
    with pytest.raises(ValueError, match="RGB image"):
        square_resize(np.zeros((4, 4, 2), np.uint8), 2)
