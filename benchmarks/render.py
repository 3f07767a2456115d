"""Render throughput: the whole pipeline against bare render calls on the same frames.

For the quickstart scene at 640x480, 1280x720 and 1920x1080 it prints stereo pairs/s of
``render_dataset`` with 1 worker (steady state: after a warm-up run in the same process) and 2
workers (cold: the pool's start-up included), and the ratio of the 1-worker pipeline time to
bare render calls for the same frames (scenes built beforehand, untimed):
- ``bare``: our renderer's calls (upload, the pass or passes the recipe's ``antialias`` asks
  for, the reads of RGB, depth and ids);
- ``pyrender``: pyrender's default pass per eye on the same meshes and lights (antialiased RGB
  and its multisampled depth, what a plain pyrender user gets), for reference.
Each configuration runs in its own process (the OpenGL platform is fixed per process).

    python benchmarks/render.py [--samples 8] [--backends egl,osmesa] [--sizes 640x480,...]
    python benchmarks/render.py --recipe recipes/surgical3d.toml --sizes 1920x1080 --project 30000
    python benchmarks/render.py --ray --sizes 640x480 --samples 24

Other figures, each printed by one flag (with any of them only those run, not the table above):
- ``--breakdown``: seconds per pair of each stage of the pipeline, one single-threaded process
  (``LP_NUM_THREADS=1``), after one warm-up pair: draw (``draw_sample``), USD build
  (``build_stage``), stage read (``stage_to_scene`` + ``stage_cameras``), raster (both eyes),
  effects (both eyes), encode (the row: PNG / JPEG RGB, 16-bit PNG depth and ids), write
  (``write_shard``), and their sum in wall and CPU seconds;
- ``--fragments``: fragments per covered pixel, averaged over the pairs and both eyes: a count
  of every fragment the rasteriser generates (an occlusion query over a pass with the depth test
  off, with the renderer's own depth-only shader, viewport and projection) over the pixels the
  real render covers (depth > 0);
- ``--scaling``: how far a second worker helps: the marginal pairs/s (between ``--samples`` and
  3 x ``--samples`` pairs, so start-up cancels) of ``render_dataset`` with 1 and with 2 workers,
  and the pairs/s of one single-threaded ``--breakdown`` process alone against two at once;
- ``--quickstart``: wall seconds of the README's quickstart command, as a user runs it
  (``surgical3d -q render --recipe quickstart --out DIR``, a fresh process, imports included;
  ``--repeat`` runs, each into a fresh directory).

    python benchmarks/render.py --breakdown --fragments --recipe recipes/surgical3d.toml --sizes 1920x1080
    python benchmarks/render.py --scaling --recipe recipes/surgical3d.toml --sizes 1920x1080 --samples 12
    python benchmarks/render.py --quickstart --repeat 3

``--compare TREE`` measures this tree against another checkout of the project (e.g.
``git archive 5a4f410 | tar -x -C /tmp/before``) in the same run, interleaved: for each of
``--repeat`` rounds, each tree in its own subprocess (``PYTHONPATH`` = that tree, the recipe path
resolved inside it, so each renders its own version of the recipe), the order alternating
(ABBA...) so drift in the machine's load falls on both alike. Per round the 1-worker pipeline
time and the bare render time of each tree, wall and CPU seconds (all threads and child processes:
what a saturated machine pays); then the after / before per-pair ratios (median over rounds, and
the ratio of the medians). With ``--breakdown`` the two trees' breakdowns, also
interleaved (the other tree need not have ``--breakdown``: this script's inner code runs there).

    python benchmarks/render.py --compare /tmp/before --recipe recipes/surgical3d.toml \\
        --sizes 1920x1080 --backends egl --samples 6 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _trees import effects_like_the_worker

ROOT = Path(__file__).resolve().parents[1]


def _recipe(size: str, samples: int, recipe: str, per_shard: int = 2, root: Path = ROOT):
    from surgical3d.recipe import load_recipe

    w, h = size.split("x")
    return load_recipe(
        root / recipe,
        overrides=[
            f"render.width={w}",
            f"render.height={h}",
            f"render.num_samples={samples}",
            f"render.samples_per_shard={per_shard}",
        ],
    )


def inner(args: argparse.Namespace) -> None:
    """One measurement in this process; prints one JSON line."""
    os.environ["PYOPENGL_PLATFORM"] = args.backend
    from surgical3d.stereo_rig import CV_TO_GL
    from surgical3d.synth import (
        StageRenderer,
        build_stage,
        draw_sample,
        render_dataset,
        select_backend,
        stage_cameras,
        stage_to_scene,
    )

    select_backend(args.backend)
    root = Path(args.root) if args.root else ROOT
    recipe = _recipe(args.size, args.samples, args.recipe, args.per_shard, root)
    result: dict[str, float | str | int] = {"size": args.size, "backend": args.backend, "samples": args.samples}
    if args.mode == "breakdown":
        result.update(breakdown(recipe, args.samples))
        print(json.dumps(result))
        return
    if args.mode == "fragments":
        result.update(fragments(recipe, args.samples))
        print(json.dumps(result))
        return
    if args.workers:
        if args.executor == "ray":
            import ray

            # A running cluster (as with --address auto): its start-up is not the executor's cost.
            t = time.perf_counter()
            ray.init(
                num_cpus=args.workers,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env={"env_vars": {"LP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": args.backend}},
            )
            result["ray_start_s"] = time.perf_counter() - t
        with tempfile.TemporaryDirectory() as tmp:
            if args.workers == 1:
                # Warm up imports, the GL context and shader compilation (a one-off per process,
                # nothing against 30,000 pairs), so the figure is the steady state.
                render_dataset(_recipe(args.size, 2, args.recipe, root=root), Path(tmp) / "warm")
            t, cpu = time.perf_counter(), _cpu_s()
            render_dataset(recipe, Path(tmp) / "ds", workers=args.workers, executor=args.executor)
            result[f"pipeline_w{args.workers}_s"] = time.perf_counter() - t
            result[f"pipeline_w{args.workers}_cpu_s"] = _cpu_s() - cpu
        print(json.dumps(result))
        return
    W, H = recipe.render.width, recipe.render.height
    r = StageRenderer(W, H, antialias=recipe.render.antialias)
    scenes = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.samples):
            stage = build_stage(draw_sample(recipe, i), Path(tmp))
            scenes.append((stage_to_scene(stage), stage_cameras(stage)))
    r.render_scene(*scenes[0])  # warm-up: shader compilation, framebuffers
    t, cpu = time.perf_counter(), _cpu_s()
    for scene, cams in scenes:
        r.render_scene(scene, cams)
    result["bare_s"] = time.perf_counter() - t
    result["bare_cpu_s"] = _cpu_s() - cpu
    if args.skip_pyrender:
        print(json.dumps(result))
        return
    # For reference, what a plain pyrender user gets: its default pass per eye (antialiased RGB
    # and the multisampled depth blit) on the same meshes and lights.
    pyrender = _pyrender_module()
    gl = pyrender.OffscreenRenderer(W, H)
    pscenes = [(_pyrender_scene(pyrender, scene), cams) for scene, cams in scenes]
    total = 0.0
    for k, (scene, cams) in enumerate(pscenes):
        for cam in cams.values():
            K = cam["K"]
            node = scene.add(
                pyrender.IntrinsicsCamera(
                    K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=cam["znear"], zfar=cam["zfar"]
                ),
                pose=cam["cam2world"] @ CV_TO_GL,
            )
            t = time.perf_counter()
            gl.render(scene)
            if k:  # the first scene warms pyrender up
                total += time.perf_counter() - t
            scene.remove_node(node)
    result["pyrender_s"] = total * len(pscenes) / max(len(pscenes) - 1, 1)
    print(json.dumps(result))


def _cpu_s() -> float:
    """CPU seconds of this process (all its threads: llvmpipe's too) and its finished children."""
    import resource

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


STAGES = ("draw", "usd_build", "stage_read", "raster", "effects", "encode", "write")


def breakdown(recipe, samples: int) -> dict[str, float]:
    """Mean seconds per pair of each pipeline stage over ``samples`` pairs (indices 1..samples;
    pair 0 warms up imports, the GL context, the shaders and the shard writer, untimed), the same
    calls in the same order as a render worker, one at a time (the worker overlaps effects and
    encoding with the next pair's rendering; here they are serial so each can be timed). Also the
    total wall and CPU seconds per pair; ``write`` is one ``write_shard`` of all the rows (as the
    worker writes a shard), divided by ``samples``."""
    import copy

    from surgical3d.dataset import write_shard
    from surgical3d.synth import (
        EyeRender,
        StageRenderer,
        apply_effects,
        build_stage,
        draw_sample,
        stage_cameras,
        stage_to_scene,
        synthetic_row,
    )

    r = recipe.render
    renderer = StageRenderer(r.width, r.height, antialias=r.antialias)
    sums = dict.fromkeys(STAGES, 0.0)
    rows = []
    cpu0 = wall0 = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(samples + 1):
            if index == 1:  # the warm-up pair is done: start the clocks
                sums = dict.fromkeys(STAGES, 0.0)
                rows = []
                cpu0, wall0 = time.process_time(), time.perf_counter()
            t0 = time.perf_counter()
            sample = draw_sample(recipe, index)
            t1 = time.perf_counter()
            textures: dict = {}
            stage = build_stage(sample, Path(tmp), textures=textures)
            t2 = time.perf_counter()
            scene, cams = stage_to_scene(stage, textures), stage_cameras(stage)
            t3 = time.perf_counter()
            eyes = renderer.render_scene(scene, cams)
            t4 = time.perf_counter()
            shaded = {
                eye: EyeRender(
                    effects_like_the_worker(apply_effects, e, sample.effects, j),
                    e.depth_m,
                    e.instances,
                    e.K,
                    e.cam2world,
                )
                for j, (eye, e) in enumerate(eyes.items())
            }
            t5 = time.perf_counter()
            # The worker's own row builder; its effects are already applied (an empty record
            # is the identity), so this times the encoding alone.
            plain = copy.copy(sample)
            plain.effects = {}
            rows.append(synthetic_row(recipe, plain, shaded))
            t6 = time.perf_counter()
            for name, dt in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5), strict=False):
                sums[name] += dt
            if index == 0:  # warm up the shard writer too (pyarrow's first use)
                write_shard(rows, Path(tmp) / "warm" / "train-00000-of-00001.parquet")
        t = time.perf_counter()
        write_shard(rows, Path(tmp) / "data" / "train-00000-of-00001.parquet")
        sums["write"] = time.perf_counter() - t
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    out = {f"{name}_s": v / samples for name, v in sums.items()}
    out["total_wall_s"] = wall / samples
    out["total_cpu_s"] = cpu / samples
    return out


