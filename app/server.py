"""The viser console: live feed, the three clicks, 3-D bench view, readouts and plots.

One :class:`Console` serves any number of browsers.  One of them holds control
at a time (the others watch and may take control; with ``--allow-remote`` an
operator passcode is needed); Stop and E-stop work for everyone in every state.
A watcher closing its tab changes nothing; the controlling operator
disconnecting stops an active procedure (the robot holds) with a message.
"""

from __future__ import annotations

import errno
import html
import io
import ipaddress
import secrets
import socket
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser
import viser.transforms as vtf

from app.controller import Controller, Snapshot
from app.geometry import MM, ImagePlane, ray_to_pixel, retina_patch_mesh, tilted_rotation, unlit_glb
from app.overlay import draw_overlay
from rvc.config import load_scenario, shipped_scenarios
from rvc.perception.goal_check import goal_warnings
from rvc.procedure.navigation import ACTIVE, Phase
from rvc.robot.kinematics import urdf_xml
from rvc.trials.campaign import real_detectors

RCM_LIMIT_UM = 22.0  # paper: largest RCM error over the trials
ELEVATION = np.deg2rad(35.0)  # the default view looks down at the bench this much
FEED = ImagePlane(center=np.array([-7.5, 0.0, -1.0]), rotation=tilted_rotation(ELEVATION),
                  render_size=(6.4, 4.8), pixels=(640, 480))
LOOK_AT = np.array([-3.9, 0.0, -0.8])
FOV = np.deg2rad(40.0)
VIEWS = {"Both": (LOOK_AT, 20.0), "Feed": (FEED.center, 9.5), "3D": (None, 12.0)}  # target (None: the eye), distance
PATCH_MM = 2.5  # half side of the retina patch shown in 3-D
READOUT_S, PLOT_S, SCENE_S = 0.1, 0.5, 0.1
PLOT_WINDOW_S = 90.0
JPEG_QUALITY = 80
PANEL_PX = 380


class ConsoleError(RuntimeError):
    """The console cannot be served as asked (port taken, remote host without the flag)."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_port_free(host: str, port: int) -> None:
    """ConsoleError if ``host:port`` cannot be bound (viser would silently move to another port)."""
    if not 1 <= port <= 65535:
        raise ConsoleError(f"port {port} is not in 1..65535")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            why = "is already in use" if e.errno == errno.EADDRINUSE else f"cannot be bound ({e.strerror})"
            raise ConsoleError(f"{host}:{port} {why}: stop the other server or pass --port") from e


def check_host(host: str, allow_remote: bool) -> None:
    if not is_loopback(host) and not allow_remote:
        raise ConsoleError(f"--host {host} is reachable from other machines: the robot could be driven from the "
                           "network. Pass --allow-remote as well (an operator passcode is then needed to take "
                           "control)")


def scaled_urdf(xml: str, s: float) -> str:
    """The URDF with every length times ``s`` (viser 1.1.1's ``ViserUrdf(scale=...)`` leaves visual
    origins unscaled, so the robot is scaled here; prismatic joint values must then be scaled too)."""
    root = ET.fromstring(xml)

    def scale(el, attr):
        if el.get(attr) is not None:
            el.set(attr, " ".join(repr(float(x) * s) for x in el.get(attr).split()))

    for el in root.iter("origin"):
        scale(el, "xyz")
    for el in root.iter("box"):
        scale(el, "size")
    for el in root.iter():
        if el.tag in ("cylinder", "sphere"):
            scale(el, "radius")
            scale(el, "length")
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if joint.get("type") == "prismatic" and limit is not None:
            for attr in ("lower", "upper", "velocity"):
                scale(limit, attr)
    return ET.tostring(root, encoding="unicode")


@dataclass
class Panel:
    """One browser's controls and readouts."""

    client: viser.ClientHandle
    role: viser.GuiMarkdownHandle
    passcode: viser.GuiTextHandle | None
    take: viser.GuiButtonHandle
    buttons: dict[str, viser.GuiButtonHandle]
    readout: viser.GuiHtmlHandle
    plots: dict[str, viser.GuiUplotHandle]
    scenario: viser.GuiDropdownHandle | None = None  # test mode: which shipped scenario a new eye is drawn from
    jog_step: viser.GuiSliderHandle | None = None  # um
    jog_gain: viser.GuiSliderHandle | None = None


