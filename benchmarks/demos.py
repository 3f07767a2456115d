"""Demonstration throughput and expert success (issue 16).

Prints, for a ``[demo]`` recipe (default: the shipped ``demo_peg_pickup``):
- per-step stereo rendering of one episode's steps at the recipe's size (256x192): the static
  stage uploaded once and only the instruments and bodies re-uploaded each step, against
  re-uploading the whole scene each step (the baseline), in ms per step and their ratio, both
  measured on the same steps in this process;
- with ``--episodes N``: ``generate_demos`` of N episodes with ``--workers`` processes, wall
  seconds, episodes/min, frames/s, and the time 50 episodes would take at that rate;
- with ``--success N``: the scripted expert's success over episodes 0..N-1 without rendering
  (the kinematic world), per region, with the Wilson 95 % interval, and the episode lengths.

    python benchmarks/demos.py --steps 40
    python benchmarks/demos.py --episodes 8 --workers 2
    python benchmarks/demos.py --success 200 --recipe demo_peg_pickup
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from pathlib import Path


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def bench_steps(recipe, steps: int) -> None:
    from surgical3d.demos.render import EpisodeRenderer
    from surgical3d.demos.rollout import run_episode
    from surgical3d.synth.render import StageRenderer

    r = recipe.render
    R = StageRenderer(r.width, r.height, backend=r.backend)
    res = run_episode(recipe, 0)  # the expert's joint path, replayed below
    joints = res.trajectory.joints[:steps]
    from surgical3d.demos.episode import draw_episode
    from surgical3d.demos.tasks import get_task

    assert recipe.demo is not None
    ep = draw_episode(recipe, 0, get_task(recipe.demo.task))
    er = EpisodeRenderer(R, ep.sample, ep.world)
    arm = ep.world.arms[0]
    er.render()  # warm-up (and the base layers)
    er.render("full")
    from surgical3d.synth.usd_write import build_stage

    def rebuild() -> None:
        # The naive way: compose the sample's stage again with the tool's new pose, read it back
        # and render it (what `surgical3d render` does per sample).
        inst = next(i for i in ep.sample.instances if i.instance_id == arm.instance_id)
        from surgical3d.demos import kinematics as kin

        inst.object2world = kin.fk_tool(arm.geom, arm.q)
        with tempfile.TemporaryDirectory() as tmp:
            textures: dict = {}
            stage = build_stage(ep.sample, Path(tmp), textures=textures)
            R.render_stage(stage, textures)

    runs = {
        "layered": lambda: er.render(),
        "upload": lambda: er.render("upload"),
        "full": lambda: er.render("full"),
        "rebuild": rebuild,
    }
    times = dict.fromkeys(runs, 0.0)
    for q in joints:
        arm.q = q[0].copy()
        for name, fn in runs.items():  # interleaved: the same machine load on each
            t = time.perf_counter()
            fn()
            times[name] += time.perf_counter() - t
    n = len(joints)
    ms = {k: v / n * 1000 for k, v in times.items()}
    print(
        f"per-step stereo render at {r.width}x{r.height}, {n} steps of episode 0 ({len(ep.sample.instances)} instances)"
    )
    base = ms["layered"]
    print(f"  static stage shaded once, moving meshes over it : {base:8.1f} ms/step")
    print(
        f"  static meshes uploaded once, all shaded again   : {ms['upload']:8.1f} ms/step ({ms['upload'] / base:.2f}x)"
    )
    print(f"  whole scene re-uploaded every step (baseline)   : {ms['full']:8.1f} ms/step ({ms['full'] / base:.2f}x)")
    print(
        f"  stage rebuilt and rendered every step (naive)   : {ms['rebuild']:8.1f} ms/step ({ms['rebuild'] / base:.2f}x)"
    )


def bench_episodes(recipe, episodes: int, workers: int) -> None:
    from surgical3d.demos import generate_demos

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        m = generate_demos(recipe, Path(tmp) / "d", episodes=episodes, workers=workers)
        dt = time.perf_counter() - t
        size = sum(p.stat().st_size for p in (Path(tmp) / "d").rglob("*") if p.is_file())
    print(f"generate_demos: {episodes} episodes, {m['total_frames']} frames, {workers} worker(s): {dt:.1f} s")
    print(f"  {episodes / dt * 60:.1f} episodes/min, {m['total_frames'] / dt:.1f} frames/s, {size / 1e6:.1f} MB")
    print(f"  50 episodes at this rate: {50 * dt / episodes / 60:.1f} min; expert success {m['successes']}/{episodes}")


def bench_success(recipe, n: int) -> None:
    from surgical3d.demos.rollout import run_episode

    by_region: dict[str, list[int]] = {}
    lengths = []
    t = time.perf_counter()
    for i in range(n):
        res = run_episode(recipe, i)
        by_region.setdefault(res.episode.region, []).append(int(res.success))
        lengths.append(res.steps)
    dt = time.perf_counter() - t
    total = sum(sum(v) for v in by_region.values())
    lo, hi = wilson(total, n)
    assert recipe.demo is not None
    print(f"expert success, {recipe.demo.task}, episodes 0..{n - 1} (kinematic, no rendering, {dt:.1f} s):")
    print(f"  all   : {total}/{n} = {total / n:.1%} (95% CI {lo:.1%}-{hi:.1%})")
    for region, v in sorted(by_region.items()):
        lo, hi = wilson(sum(v), len(v))
        print(f"  {region:6s}: {sum(v)}/{len(v)} = {sum(v) / len(v):.1%} (95% CI {lo:.1%}-{hi:.1%})")
    print(f"  episode length: min {min(lengths)}, median {statistics.median(lengths):.0f}, max {max(lengths)} steps")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", default="demo_peg_pickup")
    ap.add_argument("--set", action="append", default=[], help="recipe override key=value")
    ap.add_argument("--steps", type=int, default=40, help="steps of the per-step render comparison (0: skip)")
    ap.add_argument("--episodes", type=int, default=0, help="episodes for the generate_demos rate")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--success", type=int, default=0, help="episodes for the expert success rate")
    args = ap.parse_args()
    os.environ.setdefault("PYTHONHASHSEED", "0")
    from surgical3d.synth import load_recipe

    recipe = load_recipe(args.recipe, args.set)
    print(f"machine: {os.cpu_count()} CPUs; recipe {args.recipe}")
    if args.steps:
        bench_steps(recipe, args.steps)
    if args.episodes:
        bench_episodes(recipe, args.episodes, args.workers)
    if args.success:
        bench_success(recipe, args.success)


if __name__ == "__main__":
    main()
