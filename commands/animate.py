"""`freecloth animate RUN --motion FILE|walk|random` and `freecloth export-onnx RUN FILE.onnx`: drive a trained avatar
with new motion, frame after frame, through torch or ONNX Runtime.

Per frame: the subject's body model posed (anny: `AnnyBody.pose`, the same call the frames stage makes, so a frame
whose pose equals a preprocessed one gets the same vertices and transforms), the network's prediction (all
N_u + N_d + N_g points, or with ``--points eval`` the FPS-reduced cloud `freecloth eval` scores), written as binary
PLY (xyz, normals, branch colour, branch id; `model.eval.exports.save_prediction_ply`), optionally a screened-Poisson
mesh (``--mesh``); a front-view render by branch of every frame goes into an MP4 (OpenCV) and the evenly spaced ones
into a contact sheet PNG. Poses are read in chunks and every frame is written as soon as it is predicted: only the
contact sheet's few tiles are kept.

The output folder (default ``RUN/animate-<motion>``) holds ``animate.json`` (what was run, which files; the same
inputs give the same bytes) and ``timings.json``. A folder holding anything freecloth's ``animate.json`` does not
list is refused, so no user file is overwritten; files a previous animation listed there are replaced.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.io import read_json, save_png, write_json

ANIMATE_JSON = "animate.json"
TIMINGS_JSON = "timings.json"
ANIMATE_FORMAT = 1
RUNTIMES = ("torch", "onnx")
SHEET_TILES = 8
RENDER_PX = 384


# ---------------------------------------------------------------------------------------------------------- set-up


@dataclass
class Avatar:
    """A trained run ready to pose: run info, the posing body model, the torch model (None for onnx), the predictor
    `predict(verts (V, 3), transform (V, 4, 4)) -> (points (M, 3), normals (M, 3))`, branch (M,) and the eval's
    point count n_eval."""

    info: Any
    body: Any
    model: Any
    predict: Any
    branch: np.ndarray
    n_eval: int
    runtime: str
    providers: list[str]


def body_model_of(shards: Path, cache_root: Path, canonical: np.ndarray, motion_up: str = "z") -> Any:
    """The body model that posed a shards artifact's frames (the body artifact's recorded model and phenotype or SMPL-X
    model file), checked against / built on the subject's canonical vertices (V, 3): anny (`AnnyBody`) or SMPL-X
    (`SmplxPoser`, posed from AMASS-style motion in a `motion_up` "z" (AMASS) or "y" world)."""
    from pipeline.readers import shards_body_params

    params = shards_body_params(shards)
    if params is None:
        raise FreeclothError(f"{shards}: manifest.json: no body artifact recorded (preprocess the subject again)")
    name = str(params.get("model", "anny"))
    if name == "smplx":
        from pipeline.body.smplx_pose import load_smplx_poser

        if params.get("model_path") is None:
            raise FreeclothError(f"{shards}: body.model_path: not recorded (the SMPL-X model file is needed to pose)")
        if motion_up not in ("z", "y"):
            raise FreeclothError(f"--motion-up: expected z or y, got '{motion_up}'")
        return load_smplx_poser(Path(str(params["model_path"])), canonical, "z" if motion_up == "z" else "y")
    if name != "anny":
        raise FreeclothError(f"{shards}: body.model: '{name}' cannot be posed by freecloth animate")
    from pipeline.body.anny import AnnyBody

    body = AnnyBody(phenotype=params.get("phenotype") or {}, cache_dir=cache_root)
    if body.canonical_vertices.shape != canonical.shape or not np.allclose(
        body.canonical_vertices, canonical, atol=1e-5
    ):
        raise FreeclothError(f"{shards}: canonical_vertices: the recorded anny phenotype does not reproduce this body")
    return body


def load_avatar(
    run: Path,
    cache: Any,
    runtime: str = "torch",
    onnx_file: Path | None = None,
    device: str = "cpu",
    threads: int | None = 1,
    motion_up: str = "z",
) -> Avatar:
    """Locate and load a run for animation (`model.eval.plan.load_run`; one-line errors for a missing run, checkpoint,
    shards or ONNX file)."""
    import torch

    from model.eval.plan import load_run
    from model.export.onnx import OnnxPredictor
    from model.net.subject import SubjectConstants
    from model.train.checkpoints import load_model

    if runtime not in RUNTIMES:
        raise FreeclothError(f"--runtime: unknown runtime '{runtime}' (known: {', '.join(RUNTIMES)})")
    info = load_run(run, cache=cache)
    consts = SubjectConstants.load(info.shards)
    body = body_model_of(info.shards, Path(cache.root), consts.canonical_vertices.numpy(), motion_up)
    if runtime == "onnx":
        if onnx_file is None:
            raise FreeclothError("--runtime onnx: needs --onnx FILE.onnx (write one with: freecloth export-onnx RUN F)")
        ort = OnnxPredictor(onnx_file, n_vertices=consts.n_vertices, device=device, threads=threads)
        return Avatar(info, body, None, ort, ort.branch, consts.n_points, runtime, ort.providers)
    dev = torch.device("cuda" if device == "cuda" or (device == "auto" and torch.cuda.is_available()) else "cpu")
    model = load_model(info.run_dir, info.shards, str(dev))

    def predict(verts: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = torch.from_numpy(np.ascontiguousarray(verts, np.float32)).to(dev)[None]
        t = torch.from_numpy(np.ascontiguousarray(transform, np.float32)).to(dev)[None]
        out = model.predict(v, t)
        return out.points[0].cpu().numpy(), out.normals[0].cpu().numpy()

    return Avatar(info, body, model, predict, model.branch.cpu().numpy(), consts.n_points, runtime, [str(dev)])


def open_motion(motion: str, body: Any, frames: int | None, seed: int) -> Any:
    """`walk` / `random` (generated, `frames` long, default 60) or a pose file (its first `frames` frames): anny poses
    for anny bodies, AMASS-style npz for SMPL-X ones."""
    from pipeline.sources.motion import GENERATORS, Motion, generated_motion, read_amass_motion, read_pose_file

    smplx = getattr(body, "name", "") == "smplx"
    if motion in GENERATORS:
        if smplx:
            raise FreeclothError(
                f"--motion {motion}: the generators pose anny; SMPL-X subjects take an AMASS-style npz"
            )
        return generated_motion(body, motion, 60 if frames is None else frames, seed)
    path = Path(motion).expanduser()
    m = read_amass_motion(path) if smplx else read_pose_file(path, body.pose_dim)
    if frames is None or frames >= m.n_frames:
        return m
    if frames < 1:
        raise FreeclothError(f"--frames: must be >= 1, got {frames}")

    def head(chunk: int) -> Iterator[np.ndarray]:
        left = frames
        for block in m.chunks(chunk):
            yield block[:left]
            left -= len(block[:left])
            if left <= 0:
                return

    return Motion(m.name, frames, m.fps, m.source, head)


def prepare_out_dir(out: Path) -> list[str]:
    """Make `out` ready for an animation: absent or empty, or holding only what an earlier ``animate.json`` there
    lists (returned, to be replaced). Anything else in it is a one-line `FreeclothError` and nothing is touched."""
    if out.exists() and not out.is_dir():
        raise FreeclothError(f"{out}: --out exists and is not a folder")
    if not out.exists():
        return []
    present = sorted(p.name for p in out.iterdir())
    if not present:
        return []
    listed: set[str] = set()
    marker = out / ANIMATE_JSON
    if marker.is_file():
        try:
            doc = read_json(marker)
            if doc.get("freecloth") == "animate":
                listed = {str(f) for f in doc.get("files", [])} | {ANIMATE_JSON, TIMINGS_JSON}
        except (FreeclothError, AttributeError):
            listed = set()
    foreign = [name for name in present if name not in listed]
    if foreign:
        raise FreeclothError(
            f"{out}: --out holds files freecloth did not write ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); choose an empty or new folder"
        )
    return sorted(listed & set(present))


# ---------------------------------------------------------------------------------------------------------- frames


def frame_camera(verts: np.ndarray, px: int) -> Any:
    """One orthographic front camera for a whole sequence, fitted to the first posed body (V, 3) with room for a
    loose garment and the motion: 1.6 × its height, centred on its bounding box."""
    from model.eval.cameras import OrthographicCamera

    lo, hi = verts.min(0), verts.max(0)
    return OrthographicCamera.create(center=(lo + hi) / 2.0, extent=float(1.25 * np.max(hi - lo)), resolution=px)


def render_branches(points: np.ndarray, normals: np.ndarray, branch: np.ndarray, cam: Any) -> np.ndarray:
    """(H, W, 3) uint8 front render of a cloud by branch colour shaded by its normals (2 px disks)."""
    import torch

    from model.eval.exports import shade_branches
    from model.eval.render import render_points

    res = render_points(
        torch.from_numpy(points), torch.from_numpy(normals), cam, "front", radius=2.0, colors=torch.from_numpy(branch)
    )
    return shade_branches(res)


def contact_sheet(tiles: list[tuple[int, np.ndarray]], gap: int = 4) -> np.ndarray:
    """The tiles [(frame index, (H, W, 3) uint8)] side by side, each labelled with its frame, on white."""
    from model.eval.exports import label_image

    h = tiles[0][1].shape[0]
    parts: list[np.ndarray] = []
    for k, (i, img) in enumerate(tiles):
        if k:
            parts.append(np.full((h, gap, 3), 255, np.uint8))
        parts.append(label_image(_crop_columns(img), f"frame {i}"))
    return np.concatenate(parts, axis=1)


def _crop_columns(img: np.ndarray, keep: float = 0.6) -> np.ndarray:
    """The central `keep` of the columns (the body is taller than wide)."""
    w = img.shape[1]
    a = round(w * (1 - keep) / 2)
    return img[:, a : w - a]


def sheet_indices(n_frames: int, tiles: int = SHEET_TILES) -> list[int]:
    """Evenly spaced frame indices for the contact sheet (first and last included)."""
    return sorted({round(float(x)) for x in np.linspace(0, n_frames - 1, min(n_frames, tiles))})


class _Video:
    """An MP4 written frame by frame (OpenCV, mp4v), into a temp name renamed into place on close."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        import cv2

        self.path, self.tmp = path, path.with_name(f".{path.name}.tmp.mp4")
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
        self.ok = bool(self.writer.isOpened())

    def write(self, rgb: np.ndarray) -> None:
        if self.ok:
            self.writer.write(np.ascontiguousarray(rgb[..., ::-1]))

    def close(self) -> bool:
        self.writer.release()
        if self.ok and self.tmp.is_file():
            self.tmp.replace(self.path)
            return True
        self.tmp.unlink(missing_ok=True)
        return False


