"""``surgical3d view``: the Rerun recording, read back with Rerun's own reader, holds each row's
cameras (pinhole = K, transform = cam2world, RDF), images, depth in metres, and world point
clouds equal to an independent back-projection of the stored depth; a model's prediction sits
beside them under ``world/pred``; bad options are one-line errors and write nothing."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from helpers import cli
from plane_rows import H, W, write_plane_dataset
from typer.testing import CliRunner

from surgical3d.cli import app
from surgical3d.data import StereoPairs
from surgical3d.errors import MissingDependencyError, OptionError
from surgical3d.model import build, save_checkpoint
from surgical3d.view import parse_rows, view_dataset

pytest.importorskip("rerun")
from rerun.encodings.view_dir import ViewDir

pytestmark = pytest.mark.usefixtures("one_torch_thread")

EYES = ("left", "right")
GT_ENTITIES = {
    "/world",
    "/info",
    *(f"/world/{e}{s}" for e in EYES for s in ("", "/image", "/image/rgb", "/image/depth")),
    *(f"/world/points/{e}" for e in EYES),
}
PRED_ENTITIES = {
    "/world/pred/left",
    "/world/pred/left/image",
    "/world/pred/left/image/depth",
    "/world/pred/points/left",
    "/world/pred/points/right",
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Rows 0-1: pseudo-labels (depth only where confident, no right depth); rows 2-4: synthetic
    planes with depth everywhere; a residual rotation between the eyes and arbitrary world poses."""
    root = tmp_path_factory.mktemp("view") / "planes"
    write_plane_dataset(root, [3], split="train")
    write_plane_dataset(root, [2], split="test", source="pseudo", prefix="pseudo", drop_right_depth=True)
    return root


def stored_rows(root: Path) -> list[dict]:
    """Every row of the dataset's shards in file order (the global row order), decoded here."""
    rows = []
    for path in sorted((root / "data").glob("*.parquet")):
        for r in pq.read_table(path).to_pylist():
            eyes = {}
            for e in EYES:
                cell = r[f"{e}_depth"]
                q = None if cell is None else cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
                bgr = cv2.imdecode(np.frombuffer(r[f"{e}_image"]["bytes"], np.uint8), cv2.IMREAD_COLOR)
                eyes[e] = {
                    "K": np.array(r[f"{e}_K"]).reshape(3, 3),
                    "cam2world": np.array(r[f"{e}_cam2world"]).reshape(4, 4),
                    "depth": np.zeros((H, W)) if q is None else q.astype(np.float64) * r["depth_scale"],
                    "rgb": bgr[..., ::-1],
                }
            rows.append({"sample_id": r["sample_id"], "source": r["source"], **eyes})
    return rows


def back_project(eye: dict) -> tuple[np.ndarray, np.ndarray]:
    """(world points (N, 3), RGB (N, 3)) of the pixels with depth, row-major, in float64."""
    v, u = np.nonzero(eye["depth"] > 0)
    d = eye["depth"][v, u]
    cam = (np.linalg.inv(eye["K"]) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)) * d
    T = eye["cam2world"]
    return (T[:3, :3] @ cam + T[:3, 3:]).T, eye["rgb"][v, u]