def fragments(recipe, samples: int) -> dict[str, float]:
    """Fragments rasterised per covered pixel (depth > 0), averaged over ``samples`` pairs and both
    eyes: an occlusion query (GL_SAMPLES_PASSED) counts every fragment of a depth-test-off pass
    drawn with the renderer's depth-only program, viewport and projection; the covered pixels
    come from the real render of the same view."""
    import numpy as np
    from OpenGL import GL

    from surgical3d.synth import StageRenderer, build_stage, draw_sample, stage_cameras, stage_to_scene
    from surgical3d.synth.raster import projection_from_K, rasterizer

    r = recipe.render
    renderer = StageRenderer(r.width, r.height)
    gl = rasterizer(os.environ["PYOPENGL_PLATFORM"])
    loc = {n: GL.glGetUniformLocation(gl.depth_program, n) for n in ("M", "P", "V")}
    vao = GL.glGenVertexArrays(1)
    query = int(np.asarray(GL.glGenQueries(1)).ravel()[0])
    total_frags = total_covered = total_pixels = 0
    per_view = []
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(samples):
            textures: dict = {}
            stage = build_stage(draw_sample(recipe, index), Path(tmp), textures=textures)
            scene, cams = stage_to_scene(stage, textures), stage_cameras(stage)
            eyes = renderer.render_scene(scene, cams)
            items = gl.upload(scene)
            try:
                for eye, cam in cams.items():
                    w, h = cam["width"], cam["height"]
                    world2cam = np.linalg.inv(np.asarray(cam["cam2world"], np.float64))
                    P = projection_from_K(cam["K"], w, h, cam["znear"], cam["zfar"])
                    GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, gl.framebuffer(w, h, 0))
                    GL.glViewport(0, 0, w, h)
                    GL.glDisable(GL.GL_DEPTH_TEST)
                    GL.glDisable(GL.GL_CULL_FACE)
                    gl._cull_state = None
                    GL.glDisable(GL.GL_MULTISAMPLE)
                    GL.glDrawBuffers(3, [GL.GL_NONE, GL.GL_NONE, GL.GL_NONE])
                    GL.glUseProgram(gl.depth_program)
                    GL.glUniformMatrix4fv(loc["P"], 1, GL.GL_TRUE, P.astype(np.float32))
                    GL.glUniformMatrix4fv(loc["V"], 1, GL.GL_TRUE, world2cam.astype(np.float32))
                    GL.glBindVertexArray(vao)
                    GL.glBeginQuery(GL.GL_SAMPLES_PASSED, query)
                    for it in items:
                        if hasattr(gl, "_cull"):  # back faces of single-sided meshes, as the renderer
                            gl._cull(it)
                        GL.glUniformMatrix4fv(loc["M"], 1, GL.GL_TRUE, it["M"])
                        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, it["bufs"][0])
                        GL.glEnableVertexAttribArray(0)
                        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 0, None)
                        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, it["bufs"][3])
                        GL.glDrawElements(GL.GL_TRIANGLES, it["count"], GL.GL_UNSIGNED_INT, None)
                    GL.glEndQuery(GL.GL_SAMPLES_PASSED)
                    frags = int(GL.glGetQueryObjectuiv(query, GL.GL_QUERY_RESULT))
                    covered = int((eyes[eye].depth_m > 0).sum())
                    total_frags += frags
                    total_covered += covered
                    total_pixels += w * h
                    per_view.append(frags / max(covered, 1))
            finally:
                gl.release(items)
                GL.glEnable(GL.GL_DEPTH_TEST)
    return {
        "fragments_per_covered_pixel": total_frags / max(total_covered, 1),
        "min_view": min(per_view),
        "max_view": max(per_view),
        "covered_fraction": total_covered / max(total_pixels, 1),
    }