class _HtmlRecorder:
    """The animation as `freecloth view`'s offline HTML: one point cloud coloured by branch, updated in place per frame
    with a 1 / fps pause between frames (viser's embedded playback: a time bar; nothing fetched). Holds every frame
    in memory until `save` (viser's serializer keeps the whole recording; about 0.6 MB per 50k-point frame)."""

    def __init__(self, fps: float) -> None:
        from commands.viewer import POINT_SIZE, _make_server

        self.server = _make_server(0)
        self.server.scene.set_up_direction("+z")
        self.rec = self.server.get_scene_serializer()
        self.node: Any = None
        self.fps, self.size, self.frames = fps, POINT_SIZE, 0

    def add(self, points: np.ndarray, colors: np.ndarray) -> None:
        if self.node is None:
            import math

            from commands.viewer import FOV_DEG

            lo, hi = points.min(0), points.max(0)
            c, h = (lo + hi) / 2.0, float(hi[2] - lo[2])
            cam = self.server.initial_camera
            cam.fov = math.radians(FOV_DEG)
            cam.look_at = tuple(float(x) for x in c)
            cam.position = (float(c[0]), float(c[1] - 1.2 * h / math.tan(math.radians(FOV_DEG) / 2)), float(c[2]))
            cam.up = (0.0, 0.0, 1.0)
            self.node = self.server.scene.add_point_cloud(
                "/prediction", points, colors, point_size=self.size, point_shape="rounded"
            )
        else:
            self.rec.insert_sleep(1.0 / self.fps)
            with self.server.atomic():
                self.node.points = points
                self.node.colors = colors
        self.server.flush()
        self.frames += 1

    def save(self, path: Path) -> None:
        from pipeline.io import atomic_write_text

        if self.frames > 1:
            self.rec.insert_sleep(1.0 / self.fps)
        atomic_write_text(path, self.rec.as_html())

    def close(self) -> None:
        from commands.viewer import _stop_server

        _stop_server(self.server)


