"""End to end in a real headless Chromium (Debian's, driven by Playwright): the three clicks
on the default scenario, then the procedure alone until the hold.

Needs ``apt-get install -y chromium`` and ``pip install playwright`` (never
``playwright install``).  The console runs in this process so the test can read
the controller's world (ground truth) and the browser's camera.  Screenshots go
to ``out/console_e2e/``.

The perception here is the simulator's ORACLE detectors: this test checks the
console (feed, clicks, controls, 3D view, readouts, operators) and the loop
behind it, not the networks, whose accuracy ``rvc eval`` measures.
``RVC_E2E_PERCEPTION=real`` runs it with the shipped networks instead.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-dev-shm-usage", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--no-first-run"]
HOLD_TIMEOUT_S = float(os.environ.get("RVC_E2E_TIMEOUT_S", "900"))  # the sim may run well below real time here
FEED_JPEG_BYTES = 20_000  # websocket messages and images this large are feed frames
# The feed frames the page itself takes in: viser's client turns each image it applies into an
# object URL to load, and applies only the newest of those that arrived within one animation
# frame (session 42: 9-11 of the 18-22 a second that reached the browser's websocket).
FEED_COUNTER = f"""(() => {{ window.rvcFeedFrames = 0; const make = URL.createObjectURL;
  URL.createObjectURL = function (obj) {{
    if (obj instanceof Blob && obj.type === 'image/jpeg' && obj.size > {FEED_JPEG_BYTES}) window.rvcFeedFrames++;
    return make.call(URL, obj); }}; }})()"""
SHOTS = Path("out/console_e2e")
RAF_FPS = """() => new Promise(done => { let n = 0; const t0 = performance.now(); const f = () => { n++;
  if (performance.now() - t0 < 2000) requestAnimationFrame(f); else done(n * 1000 / (performance.now() - t0)); };
  requestAnimationFrame(f); })"""  # the page's animation frames per second (the canvas redraws at most this often)
CLICK_WATCH = """() => { const w = window.rvcClickWatch = {};
  document.addEventListener('pointerdown', e => { w.down = e.timeStamp; }, {capture: true, once: true});
  const obs = new MutationObserver(() => { const g = document.querySelector('#rvc-goal');
    if (w.down !== undefined && g && g.textContent.trim() !== '-') { w.shown = performance.now(); obs.disconnect(); } });
  obs.observe(document.body, {subtree: true, childList: true, characterData: true}); }"""
# in the page: from the input event's own timestamp (so the time it queued behind rendering counts) to the
# DOM showing the goal, without the test's round trips to the browser
CLICK_SHOWN_MS = "() => window.rvcClickWatch.shown - window.rvcClickWatch.down"
LARGEST_CANVAS = """() => { const r = [...document.querySelectorAll('canvas')].map(c => c.getBoundingClientRect())
  .sort((a, b) => b.width * b.height - a.width * a.height)[0];
  return {x: r.x, y: r.y, width: r.width, height: r.height}; }"""  # the 3-D canvas (uPlot draws on small ones)

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not Path(CHROMIUM).exists() and shutil.which("chromium") is None,
                                                    reason="Debian chromium missing: apt-get install -y chromium")]


def _cpu_s() -> tuple[float, float]:
    """CPU seconds so far of this process (the console) and of the Chromium processes under it, from
    ``/proc`` (Linux; NaN elsewhere): the browser's share of the 2 cores explains the feed's rate."""
    if not Path("/proc/self/stat").exists():
        return float("nan"), float("nan")
    tick = os.sysconf("SC_CLK_TCK")
    try:
        procs = {}
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                text = stat.read_text()
            except OSError:  # exited meanwhile
                continue
            fields = text[text.rindex(")") + 2:].split()
            procs[int(stat.parent.name)] = (text[text.index("(") + 1:text.rindex(")")], int(fields[1]),
                                            (int(fields[11]) + int(fields[12])) / tick)
    except OSError:
        return float("nan"), float("nan")

    def under_us(pid: int) -> bool:
        while pid > 1 and pid in procs:
            if pid == os.getpid():
                return True
            pid = procs[pid][1]
        return False

    browser = sum(cpu for pid, (comm, _, cpu) in procs.items() if comm.startswith("chrom") and under_us(pid))
    return time.process_time(), browser


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _detectors():
    if os.environ.get("RVC_E2E_PERCEPTION") == "real":
        from rvc.trials.campaign import real_detectors

        return real_detectors
    from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector

    return lambda w: (OracleTipDetector(w), OracleContactDetector(w), OraclePunctureDetector(w))


@pytest.fixture
def console(tmp_path):
    from app.server import serve
    from rvc.config import load_scenario

    c = serve(load_scenario(None), port=_free_port(), detectors=_detectors(), record_dir=tmp_path / "recordings")
    yield c
    c.close()


def _wait(page, cond, timeout_s: float, what: str, step_ms: int = 100):
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        value = cond()
        if value:
            return value
        page.wait_for_timeout(step_ms)  # not time.sleep: websocket events must be delivered
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def _text(page, selector: str) -> str:
    loc = page.locator(selector)
    return loc.first.inner_text() if loc.count() else ""


@pytest.fixture
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


def _open(browser, console, feed_times: list | None = None):
    """A new tab on the console, once its readouts and feed are live; and its viser client.
    ``feed_times``: filled with the arrival time of each feed frame at the browser's websocket."""
    known = set(console.server.get_clients())
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.add_init_script(FEED_COUNTER)
    if feed_times is not None:
        page.on("websocket", lambda ws: ws.on("framereceived", lambda payload: feed_times.append(time.perf_counter())
                                               if len(payload) > FEED_JPEG_BYTES else None))
    page.goto(console.url)
    client = _wait(page, lambda: next((c for k, c in console.server.get_clients().items() if k not in known), None),
                   60, "the browser to connect")
    _wait(page, lambda: _text(page, "#rvc-state") != "", 120, "the readouts")
    page.wait_for_timeout(2000)  # let the camera state settle
    return page, client


