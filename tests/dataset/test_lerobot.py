"""LeRobotDataset v3.0 written by surgical3d.dataset.lerobot: round trip, independent reads with
Hugging Face datasets / pandas, stats against plain numpy, padding, determinism, roll-over and
the validator's exact problem lines."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from surgical3d.dataset.lerobot import (
    LeRobotReader,
    finalize_lerobot,
    is_lerobot_dataset,
    validate_lerobot,
    write_episode,
)
from surgical3d.errors import DatasetError

FPS = 10
H, W = 12, 16
LENGTHS = (5, 4, 6)
TASKS = ("pick up the peg", "hand over the needle", "pick up the peg")
FEATURES = {
    "observation.images.left": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
    "observation.images.right": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": [10], "names": None},
    "action": {"dtype": "float32", "shape": [7], "names": None},
    "privileged.phase": {"dtype": "int64", "shape": [1], "names": None},
    "privileged.success": {"dtype": "bool", "shape": [1], "names": None},
    "camera.cam2world_left": {"dtype": "float32", "shape": [16], "names": None},
}
IMAGES = ("observation.images.left", "observation.images.right")
DEFAULTS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def make_frames(e: int) -> dict[str, np.ndarray]:
    """Episode ``e``'s frames: seeded noise, so every value is distinct and nothing is constant."""
    rng = np.random.default_rng(100 + e)
    T = LENGTHS[e]
    return {
        "observation.images.left": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        "observation.images.right": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        "observation.state": rng.normal(size=(T, 10)).astype(np.float32),
        "action": rng.normal(size=(T, 7)).astype(np.float32),
        "privileged.phase": rng.integers(0, 4, (T, 1)).astype(np.int64),
        "privileged.success": rng.integers(0, 2, (T, 1)).astype(bool),
        "camera.cam2world_left": rng.normal(size=(T, 16)).astype(np.float32),
    }


FRAMES = [make_frames(e) for e in range(len(LENGTHS))]


def build(tmp: Path, order=(0, 1, 2), **kw) -> Path:
    staging, root = tmp / "staging", tmp / "ds"
    for e in order:
        write_episode(staging, e, FRAMES[e], FEATURES, TASKS[e], FPS)
    finalize_lerobot(root, FEATURES, FPS, "surgical3d_psm", staging, **kw)
    return root


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("lerobot"))


@pytest.fixture
def copy(ds, tmp_path) -> Path:
    """A private copy of the dataset, to corrupt."""
    return Path(shutil.copytree(ds, tmp_path / "ds"))


def rewrite(path: Path, table: pa.Table) -> None:
    pq.write_table(table, path)


# --------------------------------------------------------------------------- round trip


def test_round_trip_is_bit_exact_and_valid(ds):
    assert validate_lerobot(ds) == []
    assert is_lerobot_dataset(ds)
    r = LeRobotReader(ds)
    assert r.num_frames == sum(LENGTHS) == 15
    assert r.fps == FPS
    assert r.tasks == ["pick up the peg", "hand over the needle"]
    assert [e["length"] for e in r.episodes] == list(LENGTHS)
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in r.episodes] == [(0, 5), (5, 9), (9, 15)]
    start = 0
    for e, frames in enumerate(FRAMES):
        got = r.episode(e)
        T = LENGTHS[e]
        for key, want in frames.items():
            assert got[key].dtype == want.dtype and got[key].shape == want.shape, key
            assert np.array_equal(got[key], want), key
        assert np.array_equal(got["frame_index"][:, 0], np.arange(T))
        assert np.array_equal(got["episode_index"][:, 0], np.full(T, e))
        assert np.array_equal(got["index"][:, 0], np.arange(start, start + T))
        assert np.array_equal(got["task_index"][:, 0], np.full(T, [0, 1, 0][e]))
        # float32(frame_index / fps): 0.1, 0.2, ... as float32, not float32(0.1) * i
        assert got["timestamp"].dtype == np.float32
        assert [float(t) for t in got["timestamp"][:, 0]] == [float(np.float32(i / FPS)) for i in range(T)]
        one = r.frame(start + 2)
        assert np.array_equal(one["action"], frames["action"][2])
        assert np.array_equal(one["observation.images.right"], frames["observation.images.right"][2])
        assert one["index"].tolist() == [start + 2]
        start += T


