"""End to end in a real headless Chromium (Debian's, driven by Playwright): the three clicks
on the default scenario, then the procedure alone until the hold.

Needs ``apt-get install -y chromium`` and ``pip install playwright`` (never
``playwright install``).  The console runs in this process so the test can read
the controller's world (ground truth) and the browser's camera.  Screenshots go
to ``out/console_e2e/``.  ``RVC_E2E_ORACLE=1`` swaps the perception for the
simulator's oracles, to develop the console apart from the networks.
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
FEED_MSG_BYTES = 20_000  # websocket messages this large are feed JPEGs
SHOTS = Path("out/console_e2e")
LARGEST_CANVAS = """() => { const r = [...document.querySelectorAll('canvas')].map(c => c.getBoundingClientRect())
  .sort((a, b) => b.width * b.height - a.width * a.height)[0]; return {x: r.x, y: r.y, width: r.width, height: r.height}; }"""

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not Path(CHROMIUM).exists() and shutil.which("chromium") is None,
                                                    reason="Debian chromium missing: apt-get install -y chromium")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _detectors():
    if os.environ.get("RVC_E2E_ORACLE") == "1":
        from rvc.sim.oracles import OracleContactDetector, OraclePunctureDetector, OracleTipDetector

        return lambda w: (OracleTipDetector(w), OracleContactDetector(w), OraclePunctureDetector(w))
    from rvc.trials.campaign import real_detectors

    return real_detectors


@pytest.fixture
def console():
    from app.server import serve
    from rvc.config import load_scenario

    c = serve(load_scenario(None), port=_free_port(), detectors=_detectors())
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


def test_three_clicks_to_hold_in_chromium(console):
    from playwright.sync_api import sync_playwright

    from app.geometry import scene_to_screen
    from app.server import FEED, RCM_LIMIT_UM
    from rvc.trials.campaign import simulated_click

    SHOTS.mkdir(parents=True, exist_ok=True)
    ctrl = console.controller
    feed_times: list[float] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.on("websocket", lambda ws: ws.on("framereceived", lambda payload: feed_times.append(time.perf_counter())
                                               if len(payload) > FEED_MSG_BYTES else None))
        page.goto(console.url)
        client = _wait(page, lambda: next(iter(console.server.get_clients().values()), None), 60, "the browser")
        _wait(page, lambda: _text(page, "#rvc-state") == "idle", 120, "the readouts")
        _wait(page, lambda: len(feed_times) > 10, 120, "the feed")
        page.wait_for_timeout(2000)  # let the camera state settle

        # Click 1: a vein point near the needle, from the world's truth, clicked where the browser shows it.
        _, goal = ctrl.call(lambda lp: simulated_click(ctrl.world, np.random.default_rng(5)))
        cam = client.camera
        sx, sy = scene_to_screen(FEED.pixel_to_scene(*goal), cam.position, cam.wxyz, cam.fov, cam.aspect)
        canvas = page.evaluate(LARGEST_CANVAS)
        t_click = time.perf_counter()
        page.mouse.click(canvas["x"] + sx * canvas["width"], canvas["y"] + sy * canvas["height"])
        _wait(page, lambda: _text(page, "#rvc-goal") != "-", 10, "the goal readout", step_ms=5)
        click_ms = (time.perf_counter() - t_click) * 1e3
        set_goal = ctrl.snapshot().goal_px
        assert set_goal is not None and np.hypot(*(np.asarray(set_goal) - goal)) < 2.5, (set_goal, goal)
        page.screenshot(path=str(SHOTS / "1_goal.png"), timeout=120_000)

        # Click 2 and 3.
        page.get_by_role("button", name="Set RCM").click()
        _wait(page, lambda: ctrl.snapshot().rcm_m is not None, 30, "the RCM point")
        start = page.get_by_role("button", name="Start")
        _wait(page, start.is_enabled, 30, "Start to be enabled")
        start.click()
        _wait(page, lambda: ctrl.snapshot().elapsed_s is not None, 30, "the procedure to start")
        n0, t0 = len(feed_times), time.perf_counter()
        sim0 = ctrl.snapshot().sim_t
        page.wait_for_timeout(3000)
        page.screenshot(path=str(SHOTS / "2_running.png"), timeout=120_000)

        done = ("hold", "aborted", "estopped")
        state = _wait(page, lambda: (_text(page, "#rvc-state") in done) and _text(page, "#rvc-state"),
                      HOLD_TIMEOUT_S, "the hold", step_ms=500)
        wall = time.perf_counter() - t0
        fps = (len(feed_times) - n0) / wall
        snap = ctrl.snapshot()
        page.screenshot(path=str(SHOTS / "3_hold.png"), timeout=120_000)
        rcm_readout = _text(page, "#rvc-rcm-max")
        browser.close()

    rtf = (snap.sim_t - sim0) / wall
    print(f"\nfeed received by Chromium: {fps:.1f} frames/s while the procedure ran "
          f"(sim {rtf:.2f}x real time, camera {1 / ctrl.world.frame_period:.0f} Hz); "
          f"click to goal readout {click_ms:.0f} ms; procedure {snap.elapsed_s:.1f} s sim in {wall:.0f} s wall; "
          f"RCM max {snap.rcm_max_um:.1f} um")
    assert state == "hold", f"the procedure ended in {state}: {snap.message}"
    assert ctrl.world.truth().phase == "lumen"
    assert float(rcm_readout) < RCM_LIMIT_UM
    assert snap.rcm_max_um < RCM_LIMIT_UM
