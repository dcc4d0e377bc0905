"""Reports of evaluations: the headline numbers in the paper's units (`summary`, per protocol), the Markdown tables of
one evaluation (`metrics_markdown`: the headline of every protocol side by side, per view, per branch and per region)
and of two side by side (`compare_markdown`). They read the results dict of `model.eval.protocol.evaluate_run` (what
``metrics.json`` holds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

__all__ = ["compare_markdown", "metrics_markdown", "protocol_names", "summary"]


def _fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def protocol_names(results: Mapping[str, Any]) -> list[str]:
    """The protocols of an evaluation, primary first."""
    return list(results.get("protocols", {})) or [str(results.get("primary_protocol", "paper"))]


def _section(results: Mapping[str, Any], protocol: str | None) -> Mapping[str, Any]:
    if protocol is None or "protocols" not in results:
        return results
    if protocol not in results["protocols"]:
        raise KeyError(f"protocol '{protocol}' not evaluated (have: {', '.join(results['protocols'])})")
    return results["protocols"][protocol]


def summary(results: Mapping[str, Any], protocol: str | None = None) -> dict[str, float | None]:
    """The headline numbers of one evaluation under `protocol` (None: the primary), in the paper's units: MSE (1e-2),
    MSE over the foreground (1e-2), CD (1e-4 m²), NML (1e-1), FID, and CD / NML of the loose region (cut-map region
    2 vs scan label 2)."""
    sec = _section(results, protocol)
    o = sec["overall"]
    loose = sec.get("regions", {}).get("generated", {})
    return {
        "MSE (1e-2)": o.get("mse_1e-2"),
        "MSE fg (1e-2)": o.get("mse_fg_1e-2"),
        "MSE vs GT mesh (1e-2)": o.get("mse_mesh_1e-2"),
        "CD (1e-4 m²)": o.get("cd_1e-4"),
        "NML (1e-1)": o.get("nml_1e-1"),
        "FID": o.get("fid"),
        "CD loose (1e-4 m²)": loose.get("cd_1e-4"),
        "NML loose (1e-1)": loose.get("nml_1e-1"),
    }


def _reduction(results: Mapping[str, Any]) -> str:
    n, m = results["n_eval_points"], results["n_output_points"]
    if m > n:
        return f"predictions FPS-reduced from {m:,} to N = {n:,} points"
    return f"predictions kept whole ({m:,} points ≤ N = {n:,}: no FPS)"


def metrics_markdown(results: Mapping[str, Any]) -> str:
    """Markdown report of one evaluation: the headline of every protocol side by side, then per protocol the views,
    and the primary protocol's branches / regions."""
    names = protocol_names(results)
    lines = [
        f"## {results['subject']} — {results['variant']} ({results['run_name']}, preset {results['preset']}, "
        f"step {results['step']})",
        "",
        f"split `{results['split']}`, {results['n_frames']} frames; {_reduction(results)}.",
        "",
    ]
    for name in names:
        sec = _section(results, name)
        r = sec["render"]
        desc = sec.get("description", name)
        lines.append(f"- {desc} (radius {r['radius_px']:.2f} px), views {', '.join(r['views'])}; GT = {r['gt']}.")
    lines += ["", "| metric | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    sums = {n: summary(results, n) for n in names}
    for key in sums[names[0]]:
        label = key
        if key == "FID":
            label = "FID (" + " / ".join(str(_section(results, n)["overall"]["fid_images"]) for n in names) + " images)"
        lines.append(f"| {label} | " + " | ".join(_fmt(sums[n][key]) for n in names) + " |")
    terms = []
    for n in names:
        o = _section(results, n)["overall"]
        terms.append(f"{_fmt(o.get('cd_pred_to_gt_1e-4'))} / {_fmt(o.get('cd_gt_to_pred_1e-4'))}")
    lines.append("| CD pred→GT / GT→pred (1e-4 m²) | " + " | ".join(terms) + " |")
    floors = [_section(results, n)["overall"].get("mse_gt_points_vs_mesh_1e-2") for n in names]
    if any(f is not None for f in floors):
        lines.append("| MSE GT points vs GT mesh (1e-2, splatting floor) | " + " | ".join(map(_fmt, floors)) + " |")
    note = results["fid"].get("note")
    if note and results["overall"].get("fid") is None:
        lines += ["", str(note)]
    for name in names:
        lines += [
            "",
            f"| view ({name}) | MSE (1e-2) | MSE fg (1e-2) | MSE vs GT mesh (1e-2) | FID | FID images |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for v, s in _section(results, name)["views"].items():
            lines.append(
                f"| {v} | {_fmt(s.get('mse_1e-2'))} | {_fmt(s.get('mse_fg_1e-2'))} | {_fmt(s.get('mse_mesh_1e-2'))} | "
                f"{_fmt(s.get('fid'), 2)} | {s.get('fid_images', 0)} vs {s.get('fid_images', 0)} |"
            )
    lines += _parts_markdown(results, names[0])
    return "\n".join(lines) + "\n"


def _parts_markdown(results: Mapping[str, Any], name: str) -> list[str]:
    """The per-branch / per-region tables of one protocol."""
    sec = _section(results, name)
    lines: list[str] = []
    if sec.get("branches") == sec.get("regions"):  # hybrid: every point's branch is its region
        tables = [("branches", "output branch = cut-map region")]
    else:
        tables = [("branches", "output branch"), ("regions", "cut-map region")]
    for by, title in tables:
        if not sec.get(by):
            continue
        lines += [
            "",
            f"| {title} ({name}) | vs GT scan label | pred points | GT points | CD (1e-4 m²) | pred→GT | GT→pred | "
            "NML (1e-1) |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for part, s in sec[by].items():
            lines.append(
                f"| {part} | {s['scan_label']} ({s['gt']}) | {s['n_pred']:.0f} | {s['n_gt']:.0f} | "
                f"{_fmt(s['cd_1e-4'])} | {_fmt(s['cd_pred_to_gt_1e-4'])} | {_fmt(s['cd_gt_to_pred_1e-4'])} | "
                f"{_fmt(s['nml_1e-1'])} |"
            )
    if not sec.get("branches"):
        lines += ["", f"per-branch scores: {results['labels']}"]
    return lines


def compare_markdown(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    """Side-by-side Markdown table of two evaluations (e.g. hybrid vs deform-only): the headline metrics of each
    under every protocol both have, b − a, and which is better (all metrics: lower is better)."""
    name_a = f"{a['variant']} ({a['run_name']})"
    name_b = f"{b['variant']} ({b['run_name']})"
    who = a["subject"] if a["subject"] == b["subject"] else f"{a['subject']} vs {b['subject']}"
    lines = [f"## {who}: {name_a} vs {name_b}, split `{a['split']}`", ""]
    if a["frames"] != b["frames"] or a["render"]["views"] != b["render"]["views"]:
        lines += ["note: the two evaluations cover different frames or views; the numbers are not comparable.", ""]
    lines += [
        f"| metric (lower is better) | protocol | {name_a} | {name_b} | B − A | better |",
        "|---|---|---:|---:|---:|---|",
    ]
    names = [n for n in protocol_names(a) if n in protocol_names(b)]
    for proto in names:
        sa, sb = summary(a, proto), summary(b, proto)
        for key in sa:
            va, vb = sa[key], sb[key]
            label = key
            if key == "FID":
                na, nb = (_section(x, proto)["overall"]["fid_images"] for x in (a, b))
                label = f"FID ({na} / {nb} images)"
            if va is None or vb is None:
                lines.append(f"| {label} | {proto} | {_fmt(va)} | {_fmt(vb)} | – | – |")
                continue
            close = math.isclose(va, vb, rel_tol=1e-9, abs_tol=1e-12)
            better = "=" if close else (a["variant"] if va < vb else b["variant"])
            lines.append(f"| {label} | {proto} | {_fmt(va)} | {_fmt(vb)} | {vb - va:+.3f} | {better} |")
    for proto in names:
        va_views, vb_views = _section(a, proto)["views"], _section(b, proto)["views"]
        views = [v for v in va_views if v in vb_views]
        if views:
            lines += ["", f"| view: MSE (1e-2), {proto} | {name_a} | {name_b} | B − A |", "|---|---:|---:|---:|"]
            for v in views:
                va, vb = va_views[v].get("mse_1e-2"), vb_views[v].get("mse_1e-2")
                d = "–" if va is None or vb is None else f"{vb - va:+.3f}"
                lines.append(f"| {v} | {_fmt(va)} | {_fmt(vb)} | {d} |")
    return "\n".join(lines) + "\n"