def test_info_json_has_every_dataset_info_field(ds):
    info = json.loads((ds / "meta/info.json").read_text())
    assert {k: v for k, v in info.items() if k != "features"} == {
        "codebase_version": "v3.0",
        "robot_type": "surgical3d_psm",
        "total_episodes": 3,
        "total_frames": 15,
        "total_tasks": 2,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": 10,
        "splits": {"train": "0:3"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
    }
    assert list(info["features"]) == [*FEATURES, *DEFAULTS]
    assert info["features"]["observation.images.left"] == FEATURES["observation.images.left"]
    for key in DEFAULTS:
        dtype = "float32" if key == "timestamp" else "int64"
        assert info["features"][key] == {"dtype": dtype, "shape": [1], "names": None}
    assert sorted(p.relative_to(ds).as_posix() for p in ds.rglob("*") if p.is_file()) == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    ]


def test_episodes_parquet_columns(ds):
    rows = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in rows] == [0, 1, 2]
    assert [r["tasks"] for r in rows] == [[t] for t in TASKS]
    r = rows[1]
    for col in ("length", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"):
        assert col in r
    assert (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == (0, 0)
    stat_cols = {c for c in r if c.startswith("stats/")}
    assert stat_cols == {f"stats/{f}/{s}" for f in [*FEATURES, *DEFAULTS] for s in
                         ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")}  # fmt: skip
    assert r["stats/action/count"] == [4]
    assert np.allclose(r["stats/action/max"], FRAMES[1]["action"].max(axis=0).astype(np.float64), rtol=0, atol=0)
    assert np.array(r["stats/observation.images.left/mean"]).shape == (3, 1, 1)
    assert r["stats/index/min"] == [5.0] and r["stats/index/max"] == [8.0]


# --------------------------------------------------------------------------- independent readers


def test_hf_datasets_and_pandas_read_it(ds, tmp_path):
    datasets = pytest.importorskip("datasets")
    pd = pytest.importorskip("pandas")
    data = ds / "data/chunk-000/file-000.parquet"
    hf = datasets.Dataset.from_parquet(str(data), cache_dir=str(tmp_path / "cache"))
    assert len(hf) == 15
    assert hf.features["observation.images.left"] == datasets.Image()
    assert hf.features["observation.state"] == datasets.List(datasets.Value("float32"), length=10)
    assert hf.features["camera.cam2world_left"] == datasets.List(datasets.Value("float32"), length=16)
    assert hf.features["privileged.phase"] == datasets.Value("int64")
    assert hf.features["privileged.success"] == datasets.Value("bool")
    assert hf.features["timestamp"] == datasets.Value("float32")
    # the schema metadata is exactly what datasets itself writes for these features
    expected = datasets.Features(
        {
            **{k: datasets.Image() for k in IMAGES},
            "observation.state": datasets.List(datasets.Value("float32"), length=10),
            "action": datasets.List(datasets.Value("float32"), length=7),
            "privileged.phase": datasets.Value("int64"),
            "privileged.success": datasets.Value("bool"),
            "camera.cam2world_left": datasets.List(datasets.Value("float32"), length=16),
            "timestamp": datasets.Value("float32"),
            **{k: datasets.Value("int64") for k in DEFAULTS[1:]},
        }
    )
    assert pq.read_schema(data).metadata[b"huggingface"] == expected.arrow_schema.metadata[b"huggingface"]
    row = hf[7]  # episode 1, frame 2
    assert np.array_equal(np.asarray(row["observation.images.right"]), FRAMES[1]["observation.images.right"][2])
    assert np.array_equal(np.asarray(row["action"], dtype=np.float32), FRAMES[1]["action"][2])
    assert row["privileged.success"] == bool(FRAMES[1]["privileged.success"][2, 0])
    tasks = pd.read_parquet(ds / "meta/tasks.parquet")
    assert list(tasks.index) == ["pick up the peg", "hand over the needle"]
    assert list(tasks.columns) == ["task_index"]
    assert tasks.loc["hand over the needle", "task_index"] == 1
    episodes = datasets.Dataset.from_parquet(
        str(ds / "meta/episodes/chunk-000/file-000.parquet"), cache_dir=str(tmp_path / "cache2")
    )
    assert episodes["length"] == list(LENGTHS)


# --------------------------------------------------------------------------- stats


def _np_stats(x: np.ndarray, count: int) -> dict[str, np.ndarray]:
    qs = {f"q{round(q * 100):02d}": np.quantile(x, q, axis=0) for q in (0.01, 0.1, 0.5, 0.9, 0.99)}
    return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([count]), **qs}


def test_stats_match_plain_numpy(ds):
    stats = json.loads((ds / "meta/stats.json").read_text())
    assert set(stats) == {*FEATURES, *DEFAULTS}
    for key in FEATURES:
        allv = np.concatenate([f[key] for f in FRAMES])
        if key in IMAGES:
            x = allv.reshape(-1, 3).astype(np.float64) / 255.0
            want = {k: v.reshape(3, 1, 1) if k != "count" else v for k, v in _np_stats(x, 15).items()}
        else:
            want = _np_stats(allv.astype(np.float64), 15)
        assert list(stats[key]) == ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
        for s, v in want.items():
            got = np.asarray(stats[key][s])
            assert got.shape == v.shape, (key, s)
            assert np.allclose(got, v, rtol=0, atol=1e-9), (key, s)
    assert stats["index"]["max"] == [14.0] and stats["index"]["mean"] == [7.0]
    assert stats["task_index"]["mean"] == [pytest.approx(4 / 15)]
    assert stats["timestamp"]["max"] == [float(np.float32(0.5))]
    assert stats["observation.images.left"]["count"] == [15]
    assert 0 <= min(np.ravel(stats["observation.images.left"]["min"])) <= 1


# --------------------------------------------------------------------------- chunk


def test_chunk_pads_exactly_past_each_episode_end(ds):
    r = LeRobotReader(ds)
    k = 4
    start = 0
    for e, T in enumerate(LENGTHS):
        action = FRAMES[e]["action"]
        for t in range(T):
            values, is_pad = r.chunk(start + t, k=k)
            assert values.shape == (k, 7) and values.dtype == np.float32
            assert is_pad.tolist() == [t + j >= T for j in range(k)]
            for j in range(k):
                assert np.array_equal(values[j], action[min(t + j, T - 1)])
        start += T
    state, pad = r.chunk(0, key="observation.state", k=6)
    assert state.shape == (6, 10) and pad.tolist() == [False] * 5 + [True]
    assert np.array_equal(state[5], FRAMES[0]["observation.state"][4])
    with pytest.raises(IndexError):
        r.chunk(15, k=2)


# --------------------------------------------------------------------------- determinism


def test_same_episodes_give_identical_bytes(ds, tmp_path):
    again = build(tmp_path, order=(2, 0, 1))
    files = sorted(p.relative_to(ds) for p in ds.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        assert (ds / rel).read_bytes() == (again / rel).read_bytes(), rel
    a = write_episode(tmp_path / "s1", 1, FRAMES[1], FEATURES, TASKS[1], FPS)
    b = write_episode(tmp_path / "s2", 1, FRAMES[1], FEATURES, TASKS[1], FPS)
    assert a.name == "episode-000001.parquet" and a.read_bytes() == b.read_bytes()


def test_refinalize_removes_stale_data_files(tmp_path):
    root = build(tmp_path, data_files_size_in_mb=1e-6)
    assert len(list((root / "data").rglob("*.parquet"))) == 3
    finalize_lerobot(root, FEATURES, FPS, "surgical3d_psm", tmp_path / "staging")
    assert [p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet")] == [
        "data/chunk-000/file-000.parquet"
    ]
    assert validate_lerobot(root) == []


# --------------------------------------------------------------------------- roll-over


def test_data_rolls_over_files_and_chunks(tmp_path, ds):
    root = build(tmp_path, data_files_size_in_mb=1e-6, chunks_size=2)
    assert sorted(p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet")) == [
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-001.parquet",
        "data/chunk-001/file-000.parquet",
    ]
    r = LeRobotReader(root)
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in r.episodes] == [(0, 0), (0, 1), (1, 0)]
    for e, (c, f) in enumerate([(0, 0), (0, 1), (1, 0)]):
        rows = pq.read_table(root / f"data/chunk-{c:03d}/file-{f:03d}.parquet").to_pydict()
        assert set(rows["episode_index"]) == {e}
        assert np.array_equal(r.episode(e)["observation.images.left"], FRAMES[e]["observation.images.left"])
    values, is_pad = r.chunk(8, k=3)  # last frame of episode 1, in file-001
    assert is_pad.tolist() == [False, True, True] and np.array_equal(values[2], FRAMES[1]["action"][3])
    assert validate_lerobot(root) == []
    # the stats do not depend on how the frames are split across files
    assert (root / "meta/stats.json").read_bytes() == (ds / "meta/stats.json").read_bytes()


# --------------------------------------------------------------------------- corruption


def test_wrong_total_frames(copy):
    info = json.loads((copy / "meta/info.json").read_text())
    info["total_frames"] = 16
    (copy / "meta/info.json").write_text(json.dumps(info))
    assert validate_lerobot(copy) == [f"{copy}/meta/info.json: total_frames = 16 but the data files hold 15 rows"]


def test_stats_value_off_by_1e_3(copy):
    stats = json.loads((copy / "meta/stats.json").read_text())
    orig = stats["action"]["mean"][2]
    stats["action"]["mean"][2] = orig + 1e-3
    (copy / "meta/stats.json").write_text(json.dumps(stats))
    assert validate_lerobot(copy) == [
        f"{copy}/meta/stats.json: action/mean[2] = {orig + 1e-3!r} but the data give {orig!r} (tolerance 1e-06)"
    ]


def test_image_stats_checked_per_channel(copy):
    stats = json.loads((copy / "meta/stats.json").read_text())
    orig = stats["observation.images.left"]["q99"][1][0][0]
    stats["observation.images.left"]["q99"][1][0][0] = orig - 1e-3
    (copy / "meta/stats.json").write_text(json.dumps(stats))
    (line,) = validate_lerobot(copy)
    assert line.startswith(f"{copy}/meta/stats.json: observation.images.left/q99[1, 0, 0] = {orig - 1e-3!r} but")


def test_non_contiguous_episode_range(copy):
    path = copy / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    rows = table.to_pylist()
    rows[1]["dataset_from_index"] += 1
    rows[1]["dataset_to_index"] += 1
    rewrite(path, pa.Table.from_pylist(rows, schema=table.schema))
    assert validate_lerobot(copy) == [
        f"{path}: episode 1: dataset_from_index..dataset_to_index = 6..10 with length 4, "
        "expected 5..9 (contiguous episodes)"
    ]


def test_image_that_does_not_decode(copy):
    path = copy / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    cells = table.column("observation.images.right").to_pylist()
    cells[7] = {"bytes": cells[7]["bytes"][:40], "path": None}  # a truncated PNG
    col = table.schema.get_field_index("observation.images.right")
    rewrite(path, table.set_column(col, table.schema.field(col), pa.array(cells, type=table.schema.field(col).type)))
    assert validate_lerobot(copy) == [
        f"{path}: row 7 (index 7): column 'observation.images.right': image does not decode to [12, 16, 3]"
    ]
    with pytest.raises(DatasetError, match=r"'observation.images.right' of frame 7 does not decode to \[12, 16, 3\]"):
        LeRobotReader(copy).frame(7)


def test_missing_data_file(tmp_path):
    root = build(tmp_path, data_files_size_in_mb=1e-6)
    (root / "data/chunk-000/file-001.parquet").unlink()
    assert validate_lerobot(root) == [f"{root}/data/chunk-000/file-001.parquet: missing (episodes [1] point at it)"]


def test_feature_name_with_slash(copy):
    info = json.loads((copy / "meta/info.json").read_text())
    info["features"]["privileged/extra"] = {"dtype": "float32", "shape": [1], "names": None}
    (copy / "meta/info.json").write_text(json.dumps(info))
    assert validate_lerobot(copy) == [
        f"{copy}/meta/info.json: feature 'privileged/extra': feature names must not contain '/'"
    ]


def test_wrong_timestamp(copy):
    path = copy / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    ts = table.column("timestamp").to_numpy().copy()
    ts[3] = np.nextafter(np.float32(0.3), np.float32(1))  # float32(3 / 10) is the only exact value
    col = table.schema.get_field_index("timestamp")
    rewrite(path, table.set_column(col, table.schema.field(col), pa.array(ts)))
    assert validate_lerobot(copy) == [f"{path}: row 3 (episode 0): timestamp = {ts[3]} but expected {np.float32(0.3)}"]


def test_wrong_dtype(copy):
    path = copy / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    col = table.schema.get_field_index("action")
    wrong = pa.array(table.column("action").to_pylist(), type=pa.list_(pa.float64(), 7))
    rewrite(path, table.set_column(col, "action", wrong))
    assert validate_lerobot(copy) == [
        f"{path}: column 'action' has type float64 [7], meta/info.json declares float32 [7]"
    ]


def test_missing_info_and_tasks_mismatch(copy):
    tasks = copy / "meta/tasks.parquet"
    rewrite(tasks, pa.table({"task_index": [0, 2], "task": ["pick up the peg", "hand over the needle"]}))
    assert validate_lerobot(copy)[0] == f"{tasks}: task_index [0, 2] must be 0..1, each once"
    (copy / "meta/info.json").unlink()
    assert not is_lerobot_dataset(copy)
    assert validate_lerobot(copy) == [f"{copy}/meta/info.json: missing"]
    with pytest.raises(DatasetError, match=r"not a LeRobot v3\.0 dataset"):
        LeRobotReader(copy)


# --------------------------------------------------------------------------- bad input


def test_missing_staging_episode(tmp_path):
    staging = tmp_path / "staging"
    for e in (0, 2):
        write_episode(staging, e, FRAMES[e], FEATURES, TASKS[e], FPS)
    with pytest.raises(DatasetError) as err:
        finalize_lerobot(tmp_path / "ds", FEATURES, FPS, "surgical3d_psm", staging)
    assert str(err.value) == (
        f"{staging}/episode-000001.parquet: staging episode 1 is missing: episodes must be contiguous 0..2"
    )
    assert not (tmp_path / "ds" / "meta/info.json").exists()


def test_finalize_rejects_other_fps(tmp_path):
    staging = tmp_path / "staging"
    path = write_episode(staging, 0, FRAMES[0], FEATURES, TASKS[0], FPS)
    with pytest.raises(DatasetError) as err:
        finalize_lerobot(tmp_path / "ds", FEATURES, 30, None, staging)
    assert str(err.value) == f"{path}: fps = 10 but finalize was given fps = 30"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda f, x: f.update({"a/b": {"dtype": "float32", "shape": [1], "names": None}}),
            "feature 'a/b': feature names must not contain '/'",
        ),
        (
            lambda f, x: x.update({"action": x["action"].astype(np.float64)}),
            "frames['action']: (5, 7) float64 but the feature is (5, [7]) float32",
        ),
        (
            lambda f, x: x.update({"action": x["action"][:4]}),
            "frames: every feature needs the same number T > 0 of frames, got [4, 5]",
        ),
        (lambda f, x: x.pop("action"), "frames keys: missing ['action'], not user features []"),
        (
            lambda f, x: f.update({"depth": {"dtype": "video", "shape": [4, 4, 3], "names": None}}),
            "feature 'depth': dtype 'video' is not supported (image or one of bool, uint8, uint16, uint32, uint64, "
            "int8, int16, int32, int64, float16, float32, float64)",
        ),
        (
            lambda f, x: f.update({"m": {"dtype": "float32", "shape": [3, 3], "names": None}}),
            "feature 'm': shape [3, 3] must be 1-D (N-D arrays are not supported)",
        ),
    ],
)
def test_write_episode_rejects_bad_input(tmp_path, change, message):
    features = {k: dict(v) for k, v in FEATURES.items()}
    frames = dict(FRAMES[0])
    change(features, frames)
    with pytest.raises(DatasetError) as err:
        write_episode(tmp_path, 0, frames, features, TASKS[0], FPS)
    assert str(err.value) == f"{tmp_path}/episode-000000.parquet: {message}"
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- crash safety