def read_recording(path: Path) -> dict[str, dict[str, dict[int | None, list]]]:
    """entity → component → {row (None: static): logged value}, with Rerun's reader."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, dict[int | None, list]]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        values = batch.to_pydict()
        times = values.get("row", [None] * chunk.num_rows)
        for f in batch.schema:
            if (f.metadata or {}).get(b"rerun:kind") != b"data":
                continue
            for t, v in zip(times, values[f.name]):
                if v is not None:
                    out.setdefault(chunk.entity_path, {}).setdefault(f.name, {})[t] = v
    return out


def rgba(rgb: np.ndarray) -> list[int]:
    """Rerun's packed colour 0xRRGGBBAA of each RGB row."""
    c = rgb.astype(np.uint64)
    return ((c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | 255).tolist()


def mat(values: list[float]) -> np.ndarray:
    """A Rerun 3 × 3 matrix (stored column-major) as a matrix."""
    return np.array(values, np.float64).reshape(3, 3).T


def test_the_recording_holds_each_row_exactly(dataset, tmp_path):
    res = view_dataset(dataset, tmp_path / "v.rrd", max_points=10_000)
    truth = stored_rows(dataset)
    assert res.rows == [0, 1, 2, 3, 4] and res.path == tmp_path / "v.rrd"
    rec = read_recording(res.path)
    assert GT_ENTITIES <= set(rec) and not any(e.startswith("/world/pred") for e in rec)
    total = 0
    for i, row in enumerate(truth):
        assert row["source"] == ("pseudo" if i < 2 else "synthetic")
        world_dirs = [ViewDir(x).name for x in rec["/world"]["ViewCoordinates:xyz"][i][0]]
        assert world_dirs == (["Right", "Down", "Forward"] if i < 2 else ["Right", "Forward", "Up"])
        assert rec["/info"]["TextDocument:text"][i][0].startswith(f"## row {i}: {row['sample_id']}")
        for e in EYES:
            eye = row[e]
            pin = rec[f"/world/{e}/image"]
            np.testing.assert_allclose(mat(pin["Pinhole:image_from_camera"][i][0]), eye["K"], rtol=1e-7)
            assert pin["Pinhole:resolution"][i][0] == [W, H]
            assert [ViewDir(x).name for x in pin["Pinhole:camera_xyz"][i][0]] == ["Right", "Down", "Forward"]
            tf = rec[f"/world/{e}"]
            np.testing.assert_allclose(mat(tf["Transform3D:mat3x3"][i][0]), eye["cam2world"][:3, :3], atol=1e-7)
            np.testing.assert_allclose(tf["Transform3D:translation"][i][0], eye["cam2world"][:3, 3], atol=1e-7)
            img = rec[f"/world/{e}/image/rgb"]["Image:buffer"][i][0]
            assert np.array_equal(np.array(img, np.uint8).reshape(H, W, 3), eye["rgb"])
            dep = rec[f"/world/{e}/image/depth"]
            assert dep["DepthImage:meter"][i] == [1.0]
            depth = np.frombuffer(bytes(dep["DepthImage:buffer"][i][0]), np.float32).reshape(H, W)
            np.testing.assert_allclose(depth, eye["depth"], atol=1e-9)
            want, colours = back_project(eye)
            pts = rec[f"/world/points/{e}"]
            got = np.array(pts["Points3D:positions"][i], np.float64).reshape(-1, 3)
            assert len(got) == int((eye["depth"] > 0).sum())
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
            assert pts["Points3D:colors"][i] == rgba(colours)
            total += len(got)
    # Pseudo rows: confident pixels only on the left (about half), nothing on the right.
    assert [len(rec["/world/points/right"]["Points3D:positions"][i]) for i in range(5)] == [0, 0, W * H, W * H, W * H]
    assert 0.3 * W * H < len(rec["/world/points/left"]["Points3D:positions"][0]) < 0.7 * W * H
    assert res.points == total


def test_rows_and_the_point_cap(dataset, tmp_path):
    res = view_dataset(dataset, tmp_path / "v.rrd", rows=[3, 1], max_points=500)
    assert res.rows == [1, 3]
    rec = read_recording(res.path)
    assert set(rec["/world/points/left"]["Points3D:positions"]) == {1, 3}
    assert set(rec["/world/left"]["Transform3D:translation"]) == {1, 3}
    truth = stored_rows(dataset)
    for i in (1, 3):
        want, _ = back_project(truth[i]["left"])
        got = np.array(rec["/world/points/left"]["Points3D:positions"][i], np.float64)
        assert len(want) > 500 and len(got) == 500
        # Every point is one of the back-projected pixels, the first and the last kept.
        nearest = np.sqrt(((got[:, None, :] - want[None, :, :]) ** 2).sum(-1)).min(1)
        assert nearest.max() < 1e-6
        np.testing.assert_allclose(got[[0, -1]], want[[0, -1]], atol=1e-6)


def test_a_checkpoint_adds_its_prediction_beside_the_ground_truth(dataset, tmp_path):
    torch.manual_seed(0)
    model = build("tiny")
    ckpt = save_checkpoint(model, tmp_path / "tiny.pth")
    res = view_dataset(dataset, tmp_path / "v.rrd", rows=[0, 2], model=ckpt, resolution=(W, H))
    assert res.checkpoint == str(ckpt) and res.predicted_points == 2 * 2 * W * H
    rec = read_recording(res.path)
    assert GT_ENTITIES | PRED_ENTITIES <= set(rec)
    # The same prediction made here: model on the views at the prediction size, median scaled
    # over view 1's ground-truth pixels, moved into the world by the left pose.
    model.eval()
    for i in (0, 2):
        v1, v2 = StereoPairs(dataset, split=None, resolution=(W, H))[i]
        with torch.no_grad():
            r1, r2 = model({"img": v1["img"][None]}, {"img": v2["img"][None]})
        pts1, pts2 = r1["pts3d"][0].double().numpy(), r2["pts3d_in_other_view"][0].double().numpy()
        m = v1["valid_mask"]
        scale = np.median(v1["depthmap"][m]) / np.median(np.maximum(pts1[..., 2][m], 1e-3))
        assert res.median_scales[(0, 2).index(i)] == pytest.approx(scale, rel=1e-6)
        T = v1["cam2world"].astype(np.float64)
        for eye, pts in (("left", pts1), ("right", pts2)):
            want = (pts.reshape(-1, 3) * scale) @ T[:3, :3].T + T[:3, 3]
            got = np.array(rec[f"/world/pred/points/{eye}"]["Points3D:positions"][i], np.float64)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        depth = rec["/world/pred/left/image/depth"]["DepthImage:buffer"][i][0]
        np.testing.assert_allclose(
            np.frombuffer(bytes(depth), np.float32).reshape(H, W), pts1[..., 2] * scale, rtol=1e-5, atol=1e-7
        )
        np.testing.assert_allclose(
            mat(rec["/world/pred/left/image"]["Pinhole:image_from_camera"][i][0]), v1["camera_intrinsics"], rtol=1e-7
        )
        np.testing.assert_allclose(rec["/world/pred/left"]["Transform3D:translation"][i][0], T[:3, 3], atol=1e-7)
    # Metric mode logs the prediction as it is.
    metric = view_dataset(dataset, tmp_path / "m.rrd", rows=[2], model=model, resolution=(W, H), pred_mode="metric")
    assert metric.median_scales == [1.0] and metric.checkpoint is None


def test_parse_rows():
    assert parse_rows("0,3,5-9") == [0, 3, 5, 6, 7, 8, 9]
    assert parse_rows(" 4 , 2,2-3") == [2, 3, 4]
    for bad in ("", "1,,2", "a", "-1", "3-", "1.5"):
        with pytest.raises(OptionError) as e:
            parse_rows(bad)
        assert str(e.value) == f"--rows = {bad!r}: expected row numbers and ranges, e.g. 0,3,5-9"
    with pytest.raises(OptionError) as e:
        parse_rows("9-5")
    assert str(e.value) == "--rows = '9-5': range 9-5 runs backwards"


def test_bad_options_are_one_line_errors_and_write_nothing(dataset, tmp_path, monkeypatch):
    out = tmp_path / "v.rrd"
    cases = [
        ({"rows": [5]}, "--rows = 5: not a row of the dataset (it has rows 0..4)"),
        ({"rows": []}, "--rows = []: no rows given"),
        ({"max_points": 0}, "--max-points = 0: must be >= 1"),
        ({"pred_mode": "raw"}, "--pred-mode = 'raw': must be one of ['scaled', 'metric']"),
    ]
    for kwargs, message in cases:
        with pytest.raises(OptionError) as e:
            view_dataset(dataset, out, **kwargs)
        assert str(e.value) == message
    shard = sorted((dataset / "data").glob("*.parquet"))[0]
    with pytest.raises(OptionError) as e:
        view_dataset(shard)
    assert str(e.value) == "--out = None: needed when the dataset is not a directory"
    monkeypatch.setitem(sys.modules, "rerun", None)  # what a missing install looks like to import
    with pytest.raises(MissingDependencyError) as e:
        view_dataset(dataset, out)
    assert str(e.value) == "rerun-sdk is not installed: run `pip install 'surgical3d[view]'`"
    assert list(tmp_path.iterdir()) == [] and not (dataset / "view.rrd").exists()


def test_the_command_writes_dataset_view_rrd_and_speaks_one_line_errors(dataset):
    res = cli("view", str(dataset), "--rows", "0,3-4", "-q")
    assert res.returncode == 0, res.stderr
    path = dataset / "view.rrd"
    assert res.stderr.strip() == f"{path}: 3 rows, {_left0(dataset) + 4 * W * H} points; open it with `rerun {path}`"
    assert set(read_recording(path)["/world/left"]["Transform3D:translation"]) == {0, 3, 4}
    path.unlink()
    for rows, message in (
        ("0,x", "--rows = '0,x': expected row numbers and ranges, e.g. 0,3,5-9"),
        ("2-9", "--rows = 5: not a row of the dataset (it has rows 0..4)"),
    ):
        res = CliRunner().invoke(app, ["view", str(dataset), "--rows", rows])  # in this process: no second start
        assert (res.exit_code, res.stderr) == (2, f"error: {message}\n")
    assert not path.exists()


def _left0(root: Path) -> int:
    return int((stored_rows(root)[0]["left"]["depth"] > 0).sum())