def _pyrender_module():
    import numpy as np

    if not hasattr(np, "infty"):
        np.infty = np.inf  # noqa: NPY201 - pyrender 0.1.45 still uses the alias numpy 2 removed
    import pyrender

    return pyrender


def _pyrender_scene(pyrender, scene):
    """The same meshes and lights as a pyrender scene (its own PBR shader, spot cone only)."""
    import numpy as np

    out = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=scene.ambient)
    for m in scene.meshes:
        tex = None if m.material.texture is None else pyrender.Texture(source=m.material.texture, source_channels="RGB")
        mat = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[*m.material.base_color, 1.0],
            baseColorTexture=tex,
            metallicFactor=m.material.metallic,
            roughnessFactor=m.material.roughness,
        )
        prim = pyrender.Primitive(
            positions=m.positions,
            normals=m.normals,
            texcoord_0=m.uv,
            indices=m.indices,
            material=mat,
            mode=pyrender.constants.GLTF.TRIANGLES,
        )
        out.add(pyrender.Mesh([prim]), pose=m.model)
    for lt in scene.lights:
        pose = np.eye(4)
        z = -np.asarray(lt.direction) / np.linalg.norm(lt.direction)
        x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        pose[:3, :3] = np.c_[x, np.cross(z, x), z]
        pose[:3, 3] = lt.position
        peak = float(np.max(lt.radiance))
        color = np.asarray(lt.radiance) / max(peak, 1e-12)
        if lt.cos_outer > -1.5:
            outer = float(np.arccos(lt.cos_outer))
            light = pyrender.SpotLight(
                color=color,
                intensity=peak,
                innerConeAngle=float(np.arccos(lt.cos_inner)),
                outerConeAngle=min(outer, np.pi / 2 - 1e-3),
            )
        else:
            light = pyrender.PointLight(color=color, intensity=peak)
        out.add(light, pose=pose)
    return out


