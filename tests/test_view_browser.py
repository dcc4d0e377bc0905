"""`freecloth view` in a real headless Chromium (Debian's `chromium`, driven by Playwright through its
`executable_path`: Playwright's own browser download is never used). The served page must show a scene (canvas pixel
variance), follow the frame slider, layer toggles and play; the exported HTML must play offline with every network
request blocked. Screenshots go to build/test-artifacts/view/ (or $FREECLOTH_TEST_ARTIFACTS).

Skipped, with the reason, only where no Chromium is installed (`.ci/run` installs it) or Playwright is missing."""

from __future__ import annotations

import base64
import io
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from test_view import tiny_run

from commands.view import ViewData
from commands.viewer import Viewer, export_html

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = Path(os.environ.get("FREECLOTH_TEST_ARTIFACTS", ROOT / "build" / "test-artifacts")) / "view"
VIEWPORT = {"width": 1200, "height": 640}
# no GPU here: WebGL through SwiftShader; root (CI) needs --no-sandbox
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu-sandbox"]


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    return None


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    exe = chromium_path()
    if exe is None:
        pytest.skip("no Chromium on this machine (Debian: apt-get install chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def data(demo_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> ViewData:
    return ViewData(demo_shards, tiny_run(demo_shards, tmp_path_factory))


def canvas_rgb(page: Any) -> np.ndarray:
    """(H, W, 3) uint8: the WebGL canvas itself (viser keeps its drawing buffer), without the GUI panel over it."""
    url = page.evaluate(
        "() => { const cs = [...document.querySelectorAll('canvas')];"
        " const c = cs.reduce((a, b) => (b.width * b.height > a.width * a.height ? b : a));"
        " return c.toDataURL('image/png'); }"
    )
    png = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def wait_for(cond: Callable[[], Any], timeout: float, what: str, step: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = cond()
        if out is not None and out is not False:
            return out
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def wait_scene(page: Any, timeout: float = 30.0) -> np.ndarray:
    """The canvas once it shows something: per-channel pixel variance well above a blank (uniform) canvas."""

    def shown() -> np.ndarray | None:
        img = canvas_rgb(page)
        return img if img.reshape(-1, 3).var(0).mean() > 50.0 else None

    return wait_for(shown, timeout, "a scene")


def wait_change(page: Any, before: np.ndarray, timeout: float = 15.0) -> np.ndarray:
    """The canvas once it differs from `before`: at least 200 pixels changed by more than 30 (sum over RGB)."""

    def changed() -> np.ndarray | None:
        img = canvas_rgb(page)
        moved = (np.abs(img.astype(np.int16) - before).sum(-1) > 30).sum()
        return img if moved >= 200 else None

    return wait_for(changed, timeout, "the picture to change")


def shot(page: Any, name: str) -> None:
    close = page.locator("button.mantine-Notification-closeButton")  # the "software WebGL" notice
    if close.count():
        close.first.click()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / name))


def test_served_page_follows_slider_toggles_and_play(browser: Any, data: ViewData) -> None:
    viewer = Viewer(data, "train", frame=1, port=0)  # port 0: any free port
    page = browser.new_page(viewport=VIEWPORT)
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    try:
        page.goto(viewer.url + "?fixedDpr=1")  # fixed resolution: viser lowers it on slow frames otherwise
        page.wait_for_selector("canvas", timeout=30_000)
        first = wait_scene(page)
        shot(page, "served-frame1.png")
        assert viewer.shown is not None and viewer.shown.index == 1

        # the frame slider (its number box: arrow keys on the thumb would also orbit viser's camera): the step
        # reaches the server, which sends the next frame; the camera stays, so the new picture is the new frame
        client = next(iter(viewer.server.get_clients().values()))
        camera = client.camera.position.copy()
        page.locator(".mantine-NumberInput-input").first.focus()
        page.keyboard.press("ArrowUp")
        wait_for(lambda: viewer.shown is not None and viewer.shown.index == 2, 15, "the server to show frame 2")
        second = wait_change(page, first)
        np.testing.assert_allclose(client.camera.position, camera)
        shot(page, "served-frame2.png")
        ids = data.frame_ids("train")
        page.get_by_text(f"frame {ids[2]}").wait_for(timeout=10_000)

        # a layer toggle adds the body-points column
        page.get_by_label("body points (cut map)").check()
        wait_for(lambda: viewer.shown is not None and "body" in viewer.shown.visible, 15, "the body layer")
        third = wait_change(page, second)
        shot(page, "served-three-layers.png")

        # normals as colours (set from the server: the dropdown shows it and the picture changes)
        viewer.colors_in.value = "normals"
        wait_for(lambda: viewer.shown is not None and viewer.shown.colors == "normals", 15, "normal colours")
        wait_change(page, third)
        shot(page, "served-normals.png")

        # play steps through the sequence (walk: indices 1..5 of the small subject's train split) and pauses
        page.get_by_role("button", name="play").click()
        seen = set()
        wait_for(lambda: seen.add(viewer.shown.index) or len(seen) >= 3, 20, "play to step through 3 frames")
        assert seen <= set(range(1, 6)), seen  # stays inside the walk sequence
        page.get_by_role("button", name="pause").click()
        wait_for(lambda: not viewer._playing.is_set(), 10, "pause")
        assert viewer.wait_rendered(timeout=15)  # a step requested before the pause may still be on its way
        still = viewer.renders
        time.sleep(0.5)
        assert viewer.renders == still
        assert all(u.startswith(viewer.url[:-1]) or u.startswith(("data:", "blob:")) for u in requests), requests
    finally:
        page.close()
        viewer.stop()


def test_exported_file_plays_offline(browser: Any, data: ViewData, tmp_path: Path) -> None:
    out = export_html(data, "train", tmp_path / "walk.html", range(1, 6), fps=2.0)
    page = browser.new_page(viewport=VIEWPORT)
    blocked: list[str] = []

    def route(r: Any) -> None:
        if r.request.url.startswith(("file:", "data:", "blob:")):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    try:
        page.goto(out.as_uri() + "?fixedDpr=1")
        page.wait_for_selector("canvas", timeout=30_000)
        first = wait_scene(page)
        wait_change(page, first, timeout=10)  # the playback moves on to the next frame by itself
        shot(page, "export-walk.png")
        assert blocked == [], blocked
    finally:
        page.close()
