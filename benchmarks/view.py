"""`freecloth view` frame-change latency in headless Chromium (Debian's `chromium` through Playwright, WebGL in
SwiftShader: no GPU), from the key press on the frame slider to the first changed picture on the canvas.

Subject: an embedded demo manifest with 50,000 GT scan points per frame (a 20-frame walk), preprocessed into the
cache on the first run. Cases: the GT scan alone (50,000 points per frame) and GT scan | body points (90,898). Each
case steps the frame slider forward `--changes` times, waiting for the picture to settle in between; both sides end
every step showing the same frame with the same layers (the step is an ArrowUp in the slider's number box):
- ours: the point clouds are updated in place (new points and colours in one atomic message group);
- baseline: every node is removed and added again each frame (what a viewer that rebuilds its scene does).
A page-side probe, armed just before the key press, hashes a 160x100 copy of the canvas on every animation frame
(viser keeps its drawing buffer) and records the first frame whose picture differs. Also printed: the server's share
of each change (read + colours + send); the CPU time the browser and Playwright's driver (every process this one
started) spend per change, which on a busy machine says more than the wall time (the load average is printed too);
and the cost and size of `--export` for the split.

Run: .venv/bin/python benchmarks/view.py [--changes 10] [--subject ID] [--run RUN_DIR]
     [--screenshot docs/view-demo-skirt.png]   (the README picture: --subject demo-skirt --run <its tiny run>)
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import types
from pathlib import Path
from typing import Any

from commands.view import ViewData
from commands.viewer import Scene, Viewer, ViewState, export_html
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.subject import find_subject, load_subject

MANIFEST = """
id: bench-view-50k
source: demo
body:
  phenotype: {gender: 1.0, age: 0.67}
garment:
  type: skirt
frames:
  scan_points: 50000
  sequences:
    - {name: walk, kind: walk, frames: 20, split: train}
    - {name: random, kind: random, frames: 2, seed: 3, split: test}
stages:
  shards: {frames_per_shard: 32}
"""
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
PROBE = """() => {
  const src = [...document.querySelectorAll('canvas')]
    .reduce((a, b) => (b.width * b.height > a.width * a.height ? b : a));
  const small = document.createElement('canvas'); small.width = 160; small.height = 100;
  const ctx = small.getContext('2d', {willReadFrequently: true});
  const grab = () => { ctx.drawImage(src, 0, 0, 160, 100); return ctx.getImageData(0, 0, 160, 100).data; };
  // pixels of the 160x100 copy whose |dR| + |dG| + |dB| > 30: a frame step moves tens of them; the copy itself
  // jitters by a few grey levels at most, so a threshold of 8 such pixels tells the two apart
  const moved = (a, b) => {
    let n = 0;
    for (let i = 0; i < a.length; i += 4)
      if (Math.abs(a[i] - b[i]) + Math.abs(a[i + 1] - b[i + 1]) + Math.abs(a[i + 2] - b[i + 2]) > 30) n++;
    return n;
  };
  // __arm(): remember the picture, then watch every animation frame until one differs from it; the loop runs only
  // while armed (an idle animation-frame loop would make the browser composite 60 frames a second for nothing)
  const tick = () => {
    if (!window.__armed) return;
    if (moved(grab(), window.__base) >= 8) {
      window.__paint = performance.now();
      window.__armed = false;
      return;
    }
    requestAnimationFrame(tick);
  };
  window.__arm = () => {
    window.__base = grab().slice(); window.__paint = null;
    if (!window.__armed) { window.__armed = true; requestAnimationFrame(tick); }
  };
  window.__disarm = () => { window.__armed = false; };
}"""


def tree_cpu_s(root: int) -> float:
    """CPU seconds (user + system) of the live descendants of process `root` (the browser and its helpers)."""
    parent: dict[int, int] = {}
    ticks: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(d.name)] = int(fields[1])
        ticks[int(d.name)] = int(fields[11]) + int(fields[12])
    total, todo = 0, [p for p, pp in parent.items() if pp == root]
    while todo:
        p = todo.pop()
        total += ticks.get(p, 0)
        todo += [c for c, pp in parent.items() if pp == p]
    return total / os.sysconf("SC_CLK_TCK")


def shards_of(subject_id: str | None, cache_dir: Path | None) -> Path:
    cache = Cache(cache_dir or Path("~/.cache/freecloth").expanduser())
    if subject_id is None:
        tmp = Path(tempfile.mkdtemp())
        (tmp / "bench-view-50k.yaml").write_text(MANIFEST)
        subject = load_subject(tmp / "bench-view-50k.yaml")
    else:
        subject = find_subject(subject_id)
    t0 = time.perf_counter()
    res = PIPELINE.run(subject, cache, ["shards"], workers=2)
    ran = [n for n, r in res.items() if r.status == "ran"]
    print(
        f"subject {subject.id}: shards {'built (' + ', '.join(ran) + ')' if ran else 'cached'} "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return Path(res["shards"].artifact.path)


def readd_show(self: Scene, state: ViewState) -> None:
    """The baseline: drop every node, then add them again (same final picture as the in-place update)."""
    for node in self.nodes.values():
        node.remove()
    self.nodes.clear()
    self.shown.clear()
    Scene.show(self, state)


def open_page(browser: Any, viewer: Viewer, viewport: dict[str, int]) -> Any:
    page = browser.new_page(viewport=viewport)
    t0 = time.perf_counter()
    page.goto(viewer.url + "?fixedDpr=1")  # a fixed resolution: viser adapts it to the frame rate otherwise
    page.wait_for_selector("canvas")
    page.wait_for_function("() => document.querySelectorAll('canvas').length > 0")
    viewer.wait_rendered()
    time.sleep(1.0)
    close = page.locator("button.mantine-Notification-closeButton")
    if close.count():
        close.first.click()  # the "software WebGL" notice
    page.evaluate(PROBE)
    print(f"    page open to first scene: {time.perf_counter() - t0:.2f} s")
    return page


def settle(page: Any, quiet_s: float = 0.3, timeout_s: float = 10.0) -> None:
    """Return once the picture has not changed for `quiet_s` (a change re-arms the probe and waits again)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        page.evaluate("() => window.__arm()")
        time.sleep(quiet_s)
        if page.evaluate("() => { const quiet = window.__paint === null; window.__disarm(); return quiet; }"):
            return