@pytest.mark.parametrize("over_old", [False, True])
@pytest.mark.parametrize("kill_at", [1, 2, 3, 4, 5])
def test_finalize_killed_then_rerun(tmp_path, ds, monkeypatch, kill_at, over_old):
    """A finalize killed before its n-th file write (data, episodes, tasks, stats, info.json), fresh
    or over a finished dataset of other episodes, leaves no dataset marker; rerunning it gives the
    clean bytes."""
    import surgical3d.dataset.lerobot.writer as lerobot_module

    staging = tmp_path / "staging"
    for e in range(3):
        write_episode(staging, e, FRAMES[e], FEATURES, TASKS[e], FPS)
    root = tmp_path / "ds"
    if over_old:
        old = tmp_path / "old"
        write_episode(old, 0, FRAMES[2], FEATURES, "another task", FPS)
        finalize_lerobot(root, FEATURES, FPS, "surgical3d_psm", old, data_files_size_in_mb=1e-6)
        assert is_lerobot_dataset(root)
    real, calls = lerobot_module.atomic_write, []

    def dying(path, data):
        calls.append(path)
        if len(calls) == kill_at:
            raise KeyboardInterrupt
        return real(path, data)

    monkeypatch.setattr(lerobot_module, "atomic_write", dying)
    with pytest.raises(KeyboardInterrupt):
        finalize_lerobot(root, FEATURES, FPS, "surgical3d_psm", staging)
    assert not is_lerobot_dataset(root)
    assert validate_lerobot(root) == [f"{root}/meta/info.json: missing"]
    monkeypatch.setattr(lerobot_module, "atomic_write", real)
    finalize_lerobot(root, FEATURES, FPS, "surgical3d_psm", staging)
    files = sorted(p.relative_to(ds) for p in ds.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    assert all((ds / rel).read_bytes() == (root / rel).read_bytes() for rel in files)
