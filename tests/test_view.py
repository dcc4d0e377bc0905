"""`freecloth view` without a browser: colours, layout, what a frame's layers hold (against the Parquet tables read
directly), a run's prediction layer, the self-contained HTML export (its recording decoded) and one-line CLI errors.
The browser side is tests/test_view_browser.py."""

from __future__ import annotations

import base64
import itertools
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pyarrow.parquet as pq
import pytest
import zstandard
from scipy.spatial import cKDTree

from commands.view import (
    LAYERS,
    UNKNOWN_COLOR,
    Layer,
    ViewData,
    column_spacing,
    label_colors,
    layer_colors,
    layer_offsets,
    next_in_sequence,
    resolve_target,
    sequence_span,
)
from pipeline.errors import FreeclothError
from pipeline.readers import LABEL_COLORS, shards_meta

ROOT = Path(__file__).resolve().parents[1]


def tiny_run(demo_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny hybrid run on the small demo subject (2 training steps), trained once per test session (both view test
    modules use it): enough of a model for a prediction to look at."""
    from model.train.config import TrainConfig
    from model.train.loop import train

    run = tmp_path_factory.getbasetemp() / "view-run" / "tiny"
    if not (run / "last.pt").is_file():
        over = {"device": "cpu", "epochs": 1, "checkpoint_every": 0}
        train(TrainConfig.from_preset("tiny").with_overrides(over), demo_shards, run, stop_after=2)
    return run


@pytest.fixture(scope="module")
def view_run(demo_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_run(demo_shards, tmp_path_factory)


@pytest.fixture(scope="module")
def run_data(demo_shards: Path, view_run: Path) -> ViewData:
    return ViewData(demo_shards, view_run)


# --------------------------------------------------------------------------------------------------- pure parts


def test_label_colors_index_the_palette_and_grey_the_unknown() -> None:
    labels = np.array([0, 1, 2, 255, 2, 3], np.uint8)
    got = label_colors(labels)
    for k, lab in enumerate(labels):
        want = LABEL_COLORS[lab] if lab < len(LABEL_COLORS) else UNKNOWN_COLOR
        np.testing.assert_array_equal(got[k], want)
    assert got.dtype == np.uint8 and got.shape == (6, 3)


def test_normal_colours_decode_back_to_the_normals() -> None:
    rng = np.random.default_rng(0)
    n = rng.normal(size=(500, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    layer = Layer(np.zeros_like(n), n, np.zeros(len(n), np.uint8))
    rgb = layer_colors(layer, "normals")
    np.testing.assert_allclose(rgb / 127.5 - 1.0, n, atol=0.5 / 127.5 + 1e-6)  # within half a quantisation step
    axes = layer_colors(Layer(np.zeros((3, 3)), np.eye(3, dtype=np.float32), np.zeros(3, np.uint8)), "normals")
    assert (axes[np.arange(3), np.arange(3)] == 255).all() and (axes[0, 1:] == 128).all()
    with pytest.raises(FreeclothError, match="--colors: unknown colour mode 'hue'"):
        layer_colors(layer, "hue")


def test_sequence_play_order_wraps_inside_each_sequence() -> None:
    seqs = ["rest", "walk", "walk", "walk", "random"]
    assert [sequence_span(seqs, i) for i in range(5)] == [(0, 1), (1, 4), (1, 4), (1, 4), (4, 5)]
    assert [next_in_sequence(seqs, i) for i in range(5)] == [0, 2, 3, 1, 4]


def test_side_by_side_columns_do_not_overlap_on_a_real_frame(run_data: ViewData) -> None:
    frame = run_data.read("test", 0)
    spacing = column_spacing(frame["scan"].points, run_data.up_axis)
    names = list(run_data.layers)
    offsets = layer_offsets(names, "side-by-side", spacing)
    boxes = [(frame[n].points[:, 0] + offsets[n][0]) for n in names]
    for a, b in itertools.pairwise(boxes):
        assert a.max() < b.min(), "columns overlap"
    overlay = layer_offsets(names, "overlay", spacing)
    assert all(not o.any() for o in overlay.values())
    with pytest.raises(FreeclothError, match="--layout: unknown layout 'grid'"):
        layer_offsets(names, "grid", spacing)


# --------------------------------------------------------------------------------------------------------- data


def _table_frame(shards: Path, split: str, table: str, frame_id: int) -> dict[str, np.ndarray]:
    """One frame's rows of a shard table, read with pyarrow alone (no freecloth reader)."""
    files = sorted((shards / split).glob(f"{table}-*.parquet"))
    for f in files:
        t = pq.read_table(f, filters=[("frame", "=", frame_id)])
        if t.num_rows:  # shard schema 3: vectors as one column per component (xyz_0, xyz_1, xyz_2)
            cols = {c: t[c].to_numpy() for c in t.column_names}
            vecs = sorted({c.rpartition("_")[0] for c in cols if c.rpartition("_")[2].isdigit()})
            out = {c: v for c, v in cols.items() if not c.rpartition("_")[2].isdigit()}
            for v in vecs:
                k = sum(c.startswith(v + "_") and c.rpartition("_")[2].isdigit() for c in cols)
                out[v] = np.stack([cols[f"{v}_{i}"] for i in range(k)], axis=1)
            return out
    raise AssertionError(f"frame {frame_id} not in {table}")


def test_layers_hold_the_shard_rows_and_the_cut_map(run_data: ViewData, demo_shards: Path) -> None:
    assert run_data.layers == LAYERS and run_data.subject == shards_meta(demo_shards)["subject"]
    assert run_data.splits == ["train", "test"] and run_data.up_axis == "z"  # anny: Z up
    ids = run_data.frame_ids("test")
    frame = run_data.read("test", 1)
    scan = _table_frame(demo_shards, "test", "scan", ids[1])
    np.testing.assert_array_equal(frame["scan"].points, scan["xyz"].astype(np.float32))
    np.testing.assert_array_equal(frame["scan"].normals, scan["normal"].astype(np.float32))
    np.testing.assert_array_equal(frame["scan"].labels, scan["label"])
    body = _table_frame(demo_shards, "test", "body", ids[1])
    np.testing.assert_array_equal(frame["body"].points, body["xyz"].astype(np.float32))
    with np.load(demo_shards / "subject.npz") as z:
        np.testing.assert_array_equal(frame["body"].labels, z["cutmap"])
    assert run_data.read("test", 1) is frame  # served from the frame cache
    with pytest.raises(FreeclothError, match="--frame: index 99 out of range for 2 'test' frames"):
        run_data.read("test", 99)
    with pytest.raises(FreeclothError, match="--split: 'val' not in"):
        run_data.read("val", 0)


def test_prediction_layer_is_the_models_whole_output_by_branch(run_data: ViewData) -> None:
    pred = run_data.read("test", 0)["prediction"]
    counts = run_data.model.branch_counts()  # N_u, N_d from the cut map and the generator's N_g
    assert len(pred.points) == sum(counts.values()) == len(pred.labels) == len(pred.normals)
    assert [int((pred.labels == k).sum()) for k in range(3)] == list(counts.values())
    np.testing.assert_allclose(np.linalg.norm(pred.normals, axis=1), 1.0, atol=1e-4)
    # the unclothed branch copies the posed body: it lands on the body layer's cut-map-0 points of the same frame
    body = run_data.read("test", 0)["body"]
    d, _ = cKDTree(body.points[body.labels == 0]).query(pred.points[pred.labels == 0])
    assert d.max() < 1e-4


def test_targets_resolve_to_shards_and_runs(demo_shards: Path, view_run: Path, tmp_path: Path) -> None:
    assert resolve_target(str(demo_shards), None, None) == (demo_shards, None)
    shards, run = resolve_target(str(view_run), None, None)
    assert run == view_run and shards.resolve() == demo_shards.resolve()
    with pytest.raises(FreeclothError, match="neither a training run"):
        resolve_target(str(tmp_path), None, None)
    with pytest.raises(FreeclothError, match="not found"):
        resolve_target(str(tmp_path / "gone" / "run"), None, None)


# ------------------------------------------------------------------------------------------------------- export


def decode_export(html: str) -> dict[str, Any]:
    """The recording inside an exported file: viser's embed (base64 of [u64 size][zstd([u64 n][msgpack n]...)])."""
    m = re.search(r'window\.__VISER_EMBED_DATA__="([A-Za-z0-9+/=]+)"', html)
    assert m, "no embedded scene"
    raw = base64.b64decode(m.group(1))
    inner = zstandard.ZstdDecompressor().decompress(raw[8:], max_output_size=int.from_bytes(raw[:8], "little"))
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8 : 8 + n])