def _click_pixel(page, client, pixel) -> float:
    """Click where this browser shows image pixel ``pixel`` of the feed; returns perf_counter() at the press."""
    from app.geometry import scene_to_screen
    from app.server import FEED

    cam = client.camera
    sx, sy = scene_to_screen(FEED.pixel_to_scene(*pixel), cam.position, cam.wxyz, cam.fov, cam.aspect)
    canvas = page.evaluate(LARGEST_CANVAS)
    x, y = canvas["x"] + sx * canvas["width"], canvas["y"] + sy * canvas["height"]
    page.mouse.move(x, y)  # as a hand does: onto the vein, then the press (the page's hover outline is drawn first)
    page.wait_for_timeout(300)
    pressed = time.perf_counter()
    page.mouse.click(x, y)
    return pressed


def _goal(console):
    from rvc.trials.campaign import simulated_click

    ctrl = console.controller
    return ctrl.call(lambda lp: simulated_click(ctrl.world, np.random.default_rng(5)))[1]


def _start(page, ctrl, press: str = "click") -> None:
    """Clicks 2 and 3: Set RCM, then Start once it is enabled (``press``: click, or dispatch a DOM click)."""
    page.get_by_role("button", name="Set RCM").click() if press == "click" else _press(page, "Set RCM")
    _wait(page, lambda: ctrl.snapshot().rcm_m is not None, 30, "the RCM point")
    start = page.get_by_role("button", name="Start")
    _wait(page, start.is_enabled, 30, "Start to be enabled")
    start.click() if press == "click" else _press(page, "Start")
    _wait(page, lambda: ctrl.snapshot().elapsed_s is not None, 30, "the procedure to start")