# ---------------------------------------------------------------------------------------------------------- command


def animate_command(
    run: Path,
    motion: str,
    cache: Any,
    out: Path | None = None,
    frames: int | None = None,
    seed: int = 0,
    runtime: str = "torch",
    onnx_file: Path | None = None,
    points: str = "all",
    mesh: bool = False,
    video: bool = True,
    device: str = "cpu",
    threads: int | None = 1,
    motion_up: str = "z",
    export_html: Path | None = None,
    console: Any | None = None,
) -> dict[str, Any]:
    """The `freecloth animate` command (see the module docstring). points: "all" (every output point), "eval" (the
    FPS-reduced cloud of `freecloth eval`) or a count; export_html: also `freecloth view`'s offline HTML of the
    sequence (a time bar; the file must be new, or one this command wrote into `out` before); motion_up: the world up
    axis of an SMPL-X subject's AMASS-style motion ("z", AMASS; "y", the SMPL-X model's frame). Returns what
    ``animate.json`` holds plus "timings"."""
    import torch

    from model.eval.exports import save_poisson_mesh, save_prediction_ply
    from model.eval.scores import reduce_prediction

    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(max(1, int(threads)))
    try:
        av = load_avatar(Path(run), cache, runtime, onnx_file, device, threads, motion_up)
        mo = open_motion(motion, av.body, frames, seed)
        m_out = len(av.branch)
        n_keep = _points_arg(points, av.n_eval, m_out)
        dst = Path(out) if out is not None else Path(run) / f"animate-{mo.name}"
        old = prepare_out_dir(dst)
        html = _html_target(export_html, dst, old)
        dst.mkdir(parents=True, exist_ok=True)
        branch_t = torch.from_numpy(av.branch)
        sheet_at = set(sheet_indices(mo.n_frames))
        tiles: list[tuple[int, np.ndarray]] = []
        files: list[str] = []
        counts = {"unclothed": 0, "deformed": 0, "generated": 0}
        tm = {"pose": 0.0, "predict": 0.0, "reduce": 0.0, "write": 0.0, "mesh": 0.0, "render": 0.0}
        cam, vid = None, None
        recorder = _HtmlRecorder(mo.fps) if html is not None else None
        t_start = time.perf_counter()
        with _progress(console, mo) as bar:
            task = bar.add_task("animate", total=mo.n_frames, fps="")
            i = 0
            for block in mo.chunks():
                for pose in block:
                    t0 = time.perf_counter()
                    verts, transform = av.body.pose(pose)
                    t1 = time.perf_counter()
                    pts, nrm = av.predict(verts, transform)
                    t2 = time.perf_counter()
                    pred = reduce_prediction(
                        torch.from_numpy(pts), torch.from_numpy(nrm), branch_t, branch_t, min(n_keep, m_out)
                    )
                    t3 = time.perf_counter()
                    name = f"frame-{i:05d}.ply"
                    save_prediction_ply(dst / name, pred, comment=f"freecloth animate {av.info.subject} frame {i}")
                    files.append(name)
                    t4 = time.perf_counter()
                    if mesh:
                        save_poisson_mesh(dst / f"frame-{i:05d}-poisson.ply", pred, depth=8)
                        files.append(f"frame-{i:05d}-poisson.ply")
                    t5 = time.perf_counter()
                    if cam is None:
                        cam = frame_camera(verts, RENDER_PX)
                    if video or i in sheet_at:
                        img = render_branches(pred.points, pred.normals, pred.branch, cam)
                        if video:
                            if vid is None:
                                vid = _Video(dst / "animation.mp4", mo.fps, (img.shape[1], img.shape[0]))
                            vid.write(img)
                        if i in sheet_at:
                            tiles.append((i, img))
                    if recorder is not None:
                        recorder.add(pred.points, _branch_rgb(pred.branch))
                    t6 = time.perf_counter()
                    for code, key in enumerate(counts):
                        counts[key] = int((pred.branch == code).sum())
                    for key, dt in zip(tm, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5), strict=True):
                        tm[key] += dt
                    i += 1
                    elapsed = time.perf_counter() - t_start
                    bar.update(task, advance=1, fps=f"{i / max(elapsed, 1e-9):.2f} frames/s")
        n = i
        if vid is not None and vid.close():
            files.append("animation.mp4")
        if recorder is not None and html is not None:
            try:
                recorder.save(html)
            finally:
                recorder.close()
            if html.parent.resolve() == dst.resolve():
                files.append(html.name)
        save_png(dst / "contact.png", contact_sheet(tiles))
        files.append("contact.png")
        for name in old:  # what an earlier animation here wrote and this one did not
            if name not in files and name not in (ANIMATE_JSON, TIMINGS_JSON):
                (dst / name).unlink(missing_ok=True)
        total = time.perf_counter() - t_start
        doc = {
            "freecloth": "animate",
            "format": ANIMATE_FORMAT,
            "run": str(av.info.run_dir),
            "subject": av.info.subject,
            "variant": av.info.variant,
            "step": av.info.step,
            "motion": {"name": mo.name, "source": mo.source, "frames": n, "fps": mo.fps, "seed": seed},
            "runtime": runtime,
            "onnx": str(onnx_file) if onnx_file is not None else None,
            "html": str(html) if html is not None else None,
            "points_per_frame": int(min(n_keep, m_out)),
            "output_points": m_out,
            "branch_counts": counts,
            "files": files,
        }
        write_json(dst / ANIMATE_JSON, doc)
        timings = {
            "seconds": round(total, 3),
            "frames_per_second": round(n / max(total, 1e-9), 3),
            "parts_seconds": {k: round(v, 3) for k, v in tm.items()},
            "providers": av.providers,
        }
        write_json(dst / TIMINGS_JSON, timings)
        if console is not None:
            console.print(
                f"animated {n} frames of {mo.name} in {total:.1f} s ({n / max(total, 1e-9):.2f} frames/s, "
                f"{runtime}); wrote {dst}",
                markup=False,
                highlight=False,
            )
        return {**doc, "out_dir": str(dst), "timings": timings}
    finally:
        torch.set_num_threads(previous)