def test_export_is_one_offline_file_that_records_every_frame(run_data: ViewData, tmp_path: Path) -> None:
    from commands.viewer import export_html

    out = export_html(run_data, "train", tmp_path / "share" / "view.html", range(3), fps=4.0)
    html = out.read_text()
    assert not list(out.parent.glob(".*.tmp")), "temp file left behind"
    # self-contained: no script, stylesheet or image is loaded from anywhere
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=\"(?!data:)", html)
    assert not re.search(r"https?://(?!www\.w3\.org/2000/svg)", html)
    rec = decode_export(html)
    assert rec["durationSeconds"] == pytest.approx(3 / 4.0)
    clouds: dict[str, list[float]] = {}  # node -> times at which its points were (re)sent
    for t, msg in rec["messages"]:
        if msg["type"] == "PointCloudMessage" or (
            msg["type"] == "SceneNodeUpdateMessage" and "points" in msg["updates"]
        ):
            clouds.setdefault(msg["name"], []).append(t)
    assert set(clouds) == {"/scan", "/prediction"}  # the default layers of a run: GT | prediction
    for name, times in clouds.items():
        assert times == pytest.approx([0.0, 0.25, 0.5]), name  # one update per frame, 1 / fps apart
    again = export_html(run_data, "train", tmp_path / "again.html", range(3), fps=4.0)
    assert again.read_bytes() == out.read_bytes()  # same inputs, same bytes


