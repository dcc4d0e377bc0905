"""Where a user's ReSynth files are: the folder layouts of POP's and FreeCloth's READMEs, resolved once, with every
path that was searched kept for the error messages and for ``freecloth subjects --check``.

Pure pathlib (no numpy): the DAG declaration imports it to put the resolved files into the artifact keys.

Layouts accepted (``resynth.root`` is the data folder, ``resynth.uv_assets`` the assets folder)
-----------------------------------------------------------------------------------------------
- FreeCloth (its README and ``scripts/download_resynth.sh``, which moves ``packed/*`` up):
  ``<root>/<subject>/{train,test}/<subject>*.npz`` with ``<root>/minimal_body_shape/<subject>.obj``,
  ``<root>/cut_map.pkl`` and ``<root>/faces_mask.pkl`` beside the subject folders; assets flat:
  ``assets/uv_mask256_with_faceid_smplx.npy``, ``assets/bary_coords_smplx_uv256.npy`` (no faces file: FreeCloth
  takes the faces from the SMPL-X model's ``f``).
- POP (its README): ``<root>/packed/<subject>/{train,test,val}/*.npz`` (``<root>`` = ``data/resynth``, or ``<root>``
  may be the ``packed`` folder itself); assets in subfolders: ``assets/uv_masks/uv_mask256_with_faceid_smplx.npy``,
  ``assets/bary_coords_uv_map/bary_coords_smplx_uv256.npy``, ``assets/smplx_faces.npy``.
The assets folder may also be a checkout of either repository (its ``assets/`` is searched). Helper files
(``minimal_body_shape/``, ``cut_map.pkl``) are searched in ``<root>``, in the folder holding the subject folder, and
in the parent of a ``packed`` root. The UV file names carry the raster side R (``body.uv_resolution``, 256 for
FreeCloth).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pipeline.errors import FreeclothError

FACES_FILE = "smplx_faces.npy"
CUT_MAP_FILE = "cut_map.pkl"
FACES_MASK_FILE = "faces_mask.pkl"
MINIMAL_BODY_DIR = "minimal_body_shape"
FACE_PART_FILE = "smplx_face_part.json"  # FreeCloth's face lists per region, beside its UV rasters
SPLITS_READ: tuple[str, ...] = ("train", "test")  # FreeCloth reads these two; POP's `val` is reported, not read
Canonical = Literal["subject", "template"]


def uv_file_names(resolution: int = 256) -> tuple[str, str]:
    """The (face-id mask, barycentrics) file names of an R x R raster, as POP and FreeCloth name them."""
    return f"uv_mask{resolution}_with_faceid_smplx.npy", f"bary_coords_smplx_uv{resolution}.npy"


def _unique(paths: list[Path]) -> tuple[Path, ...]:
    out: list[Path] = []
    for p in paths:
        if p not in out:
            out.append(p)
    return tuple(out)


def _searched(paths: tuple[Path, ...]) -> str:
    return ", ".join(str(p) for p in paths)


# --------------------------------------------------------------------------------------------------------------------
# UV assets


@dataclass(frozen=True)
class UVFiles:
    """The UV asset files found. mask, bary: the raster files; faces: ``smplx_faces.npy`` or None (FreeCloth's
    layout: the faces are the SMPL-X model's ``f``); layout: 'pop' (subfolders) or 'freecloth' (flat);
    folder: the assets folder as given (resynth.uv_assets)."""

    folder: Path
    mask: Path
    bary: Path
    faces: Path | None
    layout: Literal["pop", "freecloth"]

    def files(self) -> dict[str, Path]:
        out = {"uv_mask": self.mask, "uv_bary": self.bary}
        if self.faces is not None:
            out["uv_faces"] = self.faces
        return out


def find_uv_files(folder: Path | str, resolution: int = 256) -> UVFiles:
    """Find the UV assets in POP's or FreeCloth's layout under `folder` (or its ``assets/``), see the module
    docstring. A missing raster file is a FreeclothError naming every path searched."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FreeclothError(f"{folder}: UV assets folder not found (resynth.uv_assets)")
    mask_name, bary_name = uv_file_names(resolution)
    searched: list[Path] = []
    for base in (folder, folder / "assets"):
        flat_mask, flat_bary = base / mask_name, base / bary_name
        pop_mask, pop_bary = base / "uv_masks" / mask_name, base / "bary_coords_uv_map" / bary_name
        searched += [flat_mask, pop_mask, flat_bary, pop_bary]
        mask = flat_mask if flat_mask.is_file() else pop_mask if pop_mask.is_file() else None
        bary = flat_bary if flat_bary.is_file() else pop_bary if pop_bary.is_file() else None
        if mask is None and bary is None:
            continue
        if mask is None or bary is None:
            missing = (flat_mask, pop_mask) if mask is None else (flat_bary, pop_bary)
            raise FreeclothError(
                f"{base}: resynth.uv_assets: {missing[0].name} not found (searched: {_searched(missing)})"
            )
        faces = base / FACES_FILE
        layout: Literal["pop", "freecloth"] = "pop" if mask == pop_mask else "freecloth"
        return UVFiles(folder, mask, bary, faces if faces.is_file() else None, layout)
    raise FreeclothError(
        f"{folder}: resynth.uv_assets: no {mask_name} / {bary_name} (R = body.uv_resolution = {resolution}; "
        f"searched: {_searched(tuple(searched))})"
    )


def face_part_file(folder: Path | str, resolution: int = 256) -> Path | None:
    """FreeCloth's smplx_face_part.json beside the UV mask (its flat assets/), or None when it is not there."""
    p = find_uv_files(folder, resolution).mask.parent / FACE_PART_FILE
    return p if p.is_file() else None


# --------------------------------------------------------------------------------------------------------------------
# Data folder: subject, canonical body, cut map


@dataclass(frozen=True)
class ResynthLayout:
    """A subject's data files. subject_dir: ``<root>/<subject>`` or ``<root>/packed/<subject>``; layout: 'freecloth'
    or 'pop' (the subject sits under ``packed/``); data_dirs: where the helper files were searched;
    minimal_body / cut_map: the files found (None when absent) with the paths searched; cut_map_explicit: the
    manifest named the cut map (resynth.cut_map) rather than it being found beside the subject folders;
    extra_splits: split folders present but not read (POP's ``val``)."""

    root: Path
    subject: str
    subject_dir: Path
    layout: Literal["freecloth", "pop"]
    data_dirs: tuple[Path, ...]
    minimal_body: Path | None
    minimal_body_searched: tuple[Path, ...]
    cut_map: Path | None
    cut_map_searched: tuple[Path, ...]
    cut_map_explicit: bool
    extra_splits: tuple[str, ...]

    def canonical_body(self, canonical: Canonical) -> Path | None:
        """The OBJ that gives the canonical body, or None for the SMPL-X template. canonical 'subject' (default)
        requires ``minimal_body_shape/<subject>.obj``: without it the network's canonical inputs would belong to
        another body, so that is an error naming every path searched, unless the manifest says 'template'."""
        if canonical == "template":
            return None
        if self.minimal_body is None:
            searched = _searched(self.minimal_body_searched)
            raise FreeclothError(
                f"{MINIMAL_BODY_DIR}/{self.subject}.obj: not found (searched: {searched}); "
                "it ships in FreeCloth's resynth_helper.tar.gz - or set resynth.canonical: template to use the "
                "SMPL-X template body instead (another body than the subject's)"
            )
        return self.minimal_body


def find_subject_dir(root: Path | str, subject: str) -> tuple[Path, tuple[Path, ...]]:
    """(the subject folder, the candidates searched): ``<root>/<subject>``, then ``<root>/packed/<subject>``."""
    root = Path(root)
    if not root.is_dir():
        raise FreeclothError(f"{root}: ReSynth root folder not found (resynth.root)")
    cands = (root / subject, root / "packed" / subject)
    for c in cands:
        if c.is_dir():
            return c, cands
    raise FreeclothError(
        f"{cands[0]}: subject folder not found (resynth.root / resynth.subject; searched: {_searched(cands)})"
    )


def resolve_layout(root: Path | str, subject: str, cut_map: Path | str | None = None) -> ResynthLayout:
    """Resolve a subject's data files (module docstring). cut_map: the manifest's resynth.cut_map; when None,
    ``cut_map.pkl`` is looked for beside the subject folders (where FreeCloth's README puts it). An explicit path
    that does not exist is an error."""
    root = Path(root)
    subject_dir, _ = find_subject_dir(root, subject)
    layout: Literal["freecloth", "pop"] = "pop" if subject_dir.parent.name == "packed" else "freecloth"
    dirs = [root, subject_dir.parent]
    if root.name == "packed":
        dirs.append(root.parent)
    if subject_dir.parent.name == "packed":
        dirs.append(subject_dir.parent.parent)
    data_dirs = _unique(dirs)
    body_cands = tuple(d / MINIMAL_BODY_DIR / f"{subject}.obj" for d in data_dirs)
    minimal = next((p for p in body_cands if p.is_file()), None)
    if cut_map is not None:
        cm = Path(cut_map)
        if not cm.is_file():
            raise FreeclothError(f"{cm}: file not found (resynth.cut_map)")
        cut_cands: tuple[Path, ...] = (cm,)
        found: Path | None = cm
    else:
        cut_cands = tuple(d / CUT_MAP_FILE for d in data_dirs)
        found = next((p for p in cut_cands if p.is_file()), None)
    extra = tuple(sorted(p.name for p in subject_dir.iterdir() if p.is_dir() and p.name not in SPLITS_READ))
    return ResynthLayout(
        root=root,
        subject=subject,
        subject_dir=subject_dir,
        layout=layout,
        data_dirs=data_dirs,
        minimal_body=minimal,
        minimal_body_searched=body_cands,
        cut_map=found,
        cut_map_searched=cut_cands,
        cut_map_explicit=cut_map is not None,
        extra_splits=extra,
    )


@dataclass(frozen=True)
class CutmapChoice:
    """How a ReSynth subject's cut map source was chosen. source: 'ours' | 'official'; why: one line for the user;
    cut_map: FreeCloth's cut_map.pkl when found (named in resynth.cut_map or beside the subject folders)."""

    source: Literal["ours", "official"]
    why: str
    cut_map: Path | None


def resynth_cutmap_choice(s: Any) -> CutmapChoice:
    """stages.cutmap.source of a ReSynth subject: as written, else 'official' when FreeCloth's cut_map.pkl is there
    (what a FreeCloth user expects), else 'ours'. 'official' without the file is an error naming the paths searched.
    s: a `pipeline.subject.Subject` with a resynth section."""
    from pipeline.errors import ManifestError

    assert s.resynth is not None
    lay = resolve_layout(s.resynth.root, s.resynth.subject, s.resynth.cut_map)
    choice = s.cutmap_source()
    searched = ", ".join(str(p) for p in lay.cut_map_searched)
    if choice == "official" and lay.cut_map is None:
        raise ManifestError(f"{s.id}: stages.cutmap.source: 'official' needs cut_map.pkl (searched: {searched})")
    if choice is not None:
        return CutmapChoice(source=choice, why="as written in the manifest", cut_map=lay.cut_map)
    if lay.cut_map is not None:
        return CutmapChoice(source="official", why=f"default: {lay.cut_map} is there", cut_map=lay.cut_map)
    return CutmapChoice(source="ours", why=f"default: no cut_map.pkl found (searched: {searched})", cut_map=None)
