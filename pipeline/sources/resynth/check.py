"""``freecloth subjects --check ID`` for ReSynth subjects: every file the pipeline would read, found where and with
which shapes and counts, and the choices it will make (cut map source, canonical body, normals, part rule), before
any work. Problems are collected (each a one-line message naming the file and field), not raised, so a user sees
them all at once.

Every frame is read as the frames stage reads it (keys, dtypes, shapes, finiteness, the zip CRCs), so a frame the
check passes is one preprocessing accepts; reading an npz is cheap next to preprocessing it. A bad input never stops
the check: each part runs on whatever the others could read.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.sources.resynth.layout import (
    FACES_MASK_FILE,
    SPLITS_READ,
    ResynthLayout,
    resolve_layout,
    resynth_cutmap_choice,
)


class Progress(Protocol):
    """What the check reports while it reads the frames (a bar in ``freecloth subjects --check``)."""

    def total(self, n: int) -> None: ...

    def advance(self) -> None: ...


@dataclass
class CheckReport:
    """findings: (item, status 'ok' | 'warn' | 'error', text) rows in reading order; choices: what the pipeline
    will do, each with the manifest key that changes it."""

    subject: str
    findings: list[tuple[str, str, str]] = field(default_factory=list)
    choices: dict[str, str] = field(default_factory=dict)

    def add(self, item: str, status: str, text: str) -> None:
        self.findings.append((item, status, text))

    @property
    def ok(self) -> bool:
        return all(s != "error" for _, s, _ in self.findings)

    def as_dict(self) -> dict[str, Any]:
        return {
            "subject": self.subject,
            "ok": self.ok,
            "findings": [{"item": i, "status": s, "text": t} for i, s, t in self.findings],
            "choices": self.choices,
        }


def npz_headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{member: (shape, dtype)} of an npz from the npy headers alone (nothing decompressed beyond the header)."""
    out: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    try:
        with zipfile.ZipFile(path) as z:
            for name in z.namelist():
                if not name.endswith(".npy"):
                    continue
                with z.open(name) as fh:
                    version = np.lib.format.read_magic(fh)
                    read = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read(fh)
                out[name[:-4]] = (tuple(shape), np.dtype(dtype))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise FreeclothError(f"{path}: not a readable .npz file ({e})") from None
    return out


def _frame_files(lay: ResynthLayout) -> dict[str, list[Path]]:
    """{split: the frame files FreeCloth globs, sorted} for the splits that exist."""
    out = {}
    for split in SPLITS_READ:
        d = lay.subject_dir / split
        if d.is_dir():
            out[split] = sorted(p for p in d.glob(f"{lay.subject}*.npz") if p.is_file())
    return out


def _read_frame(path: Path, n_v: int | None) -> tuple[int, tuple[int, ...], float]:
    """Read one frame exactly as the frames stage does (keys, dtypes, shapes, finiteness, every CRC): (scan points S,
    vtransf block shape, its near-canonical distance). Raises FreeclothError naming the file and field."""
    from pipeline.sources.resynth.frames import load_resynth_frame, rotation_distance

    block = npz_headers(path).get("vtransf", ((), np.dtype(np.float32)))[0][1:]  # the header: (3, 3) or (4, 4)
    try:
        fr = load_resynth_frame(path, n_vertices=n_v)
    except FreeclothError:
        raise
    except Exception as e:  # a damaged file may fail in ways the reader does not name: still this file's problem
        raise FreeclothError(f"{path}: unreadable ({type(e).__name__}: {' '.join(str(e).split())[:200]})") from None
    return len(fr.scan_points), tuple(block), rotation_distance(fr.rotations)


def _check_frames(rep: CheckReport, lay: ResynthLayout, n_v: int | None, progress: Progress | None) -> None:
    subject = lay.subject
    files = _frame_files(lay)
    if progress is not None:
        progress.total(sum(len(f) for f in files.values()))
    best: tuple[float, str] | None = None
    for split in SPLITS_READ:
        d = lay.subject_dir / split
        if split not in files:
            rep.add(f"frames/{split}", "error", f"{d}: split folder not found")
            continue
        other = [p for p in d.glob("*.npz") if not p.name.startswith(subject)]
        problems, scan_sizes, vt_shapes = [], set(), set()
        for p in files[split]:
            try:
                n_s, block, dist = _read_frame(p, n_v)
            except FreeclothError as e:
                problems.append(str(e))
                continue
            finally:
                if progress is not None:
                    progress.advance()
            scan_sizes.add(n_s)
            vt_shapes.add(block)
            if split == "train" and (best is None or dist < best[0]):
                best = (dist, p.name)
        if not files[split]:
            rep.add(f"frames/{split}", "error", f"{d}: no {subject}*.npz frame files")
            continue
        sizes = f"S = {min(scan_sizes)}" + (f"..{max(scan_sizes)}" if len(scan_sizes) > 1 else "") if scan_sizes else ""
        vts = "/".join(f"(V, {a}, {b})" for a, b in sorted(vt_shapes))
        n_ok = len(files[split]) - len(problems)
        rep.add(
            f"frames/{split}",
            "ok" if not problems else "error",
            f"{len(files[split])} files in {d} ({n_ok} readable); scan_pc {sizes}; vtransf {vts}",
        )
        for msg in problems:  # every one: the user fixes them all in one go
            rep.add(f"frames/{split}", "error", msg)
        if other:
            rep.add(f"frames/{split}", "warn", f"{len(other)} .npz not named {subject}*.npz: not read (as FreeCloth)")
    for split in lay.extra_splits:
        n = len(list((lay.subject_dir / split).glob("*.npz")))
        rep.add(f"frames/{split}", "warn", f"{n} files: not read (FreeCloth reads train and test only)")
    if best is not None:
        rep.choices["cut-map frame"] = f"{best[1]} (nearest-canonical train frame, {best[0]:.4f} rad)"


