"""The hard fitter in worker processes (`FitterPool`): the same fits as in-process, in the same order."""

import numpy as np
import pytest

from greenhouse_vision.models.fitter import FitterPool, RansacFitter


def _crops(count=5, seed=0):
    rng = np.random.default_rng(seed)
    crops = []
    for i in range(count):
        direction = rng.normal(size=(400 + 50 * i, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        cap = direction[direction[:, 2] < 0.2] * rng.uniform(0.025, 0.04) + [0, 0, rng.uniform(0.5, 1.2)]
        crops.append(cap + rng.normal(0, 0.0008, cap.shape))
    return crops


def test_a_pool_fits_exactly_what_the_fitter_fits_in_process():
    crops = _crops()
    expected = RansacFitter(fruit="tomato").fit_many(crops, seed=3)
    with FitterPool({"fruit": "tomato"}, workers=2) as pool:
        fits = pool.fit_many(crops, seed=3)
        again = pool.fit_many(crops[::-1], seed=3)  # the pool's second frame, in another order
    assert [f.volume for f in fits] == [f.volume for f in expected]
    assert all(np.array_equal(f.inliers, e.inliers) and f.status == e.status for f, e in zip(fits, expected))
    assert [f.volume for f in again] == [f.volume for f in expected[::-1]]
    assert "workers=2" in repr(pool)


def test_pool_arguments_and_the_api():
    with pytest.raises(ValueError, match="workers must be ≥ 1"):
        FitterPool(workers=0)
    from greenhouse_vision.api import load

    crops = _crops(3, seed=1)
    pooled = load("ransac", workers=2).predict(crops)
    assert [r.volume_cm3 for r in pooled] == [r.volume_cm3 for r in load("ransac").predict(crops)]
    with pytest.raises(ValueError, match="workers applies to the hard fitter"):
        load("llsq", workers=2)
    with pytest.raises(ValueError, match="workers must be ≥ 1"):  # not silently one process
        load("ransac", workers=0)


def test_a_script_without_a_main_guard_is_told_what_to_do(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text("from greenhouse_vision.models.fitter import FitterPool\nFitterPool(workers=1)\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "if __name__ == '__main__':" in run.stderr
