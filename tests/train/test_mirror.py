"""Left-right mirroring of training pairs (``hflip_prob``): a mirrored pair is an exact pair of the
mirrored scene. Checked against independent computations: projection of mirrored points, the
analytic plane of the fixture rows, and stereo consistency of the two mirrored views."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plane_rows import DEPTH_SCALE, PLANE_NORMAL, plane_offset, write_plane_dataset

from surgical3d.data import StereoPairs
from surgical3d.data.views import mirror_view
from surgical3d.errors import OptionError
from surgical3d.stereo_rig import stereo_consistency
from surgical3d.train.config import FinetuneConfig
from surgical3d.train.trainer import _make_datasets

M = np.diag([-1.0, 1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def planes(tmp_path_factory):
    root = tmp_path_factory.mktemp("planes")
    write_plane_dataset(root, [4])
    return root


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ K.T
    return x[..., :2] / x[..., 2:3]


def test_mirrored_intrinsics_send_the_mirrored_point_to_the_mirrored_column():
    """Any K (skew included): X projects to (u, v) through K; x -> -x projects to (W-1-u, v) through K'."""
    W, H = 40, 30
    K = np.array([[50.0, 1.5, 17.3], [0.0, 52.0, 13.1], [0.0, 0.0, 1.0]])
    view = {
        "img": torch.zeros(3, H, W),
        "true_shape": np.array([H, W], np.int32),
        "pts3d": np.zeros((H, W, 3), np.float32),
        "camera_intrinsics": K.astype(np.float32),
        "camera_pose": np.eye(4, dtype=np.float32),
        "cam2world": np.eye(4, dtype=np.float32),
    }
    K2 = mirror_view(view)["camera_intrinsics"].astype(np.float64)
    X = np.random.default_rng(0).uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 2.0], (100, 3))
    uv, uv_m = _project(K, X), _project(K2, X * [-1.0, 1.0, 1.0])
    np.testing.assert_allclose(uv_m[:, 0], W - 1 - uv[:, 0], atol=1e-4)
    np.testing.assert_allclose(uv_m[:, 1], uv[:, 1], atol=1e-4)


def test_a_mirrored_pair_is_an_exact_pair_of_the_mirrored_scene(planes):
    plain = StereoPairs(planes, resolution=(32, 24))
    mirrored = StereoPairs(planes, resolution=(32, 24), hflip_prob=1.0)
    normal = PLANE_NORMAL * [-1.0, 1.0, 1.0]  # the fixture's plane, mirrored
    for i in range(len(plain)):
        pair, pair_m = plain[i], mirrored[i]
        for v, vm in zip(pair, pair_m, strict=True):
            # Images and depth are the plain ones read right to left.
            assert torch.equal(vm["img"], torch.flip(v["img"], dims=[-1]))
            np.testing.assert_array_equal(vm["depthmap"], v["depthmap"][:, ::-1])
            np.testing.assert_array_equal(vm["valid_mask"], v["valid_mask"][:, ::-1])
            # Each point, moved into its own camera, projects through the new K onto its pixel
            # at its depth.
            valid = vm["valid_mask"]
            assert valid.all()
            T = np.linalg.inv(vm["camera_pose"].astype(np.float64))
            X = vm["pts3d"].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            uv = _project(vm["camera_intrinsics"].astype(np.float64), X)
            gu, gv = np.meshgrid(np.arange(32), np.arange(24))
            assert np.abs(uv[..., 0] - gu).max() < 1e-3 and np.abs(uv[..., 1] - gv).max() < 1e-3
            np.testing.assert_allclose(X[..., 2], vm["depthmap"], rtol=1e-5)
            # Analytic truth: the points lie on the mirrored plane, in view 1's (mirrored) frame.
            d = plane_offset(i)
            assert np.abs(vm["pts3d"].reshape(-1, 3) @ normal - d).max() < 1.5 * DEPTH_SCALE
        v1m, v2m = pair_m
        # The right camera now sits on the left of view 1, at the same distance.
        assert pair[1]["camera_pose"][0, 3] > 0 > v2m["camera_pose"][0, 3]
        np.testing.assert_allclose(v2m["camera_pose"][0, 3], -pair[1]["camera_pose"][0, 3], rtol=1e-6)
        np.testing.assert_allclose(np.linalg.det(v2m["camera_pose"][:3, :3].astype(np.float64)), 1.0, atol=1e-6)
        # The two mirrored views see one surface: view 1's depth moved into view 2 agrees with view 2's.
        check = stereo_consistency(
            v1m["depthmap"],
            v1m["camera_intrinsics"].astype(np.float64),
            np.eye(4),
            v2m["depthmap"],
            v2m["camera_intrinsics"].astype(np.float64),
            v2m["camera_pose"].astype(np.float64),
            tol_rel=2e-3,
        )
        assert check.covisible > 300 and check.agree_fraction > 0.99, (check.covisible, check.agree_fraction)