def _cmd(
    args: argparse.Namespace,
    size: str,
    backend: str,
    workers: int,
    recipe: str,
    executor: str = "local",
    samples: int = 0,
    per_shard: int = 2,
    mode: str = "pipeline",
    tree: Path | None = None,
) -> list[str]:
    # In another tree (--compare) the recipe resolves there and pyrender's reference is skipped.
    extra = ["--root", str(tree), "--skip-pyrender"] if tree is not None else []
    return [
        sys.executable,
        __file__,
        "--inner",
        "--mode",
        mode,
        "--size",
        size,
        "--backend",
        backend,
        "--samples",
        str(samples or args.samples),
        "--workers",
        str(workers),
        "--recipe",
        recipe,
        "--executor",
        executor,
        "--per-shard",
        str(per_shard),
        *extra,
    ]


def _result(cmd: list[str], returncode: int, stdout: str, stderr: str) -> dict:
    if returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{stderr}")
    return json.loads(stdout.strip().splitlines()[-1])


def _run(
    args: argparse.Namespace,
    size: str,
    backend: str,
    workers: int,
    recipe: str,
    executor: str = "local",
    samples: int = 0,
    per_shard: int = 2,
    mode: str = "pipeline",
    single_thread: bool = False,
) -> dict:
    cmd = _cmd(args, size, backend, workers, recipe, executor, samples, per_shard, mode)
    env = dict(os.environ, LP_NUM_THREADS="1") if single_thread else None
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    return _result(cmd, res.returncode, res.stdout, res.stderr)


