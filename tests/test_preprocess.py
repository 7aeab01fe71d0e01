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
    resize_image,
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


def test_centre_crop_resize_and_normalise_known_pixels(tmp_path):
    import cv2

    image = np.zeros((4, 8, 3), np.uint8)
    image[:, 2:6] = (10, 20, 30)  # the central square
    square = resize_image(image, 4, "centre_crop")
    assert square.shape == (4, 4, 3) and (square == (10, 20, 30)).all()  # centre-cropped, no resize needed
    assert resize_image(image, 2, "centre_crop").shape == (2, 2, 3)
    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) RGB image"):
        resize_image(np.zeros((4, 4)), 2, "centre_crop")
    out = normalise_images([square], (0.1, 0.2, 0.3), (0.5, 0.25, 0.125))
    expected = [(10 / 255 - 0.1) / 0.5, (20 / 255 - 0.2) / 0.25, (30 / 255 - 0.3) / 0.125]
    np.testing.assert_allclose(out[0, :, 0, 0], expected, rtol=1e-6)  # float32 arithmetic
    path = tmp_path / "x.png"
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(read_image(path), image)  # RGB back, not BGR
    with pytest.raises(ValueError, match="cannot read image"):
        read_image(tmp_path / "missing.png")


def test_edges_a_mutation_probe_found():
    # centre_crop: portrait images are cropped top and bottom, and only 3 channels are accepted
    portrait = np.zeros((8, 4, 3), np.uint8)
    portrait[2:6] = 200
    assert (resize_image(portrait, 4, "centre_crop") == 200).all()
    with pytest.raises(ValueError, match="RGB image"):
        resize_image(np.zeros((4, 4, 4), np.uint8), 2, "centre_crop")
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
    square = resize_image(image, 3, "centre_crop")
    assert square[0, :, 0].tolist() == [1, 2, 3]
    tall = np.zeros((6, 3, 3), np.uint8)
    tall[:, :, 1] = np.arange(6)[:, None]
    assert resize_image(tall, 3, "centre_crop")[:, 0, 1].tolist() == [1, 2, 3]
    # enlarging: linear interpolation of a square (not area), shrinking: area (the mean of each 2×2 block)
    block = np.zeros((4, 4, 3), np.uint8)
    block[:2, :2] = 100
    assert resize_image(block, 2, "centre_crop")[..., 0].tolist() == [[100, 0], [0, 0]]
    ramp = np.zeros((2, 2, 3), np.uint8)
    ramp[:, 1] = 200
    assert resize_image(ramp, 4, "centre_crop")[0, :, 0].tolist() == [0, 50, 150, 200]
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
        resize_image(np.zeros((4, 4, 3, 3), np.uint8), 2, "centre_crop")
    for wrong in (np.zeros(3), np.zeros((20, 3, 3)), np.zeros((2, 3, 3))):
        with pytest.raises(ValueError, match=r"must have shape \(N, 3\)"):
            check_points(wrong)
    # shrinking by 3: area interpolation averages each 3×3 block (linear would sample its centre pixel)
    image = np.zeros((6, 6, 3), np.uint8)
    image[0, 0] = 90
    assert resize_image(image, 2, "centre_crop")[..., 0].tolist() == [[10, 0], [0, 0]]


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
        resize_image(np.zeros((4, 4, 2), np.uint8), 2, "centre_crop")