def _branch_rgb(branch: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 branch colours of `model.eval.exports.BRANCH_COLORS`."""
    from model.eval.exports import BRANCH_COLORS

    return np.asarray([BRANCH_COLORS[b] for b in range(3)], np.uint8)[branch]


def _html_target(export_html: Path | None, dst: Path, old: list[str]) -> Path | None:
    """--export FILE.html, checked: a .html name that does not exist yet, or one this command wrote into `dst`
    before (listed in its ``animate.json``: `old`)."""
    if export_html is None:
        return None
    p = Path(export_html).expanduser()
    if p.suffix.lower() not in (".html", ".htm"):
        raise FreeclothError(f"--export: {p}: expected a .html file name")
    if p.exists() and not (p.parent.resolve() == dst.resolve() and p.name in old):
        raise FreeclothError(f"--export: {p}: exists (freecloth writes only new files, or its own in --out)")
    return p


def _points_arg(points: str, n_eval: int, m: int) -> int:
    """--points: "all" → M, "eval" → the eval's count, or a positive count (≤ M)."""
    if points == "all":
        return m
    if points == "eval":
        return n_eval
    try:
        k = int(points)
    except ValueError:
        raise FreeclothError(f"--points: expected all, eval or a count, got '{points}'") from None
    if not 1 <= k <= m:
        raise FreeclothError(f"--points: must be in [1, {m}] (the model's output points), got {k}")
    return k


def _progress(console: Any | None, mo: Any) -> Any:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn(f"[bold]animate[/bold] {mo.name}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[fps]}"),
        TimeElapsedColumn(),
        console=console,
        disable=console is None,
        transient=True,
    )