def test_three_clicks_to_hold_in_chromium(console, browser):
    from app.server import RCM_LIMIT_UM

    SHOTS.mkdir(parents=True, exist_ok=True)
    ctrl = console.controller
    feed_times: list[float] = []
    page, client = _open(browser, console, feed_times)
    _wait(page, lambda: len(feed_times) > 10, 120, "the feed")

    # Click 1: a vein point near the needle, from the world's truth, clicked where the browser shows it.
    goal = _goal(console)
    page.evaluate(CLICK_WATCH)
    t_click = _click_pixel(page, client, goal)
    _wait(page, lambda: _text(page, "#rvc-goal") != "-", 10, "the goal readout", step_ms=5)
    click_ms = (time.perf_counter() - t_click) * 1e3
    click_in_ms = (console.click_at - t_click) * 1e3
    _wait(page, lambda: page.evaluate("() => window.rvcClickWatch.shown !== undefined"), 10, "the page's click watch")
    click_page_ms = page.evaluate(CLICK_SHOWN_MS)
    set_goal = ctrl.snapshot().goal_px
    assert set_goal is not None and np.hypot(*(np.asarray(set_goal) - goal)) < 2.5, (set_goal, goal)
    page.screenshot(path=str(SHOTS / "1_goal.png"), timeout=120_000)

    # Click 2 and 3.
    _start(page, ctrl)
    n0, shown0, t0 = len(feed_times), page.evaluate("() => window.rvcFeedFrames"), time.perf_counter()
    sim0 = ctrl.snapshot().sim_t
    cpu0 = _cpu_s()
    page.wait_for_timeout(3000)
    page.screenshot(path=str(SHOTS / "2_running.png"), timeout=120_000)
    raf_fps = page.evaluate(RAF_FPS)

    done = ("hold", "aborted", "estopped")
    state = _wait(page, lambda: (_text(page, "#rvc-state") in done) and _text(page, "#rvc-state"),
                  HOLD_TIMEOUT_S, "the hold", step_ms=500)
    wall = time.perf_counter() - t0
    fps = (len(feed_times) - n0) / wall
    shown_fps = (page.evaluate("() => window.rvcFeedFrames") - shown0) / wall
    cores = [(b - a) / wall for a, b in zip(cpu0, _cpu_s())]
    snap = ctrl.snapshot()
    page.screenshot(path=str(SHOTS / "3_hold.png"), timeout=120_000)
    rcm_readout = _text(page, "#rvc-rcm-max")

    rtf = (snap.sim_t - sim0) / wall
    print(f"\nfeed received by Chromium: {fps:.1f} frames/s while the procedure ran, {shown_fps:.1f} taken in by "
          f"the page, page at {raf_fps:.1f} animation frames/s "
          f"(sim {rtf:.2f}x real time, camera {1 / ctrl.world.frame_period:.0f} Hz); "
          f"click to goal readout {click_page_ms:.0f} ms in the page (the test's view, with its round trips to the "
          f"browser: {click_ms:.0f} ms; browser to server {click_in_ms:.0f} ms, server {console.click_ms:.0f} ms); "
          f"procedure {snap.sim_t - sim0:.1f} s sim in {wall:.0f} s wall; RCM max {snap.rcm_max_um or float('nan'):.1f} um; "
          f"cores: this process (console and test) {cores[0]:.2f}, Chromium {cores[1]:.2f} of {os.cpu_count()}")
    assert state == "hold", f"the procedure ended in {state}: {snap.message}"
    assert ctrl.world.truth().phase == "lumen"
    assert float(rcm_readout) < RCM_LIMIT_UM
    assert snap.rcm_max_um < RCM_LIMIT_UM
    # the page names the folder the procedure is being recorded in; it holds the feed up to the hold
    from rvc.procedure.recording import read_recording

    shown = _text(page, "#rvc-recording")
    assert shown.endswith("(recording)"), shown
    rec = read_recording(shown.rsplit(" (", 1)[0])
    assert "hold" in [e[1] for e in rec.events] and len(rec.frames) == len(rec.rows) > 30


def test_one_operator_controls_and_leaving_stops_safely(console, browser):
    from rvc.procedure.navigation import ACTIVE, Phase

    ctrl = console.controller
    a, client_a = _open(browser, console)
    b, _ = _open(browser, console)
    assert a.get_by_text("You have control.").is_visible()
    assert b.get_by_text("View only.").is_visible()
    assert not b.get_by_role("button", name="Set RCM").is_enabled()

    _press(b, "Take control")  # control moves to B, then back to A
    _wait(a, lambda: a.get_by_text("View only.").is_visible(), 60, "A to become view-only")
    _press(a, "Take control")
    _wait(a, lambda: a.get_by_text("You have control.").is_visible(), 60, "A to take control back")

    a.bring_to_front()
    _click_pixel(a, client_a, _goal(console))
    _wait(a, lambda: ctrl.snapshot().goal_px is not None, 10, "the goal")
    _start(a, ctrl, press="dispatch")
    b.close()  # a watcher leaving changes nothing
    a.wait_for_timeout(1500)
    assert ctrl.snapshot().phase in ACTIVE

    a.close()  # the operator leaving stops the procedure: the robot holds
    s = _wait_state(ctrl, lambda s: s.phase is Phase.ABORTED, 30)
    assert "stopped by the operator" in s.message
    s = _wait_state(ctrl, lambda n: n.sim_t > s.sim_t + 0.6, 30)  # the joints settle (servo lag)
    _wait_state(ctrl, lambda n: n.sim_t > s.sim_t + 0.3, 30)
    assert np.abs(ctrl.world.robot.q_true - s.q).max() < 1e-7


def _press(page, name: str, timeout_s: float = 120, exact: bool = False) -> None:
    """Press a button by dispatching a DOM click once it is in the page.  Two live tabs starve this CPU:
    the page can take tens of seconds to render a panel change, and Playwright's actionability checks
    (stable for two animation frames) can wait for ages, so neither is left to Playwright's 30 s default."""
    button = page.get_by_role("button", name=name, exact=exact)
    _wait(page, lambda: button.count() > 0, timeout_s, f"the {name!r} button", step_ms=250)
    button.dispatch_event("click", timeout=timeout_s * 1e3)


def _wait_state(ctrl, cond, timeout_s: float):
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        s = ctrl.wait_snapshot(ctrl.snapshot().seq, timeout=0.5)
        if cond(s):
            return s
    raise AssertionError(f"timed out: phase {ctrl.snapshot().phase}, {ctrl.snapshot().message}")