def step_latencies(page: Any, viewer: Viewer, changes: int) -> tuple[list[float], list[float], float]:
    """Step the frame slider `changes` times (ArrowUp in its number box) → (ms from the key press to the first changed
    picture, server ms per change, CPU s of everything this process started (browser, driver) per change)."""
    # the slider's number box, not its thumb: viser also orbits the camera on arrow keys outside text inputs
    page.locator(".mantine-NumberInput-input").first.focus()
    out, server, cpu = [], [], 0.0
    for _ in range(changes):
        settle(page)
        start = viewer.shown.index
        c0 = tree_cpu_s(os.getpid())
        t_key = page.evaluate("() => { window.__arm(); return performance.now(); }")
        page.keyboard.press("ArrowUp")
        page.wait_for_function("() => window.__paint !== null", timeout=20_000)
        t_paint = page.evaluate("() => window.__paint")
        cpu += tree_cpu_s(os.getpid()) - c0
        deadline = time.monotonic() + 20
        while viewer.shown.index != start + 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert viewer.shown.index == start + 1, (start, viewer.shown.index)
        out.append(t_paint - t_key)
        server.append(viewer.last_update_s * 1000.0)
    return out, server, cpu / changes


def summary(xs: list[float]) -> str:
    q = statistics.quantiles(xs, n=10) if len(xs) >= 2 else xs * 9
    return f"min {min(xs):5.0f}  median {statistics.median(xs):5.0f}  p90 {q[-1]:5.0f}  max {max(xs):5.0f} ms"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--changes", type=int, default=10)
    ap.add_argument("--subject", default=None, help="a subject id (default: the embedded 50k-point manifest)")
    ap.add_argument("--run", type=Path, default=None, help="also show this run's prediction")
    ap.add_argument("--cache-dir", type=Path, default=None)
    ap.add_argument("--screenshot", type=Path, default=None, help="write a picture of the viewer here and exit")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    shards = shards_of(args.subject, args.cache_dir)
    data = ViewData(shards, args.run)
    n_train = len(data.frame_ids("train"))
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, args=ARGS)
        if args.screenshot is not None:
            layers = ("scan", "body", "prediction") if args.run else ("scan", "body")
            viewer = Viewer(data, "train", frame=min(20, n_train - 1), port=0, visible=layers)
            page = open_page(browser, viewer, {"width": 1500, "height": 820})
            args.screenshot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.screenshot))
            print(f"wrote {args.screenshot}")
            viewer.stop()
            browser.close()
            return
        changes = min(args.changes, n_train - 1)
        print(f"{changes} frame changes per case, train split ({n_train} frames), 1000x700 viewport, SwiftShader")
        print(f"  load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (others' work slows this)")
        for layers in (("scan",), ("scan", "body")):
            frame = data.read("train", 0)
            n = sum(len(frame[k].points) for k in layers)
            print(f"  {' + '.join(layers)}: {n:,} points per frame")
            for name in ("ours (update in place)", "baseline (remove + add)"):
                viewer = Viewer(data, "train", frame=0, port=0, visible=layers)
                if name.startswith("baseline"):
                    viewer.scene.show = types.MethodType(readd_show, viewer.scene)  # type: ignore[method-assign]
                page = open_page(browser, viewer, {"width": 1000, "height": 700})
                lat, server, cpu = step_latencies(page, viewer, changes)
                print(
                    f"    {name:<24} key -> picture: {summary(lat)}   server part: median "
                    f"{statistics.median(server):.0f} ms; browser CPU {cpu * 1000:.0f} ms per change"
                )
                page.close()
                viewer.stop()
        browser.close()
    print(f"  load average at end: {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = export_html(data, "train", Path(tmp) / "v.html", range(n_train))
        print(
            f"  --export of the train split ({n_train} frames, scan + body): {time.perf_counter() - t0:.1f} s, "
            f"{out.stat().st_size / 1e6:.1f} MB"
        )


if __name__ == "__main__":
    main()