def export_onnx_command(
    run: Path, path: Path, cache: Any, frames: int = 2, opset: int = 17, console: Any | None = None
) -> dict[str, Any]:
    """`freecloth export-onnx RUN FILE.onnx`: trace the run's network, check it with onnxruntime on the first `frames`
    held-out (test) frames against torch (max abs point difference ≤ 1e-4 m, else nothing is written), write it with
    its metadata. An existing FILE is replaced only when it is a freecloth ONNX export. Returns the metadata."""
    import onnxruntime

    from model.eval.plan import load_run
    from model.export.onnx import export_onnx
    from model.train.checkpoints import load_model
    from model.train.data import FrameDataset

    dst = Path(path)
    if dst.suffix != ".onnx":
        raise FreeclothError(f"{dst}: FILE must end in .onnx")
    if dst.exists() and not _is_freecloth_onnx(dst):
        raise FreeclothError(f"{dst}: exists and is not a freecloth ONNX export; choose another name")
    info = load_run(run, cache=cache)
    model = load_model(info.run_dir, info.shards, "cpu")
    split = "test" if (info.shards / "test" / "frames.parquet").is_file() else "train"
    ds = FrameDataset(info.shards, split=split)
    take = list(range(min(max(1, frames), len(ds))))
    check = [
        (int(ds.reader.frame_ids[k]), np.array(ds[k]["verts_xyz"]), np.array(ds[k]["verts_transform"])) for k in take
    ]
    meta_in = {
        "subject": info.subject,
        "variant": info.variant,
        "preset": info.preset,
        "step": str(info.step),
        "check_split": split,
    }
    chk, meta = export_onnx(model, dst, check, meta_in, opset=opset)
    if console is not None:
        console.print(
            f"wrote {dst} ({dst.stat().st_size / 1e6:.1f} MB, opset {opset}, onnxruntime {onnxruntime.__version__}): "
            f"max |onnxruntime - torch| {chk.max_abs_diff_points_m:.2e} m on points, "
            f"{chk.max_abs_diff_normals:.2e} on normals, {split} frames {chk.frames}",
            markup=False,
            highlight=False,
        )
    return meta


def _is_freecloth_onnx(path: Path) -> bool:
    """Whether `path` is an ONNX file with freecloth's metadata (one this command may replace)."""
    from model.export.onnx import read_metadata

    if not path.is_file():
        return False
    try:
        return read_metadata(path).get("freecloth.format") is not None
    except FreeclothError:
        return False
