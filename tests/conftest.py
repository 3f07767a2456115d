"""Shared fixtures: the quickstart dataset, one offscreen renderer per size, single-threaded torch."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from helpers import cli


@pytest.fixture(scope="session")
def quickstart(tmp_path_factory) -> Path:
    """The README's quickstart command, run as a user would (one worker), from a directory that
    holds no recipe: ``--recipe quickstart`` names the shipped one."""
    here = tmp_path_factory.mktemp("qs")
    out = here / "quickstart"
    res = cli("render", "--recipe", "quickstart", "--out", str(out), cwd=here)
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="session")
def renderer_factory():
    """A renderer of the given size (all share the process's one GL context)."""
    from surgical3d.synth import StageRenderer

    def get(W: int, H: int) -> StageRenderer:
        return StageRenderer(W, H, backend=os.environ.get("SURGICAL3D_TEST_BACKEND", "auto"))

    return get


@pytest.fixture
def render_sample(renderer_factory, tmp_path):
    """Render a Sample (from helpers.make_sample) through a real USD stage; returns (stage, eyes)."""
    from surgical3d.synth import build_stage

    def run(sample):
        stage = build_stage(sample, tmp_path / "tex")
        return stage, renderer_factory(sample.width, sample.height).render_stage(stage)

    return run


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """Tiny tensors gain nothing from intra-op threads, and on a busy 2-core machine the
    OpenMP spin-waits made the model and policy tests 10-30x slower (a tiny SST step: 2.0 s with
    two threads, 0.06 s with one, on the loaded development box); so every test runs with one
    intra-op thread, and so do the subprocesses it starts (OMP_NUM_THREADS)."""
    import torch

    previous = torch.get_num_threads()
    previous_env = os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    yield
    torch.set_num_threads(previous)
    if previous_env is None:
        os.environ.pop("OMP_NUM_THREADS", None)
    else:
        os.environ["OMP_NUM_THREADS"] = previous_env
