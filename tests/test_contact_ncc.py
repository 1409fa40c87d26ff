"""NCC contact detector (paper: contact detection): no contact -> no drop; deflection -> drop."""

import cv2
import numpy as np
import pytest

from rvc.perception.contact import NccContactDetector


def _needle_image(tip=(320.0, 240.0), bend=0.0, noise_seed=0, shift=(0.0, 0.0)):
    """A grey background with a tapered bright needle ending at ``tip``; ``bend`` curls its last 40 px."""
    rng = np.random.default_rng(noise_seed)
    img = np.full((480, 640, 3), 120, np.uint8)
    tx, ty = tip[0] + shift[0], tip[1] + shift[1]
    s = np.linspace(0, 200, 120)
    xs = tx - s * np.cos(np.deg2rad(20))
    ys = ty - s * np.sin(np.deg2rad(20)) + bend * np.clip(1 - s / 40, 0, 1) ** 2 * 40
    for x, y, r in zip(xs, ys, 1 + s / 40):
        cv2.circle(img, (int(round(x * 16)), int(round(y * 16))), int(r * 16), (230, 230, 235), -1, cv2.LINE_AA, shift=4)
    img = img.astype(np.int16) + rng.normal(0, 2.0, img.shape).astype(np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_no_contact_no_drop_even_when_the_needle_moves():
    det = NccContactDetector()
    det.start(_needle_image(), (320, 240))
    for k in range(1, 10):
        r = det.update(_needle_image(noise_seed=k, shift=(0.7 * k, -0.4 * k)), (320 + 0.7 * k, 240 - 0.4 * k))
        assert not r.contact and r.drop < 0.1
        assert abs(r.match_px[0] - (320 + 0.7 * k)) < 3


def test_deflection_drops_the_score_past_gamma():
    det = NccContactDetector(gamma=0.18)
    det.start(_needle_image(), (320, 240))
    drops = [det.update(_needle_image(bend=b, noise_seed=5), (320, 240)).drop for b in (0.0, 0.1, 0.25, 0.5)]
    assert drops == sorted(drops)
    assert drops[0] < 0.1 and drops[-1] >= 0.18
    assert det.update(_needle_image(bend=1.0, noise_seed=6), (320, 240)).contact


def test_bad_use_is_a_clear_error():
    with pytest.raises(ValueError, match="gamma"):
        NccContactDetector(gamma=1.5)
    det = NccContactDetector()
    with pytest.raises(RuntimeError, match="before start"):
        det.update(_needle_image(), (320, 240))
    with pytest.raises(ValueError, match="no texture"):
        det.start(np.full((480, 640, 3), 100, np.uint8), (320, 240))
    with pytest.raises(ValueError, match="finite"):
        det.start(_needle_image(), (float("nan"), 240))
    # a tip at the image border still gives a window inside the image
    det.start(_needle_image(tip=(630, 470)), (630, 470))
    assert det.update(_needle_image(tip=(630, 470)), (630, 470)).roi[2] == 640
