"""The hold's focus watch (rvc.perception.focus_watch): global blur fires it, local changes do not."""

import cv2
import numpy as np
import pytest

from rvc.perception.focus_watch import FocusWatch, tile_sharpness


def _retina(seed=0, noise=2.0, blur=0.0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(np.random.default_rng(99).uniform(60, 200, (480, 640)).astype(np.float32), (0, 0), 1.2)
    if blur > 0:
        base = cv2.GaussianBlur(base, (0, 0), blur)
    img = np.clip(base + rng.normal(0, noise, base.shape), 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def test_tile_sharpness_is_one_value_per_tile_and_drops_with_blur():
    s, b = tile_sharpness(_retina()), tile_sharpness(_retina(blur=1.0))
    assert s.shape == (48,) and np.all(b < s)


def test_a_still_retina_never_fires_and_a_defocused_one_does():
    w = FocusWatch()
    readings = [w.update(_retina(seed=i)) for i in range(60)]
    assert readings[0].change is None and readings[5].change is not None
    assert not any(r.fired for r in readings) and max(abs(r.change) for r in readings[5:]) < 0.05
    blurred = [w.update(_retina(seed=100 + i, blur=0.8)) for i in range(3)]
    assert [r.fired for r in blurred] == [False, False, True] and blurred[-1].change < -0.12


def test_glare_or_debris_over_a_few_tiles_does_not_fire():
    w = FocusWatch()
    for i in range(5):
        w.update(_retina(seed=i))
    for i in range(20):
        img = _retina(seed=10 + i)
        cv2.circle(img, (320, 240), 30, (255, 255, 255), -1)  # glare
        cv2.circle(img, (100, 100), 30, (0, 0, 0), -1)  # debris
        assert not w.update(img).fired


def test_reset_rebuilds_the_reference_and_bad_parameters_are_refused():
    w = FocusWatch()
    for i in range(8):
        w.update(_retina(seed=i))
    w.reset()
    assert w.update(_retina(blur=1.0)).change is None
    for bad in ({"threshold": 0.0}, {"threshold": 1.5}, {"consecutive": 0}, {"reference_frames": 0}):
        with pytest.raises(ValueError, match="focus-watch"):
            FocusWatch(**bad)