def test_mirror_and_swap_compose_and_the_draw_is_seeded(planes):
    both = StereoPairs(planes, resolution=(32, 24), swap_prob=1.0, hflip_prob=1.0)
    v1, v2 = both[1]
    assert (v1["eye"], v2["eye"]) == ("right", "left")
    # Swapped then mirrored: the left camera is again on view 1's right (x > 0).
    assert v2["camera_pose"][0, 3] > 0
    half = [StereoPairs(planes, resolution=(32, 24), hflip_prob=0.5, seed=s) for s in range(6)]
    plain_cx = StereoPairs(planes, resolution=(32, 24))[0][0]["camera_intrinsics"][0, 2]
    flips = [bool(ds[0][0]["camera_intrinsics"][0, 2] != plain_cx) for ds in half]
    again = [
        bool(
            StereoPairs(planes, resolution=(32, 24), hflip_prob=0.5, seed=s)[0][0]["camera_intrinsics"][0, 2]
            != plain_cx
        )
        for s in range(6)
    ]
    assert flips == again and any(flips) and not all(flips)


def test_finetune_config_checks_and_passes_the_probabilities(planes, tmp_path):
    for name in ("swap_prob", "hflip_prob"):
        with pytest.raises(OptionError, match=name.replace("_", "-")):
            FinetuneConfig(data=[str(planes)], out=str(tmp_path), **{name: 1.5}).validate()
    cfg = FinetuneConfig(data=[str(planes)], out=str(tmp_path), swap_prob=0.5, hflip_prob=0.25)
    cfg.validate()
    train, _ = _make_datasets(cfg.resolved())
    assert (train.options.swap_prob, train.options.hflip_prob) == (0.5, 0.25)


def test_finetune_config_checks_and_passes_crop_zoom_and_eval_resolution(planes, tmp_path):
    base = {"data": [str(planes)], "out": str(tmp_path), "resolution": (32, 16)}
    for bad, rule in (((0.5, 2.0), ">= 1"), ((2.0, 1.0), "lo must not exceed hi"), ((1.0, float("nan")), ">= 1")):
        with pytest.raises(OptionError, match=rf"--crop-zoom.*{rule}"):
            FinetuneConfig(**base, crop_zoom=bad).validate()
    with pytest.raises(OptionError, match=r"--eval-resolution.*multiples of 16"):
        FinetuneConfig(**base, eval_resolution=(40, 24)).validate()
    cfg = FinetuneConfig(**base, crop="random", crop_zoom=(1.5, 2.0), eval_resolution=(48, 32))
    cfg.validate()
    train, held = _make_datasets(cfg.resolved())
    assert train.options.crop_zoom == (1.5, 2.0) and cfg.eval_size() == (48, 32)
    if held is not None:
        assert held[0][0]["img"].shape[1:] == (32, 48) and held.options.crop_zoom == (1.0, 1.0)
    assert FinetuneConfig(**base).eval_size() == (32, 16)
