"""The live viewer in a real browser: Playwright driving Debian's Chromium.

One live viewer (K = 64, H = 20, compiled once) runs on a free port for the whole
module; the checks look at both sides: viser's server-side scene (node handles) and
what the page got (its scene tree, read-outs, screenshots). Chromium is required,
never skipped: CI installs it (``.ci/run``). Replays and the HTML export are in
``test_viewer_browser_replay.py``.
"""

from __future__ import annotations

import io
import shutil
import time

import numpy as np
import pytest

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1280, "height": 800}
CANVAS = (0, 0, 860, 800)  # left of viser's control panel
K, H = 64, 20


def click(locator) -> None:
    """Clicks without Playwright's wait for a stable layout: software WebGL draws this
    scene at a few frames per second while the car drives, and that wait takes seconds."""
    locator.wait_for(state="visible")
    locator.click(force=True)


def choose(page, label: str, option: str) -> None:
    """Picks ``option`` in viser's (Mantine) dropdown ``label``."""
    click(page.get_by_role("combobox", name=label))
    click(page.get_by_role("option", name=option, exact=True))


def wait_until(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def pixels(page, clip=CANVAS) -> np.ndarray:
    from PIL import Image

    x, y, w, h = clip
    png = page.screenshot(clip={"x": x, "y": y, "width": w, "height": h})
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def assert_not_blank(image: np.ndarray) -> None:
    assert image.std() > 15, f"the picture is (nearly) blank: pixel std {image.std():.1f}"
    colours = np.unique(image.reshape(-1, 3) // 16, axis=0)
    assert len(colours) > 20, f"only {len(colours)} colours on screen"


def chassis_centroid(image: np.ndarray):
    """Centre of the pixels of the car's red chassis (rgba 0.8 0.2 0.1 in the MJCF), or None.

    Matched by chromaticity, so the test does not depend on the lighting. The failure
    set's red edge matches too: switch that layer off first.
    """
    rgb = image.astype(np.float64)
    total = rgb.sum(-1) + 1e-9
    r, g, b = (rgb[..., i] / total for i in range(3))
    mask = (rgb[..., 0] > 150) & (r > 0.62) & (g > 0.12) & (g < 0.26) & (b < 0.17)
    if mask.sum() < 15:
        return None
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


@pytest.fixture(scope="module")
def browser():
    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("Chromium is not installed: the viewer's browser tests need Debian's chromium "
                    "(apt-get install -y chromium; .ci/run does this)", pytrace=False)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def live_viewer():
    from sim.viewer import LiveOptions, LiveViewer, PlannerSettings, auto_threshold, load_live_setup

    setup = load_live_setup("rc_lab", log=lambda m: None)
    settings = PlannerSettings(samples=K, horizon=H, threshold=auto_threshold(setup))
    viewer = LiveViewer(setup, LiveOptions(settings=settings, port=0, verbose=False), log=lambda m: None).start()
    yield viewer
    viewer.stop()


def open_page(browser, url: str, ready: str):
    page = browser.new_page(viewport=VIEWPORT)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_selector(ready, timeout=30_000)
    toast = page.query_selector(".mantine-Notification-closeButton")
    if toast is not None:
        toast.click(force=True)
    page.errors = errors
    return page


@pytest.fixture(scope="module")
def live_page(browser, live_viewer):
    page = open_page(browser, live_viewer.url, "[data-dg=controller]")
    yield page
    page.close()


def scene_tree(page) -> str:
    """Text of the client's scene tree (viser's server-controls panel)."""
    click(page.locator("button:has(svg.tabler-icon-adjustments)"))
    page.wait_for_selector("text=Scene tree")
    return page.inner_text("body")


def close_scene_tree(page) -> None:
    click(page.locator("button:has(svg.tabler-icon-arrow-back)"))
    page.wait_for_selector("[data-dg=status]")


# -- live -----------------------------------------------------------------------------

def test_live_page_holds_track_car_and_rollouts(live_viewer, live_page):
    scene = live_viewer.server.scene
    for name in ("/track/surface", "/track/walls/left", "/car", "/car/chassis", "/plan/rollouts", "/plan/nominal",
                 "/path", "/brt/zero", "/brt/slice", "/failure/set"):
        assert scene.get_handle_by_name(name) is not None, f"server scene lacks {name}"
    rollouts = scene.get_handle_by_name("/plan/rollouts")
    wait_until(lambda: rollouts.points.shape[0] == K * H, 10, "all K rollouts drawn (K <= max_drawn)")
    assert scene.get_handle_by_name("/plan/nominal").points.shape == (H, 2, 3)

    tree = scene_tree(live_page)
    for name in ("/track", "/car", "/plan", "/brt", "/failure", "/path"):
        assert name in tree, f"the page's scene tree lacks {name}"
    click(live_page.get_by_text("/plan", exact=True))
    live_page.wait_for_selector("text=/rollouts")
    assert "/nominal" in live_page.inner_text("body")
    close_scene_tree(live_page)

    wait_until(lambda: "running" in live_page.inner_text("[data-dg=status]"), 10, "the status to say running")
    assert live_page.inner_text("[data-dg=controller]") == "DualGuard MPPI"
    assert_not_blank(pixels(live_page))
    # The rate spans the last RATE_WINDOW_S: on a loaded machine (the other test workers
    # compiling) two updates may take a while to fall inside it, so wait for them.
    wait_until(lambda: live_viewer.renderer.stats().updates_per_s > 0, 20,
               "the scene to keep updating with a browser connected")
    assert not live_page.errors


def overview(viewer, zoom: float = 1.4) -> None:
    """Moves every page's camera back from the initial view, so the whole track is left of the panel."""
    look_at = np.asarray(viewer.server.initial_camera.look_at)
    position = np.asarray(viewer.server.initial_camera.position)
    for client in viewer.server.get_clients().values():
        client.camera.look_at = tuple(look_at)
        client.camera.position = tuple(look_at + zoom * (position - look_at))


def test_car_moves_between_screenshots(live_viewer, live_page):
    overview(live_viewer)
    click(live_page.get_by_text("Layers", exact=True))
    box = live_page.get_by_role("checkbox", name="Failure set")
    click(box)
    wait_until(lambda: not live_viewer.renderer.layers["failure"], 5, "the failure layer to switch off")
    assert live_viewer.server.scene.get_handle_by_name("/failure").visible is False
    time.sleep(0.3)
    first = chassis_centroid(pixels(live_page))
    x0 = live_viewer.loop.snapshot().state[:2].copy()
    time.sleep(1.0)
    second = chassis_centroid(pixels(live_page))
    x1 = live_viewer.loop.snapshot().state[:2]
    click(box)
    wait_until(lambda: live_viewer.renderer.layers["failure"], 5, "the failure layer to switch on")
    assert first is not None and second is not None, "the car is on screen"
    assert np.linalg.norm(x1 - x0) > 0.5, "the simulated car drove on"
    assert np.linalg.norm(second - first) > 8, f"the car moved on screen from {first} to {second}"


def test_pause_step_and_reset(live_viewer, live_page):
    loop = live_viewer.loop
    click(live_page.get_by_role("button", name="Pause"))
    wait_until(lambda: loop.paused, 5, "the loop to pause")
    time.sleep(0.2)
    step = loop.snapshot().step
    time.sleep(0.3)
    assert loop.snapshot().step == step, "paused means paused"
    step_button = live_page.get_by_role("button", name="Step")
    wait_until(step_button.is_enabled, 5, "the Step button to be enabled while paused")
    click(step_button)
    wait_until(lambda: loop.snapshot().step == step + 1, 5, "one control step")
    episode = loop.snapshot().episode
    click(live_page.get_by_role("button", name="Reset"))
    wait_until(lambda: loop.snapshot().episode == episode + 1, 5, "a new episode")
    assert loop.snapshot().step == 0
    click(live_page.get_by_role("button", name="Resume"))
    wait_until(lambda: not loop.paused and loop.snapshot().step > 5, 5, "the loop to run again")


def test_controller_change_takes_effect(live_viewer, live_page):
    choose(live_page, "Controller", "Shield-MPPI")
    wait_until(lambda: live_viewer.loop.settings.controller == "shield_mppi", 60, "the Shield-MPPI planner")
    wait_until(lambda: live_viewer.loop.snapshot().settings.controller == "shield_mppi", 5, "a Shield-MPPI step")
    wait_until(lambda: live_page.inner_text("[data-dg=controller]") == "Shield-MPPI", 5, "the read-out to follow")
    assert live_viewer.loop.compile_status() == (None, None)