def test_estop_in_the_browser_zeroes_the_command_at_once(console, browser):
    """Issue 7: the E-stop from the UI; its latency from the click to zero commanded velocity is
    printed (and written to out/console_e2e/estop_latency.json), bounded loosely here."""
    import json

    from rvc.procedure.navigation import Phase

    ctrl = console.controller
    robot = ctrl.world.robot
    stopped_at: list[float] = []
    stop = robot.stop
    robot.stop = lambda: (stopped_at.append(time.time() * 1e3), stop())[1]  # epoch ms, the browser's clock too
    page, client = _open(browser, console)
    _click_pixel(page, client, _goal(console))
    _wait(page, lambda: ctrl.snapshot().goal_px is not None, 10, "the goal")
    _start(page, ctrl)
    _wait_state(ctrl, lambda s: s.phase is Phase.ALIGN and np.any(robot.last_sent), 60)
    button = page.get_by_role("button", name="E-STOP")
    button.evaluate("b => b.addEventListener('click', () => { window.rvcEstopAt = performance.timeOrigin + "
                    "performance.now(); }, {capture: true})")  # when the click reaches the page, not Playwright's wait
    n0 = len(stopped_at)
    button.click()
    _wait(page, lambda: len(stopped_at) > n0, 10, "the robot to stop", step_ms=2)
    latency_ms = stopped_at[n0] - page.evaluate("() => window.rvcEstopAt")
    assert not np.any(robot.last_sent)  # zero velocity commanded
    s = _wait_state(ctrl, lambda s: s.phase is Phase.ESTOPPED, 30)
    assert s.message == "E-stop"
    s = _wait_state(ctrl, lambda n: n.sim_t > s.sim_t + 0.6, 30)  # the joints settle (servo lag)
    _wait_state(ctrl, lambda n: n.sim_t > s.sim_t + 0.3, 30)
    assert np.abs(robot.q_true - s.q).max() < 1e-7  # nothing moves after the E-stop
    SHOTS.mkdir(parents=True, exist_ok=True)
    (SHOTS / "estop_latency.json").write_text(json.dumps({"click_to_zero_command_ms": latency_ms}))
    print(f"\nE-stop: browser click to zero commanded velocity {latency_ms:.0f} ms")
    assert latency_ms < 2000


def test_escape_and_space_are_keyboard_estops(console, browser):
    """Issue 7: Escape and Space (outside text fields) take the E-STOP button's path to the robot."""
    from rvc.procedure.navigation import Phase

    ctrl = console.controller
    robot = ctrl.world.robot
    page, client = _open(browser, console)
    hint = page.get_by_text("E-STOP: Esc or Space")
    _wait(page, hint.is_visible, 10, "the keyboard E-stop hint")
    for key in ("Escape", "Space"):
        _click_pixel(page, client, _goal(console))
        _wait(page, lambda: ctrl.snapshot().goal_px is not None, 10, "the goal")
        _start(page, ctrl)
        _wait_state(ctrl, lambda s: s.phase is Phase.ALIGN and np.any(robot.last_sent), 60)
        page.evaluate("() => document.activeElement && document.activeElement.blur()")  # no text field focused
        page.keyboard.press(key)
        s = _wait_state(ctrl, lambda s: s.phase is Phase.ESTOPPED, 30)
        assert s.message == "E-stop" and not np.any(robot.last_sent), key
        page.get_by_role("button", name="Reset").click()
        _wait_state(ctrl, lambda s: s.phase is Phase.IDLE, 30)


def test_test_mode_new_eye_and_a_manual_jog_in_chromium(console, browser):
    """Issue 5 part 7: in the Test mode folder, a new eye of a picked shipped scenario replaces the
    simulated one (the readout names it), and a jog button moves the tip one step up."""
    ctrl = console.controller
    page, _ = _open(browser, console)
    page.get_by_text("Test mode (simulated SHER)").click()
    seed0 = ctrl.world.scenario.seed
    _press(page, "New eye")
    _wait(page, lambda: ctrl.world.scenario.seed != seed0, 60, "the new eye")
    _wait(page, lambda: "default, seed" in page.locator("body").inner_text(), 30, "the eye readout")
    z0 = ctrl.world.kin.tip_pose(ctrl.world.robot.q_true).translation[2]
    _press(page, "Up", exact=True)
    _wait(page, lambda: ctrl.world.kin.tip_pose(ctrl.world.robot.q_true).translation[2] - z0 > 95e-6, 30,
          "the jog up (100 um)")
    page.wait_for_timeout(1500)
    assert ctrl.world.kin.tip_pose(ctrl.world.robot.q_true).translation[2] - z0 == pytest.approx(100e-6, abs=6e-6)
    assert ctrl.snapshot().phase.value == "idle" and ctrl.loop.plan is None
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "4_test_mode.png"), timeout=120_000)
