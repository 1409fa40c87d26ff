"""Where the networks run (rvc.perception.device): the CPU, or a CUDA GPU when there is one.
The GPU tests run only where PyTorch sees a GPU; on the CPU the same code paths are the ones every
other test and campaign uses."""

import json

import numpy as np
import pytest
import torch

from rvc.perception import device as dev
from rvc.perception.device import resolve_device
from rvc.perception.tip_net import TipNet
from rvc.perception.weights import load_weights, save_weights
from rvc.types import Frame

GPU = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU visible to PyTorch")


def test_auto_is_the_gpu_when_there_is_one_and_the_cpu_otherwise(monkeypatch):
    monkeypatch.setattr(dev.torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") == resolve_device(None)
    monkeypatch.setattr(dev.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(dev.torch.cuda, "device_count", lambda: 1)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device(" CUDA:0 ") == torch.device("cuda:0")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


def test_a_gpu_that_is_not_there_and_unknown_names_are_clear_errors(monkeypatch):
    monkeypatch.setattr(dev.torch.cuda, "is_available", lambda: False)
    with pytest.raises(RuntimeError, match="sees no CUDA GPU.*--device cpu"):
        resolve_device("cuda")
    monkeypatch.setattr(dev.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(dev.torch.cuda, "device_count", lambda: 1)
    with pytest.raises(RuntimeError, match="only 1 CUDA GPU"):
        resolve_device("cuda:3")
    for bad in ("tpu", "gpu", "cuda:x", ""):
        with pytest.raises(ValueError, match="unknown device"):
            resolve_device(bad)


def test_a_campaign_process_limits_both_thread_pools():
    import cv2

    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        dev.limit_threads(1)
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (1, 1)
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


def test_the_int8_tip_network_is_refused_off_the_cpu(tmp_path, monkeypatch):
    from rvc.perception import tip_detector

    weights = tmp_path / "tip.pt"
    save_weights(TipNet(), weights)
    monkeypatch.setattr(tip_detector, "resolve_device", lambda name: torch.device("cuda"))
    with pytest.raises(ValueError, match="int8 tip network runs on the CPU only"):
        tip_detector.TipDetector(weights, int8=True, device="cuda")


def test_the_command_line_refuses_a_bad_device_before_anything_runs(tmp_path, capsys):
    from rvc.cli import main

    out = tmp_path / "campaign"
    assert main(["trials", "--eyes", "1", "--per-eye", "1", "--device", "tpu", "--out", str(out)]) == 2
    assert "unknown device 'tpu'" in capsys.readouterr().err
    assert not out.exists()


def _frame(seed: int = 0) -> Frame:
    rng = np.random.default_rng(seed)
    return Frame(image=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), t=0.0)


@GPU
def test_the_tip_detector_on_the_gpu_finds_what_it_finds_on_the_cpu(tmp_path):
    from rvc.perception.tip_detector import TipDetector

    weights = tmp_path / "tip.pt"
    save_weights(TipNet(), weights)
    f = _frame()
    cpu, gpu = TipDetector(weights, device="cpu", bf16=False, int8=False), TipDetector(weights, device="cuda")
    assert gpu.device.type == "cuda" and gpu.precision == "float32"
    for run in (lambda d: d.acquire(f), lambda d: d.track(f, (320.0, 240.0))):
        a, b = run(cpu), run(gpu)
        assert np.hypot(a.u - b.u, a.v - b.v) < 0.5 and abs(a.confidence - b.confidence) < 0.02


@GPU
def test_the_puncture_detector_on_the_gpu_steps_as_on_the_cpu(tmp_path):
    from rvc.perception.puncture_detector import PunctureDetector
    from rvc.perception.puncture_net import PunctureNet

    weights = tmp_path / "puncture.pt"
    save_weights(PunctureNet(), weights)
    cpu, gpu = PunctureDetector(weights, device="cpu", bf16=False), PunctureDetector(weights, device="cuda")
    for k in range(3):
        f = Frame(image=_frame(k).image, t=k / 7.0)
        a, b = cpu.update(f, (320.0, 240.0)), gpu.update(f, (320.0, 240.0))
        assert a.stepped and b.stepped and abs(a.probability - b.probability) < 1e-3


@GPU
def test_tip_training_on_the_gpu_writes_cpu_weights(tmp_path):
    import cv2

    from rvc.perception.tip_train import train_tip

    data = tmp_path / "tips"
    data.mkdir()
    rows = []
    for k in range(4):
        cv2.imwrite(str(data / f"{k}.png"), _frame(k).image)
        rows.append(json.dumps({"file": f"{k}.png", "u": 320.0, "v": 240.0}))
    (data / "labels.jsonl").write_text("\n".join(rows))
    facts = train_tip(data, tmp_path / "tip.pt", steps=2, batch=2, device="cuda", log=lambda m: None)
    assert facts["device"].startswith("cuda")
    state = torch.load(tmp_path / "tip.pt", weights_only=True)
    assert all(v.device.type == "cpu" for v in state.values())
    load_weights(TipNet(), tmp_path / "tip.pt")


def test_the_perception_benchmark_names_the_device_it_timed(capsys):
    from rvc.cli import _bench_perception

    frames = [(_frame(k).image, (320.0, 240.0)) for k in range(3)]
    out = _bench_perception(frames, threads=1, device="cpu")
    assert out["device"] == "cpu" and out["frames"] == 3 and out["tip_ms"] > 0 and out["frame_ms"] > out["tip_ms"]
    assert "networks on cpu" in capsys.readouterr().out