def _run_concurrently(args: argparse.Namespace, size: str, backend: str, copies: int) -> list[dict]:
    """``copies`` single-threaded ``--breakdown`` processes started together."""
    cmd = _cmd(args, size, backend, 0, args.recipe, mode="breakdown")
    env = dict(os.environ, LP_NUM_THREADS="1")
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        for _ in range(copies)
    ]
    outs = [p.communicate() for p in procs]
    return [_result(cmd, p.returncode, o, e) for p, (o, e) in zip(procs, outs, strict=True)]


def print_breakdown(args: argparse.Namespace, size: str, backend: str) -> None:
    b = _run(args, size, backend, 0, args.recipe, mode="breakdown", single_thread=True)
    cells = "  ".join(f"{name} {b[f'{name}_s']:.3f}" for name in STAGES)
    print(
        f"{size:>10} {backend:>7} breakdown, s per pair ({args.samples} pairs, LP_NUM_THREADS=1): {cells}; "
        f"sum {sum(b[f'{name}_s'] for name in STAGES):.3f}; total wall {b['total_wall_s']:.3f}, "
        f"cpu {b['total_cpu_s']:.3f} core-s",
        flush=True,
    )


def print_fragments(args: argparse.Namespace, size: str, backend: str) -> None:
    f = _run(args, size, backend, 0, args.recipe, mode="fragments")
    print(
        f"{size:>10} {backend:>7} fragments per covered pixel ({args.samples} pairs, both eyes): "
        f"{f['fragments_per_covered_pixel']:.2f} (views {f['min_view']:.2f}-{f['max_view']:.2f}; "
        f"covered fraction {f['covered_fraction']:.2f})",
        flush=True,
    )


def print_scaling(args: argparse.Namespace, size: str, backend: str) -> None:
    n, big = args.samples, 3 * args.samples
    per_shard = max(1, n // 2)
    marginal = {}
    for w in (1, 2):
        small = _run(args, size, backend, w, args.recipe, samples=n, per_shard=per_shard)[f"pipeline_w{w}_s"]
        large = _run(args, size, backend, w, args.recipe, samples=big, per_shard=per_shard)[f"pipeline_w{w}_s"]
        # Under load the larger run can come out no slower: then there is no marginal rate to give.
        marginal[w] = (big - n) / (large - small) if large > small else float("nan")
    alone = _run_concurrently(args, size, backend, 1)[0]
    pair = _run_concurrently(args, size, backend, 2)
    rate1 = 1 / alone["total_wall_s"]
    rate2 = sum(1 / b["total_wall_s"] for b in pair)
    print(
        f"{size:>10} {backend:>7} scaling: render_dataset marginal pairs/s (between {n} and {big} pairs, shards of "
        f"{per_shard}) 1 worker {marginal[1]:.2f}, 2 workers {marginal[2]:.2f} = {marginal[2] / marginal[1]:.2f}x; "
        f"independent single-threaded processes: 1 alone {rate1:.2f} pairs/s, 2 at once {rate2:.2f} pairs/s "
        f"= {rate2 / rate1:.2f}x",
        flush=True,
    )


def _run_in(args: argparse.Namespace, tree: Path, size: str, backend: str, workers: int, mode: str) -> dict:
    """One inner measurement of ``tree`` (its own package on ``PYTHONPATH``, its own recipe)."""
    other = tree != ROOT
    cmd = _cmd(
        args, size, backend, workers, args.recipe, per_shard=args.per_shard, mode=mode, tree=tree if other else None
    )
    env = dict(os.environ, PYTHONPATH=str(tree))
    if mode == "breakdown":
        env["LP_NUM_THREADS"] = "1"
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tree, env=env)
    return _result(cmd, res.returncode, res.stdout, res.stderr)


