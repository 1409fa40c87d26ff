"""Saving and safely loading network weights (``torch.load(weights_only=True)``:
no pickled code runs).  A missing or corrupt file is a :class:`WeightsError`
that names the file and what is wrong with it."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path

import torch
from torch import nn

SHARED_NETWORKS = 8  # loaded inference networks kept per process (:func:`shared_network`)
_shared: OrderedDict[tuple, nn.Module] = OrderedDict()
_shared_lock = threading.Lock()


class WeightsError(RuntimeError):
    pass


def save_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    """A dict of tensors, written atomically (a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(tensors, tmp)
    tmp.replace(path)


def save_weights(net: nn.Module, path: Path) -> None:
    """State dict in half precision (the card records the format), on the CPU whatever device trained it."""
    save_tensors({k: (v.half() if v.is_floating_point() else v).cpu() for k, v in net.state_dict().items()}, path)


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """The dict of tensors in ``path``, loaded without running any pickled code."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path} (train it with `rvc train`)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a damaged file
        # torch's message runs to many lines and suggests weights_only=False, which would run pickled code:
        # only what was wrong (the line after its "WeightsUnpickler error:", else its first)
        text = str(e)
        what = text.split("WeightsUnpickler error:", 1)[1] if "WeightsUnpickler error:" in text else text
        what = next((line.strip() for line in what.splitlines() if line.strip()), "")
        raise WeightsError(f"weights file {path} is corrupt or not a weights file ({type(e).__name__}"
                           f"{': ' + what[:200] if what else ''})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"weights file {path} does not hold a state dict of tensors")
    return state


def load_weights(net: nn.Module, path: Path) -> nn.Module:
    """Load ``path`` into ``net`` (same architecture) and put it in eval mode."""
    state = load_tensors(path)
    ref = net.state_dict()
    missing, unexpected = sorted(set(ref) - set(state)), sorted(set(state) - set(ref))
    if missing or unexpected:
        raise WeightsError(f"weights file {path} does not fit {type(net).__name__}: "
                           f"missing {missing[:3]}, unexpected {unexpected[:3]}")
    for k, v in state.items():
        if v.shape != ref[k].shape:
            raise WeightsError(f"weights file {path}: tensor {k} has the wrong shape")
    net.load_state_dict({k: v.to(ref[k].dtype) for k, v in state.items()})
    return net.eval()


def shared_network(files: Sequence[Path], options: Hashable, build: Callable[[], nn.Module]) -> nn.Module:
    """The inference network ``build()`` makes from ``files`` with ``options``, built once per process
    and shared by every detector that asks for the same (the networks only run in inference mode and
    hold no state between calls).  A file rewritten since (retrained, recalibrated) is built again; a
    missing one goes to ``build``, which says so.  A campaign process built the tip networks afresh for
    each eye, 1.3-1.7 s each time (session 31)."""
    try:
        key = (tuple((str(Path(f).resolve()), (st := Path(f).stat()).st_ino, st.st_size, st.st_mtime_ns) for f in files),
               options)
    except OSError:
        return build()
    with _shared_lock:
        if key in _shared:
            _shared.move_to_end(key)
            return _shared[key]
        net = _shared[key] = build()
        while len(_shared) > SHARED_NETWORKS:
            _shared.popitem(last=False)
        return net