def test_letterbox_known_pixels_landscape_portrait_and_wide():
    landscape = np.full((6, 8, 3), 100, np.uint8)
    out = resize_image(landscape, 8)  # letterbox by default: scale 1, rows 1–6 hold the photo
    assert out.shape == (8, 8, 3)
    assert (out[1:7] == 100).all() and (out[0] == 0).all() and (out[7] == 0).all()
    portrait = np.full((8, 6, 3), 50, np.uint8)
    out = resize_image(portrait, 8, "letterbox")
    assert (out[:, 1:7] == 50).all() and (out[:, 0] == 0).all() and (out[:, 7] == 0).all()
    wide = np.full((9, 16, 3), 200, np.uint8)  # 16:9: 9 rows centred at ⌊(16 − 9) / 2⌋ = 3
    out = resize_image(wide, 16, "letterbox")
    assert (out[3:12] == 200).all() and (out[:3] == 0).all() and (out[12:] == 0).all()
    # shrinking a 4:3 photo by 2: the area mean of each 2×2 block, 3 rows of 4, the odd pad row at the bottom
    ramp = np.zeros((6, 8, 3), np.uint8)
    ramp[:, :, 0] = np.repeat([0, 40, 80, 120], 2) + np.repeat([0, 2, 4], 2)[:, None]
    out = resize_image(ramp, 4)
    assert out[:3, :, 0].tolist() == [[0, 40, 80, 120], [2, 42, 82, 122], [4, 44, 84, 124]] and (out[3] == 0).all()
    square = np.arange(48, dtype=np.uint8).reshape(4, 4, 3)
    np.testing.assert_array_equal(resize_image(square, 4), square)  # a square photo: the same in every mode
    np.testing.assert_array_equal(resize_image(square, 4, "stretch"), square)


def test_stretch_keeps_every_column_and_mode_errors():
    image = np.zeros((4, 8, 3), np.uint8)
    image[:, :2] = 255  # the left quarter
    out = resize_image(image, 4, "stretch")
    assert out.shape == (4, 4, 3) and (out[:, 0] == 255).all() and (out[:, 2:] == 0).all()
    assert (resize_image(image, 4, "centre_crop") == 0).all()  # the centre crop never sees it
    with pytest.raises(ValueError, match=r"unknown resize mode 'pad'; valid modes: \['letterbox', 'stretch'"):
        resize_image(image, 4, "pad")
    with pytest.raises(ValueError, match=r"the image is empty \(0×0 pixels\)"):
        resize_image(np.zeros((0, 0, 3), np.uint8), 4)


def test_older_files_without_a_mode_read_as_centre_crop():
    from greenhouse_vision.preprocess import resize_mode

    assert resize_mode(None) == "centre_crop"
    old = "centre-crop to a square, then resize (OpenCV INTER_AREA shrinking, INTER_LINEAR enlarging)"
    assert resize_mode(old) == "centre_crop"
    assert [resize_mode(m) for m in ("letterbox", "stretch", "centre_crop")] == ["letterbox", "stretch", "centre_crop"]