class Console:
    """The viser server around a running :class:`Controller`."""

    def __init__(self, controller: Controller, host: str = "127.0.0.1", port: int = 8080,
                 passcode: str | None = None, feed_fps: float = 30.0):
        check_port_free(host, port)
        self.controller = controller
        self.passcode = passcode
        self.server = viser.ViserServer(host=host, port=port, label="RVC console", verbose=False)
        if self.server.get_port() != port:  # taken between the check and viser's bind
            self.server.stop()
            raise ConsoleError(f"{host}:{port} was taken while starting: try again or pass --port")
        self.host, self.port = host, port
        self._lock = threading.RLock()
        self._panels: dict[int, Panel] = {}
        self._owner: int | None = None
        self._history: deque = deque()
        self._seen_events = 0
        self._closed = threading.Event()
        self.feed_frames = 0  # JPEG frames pushed (for tests and the readout)
        self._feed_period = 1.0 / feed_fps
        self._feed_due = 0.0
        self.click_ms: float | None = None  # server time from a goal click to the refreshed readouts
        self.click_at: float | None = None  # perf_counter() when the last goal click arrived
        try:
            self._build_scene()
        except BaseException:
            self.server.stop()
            raise
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._publisher = threading.Thread(target=self._publish, name="rvc-console-publish", daemon=True)
        self._publisher.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def close(self) -> None:
        """Stop publishing, the server and the controller (the robot stops)."""
        self._closed.set()
        self._publisher.join(timeout=2.0)
        self.server.stop()
        self.controller.close()

    # ---------------------------------------------------------------- scene
    def _build_scene(self) -> None:
        import yourdfpy
        from viser.extras import ViserUrdf

        sc, world = self.server.scene, self.controller.world
        sc.configure_default_lights(cast_shadow=False)
        sc.configure_environment_map(hdri=None)
        snap = self.controller.snapshot()
        image = snap.image if snap.image is not None else np.zeros((480, 640, 3), np.uint8)
        self.feed = sc.add_image("/feed", image, *FEED.render_size, format="jpeg", jpeg_quality=JPEG_QUALITY,
                                 cast_shadow=False, receive_shadow=False,
                                 wxyz=vtf.SO3.from_matrix(FEED.rotation).wxyz, position=FEED.center)
        self.feed.on_click(self._on_feed_click)
        self._add_eye(world)
        urdf = yourdfpy.URDF.load(io.StringIO(scaled_urdf(urdf_xml(), MM)))
        self.robot = ViserUrdf(self.server, urdf, root_node_name="/robot", mesh_color_override=(0.75, 0.78, 0.82))
        self._q_scale = np.where(world.kin.prismatic, MM, 1.0)
        self.robot.update_cfg(snap.q * self._q_scale)
        self.needle = sc.add_spline_catmull_rom("/needle", snap.needle * MM, color=(0.85, 0.95, 1.0),
                                                 thickness=4.0, thickness_units="screen")
        self.tip = sc.add_icosphere("/tip", radius=0.03, color=(0.2, 1.0, 0.3), position=snap.needle[0] * MM)
        self.rcm = sc.add_icosphere("/rcm", radius=0.3, color=(1.0, 0.6, 0.0), visible=False)
        self.axis = sc.add_line_segments("/rcm_axis", np.zeros((1, 2, 3)), colors=(1.0, 0.6, 0.0), thickness=2.0,
                                         thickness_units="screen",
                                         visible=False)
        self.plan = sc.add_point_cloud("/plan", np.zeros((1, 3)), colors=(1.0, 0.0, 1.0), point_size=0.025,
                                       visible=False)
        self.trail = sc.add_spline_catmull_rom("/trail", np.zeros((2, 3)), color=(0.2, 1.0, 0.3), thickness=2.0,
                                               thickness_units="screen",
                                               visible=False)
        cam = self.server.initial_camera
        cam.fov = FOV
        cam.look_at = LOOK_AT
        cam.position = LOOK_AT - VIEWS["Both"][1] * FEED.rotation[:, 2]

    def _add_eye(self, world) -> None:
        """The retina cup under the microscope, painted with the retina the microscope images (unlit:
        the lit mesh halved a software-rendered page's frame rate)."""
        mesh = retina_patch_mesh(world.eye, world.renderer.tex, PATCH_MM * 1e-3)
        self.server.scene.add_glb("/eye/retina", unlit_glb(mesh), cast_shadow=False, receive_shadow=False)

    def _update_scene(self, s: Snapshot) -> None:
        self.robot.update_cfg(s.q * self._q_scale)
        self.needle.points = s.needle * MM
        self.tip.position = s.needle[0] * MM
        self.rcm.visible = self.axis.visible = s.rcm_m is not None
        if s.rcm_m is not None:
            self.rcm.position = s.rcm_m * MM
            down = s.rcm_m + np.array([0.0, 0.022])[:, None] * s.tool_axis
            self.axis.points = (down * MM)[None]
        self.plan.visible = s.plan_p is not None
        if s.plan_p is not None:
            self.plan.points = s.plan_p * MM
        self.trail.visible = len(s.trail) >= 2
        if len(s.trail) >= 2:
            self.trail.points = s.trail[:: max(1, len(s.trail) // 500)] * MM

    # -------------------------------------------------------------- clients
    def _on_connect(self, client: viser.ClientHandle) -> None:
        gui = client.gui
        gui.configure_theme(dark_mode=True)
        gui.main_panel.dock_right()
        gui.main_panel.set_width(PANEL_PX)
        role = gui.add_markdown("")
        passcode = gui.add_text("Passcode", "") if self.passcode else None
        take = gui.add_button("Take control", icon=viser.Icon.HAND_STOP)
        with gui.add_folder("Procedure"):
            buttons = {
                "set_rcm": gui.add_button("Set RCM", hint="virtual RCM 2 cm up the tool axis from the tip"),
                "start": gui.add_button("Start", color="green", hint="enabled once the goal and the RCM are set"),
                "stop": gui.add_button("Stop", color="orange", hint="stop the procedure: the robot holds"),
                "estop": gui.add_button("E-STOP", color="red", hint="zero velocity at once; Reset to continue"),
                "retract": gui.add_button("Retract", hint="withdraw along the needle axis (after a hold)"),
                "reset": gui.add_button("Reset", hint="clear an abort or an E-stop"),
            }
        readout = gui.add_html("")
        gui.add_html(ESTOP_KEY_HTML)
        with gui.add_folder("Plots"):
            plots = {key: self._add_plot(gui, key) for key in PLOTS}
        with gui.add_folder("Test mode (simulated SHER)", expand_by_default=False):
            scenario = gui.add_dropdown("Scenario", shipped_scenarios(), initial_value="default",
                                        hint="shipped scenarios (rvc/scenarios); a new eye is drawn from it")
            new_eye = gui.add_button("New eye", hint="a fresh simulated eye (new seed), outside a procedure")
            gui.add_markdown("**Manual jog** (robot-assisted, outside a procedure): each press moves the tip one "
                             "step, pivoting about the RCM point.")
            jog_step = gui.add_slider("Jog step (um)", 10, 500, 10, 100)
            jog_gain = gui.add_slider("Jog gain", 0.1, 1.0, 0.05, 0.5, hint="pedal gain: of 0.5 mm/s")
            jog_xy = gui.add_button_group("Jog", ["X-", "X+", "Y-", "Y+"])
            jog_z = gui.add_button_group("Jog Z", ["Up", "Down", "Needle in", "Needle out"])
        with gui.add_folder("View", expand_by_default=False):
            for name in ("Both", "Feed", "3D"):
                gui.add_button(name).on_click(lambda e, n=name: self._set_view(e.client, n))
        panel = Panel(client, role, passcode, take, buttons, readout, plots, scenario, jog_step, jog_gain)
        new_eye.on_click(lambda e: self._new_eye(e.client))
        for group in (jog_xy, jog_z):
            group.on_click(lambda e: self._jog(e.client, e.target.value))
        take.on_click(lambda e: self._take_control(e.client))
        actions = {"set_rcm": self._set_rcm, "start": lambda c: self._request(c, "start"),
                   "stop": lambda c: self._request(c, "stop", needs_control=False), "estop": self._estop,
                   "retract": lambda c: self._request(c, "retract"), "reset": lambda c: self._request(c, "reset")}
        for key, fn in actions.items():
            buttons[key].on_click(lambda e, fn=fn: fn(e.client))
        with self._lock:
            self._panels[client.client_id] = panel
            if self._owner is None and self.passcode is None:
                self._owner = client.client_id
        self._refresh(panel, self.controller.snapshot())

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._panels.pop(client.client_id, None)
            was_owner = self._owner == client.client_id
            if was_owner:
                self._owner = None
        if not was_owner:
            return
        phase = self.controller.snapshot().phase
        if phase in ACTIVE:
            self.controller.request("stop")
            self._notify_all("Operator disconnected", "The controlling browser left: the procedure was stopped and "
                             "the robot holds. Take control to continue.", "red")
        else:
            self._notify_all("Operator disconnected", "Nobody holds control now.", "yellow")

    def _take_control(self, client: viser.ClientHandle) -> None:
        with self._lock:
            panel = self._panels.get(client.client_id)
            given = "" if panel is None or panel.passcode is None else panel.passcode.value
            if self.passcode is not None and not secrets.compare_digest(given.encode(), self.passcode.encode()):
                client.add_notification("Wrong passcode", "Enter the operator passcode printed by `rvc console`.",
                                        color="red", auto_close_seconds=5.0)
                return
            previous, self._owner = self._owner, client.client_id
            other = self._panels.get(previous) if previous != client.client_id else None
        if other is not None:
            other.client.add_notification("Control taken", "Another browser took control: you are view-only now.",
                                          color="yellow", auto_close_seconds=8.0)
        self._refresh_all()

    def _has_control(self, client: viser.ClientHandle) -> bool:
        with self._lock:
            ok = self._owner == client.client_id
        if not ok:
            client.add_notification("View only", "Press 'Take control' first.", color="yellow", auto_close_seconds=4.0)
        return ok

    def _set_view(self, client: viser.ClientHandle, name: str) -> None:
        """Point this browser's camera at the feed, the 3-D bench or both (same viewing direction)."""
        target, dist = VIEWS[name]
        if target is None:
            target = np.array([*self.controller.world.eye.center_xy * MM, -0.8])
        with client.atomic():
            client.camera.fov = FOV
            client.camera.look_at = target
            client.camera.position = target - dist * FEED.rotation[:, 2]

    # ------------------------------------------------------------- actions
    def _run(self, client: viser.ClientHandle, title: str, fn) -> bool:
        """Run an operator action; any refusal becomes a notification and moves nothing."""
        try:
            fn()
            return True
        except (ValueError, RuntimeError) as e:
            client.add_notification(title, str(e) or type(e).__name__, color="red", auto_close_seconds=6.0)
            return False

    def _on_feed_click(self, event) -> None:
        t0 = self.click_at = time.perf_counter()
        client = event.client
        if not self._has_control(client):
            return

        def set_goal():
            u, v = ray_to_pixel(FEED, np.array(event.ray_origin), np.array(event.ray_direction))
            snap = self.controller.snapshot()
            rec = snap.record
            tip = None if rec is None or rec["tip_confidence"] < self.controller.min_tip_confidence else rec["tip_px"]
            warnings = [] if snap.image is None else goal_warnings(snap.image, (u, v), tip)
            if warnings:  # off a vessel or near the edge: asked, never used on its own
                self._confirm_goal(client, u, v, warnings)
                return
            self.controller.set_goal(u, v)

        if self._run(client, "Goal not set", set_goal):
            self._refresh_all()
            self.click_ms = (time.perf_counter() - t0) * 1e3

    def _confirm_goal(self, client: viser.ClientHandle, u: float, v: float, warnings: list[str]) -> None:
        """Ask before using a doubtful goal; Cancel (or closing) leaves the goal as it was."""
        with client.gui.add_modal("Confirm the goal") as modal:
            client.gui.add_markdown(f"Goal ({u:.0f}, {v:.0f}) px: " + "; ".join(warnings) + ".")
            use = client.gui.add_button("Use this goal", color="yellow")
            cancel = client.gui.add_button("Cancel")

        def confirmed(_):
            modal.close()
            if self._has_control(client) and self._run(client, "Goal not set", lambda: self.controller.set_goal(u, v)):
                self._refresh_all()

        use.on_click(confirmed)
        cancel.on_click(lambda _: modal.close())

    def _set_rcm(self, client) -> None:
        if self._has_control(client) and self._run(client, "RCM not set", self.controller.set_rcm):
            self._refresh_all()

    def _request(self, client, name: str, needs_control: bool = True) -> None:
        if (not needs_control or self._has_control(client)) and self._run(
                client, f"{name.capitalize()} refused", lambda: self.controller.request(name)):
            self._refresh_all()

    def _new_eye(self, client) -> None:
        """Test mode: a fresh eye (random seed) of the shipped scenario picked in this browser."""
        with self._lock:
            panel = self._panels.get(client.client_id)
        if panel is None or not self._has_control(client):
            return
        name = panel.scenario.value
        if name not in shipped_scenarios():  # only the listed names, never a path from the browser
            client.add_notification("New eye refused", f"unknown scenario {name!r}", color="red", auto_close_seconds=6.0)
            return
        seed = secrets.randbelow(2**31 - 2) + 1
        if self._run(client, "New eye refused",
                     lambda: self.controller.new_eye(load_scenario(name).with_seed(seed), f"{name}, seed {seed}")):
            self._add_eye(self.controller.world)
            self._notify_all("New eye", f"Scenario {name}, seed {seed}: set the goal and the RCM point.", "blue")
            self._refresh_all()

    def _jog(self, client, direction: str) -> None:
        with self._lock:
            panel = self._panels.get(client.client_id)
        if panel is not None and self._has_control(client):
            self._run(client, "Jog refused", lambda: self.controller.jog(direction, panel.jog_step.value * 1e-6,
                                                                         panel.jog_gain.value))

    def _estop(self, client) -> None:
        self.controller.estop()
        self._notify_all("E-STOP", "Robot stopped. Press Reset to continue.", "red")

    def _notify_all(self, title: str, body: str, color: str) -> None:
        with self._lock:
            clients = [p.client for p in self._panels.values()]
        for c in clients:
            c.add_notification(title, body, color=color, auto_close_seconds=8.0)

    # ------------------------------------------------------------ publishing
    def _publish(self) -> None:
        """Feed at every new frame; readouts, scene and plots at their own rates."""
        seq, due = -1, {"readout": 0.0, "plot": 0.0, "scene": 0.0}
        while not self._closed.is_set():
            s = self.controller.wait_snapshot(seq, timeout=0.2)
            if s.seq == seq:
                continue
            seq = s.seq
            try:
                self._publish_one(s, due)
            except RuntimeError as e:  # viser 1.1.1 races when messages are queued from two threads at once
                print(f"rvc console: publishing skipped one frame: {e}", flush=True)

    def _publish_one(self, s: Snapshot, due: dict) -> None:
        if s.record is not None:
            self._history.append(s.record)
            while self._history and s.record["t"] - self._history[0]["t"] > PLOT_WINDOW_S:
                self._history.popleft()
        now = time.perf_counter()
        if s.image is not None and now >= self._feed_due - 0.25 * self._feed_period:  # a little jitter is fine
            self._feed_due = max(self._feed_due + self._feed_period, now - self._feed_period)
            min_conf = self.controller.min_tip_confidence
            self.feed.image = draw_overlay(s.image, s.record, s.plan_p, min_conf, _status_line(s))
            self.feed_frames += 1
        self._announce(s)
        for key, period, fn in (("scene", SCENE_S, lambda: self._update_scene(s)), ("plot", PLOT_S, self._update_plots),
                                ("readout", READOUT_S, lambda: self._refresh_all(s))):
            if now >= due[key]:
                fn()
                due[key] = now + period

    def _announce(self, s: Snapshot) -> None:
        for t, event, message in s.events[self._seen_events:]:
            if event in NOTIFY:
                title, color = NOTIFY[event]
                self._notify_all(title, message or f"at t = {t:.2f} s", color)
        self._seen_events = len(s.events)

    def _refresh_all(self, s: Snapshot | None = None) -> None:
        s = s or self.controller.snapshot()
        with self._lock:
            panels = list(self._panels.values())
        for p in panels:
            self._refresh(p, s)

    def _refresh(self, p: Panel, s: Snapshot) -> None:
        with self._lock:
            owner = self._owner == p.client.client_id
            nobody = self._owner is None
        role = ("**You have control.** Click the vein in the microscope image to set the goal." if owner else
                "**View only.** " + ("Nobody has control: take it." if nobody else "Another browser has control."))
        if p.role.content != role:
            p.role.content = role
        if p.take.visible == owner:
            p.take.visible = not owner
        allowed = {"set_rcm": s.phase in (Phase.IDLE, Phase.READY), "start": s.phase is Phase.READY,
                   "retract": s.phase in (Phase.HOLD, Phase.ABORTED),
                   "reset": s.phase in (Phase.ABORTED, Phase.ESTOPPED), "stop": True, "estop": True}
        for key, button in p.buttons.items():
            disabled = not allowed[key] or (not owner and key not in ("stop", "estop"))
            if button.disabled != disabled:
                button.disabled = disabled
        html = readout_html(s, self.controller.gamma, self.feed_frames, self.click_ms, self.controller.puncture_stops)
        if p.readout.content != html:
            p.readout.content = html

    def _add_plot(self, gui, key: str):
        label, colour = PLOTS[key]
        return gui.add_uplot(data=(np.zeros(1), np.zeros(1)), series=({"label": "t (s)"},
                             {"label": label, "stroke": colour, "width": 2}), title=label, aspect=2.0,
                             scales={"x": {"time": False}})

    def _update_plots(self) -> None:
        rows = list(self._history)
        if len(rows) < 2:
            return
        t = np.array([r["t"] for r in rows])
        data = {key: (t, np.array([np.nan if r[key] is None else r[key] for r in rows], float)) for key in PLOTS}
        with self._lock:
            panels = list(self._panels.values())
        for p in panels:
            for key, handle in p.plots.items():
                handle.data = data[key]


PLOTS = {"pixel_error": ("pixel error (px)", "#4cc9f0"), "ncc_drop": ("NCC drop", "#ffd166"),
         "puncture_probability": ("puncture probability", "#ef476f"), "rcm_error_um": ("RCM error (um)", "#06d6a0")}
# The keyboard E-stop (issue 7): viser has no key events, but its HTML element runs an image's
# error handler, which binds Escape (anywhere) and Space (outside text fields) to a click on this
# browser's own E-STOP button, so the key takes the button's path to the robot.  Static text: nothing
# from any browser is put into it.
ESTOP_KEY_HTML = (
    '<small>E-STOP: Esc or Space</small><img src="data:," alt="" style="display:none" onerror="'
    "if(!window.rvcEstopKey){window.rvcEstopKey=1;document.addEventListener('keydown',function(e){"
    "var t=e.target&&e.target.tagName;"
    "if(e.key==='Escape'||(e.key===' '&&t!=='INPUT'&&t!=='TEXTAREA')){"
    "var b=Array.from(document.querySelectorAll('button')).find(function(x){return x.textContent.trim()==='E-STOP';});"
    "if(b){e.preventDefault();b.click();}}},true);}"
    '">'
)
NOTIFY = {"contact": ("Contact", "blue"), "puncture": ("Puncture", "violet"), "hold": ("Hold", "green"),
          "aborted": ("Aborted", "red"), "estop": ("E-STOP", "red"), "retracted": ("Retracted", "gray"),
          "withdrawn": ("Needle withdrawn", "orange"), "retry": ("Insertion retried", "orange"),
          "decoy": ("Tip look-alike left out", "yellow"), "graze": ("Tip lifted off the tissue", "orange"),
          "dead reckoning": ("Tip dead-reckoned beside a look-alike", "yellow")}


def _status_line(s: Snapshot) -> str:
    text = f"{s.phase.value.upper()}  t={s.sim_t:6.2f} s  {s.rtf:.2f}x real time"
    return f"{text}  {s.message}" if s.message else text


def _fmt(value, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def readout_html(s: Snapshot, gamma: float, frames: int, click_ms: float | None,
                 puncture_stops: bool | None = None) -> str:
    """The readout panel: state, RCM error large and coloured against its limit, servo, NCC, puncture
    (``puncture_stops`` False: the network only advises, said beside its probability)."""
    r = s.record or {}
    rcm = r.get("rcm_error_um")
    colour = "#888" if rcm is None else "#2ecc71" if rcm < 0.75 * RCM_LIMIT_UM else \
        "#f39c12" if rcm < RCM_LIMIT_UM else "#e74c3c"
    drop = r.get("ncc_drop")
    rows = [
        ("State", f"<b id='rvc-state'>{s.phase.value}</b>"),
        ("Eye", html.escape(s.eye) or "-"),
        ("Message", s.error or s.message or "-"),
        ("Goal", "<span id='rvc-goal'>" + ("-" if s.goal_px is None else
                                          f"({s.goal_px[0]:.1f}, {s.goal_px[1]:.1f}) px") + "</span>"),
        ("Pixel error", _fmt(r.get("pixel_error"), ".1f", " px")),
        ("Tip confidence", _fmt(r.get("tip_confidence"), ".2f")),
        ("NCC score", _fmt(r.get("ncc_score"), ".3f")),
        ("NCC drop / gamma", "-" if drop is None else f"{drop:.3f} / {gamma:.3f}"),
        ("Puncture prob." + (" (advisory)" if puncture_stops is False else ""),
         _fmt(r.get("puncture_probability"), ".2f")),
        ("Broyden updates", f"{r.get('broyden_updates', 0)} (last change {_fmt(s.jacobian_change, '.1%')})"),
        ("Elapsed", _fmt(s.elapsed_s, ".1f", " s")),
        ("Sim time", f"{s.sim_t:.1f} s at {s.rtf:.2f}x real time"),
        ("Feed frames", str(frames)),
        ("Last goal click", _fmt(click_ms, ".0f", " ms on the server")),
        ("Recording", f"<span id='rvc-recording'>{html.escape(s.recording or '-')}</span>"),
    ]
    table = "".join(f"<tr><td style='opacity:.7;padding-right:8px'>{k}</td><td>{v}</td></tr>" for k, v in rows)
    return (f"<div style='font-family:sans-serif;font-size:13px'>"
            f"<div style='font-size:12px;opacity:.7'>RCM error (limit {RCM_LIMIT_UM:.0f} um)</div>"
            f"<div id='rvc-rcm' style='font-size:34px;font-weight:700;color:{colour}'>{_fmt(rcm, '.1f', ' um')}</div>"
            f"<div style='font-size:12px'>max since Start <span id='rvc-rcm-max'>{_fmt(s.rcm_max_um, '.1f')}</span> um"
            f"</div><table style='margin-top:6px'>{table}</table></div>")


def serve(scenario, host: str = "127.0.0.1", port: int = 8080, allow_remote: bool = False,
          passcode: str | None = None, detectors=real_detectors, feed_fps: float = 30.0,
          replay: Path | None = None, record_dir: Path | None = None) -> Console:
    """Check the host policy and the port, start the controller (or the replay of a recorded
    trial) and the console, print the URL.  ``record_dir``: where each procedure is recorded."""
    if passcode is not None and not passcode.strip():
        raise ConsoleError("--passcode must not be empty")
    if not 1.0 <= feed_fps <= 120.0:
        raise ConsoleError(f"--feed-fps must be in 1..120, got {feed_fps:g}")
    check_host(host, allow_remote)
    check_port_free(host, port)
    if passcode is None and not is_loopback(host):
        passcode = secrets.token_urlsafe(6)
    if replay is not None:
        from app.replay import ReplayController

        controller = ReplayController(scenario, replay)
    else:
        controller = Controller(scenario, detectors, record_dir=record_dir)
    controller.start()
    try:
        console = Console(controller, host, port, passcode, feed_fps)
    except BaseException:
        controller.close()
        raise
    print(f"RVC console: {console.url}", flush=True)
    if record_dir is not None and replay is None:
        print(f"each procedure is recorded under {Path(record_dir).resolve()}", flush=True)
    if console.passcode:
        print(f"operator passcode: {console.passcode}", flush=True)
    return console