def _guard(rep: CheckReport, item: str, fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except FreeclothError as e:
        rep.add(item, "error", str(e))
        return None


def check_resynth(subject: Any, progress: Progress | None = None) -> CheckReport:
    """Check a ReSynth subject's files (see the module docstring). subject: a validated ``pipeline.subject.Subject``
    with source 'resynth'; progress: told the number of frame files, then each one read."""
    from pipeline.sources.resynth.layout import find_uv_files

    spec, body = subject.resynth, subject.body
    rep = CheckReport(subject.id)
    lay = _guard(rep, "data folder", lambda: resolve_layout(spec.root, spec.subject, spec.cut_map))
    if lay is not None:
        rep.add(
            "data folder", "ok", f"{lay.subject_dir} ({'POP, under packed/' if lay.layout == 'pop' else 'FreeCloth'})"
        )
    model = _guard(rep, "SMPL-X model", lambda: _check_model(rep, body.model_path))
    n_v = model.n_vertices if model is not None else None
    if lay is not None:
        _check_frames(rep, lay, n_v, progress)
    uv_files = _guard(rep, "UV assets", lambda: find_uv_files(spec.uv_assets, body.uv_resolution))
    uv = (
        _guard(rep, "UV assets", lambda: _check_uv(rep, spec.uv_assets, body.uv_resolution, model, spec))
        if uv_files
        else None
    )
    canonical = None
    if lay is not None:
        canonical = _check_canonical(rep, lay, spec.canonical, model)
        _check_cut_map(rep, lay, subject, uv)
    _check_choices(rep, subject, model, uv, canonical)
    return rep


def _check_model(rep: CheckReport, model_path: Any) -> Any:
    from pipeline.body.smplx import load_smplx_model

    m = load_smplx_model(model_path)
    extra = ", ".join(
        n for n, ok in (("kintree_table", m.parents is not None), ("vt/ft", m.corner_uvs is not None)) if ok
    )
    rep.add(
        "SMPL-X model",
        "ok",
        f"{m.path}: v_template {m.v_template.shape}, f {m.faces.shape}, weights {m.weights.shape}"
        + (f"; {extra}" if extra else ""),
    )
    return m


def _check_uv(rep: CheckReport, folder: Any, resolution: int, model: Any, spec: Any) -> Any:
    from pipeline.sources.resynth.assets import load_uv_assets

    uv = load_uv_assets(folder, resolution, model)
    n_faces = len(np.unique(uv.points.face))
    rep.add(
        "UV assets",
        "ok",
        f"{uv.layout} layout: {uv.mask_path} {uv.face_image.shape}, {uv.bary_path} ({resolution**2}, 3): "
        f"{len(uv.points)} body points on {n_faces} of {len(uv.faces)} faces; faces from {uv.faces_path}",
    )
    _guard(rep, "face parts", lambda: _note_face_parts(rep, uv, model, spec))
    return uv


def _note_face_parts(rep: CheckReport, uv: Any, model: Any, spec: Any) -> None:
    """FreeCloth's assets/smplx_face_part.json: read (resynth.face_parts 'official', the default) it gives the
    unclothed and leg parts; on the real assets its head + hand + feet faces hold exactly the paper's N_u = 13,240
    body points. Reports the counts it changes against the skinning rule."""
    from pipeline.body.parts import point_parts
    from pipeline.sources.resynth.assets import load_face_parts, part_counts, parts_from_face_lists
    from pipeline.sources.resynth.layout import FACE_PART_FILE

    path = uv.mask_path.parent / FACE_PART_FILE
    if not path.is_file():
        rep.choices["face parts"] = f"skinning rule (no {FACE_PART_FILE} beside the UV mask) [resynth.face_parts]"
        return
    if spec.face_parts != "official":
        rep.add("face parts", "warn", f"{path}: not read [resynth.face_parts: skinning]")
        rep.choices["face parts"] = "skinning rule (as written) [resynth.face_parts: official | skinning]"
        return
    if model is None:
        rep.add("face parts", "warn", f"{path}: not checked (the SMPL-X model did not read)")
        return
    lists = load_face_parts(path, uv.faces, model.v_template)
    skin_v = model.vertex_parts(spec.part_rule)
    _, bp_part = parts_from_face_lists(lists, uv.faces, skin_v, uv.points.face, uv.points.bary)
    skin = point_parts(skin_v, uv.faces, uv.points.face, uv.points.bary)
    got, base = part_counts(bp_part), part_counts(skin)
    legs = ", ".join(f"{k} {v} ({base[k]})" for k, v in got.items() if k != "unclothed")
    rep.add(
        "face parts",
        "ok",
        f"{path}: unclothed (head/hand/feet) {got['unclothed']} body points (skinning rule: {base['unclothed']}); "
        f"legs {legs}; {int(np.sum(bp_part != skin))} of {len(skin)} body points change part",
    )
    rep.choices["face parts"] = f"{path} (default: it is there) [resynth.face_parts: official | skinning]"


def _check_canonical(rep: CheckReport, lay: ResynthLayout, canonical: str, model: Any) -> np.ndarray | None:
    """The canonical body's vertices when they read (the template's for 'template'), else None (reported)."""
    from pipeline.body.smplx import load_obj_vertices

    v = None
    if lay.minimal_body is not None:
        v = _guard(
            rep, "canonical body", lambda: load_obj_vertices(lay.minimal_body, model.n_vertices if model else None)
        )
        if v is not None:
            rep.add("canonical body", "ok", f"{lay.minimal_body}: {len(v)} vertices")
    path = _guard(rep, "canonical body", lambda: lay.canonical_body(canonical))  # type: ignore[arg-type]
    if canonical == "template":
        rep.choices["canonical body"] = "SMPL-X v_template [resynth.canonical: template]"
        return model.v_template if model is not None else None
    if path is not None:
        rep.choices["canonical body"] = f"{path} [resynth.canonical: subject]"
    return v


def _check_cut_map(rep: CheckReport, lay: ResynthLayout, subject: Any, uv: Any) -> None:
    from pipeline.sources.resynth.cutmap import load_cut_map

    if lay.cut_map is None:
        rep.add("cut map", "warn", f"no cut_map.pkl (searched: {', '.join(map(str, lay.cut_map_searched))})")
    else:
        n = len(uv.points) if uv is not None else None
        labels = _guard(rep, "cut map", lambda: load_cut_map(lay.cut_map, lay.subject, n))
        if labels is not None:
            c = np.bincount(labels, minlength=3)
            rep.add(
                "cut map",
                "ok",
                f"{lay.cut_map}: {len(labels)} labels (unclothed {c[0]}, deformed {c[1]}, generated {c[2]})",
            )
    fm = [d / FACES_MASK_FILE for d in lay.data_dirs if (d / FACES_MASK_FILE).is_file()]
    if fm:
        rep.add("faces mask", "warn", f"{fm[0]}: not read (FreeCloth uses it only for uv_resample at test time)")


def _check_choices(rep: CheckReport, subject: Any, model: Any, uv: Any, canonical: np.ndarray | None) -> None:
    from pipeline.body.parts import point_parts
    from pipeline.body.points import point_normals

    source = _guard(rep, "cut map", lambda: resynth_cutmap_choice(subject).source)
    if source is not None:
        how = (
            "as written"
            if subject.cutmap_source()
            else "default: " + ("the file is there" if source == "official" else "no file")
        )
        rep.choices["cut map source"] = f"{source} ({how}) [stages.cutmap.source: ours | official]"
    spec, normals = subject.resynth, subject.body.normals or "face"
    text = (
        f"{normals} ({'as written' if subject.body.normals else 'default for ReSynth'}) [body.normals: face | vertex]"
    )
    rule = spec.part_rule
    rule_text = f"{rule} [resynth.part_rule: skirt | dominant]"
    if canonical is not None and uv is not None and int(uv.faces.max()) < len(canonical):
        fn = point_normals(canonical, uv.faces, uv.points, "face").astype(np.float64)
        vn = point_normals(canonical, uv.faces, uv.points, "vertex").astype(np.float64)
        ang = np.degrees(np.arccos(np.clip((fn * vn).sum(axis=1), -1.0, 1.0)))
        p95 = np.percentile(ang, 95)
        text += f"; face vs vertex normals at the body points: mean {ang.mean():.1f}, p95 {p95:.1f}, "
        text += f"max {ang.max():.1f} deg"
    else:
        text += "; face vs vertex normals not measured (the canonical body or the UV assets did not read)"
    if model is not None and uv is not None:
        pts = {
            r: point_parts(model.vertex_parts(r), uv.faces, uv.points.face, uv.points.bary)
            for r in ("skirt", "dominant")
        }
        changed = int(np.sum(pts["skirt"] != pts["dominant"]))
        rule_text += f"; {changed} of {len(uv.points)} body points get another part under the other rule"
    rep.choices["normals"] = text
    rep.choices["part rule"] = rule_text