def _outer_tenth_pixels(height: int, width: int) -> list[tuple[int, int]]:
    """Pixels of an image's left and right tenths: corners, edge midpoints and the tenths' inner columns."""
    tenth = max(1, width // 10)
    columns = (0, tenth - 1, width - tenth, width - 1)
    return [(row, column) for column in columns for row in (0, height // 2, height - 1)]


@pytest.mark.parametrize("height, width", [(240, 320), (180, 320), (320, 240), (1080, 1920)])
@pytest.mark.parametrize("mode", ["letterbox", "stretch"])
def test_every_pixel_of_the_outer_tenths_reaches_the_network(height, width, mode):
    """A spot the size of one network pixel (a single photo pixel at 320 px; at 1920 px one photo pixel is 1/900
    of a network pixel and rounds away in uint8) anywhere in the outer tenths changes what the network sees."""
    rng = np.random.default_rng(height + width)
    image = rng.integers(40, 200, (height, width, 3), dtype=np.uint8)
    block = -(-max(height, width) // 64) if max(height, width) > 320 else 1
    reference = resize_image(image, 64, mode)

    def spotted(row, column):
        changed = image.copy()
        top, left = min(row, height - block), min(column, width - block)
        changed[top : top + block, left : left + block] = 255
        return changed

    for row, column in _outer_tenth_pixels(height, width):
        assert not np.array_equal(resize_image(spotted(row, column), 64, mode), reference), (mode, row, column)
    # and the check can fail: a centre crop discards the left tenth of a landscape photo, the top of a portrait one
    row, column = (height // 2, 0) if width > height else (0, width // 2)
    centre = resize_image(image, 64, "centre_crop")
    assert np.array_equal(resize_image(spotted(row, column), 64, "centre_crop"), centre)


def test_tile_boxes_known_answers_and_coverage():
    from greenhouse_vision.preprocess import tile_boxes

    assert tile_boxes(1080, 1920, 2) == [(0, 0, 1080, 1080), (840, 0, 1920, 1080)]
    three = tile_boxes(1080, 1920, 3)
    assert len(three) == 6 and {b[2] - b[0] for b in three} == {640} and {b[1] for b in three} == {0, 440}
    assert tile_boxes(1920, 1080, 2) == [(0, 0, 1080, 1080), (0, 840, 1080, 1920)]  # portrait: down the frame
    assert tile_boxes(256, 256, 1) == [(0, 0, 256, 256)]
    rng = np.random.default_rng(0)
    for _ in range(50):
        height, width, tiles = int(rng.integers(1, 400)), int(rng.integers(1, 400)), int(rng.integers(1, 6))
        covered = np.zeros((height, width), bool)
        for x0, y0, x1, y1 in tile_boxes(height, width, tiles):
            assert 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height
            assert x1 - x0 == y1 - y0 or min(x1 - x0, y1 - y0) == min(height, width)  # square unless clipped
            covered[y0:y1, x0:x1] = True
        assert covered.all(), (height, width, tiles)
    with pytest.raises(ValueError, match="tiles must be ≥ 1"):
        tile_boxes(10, 10, 0)
    with pytest.raises(ValueError, match="the frame is empty"):
        tile_boxes(0, 10, 2)


def test_a_crops_subset_depends_on_the_crop_and_seed_only():
    """Crops over num_points are subsampled from their own seed: the same crop gives the same subset in any batch,
    order, call or thread, and gv-evaluate's regressor path (`trainers.evaluation._resample` with the crops'
    seeds) feeds the network the very rows the runtime and the API feed it."""
    import torch

    from greenhouse_vision.models.fitter import crop_seed
    from greenhouse_vision.trainers.evaluation import _resample

    rng = np.random.default_rng(0)
    crops = [rng.normal(0, 0.03, (n, 3)).astype(np.float32) for n in (700, 90, 1300)]
    points, mask = pad_crops(crops, 512, 0, "repeat")
    alone, _ = pad_crops([crops[2]], 512, 0, "repeat")
    reordered, _ = pad_crops(crops[::-1], 512, 0, "repeat")
    assert np.array_equal(points[2], alone[0]) and np.array_equal(points[0], reordered[2])
    assert np.array_equal(points, pad_crops(crops, 512, 0, "repeat")[0])  # a second call
    assert not np.array_equal(points[2], pad_crops([crops[2]], 512, 1, "repeat")[0][0])  # another seed
    padded = torch.zeros(3, 1300, 3)
    valid = torch.zeros(3, 1300, dtype=torch.bool)
    for i, crop in enumerate(crops):
        padded[i, : len(crop)], valid[i, : len(crop)] = torch.from_numpy(crop), True
    seeds = torch.tensor([crop_seed(c, 0) for c in crops])
    fed, fed_mask = _resample(padded, valid, 512, "repeat", None, seeds)
    assert np.array_equal(fed.numpy(), points) and bool(fed_mask.all())


def test_a_zero_padded_batch_without_a_mask_is_refused_naming_the_crop():
    from greenhouse_vision.api import load
    from greenhouse_vision.preprocess import padding_problem

    rng = np.random.default_rng(1)
    direction = rng.normal(size=(600, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    cap = direction[direction[:, 2] < 0][:200] * 0.03 + [0, 0, 0.8]  # the camera-facing half of a 3 cm fruit
    batch = np.zeros((2, 200, 3))
    batch[0] = cap
    batch[1, :160] = cap[:160]  # padded with 40 rows of zeros, as collate_crops does
    assert padding_problem(batch[:1], "x") is None
    assert "crop 1" in padding_problem(batch, "x") and "40 rows of exact zeros" in padding_problem(batch, "x")
    with pytest.raises(ValueError, match="crop 1 of the .B, N, 3. batch has 40 rows of exact zeros"):
        load("ransac").predict(batch)
    (alone,) = load("ransac").predict([batch[1, :160]])  # its own points: fine
    assert alone.found