def print_compare(args: argparse.Namespace, size: str, backend: str, before: Path) -> None:
    """This tree ("after") against ``before``, measured interleaved: ``--repeat`` rounds, the
    order alternating ABBA, each measurement its own process."""
    import statistics

    trees = {"after": ROOT, "before": before}
    n = args.samples
    keys = ["pipeline_w1_s", "pipeline_w1_cpu_s", "bare_s", "bare_cpu_s"] if not args.breakdown else ["total_wall_s"]
    times: dict[str, dict[str, list[float]]] = {t: {k: [] for k in keys} for t in trees}
    stages: dict[str, list[dict]] = {t: [] for t in trees}
    for k in range(args.repeat):
        order = ["before", "after"] if k % 2 == 0 else ["after", "before"]
        for name in order:
            if args.breakdown:
                b = _run_in(args, trees[name], size, backend, 0, "breakdown")
                stages[name].append(b)
                times[name]["total_wall_s"].append(b["total_wall_s"] * n)
                cells = "  ".join(f"{s} {b[f'{s}_s']:.3f}" for s in STAGES)
                print(
                    f"{size:>10} {backend:>7} round {k + 1} {name:>6} breakdown, s per pair (LP_NUM_THREADS=1): "
                    f"{cells}; total wall {b['total_wall_s']:.3f}, cpu {b['total_cpu_s']:.3f} core-s",
                    flush=True,
                )
                continue
            res = _run_in(args, trees[name], size, backend, 1, "pipeline")
            res.update(_run_in(args, trees[name], size, backend, 0, "pipeline"))
            for key in keys:
                times[name][key].append(res[key])
            print(
                f"{size:>10} {backend:>7} round {k + 1} {name:>6}: w1 {res['pipeline_w1_s'] / n:.3f} s/pair "
                f"({res['pipeline_w1_cpu_s'] / n:.3f} CPU s), bare {res['bare_s'] / n:.3f} s/pair "
                f"({res['bare_cpu_s'] / n:.3f} CPU s)",
                flush=True,
            )
    for key in keys:
        ratios = [a / b for a, b in zip(times["after"][key], times["before"][key], strict=True)]
        med = {t: statistics.median(times[t][key]) / n for t in trees}
        print(
            f"{size:>10} {backend:>7} {key[:-2]}: after / before per-pair time, median of {args.repeat} rounds "
            f"{statistics.median(ratios):.2f}x (rounds {', '.join(f'{r:.2f}' for r in ratios)}); "
            f"medians {med['after']:.3f} / {med['before']:.3f} s per pair = {med['after'] / med['before']:.2f}x",
            flush=True,
        )
    if args.breakdown:
        for s in STAGES:
            a = statistics.median(b[f"{s}_s"] for b in stages["after"])
            b0 = statistics.median(b[f"{s}_s"] for b in stages["before"])
            print(f"{size:>10} {backend:>7} {s:>10}: after {a:.3f}  before {b0:.3f} s per pair (medians)", flush=True)


