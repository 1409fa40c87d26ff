"""Ground truth must never reach the controller (DESIGN.md): nothing on the
controller side imports the simulator, and a Frame carries only image and time."""

import ast
import dataclasses
from pathlib import Path

import rvc
from rvc.types import Frame, JointState

ROOT = Path(rvc.__file__).parent
CONTROLLER_SIDE = ["control", "perception", "procedure", "types.py", "interfaces.py"]


def sim_imports(source: str) -> list[str]:
    """Import statements in ``source`` that reach rvc.sim (absolute or relative)."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            bad += [a.name for a in node.names if a.name == "rvc.sim" or a.name.startswith("rvc.sim.")]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            absolute = node.level == 0 and (mod == "rvc.sim" or mod.startswith("rvc.sim.") or
                                             (mod == "rvc" and any(a.name == "sim" for a in node.names)))
            relative = node.level > 0 and (mod.split(".")[0] == "sim" or (not mod and any(a.name == "sim" for a in node.names)))
            if absolute or relative:
                bad.append("." * node.level + mod)
    return bad


def controller_files():
    for name in CONTROLLER_SIDE:
        p = ROOT / name
        if p.is_dir():
            yield from sorted(p.rglob("*.py"))
        elif p.is_file():
            yield p


def test_checker_catches_every_import_form():
    for src in ["import rvc.sim", "import rvc.sim.world as w", "from rvc.sim import world",
                "from rvc.sim.world import SimWorld", "from rvc import sim", "from ..sim import eye", "from .. import sim"]:
        assert sim_imports(src), src
    assert not sim_imports("import rvc.simple\nfrom rvc.types import Frame\nfrom . import simulate")


def test_controller_side_never_imports_the_simulator():
    files = list(controller_files())
    assert files, "no controller-side modules found"
    leaks = {str(f.relative_to(ROOT)): sim_imports(f.read_text()) for f in files}
    assert not any(leaks.values()), {k: v for k, v in leaks.items() if v}


def test_frame_carries_only_image_and_time():
    assert [f.name for f in dataclasses.fields(Frame)] == ["image", "t"]
    assert [f.name for f in dataclasses.fields(JointState)] == ["q", "t"]
