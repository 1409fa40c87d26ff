"""Tip training pieces: augmentation keeps the label on the tip; safe weight loading; the detector's modes."""

import numpy as np
import pytest
import torch

from rvc.perception.tip_detector import TipDetector
from rvc.perception.tip_net import TipNet
from rvc.perception.tip_train import CROP, augment, load_tip_set
from rvc.perception.weights import SHARED_NETWORKS, WeightsError, load_weights, save_weights, shared_network
from rvc.types import Frame


def test_augmented_label_follows_the_marked_pixel():
    rng = np.random.default_rng(0)
    for _ in range(20):
        img = np.full((480, 640, 3), 90, np.uint8)
        uv = np.array([rng.integers(20, 620), rng.integers(20, 460)], np.float32)
        img[int(uv[1]) - 1:int(uv[1]) + 2, int(uv[0]) - 1:int(uv[0]) + 2] = 255  # a 3x3 mark centred on uv
        out, target = augment(img, uv, rng)
        assert out.shape == (CROP, CROP, 3)
        g = out.max(-1).astype(float) - 120
        ys, xs = np.nonzero(g > 0)
        w = g[ys, xs]
        centroid = np.array([(xs * w).sum(), (ys * w).sum()]) / w.sum()
        assert np.hypot(*(centroid - target)) < 1.0


def test_tip_sets_load_together_in_order_and_a_folder_without_labels_is_named(tmp_path):
    import json

    import cv2

    for name, value in (("a", 40), ("b", 200)):
        (tmp_path / name).mkdir()
        cv2.imwrite(str(tmp_path / name / "img_00000.png"), np.full((8, 8, 3), value, np.uint8))
        (tmp_path / name / "labels.jsonl").write_text(json.dumps({"file": "img_00000.png", "u": value, "v": 1}) + "\n")
    images, labels = load_tip_set(tmp_path / "a", tmp_path / "b")
    assert [int(i[0, 0, 0]) for i in images] == [40, 200] and labels.tolist() == [[40, 1], [200, 1]]
    with pytest.raises(ValueError, match="missing: no labels.jsonl"):
        load_tip_set(tmp_path / "a", tmp_path / "missing")


def test_weights_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(0)
    net = TipNet()
    path = tmp_path / "tip.pt"
    save_weights(net, path)
    other = load_weights(TipNet(), path)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(net.eval()(x), other(x), atol=5e-2)
    with pytest.raises(WeightsError, match="not found"):
        load_weights(TipNet(), tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"this is not a weights file")
    with pytest.raises(WeightsError, match="corrupt"):
        load_weights(TipNet(), bad)
    torch.save({"w": torch.zeros(3)}, bad)
    with pytest.raises(WeightsError, match="does not fit"):
        load_weights(TipNet(), bad)


def test_detectors_share_a_network_until_its_file_changes(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tip.pt"
    save_weights(TipNet(), path)
    a, b = TipDetector(path, roi_px=64), TipDetector(path, roi_px=64)
    assert a.free_net is b.free_net  # built once per process
    assert TipDetector(path, roi_px=96).free_net is not a.free_net  # other options: its own
    save_weights(TipNet(), path)  # retrained: loaded again
    c = TipDetector(path, roi_px=64)
    assert c.free_net is not a.free_net
    with torch.no_grad():
        x = torch.rand(1, 3, 64, 64)
        assert not torch.allclose(c.free_net(x), a.free_net(x))
    with pytest.raises(WeightsError, match="not found"):  # a missing file is still said to be missing
        TipDetector(tmp_path / "missing.pt", int8=False)
    built = []
    for k in range(SHARED_NETWORKS + 1):
        shared_network([path], ("test", k), lambda: built.append(1) or TipNet())
    shared_network([path], ("test", 0), lambda: built.append(1) or TipNet())  # the oldest was let go
    assert len(built) == SHARED_NETWORKS + 2


def test_pickled_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"x": Evil()}, evil)
    with pytest.raises(WeightsError, match="corrupt") as refused:
        load_weights(TipNet(), evil)
    assert "\n" not in str(refused.value) and "weights_only` set to `False" not in str(refused.value)


def test_detector_tracks_and_reacquires(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tip.pt"
    save_weights(TipNet(), path)
    det = TipDetector(path, roi_px=64, reacquire_below=2.0)  # nothing is ever confident: always re-acquire
    img = np.zeros((480, 640, 3), np.uint8)
    est = det.detect(Frame(img, 1.5))
    assert 0 <= est.u < 640 and 0 <= est.v < 480 and est.t == 1.5
    tr = det.track(Frame(img, 2.0), (630.0, 5.0))  # a crop at the corner stays inside the image
    assert 640 - 64 <= tr.u < 640 and 0 <= tr.v < 64
    with pytest.raises(ValueError, match="480x640x3"):
        det.detect(Frame(np.zeros((10, 10, 3), np.uint8), 0.0))
    with pytest.raises(ValueError, match="multiple of 32"):
        TipDetector(path, roi_px=100)