def print_quickstart(repeat: int) -> None:
    """Wall seconds of the README's quickstart command, each run into a fresh directory."""
    times = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "surgical3d.cli", "-q", "render", "--recipe", "quickstart"]
            cmd += ["--out", str(Path(tmp) / "quickstart")]
            t = time.perf_counter()
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
            times.append(time.perf_counter() - t)
            if res.returncode != 0:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr}")
    print(
        f"quickstart: `surgical3d -q render --recipe quickstart --out DIR` in {min(times):.1f} s "
        f"(best of {repeat}; all: {', '.join(f'{t:.1f}' for t in times)} s; {os.cpu_count()} CPUs)",
        flush=True,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=8, help="stereo pairs per measurement")
    p.add_argument("--sizes", default="640x480,1280x720,1920x1080")
    p.add_argument("--backends", default="egl,osmesa")
    p.add_argument("--recipe", default="recipes/quickstart.toml")
    p.add_argument("--project", type=int, default=0, help="also print the projected time for this many pairs")
    p.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--size", help=argparse.SUPPRESS)
    p.add_argument("--backend", help=argparse.SUPPRESS)
    p.add_argument("--workers", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--executor", default="local", help=argparse.SUPPRESS)
    p.add_argument("--per-shard", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--ray", action="store_true", help="also time the Ray executor (local 2-CPU cluster) vs --workers 2")
    p.add_argument("--breakdown", action="store_true", help="print seconds per pair of each pipeline stage")
    p.add_argument("--fragments", action="store_true", help="print fragments rasterised per covered pixel")
    p.add_argument("--scaling", action="store_true", help="print what a second worker / process adds")
    p.add_argument("--quickstart", action="store_true", help="print the README quickstart command's wall time")
    p.add_argument(
        "--repeat", type=int, default=1, help="runs of --quickstart (the best is printed), rounds of --compare"
    )
    p.add_argument("--mode", default="pipeline", help=argparse.SUPPRESS)
    p.add_argument("--root", default="", help=argparse.SUPPRESS)
    p.add_argument("--skip-pyrender", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--compare",
        default="",
        metavar="TREE",
        help="interleave measurements of this tree and TREE (another checkout); --repeat rounds",
    )
    args = p.parse_args()
    if args.inner:
        inner(args)
        return
    if args.compare:
        print(f"recipe {args.recipe}, {args.samples} stereo pairs per measurement, {os.cpu_count()} CPUs")
        for size in args.sizes.split(","):
            for backend in args.backends.split(","):
                print_compare(args, size, backend, Path(args.compare).resolve())
        return
    if args.breakdown or args.fragments or args.scaling or args.quickstart:
        if args.quickstart:
            print_quickstart(args.repeat)
        if args.breakdown or args.fragments or args.scaling:
            print(f"recipe {args.recipe}, {args.samples} stereo pairs per measurement, {os.cpu_count()} CPUs")
        for size in args.sizes.split(",") if args.breakdown or args.fragments or args.scaling else ():
            for backend in args.backends.split(","):
                if args.breakdown:
                    print_breakdown(args, size, backend)
                if args.fragments:
                    print_fragments(args, size, backend)
                if args.scaling:
                    print_scaling(args, size, backend)
        return
    print(f"recipe {args.recipe}, {args.samples} stereo pairs per measurement, {os.cpu_count()} CPUs")
    print(
        f"{'size':>10} {'backend':>7} {'w1 pairs/s':>10} {'w2 pairs/s':>10} {'bare pairs/s':>12} "
        f"{'pyrender pairs/s':>16} {'w1/bare':>7} {'w1/pyrender':>11}"
    )
    for size in args.sizes.split(","):
        for backend in args.backends.split(","):
            bare = _run(args, size, backend, 0, args.recipe)
            w1 = _run(args, size, backend, 1, args.recipe)["pipeline_w1_s"]
            w2 = _run(args, size, backend, 2, args.recipe)["pipeline_w2_s"]
            n = args.samples
            print(
                f"{size:>10} {backend:>7} {n / w1:10.2f} {n / w2:10.2f} {n / bare['bare_s']:12.2f} "
                f"{n / bare['pyrender_s']:16.2f} {w1 / bare['bare_s']:7.2f} {w1 / bare['pyrender_s']:11.2f}",
                flush=True,
            )
            if args.ray:
                r = _run(args, size, backend, 2, args.recipe, "ray")
                print(
                    f"{'':>10} {backend:>7} ray (2 CPUs, cluster already up): {n / r['pipeline_w2_s']:.2f} pairs/s, "
                    f"ray / --workers 2 = {r['pipeline_w2_s'] / w2:.2f}x (cluster start-up {r['ray_start_s']:.1f} s "
                    "not included)",
                    flush=True,
                )
            if args.project:
                # Start-up (pool, imports, shader compilation) is paid once and each shard's
                # last sample has nothing to overlap its encoding with: the marginal rate between
                # n and 4n pairs, in shards of n / 2 pairs (the recipe's own are 100), is what
                # 30,000 pairs cost.
                per_shard, big = max(2, n // 2), 4 * n
                w2 = _run(args, size, backend, 2, args.recipe, samples=n, per_shard=per_shard)["pipeline_w2_s"]
                w2_big = _run(args, size, backend, 2, args.recipe, samples=big, per_shard=per_shard)["pipeline_w2_s"]
                marginal = (w2_big - w2) / (big - n)
                total = w2 + (args.project - n) * marginal
                print(
                    f"{'':>10} {backend:>7} 2 workers, {big} pairs in shards of {per_shard}: "
                    f"{big / w2_big:.2f} pairs/s; marginal "
                    f"{1 / marginal:.2f} pairs/s -> {args.project} pairs in {total / 3600:.2f} h "
                    f"(start-up {w2 - n * marginal:.1f} s)",
                    flush=True,
                )


if __name__ == "__main__":
    main()
