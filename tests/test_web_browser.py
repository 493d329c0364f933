"""A real browser on the viewer: Debian's chromium (software WebGL) driven by
playwright. The page must connect, draw the 3D view, and redraw when the
timeline moves on the server; with 3D APIs disabled the view stays blank."""

from __future__ import annotations

import io
import logging
import time
from pathlib import Path

import numpy as np
import pytest

log = logging.getLogger(__name__)

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
         "--use-angle=swiftshader", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1024, "height": 700}
# The middle of the 3D view, left of viser's control panel (right ~400 px).
CENTRE = {"x": 160, "y": 150, "width": 420, "height": 400}
DRAWN_STD = 12.0  # grey-level spread of a drawn centre (robot on the floor) vs blank


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not CHROMIUM.is_file():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium); no browser is downloaded")
    with sync_api.sync_playwright() as p:
        yield p


def _launch(p, extra: tuple[str, ...] = ()):
    try:
        return p.chromium.launch(executable_path=str(CHROMIUM), args=[*FLAGS, *extra],
                                 timeout=60_000)
    except Exception as exc:  # playwright raises its own Error for a browser that will not start
        pytest.skip(f"chromium could not be launched: {exc}")


@pytest.fixture(scope="module")
def viewer(short_dataset):
    from web.app import Viewer
    from web.episode_store import EpisodeStore

    v = Viewer(EpisodeStore(short_dataset), port=0)
    v.gui["shadows"].value = False  # software WebGL: one render pass per frame, not two
    yield v
    v.close()


def _centre(page) -> np.ndarray:
    from PIL import Image

    png = page.screenshot(clip=CENTRE)
    return np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)


def _open(b, url: str):
    page = b.new_page(viewport=VIEWPORT)
    page.goto(url)
    page.wait_for_selector("canvas", timeout=60_000)
    page.get_by_text("Connected", exact=True).wait_for(timeout=60_000)
    return page


def _poll(page, cond, *, timeout: float, period: float = 0.5) -> tuple[bool, np.ndarray]:
    end = time.monotonic() + timeout
    img = _centre(page)
    while not cond(img):
        if time.monotonic() > end:
            return False, img
        time.sleep(period)
        img = _centre(page)
    return True, img


def test_browser_draws_and_follows_the_timeline(browser, viewer):
    t0 = time.perf_counter()
    b = _launch(browser)
    try:
        viewer.set_frame(0)
        page = _open(b, viewer.url)
        ok, img = _poll(page, lambda im: im.std() > DRAWN_STD, timeout=90)
        assert ok, f"3D view not drawn: centre grey std {img.std():.1f}"
        log.info("drawn after %.1f s", time.perf_counter() - t0)
        # wait until the picture settles (meshes and shadows arrive over a few frames)
        prev = [img]

        def settled(im):
            same = np.abs(im - prev[0]).mean() < 0.5
            prev[0] = im
            return same

        _poll(page, settled, timeout=30, period=1.0)
        log.info("settled after %.1f s", time.perf_counter() - t0)
        before = prev[0]
        viewer.set_frame(viewer.n_frames - 1)  # the robot walked ~2 m and turned
        ok, after = _poll(page, lambda im: np.abs(im - before).mean() > 2.0, timeout=60)
        assert ok, f"picture did not change: mean diff {np.abs(after - before).mean():.2f}"
        assert after.std() > DRAWN_STD
        log.info("browser test: drawn and redrawn in %.1f s", time.perf_counter() - t0)
    finally:
        b.close()


def test_browser_without_3d_shows_a_blank_view(browser, viewer):
    b = _launch(browser, ("--disable-3d-apis",))
    try:
        page = _open(b, viewer.url)
        time.sleep(3.0)  # nothing can be drawn; give the page time to try
        img = _centre(page)
        assert img.std() < DRAWN_STD / 4, f"expected a blank view, grey std {img.std():.1f}"
    finally:
        b.close()
