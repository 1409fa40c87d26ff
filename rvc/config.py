"""Scenario configuration: typed, frozen dataclasses loaded from TOML.

A scenario file (see ``rvc/scenarios/default.toml``) sets the simulated world:
seed, eye anatomy and tissue mechanics, needle, microscope, robot, eye motion
and injected faults.  Every key has a type and an allowed range; unknown keys,
wrong types and out-of-range values raise :class:`ScenarioError` naming the
key and what is allowed.  Nothing in a scenario file is evaluated as code.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints


class ScenarioError(ValueError):
    """A scenario file or value is invalid; the message names the key."""


def _f(default, lo, hi, doc: str = ""):
    """A bounded scalar or [lo, hi] range field."""
    return field(default=default, metadata={"range": (lo, hi), "doc": doc})


def _choice(default: str, choices: tuple[str, ...], doc: str = ""):
    return field(default=default, metadata={"choices": choices, "doc": doc})


Range = tuple[float, float]


@dataclass(frozen=True)
class EyeConfig:
    """Open-sky pig eye cup (PHYSICS.md: vessel and retina facts)."""

    radius_mm: float = _f(12.0, 6.0, 20.0, "radius of the spherical retinal cup")
    vein_diameter_um: Range = _f((80.0, 120.0), 40.0, 250.0, "vein outer diameter range")
    artery_diameter_um: Range = _f((50.0, 80.0), 30.0, 200.0, "artery outer diameter range")
    n_veins: int = _f(3, 1, 8, "main veins crossing the field")
    n_arteries: int = _f(2, 0, 8, "main arteries crossing the field")
    branch_probability: float = _f(0.5, 0.0, 1.0, "chance that a main vessel branches")
    retina_thickness_um: float = _f(250.0, 100.0, 500.0, "retinal thickness")
    wall_thickness_um: Range = _f((10.0, 20.0), 2.0, 40.0, "vessel wall thickness")
    tenting_depth_um: Range = _f((20.0, 60.0), 5.0, 150.0, "wall tenting before it gives")
    release_jump_um: Range = _f((10.0, 30.0), 0.0, 60.0, "forward jump when the wall gives")
    puncture_release_s: Range = _f((0.02, 0.35), 0.0, 2.0, "duration of the pop: fast = dramatic, slow = subtle")
    far_wall_tenting_um: Range = _f((4.0, 12.0), 0.0, 60.0, "far-wall tenting before a double puncture")
    retina_puncture_um: float = _f(35.0, 5.0, 200.0, "axial push into retina or artery that cuts it")
    tissue_share: float = _f(0.35, 0.0, 1.0, "share of a press taken by the tissue (dimple); the rest bends the needle")


@dataclass(frozen=True)
class NeedleConfig:
    """Glass micropipette with a 45 degree elbow (paper, experimental setup)."""

    tip_diameter_um: float = _f(12.0, 10.0, 15.0, "outer diameter at the tip")
    taper_um_per_mm: float = _f(45.0, 5.0, 200.0, "outer-diameter growth per mm from the tip")
    max_deflection_um: float = _f(160.0, 20.0, 500.0, "tip deflection at which the glass tip breaks")
    lateral_skid: float = _f(0.6, 0.0, 2.0, "sideways slip of the pressed tip off a vessel's crown per um of bend")


@dataclass(frozen=True)
class MicroscopeConfig:
    """Top-down monocular microscope, 640 x 480 RGB at 30 Hz (paper; PHYSICS.md)."""

    px_per_mm: float = _f(136.33, 40.0, 400.0, "magnification")
    tilt_deg: float = _f(3.0, 0.0, 15.0, "optical axis vs robot Z, unknown to the controller")
    tilt_azimuth_deg: float = _f(35.0, -180.0, 180.0, "direction of the optical-axis tilt")
    rotation_deg: float = _f(0.0, -180.0, 180.0, "image axes vs robot XY, unknown to the controller")
    fps: float = _f(30.0, 5.0, 120.0, "frame rate")
    latency_ms: float = _f(25.0, 0.0, 200.0, "exposure-to-delivery latency")
    blur_um_per_px: float = _f(220.0, 10.0, 1000.0, "height off the focus plane per px of blur sigma")
    focus_offset_um: float = _f(0.0, -500.0, 500.0, "focus plane height above the retina at the centre")
    noise_sigma: float = _f(2.5, 0.0, 20.0, "sensor noise, grey levels")
    jpeg_quality: int = _f(85, 20, 100, "compression quality (100 = lossless-looking)")
    vignette: float = _f(0.55, 0.0, 0.95, "light-pipe vignetting strength")
    light_motion_um: float = _f(400.0, 0.0, 3000.0, "amplitude of the light-pipe spot wander")
    light_elevation_deg: float = _f(55.0, 20.0, 89.0, "light-pipe elevation: sets the shadow offset")
    light_azimuth_deg: float = _f(-120.0, -180.0, 180.0, "light-pipe azimuth in the robot XY plane")


@dataclass(frozen=True)
class RobotConfig:
    """Simulated SHER low level (paper, robot control)."""

    control_hz: float = _f(1000.0, 200.0, 5000.0, "low-level PID rate")
    latency_ms: float = _f(4.0, 0.0, 100.0, "command latency")
    encoder_um: float = _f(1.0, 0.05, 10.0, "linear encoder resolution")
    encoder_urad: float = _f(25.0, 1.0, 500.0, "angular encoder resolution")
    bandwidth_hz: float = _f(15.0, 1.0, 100.0, "closed-loop velocity bandwidth of the PID")


@dataclass(frozen=True)
class MotionConfig:
    """Eye motion from breathing (PHYSICS.md: assumption, 0.2-0.3 Hz)."""

    breathing_amplitude_um: float = _f(0.0, 0.0, 500.0, "peak amplitude, mostly vertical")
    breathing_hz: float = _f(0.2, 0.0, 2.0, "breathing frequency")


FAULT_KINDS = ("magnification_change", "microscope_bump", "camera_freeze", "dropped_frames", "latency_spike",
               "tip_occlusion", "glare", "encoder_glitch", "comm_loss", "breathing", "browser_disconnect")


@dataclass(frozen=True)
class FaultConfig:
    """One injected fault (``[[faults]]``); ``value`` is kind-specific:
    magnification_change -> new px/mm, microscope_bump -> image shift in px,
    dropped_frames -> fraction dropped, latency_spike -> extra frame latency in ms,
    tip_occlusion / glare -> radius in px of a dark (debris, blood) / saturated (light-pipe
    reflex) patch over the tip, encoder_glitch -> um added to the X encoder reading,
    breathing -> eye motion amplitude in um (at ``motion.breathing_hz``); camera_freeze,
    comm_loss (no commands reach the robot, no readings come back) and browser_disconnect
    (the controlling browser leaves; the console acts on it) -> unused."""

    kind: str = _choice("camera_freeze", FAULT_KINDS, "what goes wrong")
    at_s: float = _f(0.0, 0.0, 3600.0, "start time after the procedure clock starts")
    duration_s: float = _f(0.0, 0.0, 3600.0, "how long it lasts (0 = permanent for step faults)")
    value: float = _f(0.0, -1000.0, 1000.0, "kind-specific magnitude")


@dataclass(frozen=True)
class Scenario:
    seed: int = _f(1, 0, 2**31 - 1, "world seed: vessel layout, tissue, light")
    eye: EyeConfig = field(default_factory=EyeConfig)
    needle: NeedleConfig = field(default_factory=NeedleConfig)
    microscope: MicroscopeConfig = field(default_factory=MicroscopeConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    faults: tuple[FaultConfig, ...] = ()

    def with_seed(self, seed: int) -> "Scenario":
        return dataclasses.replace(self, seed=int(seed))


def _check_number(path: str, value: Any, typ: type, lo: float, hi: float) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{path}: expected a number in [{lo}, {hi}], got {value!r}")
    if typ is int and not isinstance(value, int):
        raise ScenarioError(f"{path}: expected an integer in [{lo}, {hi}], got {value!r}")
    if not math.isfinite(value) or not lo <= value <= hi:
        raise ScenarioError(f"{path}: {value!r} is out of range, allowed [{lo}, {hi}]")
    return typ(value)


def _build(cls, data: Any, path: str):
    if not isinstance(data, dict):
        raise ScenarioError(f"{path or 'scenario'}: expected a table, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        raise ScenarioError(
            f"unknown key '{where}{unknown[0]}'; allowed keys{' in [' + path + ']' if path else ''}: "
            + ", ".join(sorted(fields))
        )
    kwargs = {}
    for name, value in data.items():
        f, typ, key = fields[name], hints[name], f"{path}.{name}" if path else name
        if dataclasses.is_dataclass(typ):
            kwargs[name] = _build(typ, value, key)
        elif get_origin(typ) is tuple and get_args(typ)[-1] is Ellipsis:
            item = get_args(typ)[0]
            if not isinstance(value, list):
                raise ScenarioError(f"{key}: expected an array of tables, got {value!r}")
            kwargs[name] = tuple(_build(item, v, f"{key}[{i}]") for i, v in enumerate(value))
        elif "choices" in f.metadata:
            if value not in f.metadata["choices"]:
                raise ScenarioError(f"{key}: {value!r} is not one of {', '.join(f.metadata['choices'])}")
            kwargs[name] = value
        elif get_origin(typ) is tuple:
            lo, hi = f.metadata["range"]
            if not isinstance(value, list) or len(value) != 2:
                raise ScenarioError(f"{key}: expected [low, high] within [{lo}, {hi}], got {value!r}")
            a, b = (_check_number(key, v, float, lo, hi) for v in value)
            if a > b:
                raise ScenarioError(f"{key}: low {a} is above high {b}")
            kwargs[name] = (a, b)
        else:
            lo, hi = f.metadata["range"]
            kwargs[name] = _check_number(key, value, typ, lo, hi)
    return cls(**kwargs)


def scenario_from_dict(data: dict) -> Scenario:
    """Validate a parsed TOML table into a :class:`Scenario`."""
    return _build(Scenario, data, "")


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``rvc/scenarios`` (``default`` first)."""
    names = sorted(f.name[:-5] for f in resources.files("rvc.scenarios").iterdir() if f.name.endswith(".toml"))
    return sorted(names, key=lambda n: n != "default")


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and validate a scenario TOML file; ``None`` loads the shipped default, and the name of a
    shipped scenario (``shipped_scenarios()``, no such file here) loads that one."""
    if path is None or (not Path(path).exists() and str(path) in shipped_scenarios()):
        name = f"{path or 'default'}.toml"
        text = resources.files("rvc.scenarios").joinpath(name).read_text()
    else:
        p = Path(path)
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p} (shipped scenarios: {', '.join(shipped_scenarios())})")
        if p.stat().st_size > 1_000_000:
            raise ScenarioError(f"scenario file too large (over 1 MB): {p}")
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise ScenarioError(f"scenario file is not UTF-8 text: {p}") from e
        name = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{name}: not valid TOML: {e}") from e
    try:
        return scenario_from_dict(data)
    except ScenarioError as e:
        raise ScenarioError(f"{name}: {e}") from None