# ---------------------------------------------------------------------------------------------------------- CLI


def test_command_rejects_bad_options_before_serving(demo_shards: Path, tmp_path: Path) -> None:
    from commands.view import view_command

    cases = [
        ({"layers": ["scan", "mesh"]}, "--layers: unknown layer(s) mesh"),
        ({"layers": ["prediction"]}, "--layers: prediction: only a training run has a prediction"),
        ({"frame": 5, "split": "test"}, "--frame: index 5 out of range for 2 'test' frames"),
        ({"frames": 0}, "--frames: must be >= 1"),
        ({"colors": "hue"}, "--colors: unknown colour mode 'hue'"),
        ({"port": 70000}, "--port: 70000 is not a TCP port"),
    ]
    for kwargs, msg in cases:
        with pytest.raises(FreeclothError) as e:
            view_command(str(demo_shards), export=tmp_path / "x.html", **kwargs)
        assert msg in str(e.value) and "\n" not in str(e.value), kwargs
    assert not (tmp_path / "x.html").exists()


def test_cli_exports_and_reports_bad_input_in_one_line(demo_shards: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    import cli

    out = tmp_path / "v.html"
    args = ["--cache-dir", str(tmp_path), "view", str(demo_shards), "--split", "test", "--frames", "1"]
    r = CliRunner().invoke(cli.app, [*args, "--layers", "scan", "--export", str(out)])
    assert r.exit_code == 0, r.output
    assert out.is_file() and f"wrote {out}" in r.output and "1 'test' frames" in r.output
    assert {m["name"] for _, m in decode_export(out.read_text())["messages"] if m["type"] == "PointCloudMessage"} == {
        "/scan"
    }
    # the real entry point: a user error is one line on stderr and exit 1, no traceback
    bad = [sys.executable, str(ROOT / "cli.py"), "--cache-dir", str(tmp_path), "view", str(tmp_path / "no" / "run")]
    p = subprocess.run(bad, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith("error: ") and "not found" in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_cli_serves_on_loopback_until_ctrl_c(demo_shards: Path, tmp_path: Path) -> None:
    import signal
    import urllib.request

    p = subprocess.Popen(
        [sys.executable, str(ROOT / "cli.py"), "--cache-dir", str(tmp_path), "view", str(demo_shards), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a background child may inherit SIG_IGN
    )
    try:
        line = p.stdout.readline() if p.stdout else ""
        assert line.startswith("freecloth view: http://127.0.0.1:"), (line, p.stderr.read() if p.stderr else "")
        url = line.split()[2]
        with urllib.request.urlopen(url, timeout=10) as r:
            page = r.read().decode()
        # viser's built client, one file: its scripts are inline, nothing to fetch from elsewhere
        assert r.status == 200 and '<div id="root"' in page and not re.search(r"<script[^>]+src=", page)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 0 and "Traceback" not in err, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
