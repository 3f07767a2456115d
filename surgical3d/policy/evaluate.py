"""Closed-loop evaluation of a policy (``surgical3d eval-policy``, POLICY.md §5.2, §5.6 A9–A11).

Episodes ``start … start + episodes - 1`` of a ``[demo]`` recipe are drawn exactly as
``surgical3d demos`` draws them (same scene, region, placement, speeds) and run by one of:

* a trained policy run folder (:func:`surgical3d.policy.checkpoint.load_policy`): at every step
  both eyes are resized to the policy's ``image_size``, the state is encoded from the measured
  tool poses, a chunk is predicted, and the step's action comes from temporal ensembling (the
  default; coeff and order from the policy config or the overrides) or from an action queue of
  ``n_action_steps`` (no ensembling). The action is decoded from the measured pose Ê into a
  target Ê' in the endoscope frame, mapped to the world by T = C · B⁻¹ · Ê' (C the left camera,
  B the episode's kinematic offset) and turned into joints by the arm's inverse kinematics;
* ``"expert"``: the task's scripted expert (the row the dataset was recorded with);
* ``"replay:DATASET"``: the recorded actions of the dataset's episode with the same index,
  decoded from the measured poses at each step (open loop; past the recording's end the arms
  hold). On a dataset recorded from the same recipe it must match the expert.

``region`` does not draw more indexes: exactly the given indexes are drawn, the episodes of the
other region are skipped (listed in ``skipped``), and the figures are reported per region.

The summary holds per episode (index, region, success, steps, subtasks, jerk), the totals, the
success per region and per subtask with Wilson 95 % intervals, the action jerk (RMS over steps
and arms of the second difference of the executed tool translation, mm) and the mean policy
step latency (ms; None for the expert). Failed episodes get a strip of left frames next to the
JSON (``<stem>-fail-<index>.png``) when images are rendered.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset.layout import atomic_write
from ..errors import OptionError
from ..recipe import Recipe

EXPERT = "expert"
REPLAY_PREFIX = "replay:"
#: The two-sided 95 % normal quantile of the Wilson score interval.
Z95 = 1.959963984540054
ORDER_ALIASES = {"oldest": "oldest_first", "newest": "newest_first"}


# --------------------------------------------------------------------------------------------
# figures


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials: (low, high) in [0, 1]; (0, 1) when
    n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, center - half), min(1.0, center + half)


def _rate(k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson_interval(k, n)
    return {"success": k, "episodes": n, "rate": k / n if n else None, "wilson95": [lo, hi]}


def second_differences_mm(translations: np.ndarray) -> np.ndarray:
    """|p[t+1] − 2 p[t] + p[t−1]| in mm per step and arm from translations (T+1, n, 3) in metres:
    (T−1, n); empty when fewer than 3 states."""
    p = np.asarray(translations, dtype=np.float64)
    if len(p) < 3:
        return np.zeros((0, *p.shape[1:-1]))
    return np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=-1) * 1000.0


def _rms(values: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(values)))) if values.size else None


# --------------------------------------------------------------------------------------------
# actors


def resize_rgb(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``img`` (H, W, 3) uint8 resized to ``size`` = (H', W') (area filter down, linear up); as
    is when ``size`` is (0, 0) or already its size."""
    h, w = size
    if (h, w) == (0, 0) or img.shape[:2] == (h, w):
        return img
    import cv2

    interp = cv2.INTER_AREA if h <= img.shape[0] and w <= img.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def policy_batch(rgb: tuple[np.ndarray, np.ndarray], ee_cam: np.ndarray, jaw: np.ndarray, image_size, device="cpu"):
    """The batch of one observation (the policies' contract): both eyes (1, 3, H, W) float in
    [0, 1] at ``image_size`` and the state (1, 10·n) from the measured poses."""
    import torch

    from ..demos.actions import encode_state

    def img(x: np.ndarray):
        a = np.ascontiguousarray(resize_rgb(x, image_size)).astype(np.float32) / 255.0
        return torch.from_numpy(a).permute(2, 0, 1)[None].to(device)

    state = torch.from_numpy(encode_state(ee_cam, jaw).astype(np.float32))[None].to(device)
    return {
        "observation.images.left": img(rgb[0]),
        "observation.images.right": img(rgb[1]),
        "observation.state": state,
    }


def world_targets(episode, B: np.ndarray, ee_cam: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One action (7·n,) from the measured poses Ê (n, 4, 4): the world targets C · B⁻¹ · Ê'
    (n, 4, 4) and the jaws (n,)."""
    from ..demos.actions import decode_action

    E_next, jaw = decode_action(ee_cam, action)
    C = episode.sample.cam2world_left
    return np.einsum("ij,njk->nik", C @ np.linalg.inv(B), E_next), jaw


def _commands(world, T_w: np.ndarray, jaw: np.ndarray) -> dict[str, np.ndarray]:
    from ..demos.control import command

    return {arm.name: command(arm.geom, arm.q, T_w[i], float(jaw[i])) for i, arm in enumerate(world.arms)}


@dataclasses.dataclass
class _Timer:
    step_s: list[float] = dataclasses.field(default_factory=list)
    predict_s: list[float] = dataclasses.field(default_factory=list)


def _policy_actor(loaded, recipe: Recipe, execution: dict[str, Any], timer: _Timer, device) -> Callable:
    import torch

    from ..demos.rollout import kinematic_offset
    from .ensemble import ActionQueue, TemporalEnsembler

    policy = loaded.policy.eval()

    def make(episode):
        B = kinematic_offset(recipe, episode.index)
        if execution["mode"] == "ensemble":
            ens = TemporalEnsembler(execution["coeff"], loaded.chunk_size, execution["order"])
        else:
            queue = ActionQueue(execution["n_action_steps"])

        def step(world, ee_cam, jaw, rgb):
            if rgb is None:
                raise RuntimeError("a policy needs rendered images")
            t0 = time.perf_counter()
            if execution["mode"] == "ensemble" or queue.needs_chunk:
                batch = policy_batch(rgb, ee_cam, jaw, loaded.image_size, device)
                with torch.no_grad():
                    chunk = policy.predict_chunk(batch)[0].double().cpu().numpy()
                timer.predict_s.append(time.perf_counter() - t0)
                if execution["mode"] == "ensemble":
                    action = ens.update(chunk)
                else:
                    queue.push(chunk)
            if execution["mode"] != "ensemble":
                action = queue.pop()
            T_w, jaw_t = world_targets(episode, B, ee_cam, action)
            out = _commands(world, T_w, jaw_t)
            timer.step_s.append(time.perf_counter() - t0)
            return out

        return step

    return make


def _replay_actor(actions: dict[int, np.ndarray], recipe: Recipe, timer: _Timer) -> Callable:
    from ..demos.rollout import kinematic_offset

    def make(episode):
        B = kinematic_offset(recipe, episode.index)
        recorded = actions[episode.index]
        t = [0]

        def step(world, ee_cam, jaw, rgb):
            t0 = time.perf_counter()
            if t[0] < len(recorded):
                action = recorded[t[0]]
            else:  # past the recording: hold the pose and the jaw
                n = len(world.arms)
                action = np.zeros(7 * n)
                action[6::7] = jaw
            t[0] += 1
            T_w, jaw_t = world_targets(episode, B, ee_cam, action)
            out = _commands(world, T_w, jaw_t)
            timer.step_s.append(time.perf_counter() - t0)
            return out

        return step

    return make


# --------------------------------------------------------------------------------------------
# inputs


def _replay_actions(root: Path, indexes: list[int]) -> tuple[dict[int, np.ndarray], dict[str, Any]]:
    """The recorded actions (T, 7·n) float64 of the dataset's episodes of these recipe indexes."""
    from ..dataset.lerobot import LeRobotReader

    reader = LeRobotReader(root)
    manifest: dict[str, Any] = {}
    try:
        manifest = json.loads((root / "surgical3d.json").read_text())
    except (OSError, ValueError):
        manifest = {}
    recorded = manifest.get("episodes") if isinstance(manifest, dict) else None
    if isinstance(recorded, list) and len(recorded) == len(reader.episodes):
        by_index = {int(e["index"]): k for k, e in enumerate(recorded)}
    else:  # no manifest: episode i was recorded from recipe index i
        by_index = {int(e["episode_index"]): k for k, e in enumerate(reader.episodes)}
    out = {}
    for i in indexes:
        if i not in by_index:
            raise OptionError(
                "--episodes",
                i,
                f"the replayed dataset {root} has no episode of recipe index {i} (it holds {len(by_index)} episode(s))",
            )
        ep = reader.episodes[by_index[i]]
        start, length = int(ep["dataset_from_index"]), int(ep["length"])
        values, _ = reader.chunk(start, "action", k=length)
        out[i] = values.astype(np.float64)
    return out, manifest


def _parse_policy(policy: str | Path) -> tuple[str, Path | None]:
    """("expert" | "replay" | "run", path)."""
    text = str(policy)
    if text == EXPERT:
        return "expert", None
    if text.startswith(REPLAY_PREFIX):
        root = text[len(REPLAY_PREFIX) :]
        if not root:
            raise OptionError("policy", text, "replay needs a dataset folder: replay:DATASET")
        if not Path(root).is_dir():
            raise OptionError("policy", text, f"no such demonstration dataset folder {root!r}")
        return "replay", Path(root)
    path = Path(text)
    if path.is_dir():
        from .checkpoint import CONFIG_FILE

        if not (path / CONFIG_FILE).is_file():
            raise OptionError("policy", text, f"not a policy run folder (no {CONFIG_FILE})")
        return "run", path
    if "/" in text or "\\" in text or text.startswith("."):
        raise OptionError("policy", text, "no such run folder")
    raise OptionError("policy", text, "unknown policy: give a run folder, 'expert' or 'replay:DATASET'")


def _execution(loaded, coeff: float | None, order: str | None, n_action_steps: int | None) -> dict[str, Any]:
    """How chunks become actions: {"mode": "ensemble", "coeff", "order"} or {"mode": "queue",
    "n_action_steps"}, from the policy's config and the overrides."""
    from .ensemble import ORDERS

    if order is not None:
        order = ORDER_ALIASES.get(order, order)
        if order not in ORDERS:
            raise OptionError("--ensemble-order", order, "must be oldest or newest (oldest_first, newest_first)")
    if coeff is not None and (isinstance(coeff, bool) or not math.isfinite(coeff)):
        raise OptionError("--ensemble-coeff", coeff, "must be a finite number")
    k = loaded.chunk_size
    if n_action_steps is not None:
        if coeff is not None or order is not None:
            raise OptionError(
                "--n-action-steps", n_action_steps, "turns ensembling off: do not combine it with --ensemble-*"
            )
        if isinstance(n_action_steps, bool) or not 1 <= n_action_steps <= k:
            raise OptionError("--n-action-steps", n_action_steps, f"must be in [1, {k}] (the chunk size)")
        return {"mode": "queue", "n_action_steps": int(n_action_steps)}
    cfg = loaded.config
    default_coeff = getattr(cfg, "ensemble_coeff", getattr(cfg, "temporal_ensemble_coeff", None))
    default_order = getattr(cfg, "ensemble_order", "oldest_first")
    if coeff is None and default_coeff is None:  # ACT without ensembling: its own queue
        if order is not None:
            raise OptionError("--ensemble-order", order, "the policy does not ensemble; give --ensemble-coeff too")
        return {"mode": "queue", "n_action_steps": int(getattr(cfg, "n_action_steps", k))}
    chosen = coeff if coeff is not None else default_coeff
    assert chosen is not None
    return {"mode": "ensemble", "coeff": float(chosen), "order": order or default_order}


def _with_offset(recipe: Recipe, mm: float | None, deg: float | None) -> Recipe:
    """The recipe with its ``demo.kinematic_offset_mm`` / ``_deg`` replaced where given."""
    demo = recipe.demo
    assert demo is not None
    for value, part in ((mm, "mm"), (deg, "deg")):
        if value is not None and (isinstance(value, bool) or not math.isfinite(value) or value < 0):
            raise OptionError("--kinematic-offset", value, f"the {part} part must be a finite number >= 0")
    if mm is None and deg is None:
        return recipe
    demo = dataclasses.replace(
        demo,
        kinematic_offset_mm=float(mm if mm is not None else demo.kinematic_offset_mm),
        kinematic_offset_deg=float(deg if deg is not None else demo.kinematic_offset_deg),
    )
    return dataclasses.replace(recipe, demo=demo)


def _default_renderer(recipe: Recipe):
    import os

    from ..synth.render import StageRenderer, select_backend

    r = recipe.render
    os.environ["PYOPENGL_PLATFORM"] = select_backend(r.backend)
    return StageRenderer(r.width, r.height, backend=r.backend)


def _write_strip(path: Path, frames: list[np.ndarray]) -> None:
    import cv2

    from ..demos.preview import episode_strip

    ok, buf = cv2.imencode(".png", episode_strip(np.stack(frames))[..., ::-1])
    assert ok
    atomic_write(path, buf.tobytes())


# --------------------------------------------------------------------------------------------
# the evaluation


def eval_policy(
    policy: str | Path,
    recipe: Recipe,
    start: int,
    episodes: int,
    *,
    region: str | None = None,
    ensemble_coeff: float | None = None,
    ensemble_order: str | None = None,
    n_action_steps: int | None = None,
    kinematic_offset_mm: float | None = None,
    kinematic_offset_deg: float | None = None,
    out: str | Path | None = None,
    strips: bool = True,
    renderer=None,
    render: bool = True,
    max_steps: int | None = None,
    device: str = "cpu",
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run ``policy`` (a run folder, ``"expert"`` or ``"replay:DATASET"``) closed loop on
    episodes ``start … start + episodes − 1`` of ``recipe`` and return the summary (written to
    ``out`` as JSON, atomically, when given). ``renderer``: a StageRenderer of the recipe's size
    (made when None and ``render``); ``render=False`` skips the images (expert and replay only;
    no strips then). ``max_steps`` overrides the recipe's ``demo.max_steps``. ``progress(record)``
    is called after each episode."""
    from ..demos.control import rotvec
    from ..demos.episode import draw_region, episode_rng
    from ..demos.pipeline import check_demo_recipe
    from ..demos.rollout import run_episode

    kind, path = _parse_policy(policy)
    if isinstance(start, bool) or not isinstance(start, int) or start < 0:
        raise OptionError("--episodes", start, "the first episode index must be an integer >= 0")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise OptionError("--episodes", episodes, "must be >= 1")
    if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
        raise OptionError("--max-steps", max_steps, "must be >= 1")
    check_demo_recipe(recipe)
    recipe = _with_offset(recipe, kinematic_offset_mm, kinematic_offset_deg)
    demo = recipe.demo
    assert demo is not None
    regions = sorted(demo.regions)
    if region is not None and region not in regions:
        raise OptionError("--region", region, f"unknown region (the recipe's: {regions})")
    if kind != "run" and (ensemble_coeff is not None or ensemble_order is not None or n_action_steps is not None):
        raise OptionError("policy", str(policy), "--ensemble-* and --n-action-steps apply to a trained policy only")
    if kind == "run" and not render:
        raise OptionError("--no-render", True, "a trained policy needs the rendered images")

    indexes = list(range(start, start + episodes))
    drawn = {i: draw_region(demo, episode_rng(recipe, i)) for i in indexes}
    kept = [i for i in indexes if region is None or drawn[i] == region]
    if not kept:
        raise OptionError("--region", region, f"none of episodes {start}..{start + episodes - 1} lies in it")

    timer = _Timer()
    info: dict[str, Any] = {"name": str(policy), "kind": kind}
    execution: dict[str, Any] | None = None
    actor = None
    if kind == "run":
        from .checkpoint import load_policy

        assert path is not None
        loaded = load_policy(path, device=device)
        execution = _execution(loaded, ensemble_coeff, ensemble_order, n_action_steps)
        info.update(
            kind=loaded.kind,
            path=str(path),
            image_size=list(loaded.image_size),
            chunk_size=loaded.chunk_size,
        )
        actor = _policy_actor(loaded, recipe, execution, timer, device)
    elif kind == "replay":
        assert path is not None
        actions, manifest = _replay_actions(path, kept)
        info.update(path=str(path), recipe_sha256_match=manifest.get("recipe_sha256") == recipe.sha256)
        actor = _replay_actor(actions, recipe, timer)

    make_renderer = None
    if render:
        from ..demos.render import EpisodeRenderer

        stage_renderer = renderer if renderer is not None else _default_renderer(recipe)

        def make_renderer(ep):
            return EpisodeRenderer(stage_renderer, ep.sample, ep.world)

    out_path = Path(out) if out is not None else None
    records: list[dict[str, Any]] = []
    seconds: list[np.ndarray] = []
    for i in kept:
        res = run_episode(recipe, i, renderer=make_renderer, actor=actor, max_steps=max_steps)
        traj = res.trajectory
        tips = np.stack(traj.tool_world)[:, :, :3, 3]
        d2 = second_differences_mm(tips)
        seconds.append(d2.ravel())
        C_inv = np.linalg.inv(res.episode.sample.cam2world_left)
        err = traj.ee_cam[0][0] @ np.linalg.inv(C_inv @ traj.tool_world[0][0])  # B = Ê · E⁻¹
        final_cam = np.einsum("ij,nj->ni", C_inv[:3, :3], tips[-1]) + C_inv[:3, 3]
        rec: dict[str, Any] = {
            "index": i,
            "region": res.episode.region,
            "success": bool(res.success),
            "steps": int(res.steps),
            "subtasks": {k: bool(v) for k, v in res.monitor.subtasks.items()},
            "jerk_rms_mm": _rms(d2),
            "measured_error": {
                "mm": 1000.0 * float(np.linalg.norm(err[:3, 3])),
                "deg": math.degrees(float(np.linalg.norm(rotvec(err[:3, :3])))),
            },
            "final_tool_cam_mm": (final_cam * 1000.0).tolist(),
        }
        if not res.success and strips and out_path is not None and traj.left:
            strip = out_path.with_name(f"{out_path.stem}-fail-{i}.png")
            out_path.parent.mkdir(parents=True, exist_ok=True)
            _write_strip(strip, traj.left)
            rec["strip"] = strip.name
        records.append(rec)
        if progress is not None:
            progress(rec)

    k = sum(r["success"] for r in records)
    by_region = {
        name: _rate(
            sum(r["success"] for r in records if r["region"] == name), sum(r["region"] == name for r in records)
        )
        for name in regions
        if any(r["region"] == name for r in records)
    }
    subtask_names = list(records[0]["subtasks"]) if records else []
    by_subtask = {s: _rate(sum(r["subtasks"].get(s, False) for r in records), len(records)) for s in subtask_names}
    all_d2 = np.concatenate(seconds) if seconds else np.zeros(0)
    result: dict[str, Any] = {
        "kind": "policy-evaluation",
        "policy": info,
        "execution": execution,
        "task": demo.task,
        "recipe_sha256": recipe.sha256,
        "seed": recipe.render.seed,
        "render": bool(render),
        "start": start,
        "episodes_requested": episodes,
        "region": region,
        "skipped": [i for i in indexes if i not in kept],
        "kinematic_offset": {"mm": demo.kinematic_offset_mm, "deg": demo.kinematic_offset_deg},
        "max_steps": max_steps or demo.max_steps,
        **_rate(k, len(records)),
        "by_region": by_region,
        "by_subtask": by_subtask,
        "jerk_rms_mm": _rms(all_d2),
        "latency_ms": 1000.0 * float(np.mean(timer.step_s)) if timer.step_s else None,
        "predict_ms": 1000.0 * float(np.mean(timer.predict_s)) if timer.predict_s else None,
        "predictions": len(timer.predict_s),
        "results": records,
    }
    if out_path is not None:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out_path, json.dumps(result, indent=1, sort_keys=True))
    return result


def _pct(v: dict[str, Any]) -> str:
    lo, hi = v["wilson95"]
    return f"{v['success']}/{v['episodes']} (Wilson 95 %: {100 * lo:.1f}–{100 * hi:.1f} %)"


def summary_text(result: dict[str, Any]) -> str:
    """The summary as text; the first line is exactly ``success k/N``."""
    lines = [f"success {result['success']}/{result['episodes']}", f"  overall {_pct(result)}"]
    for name, v in result["by_region"].items():
        lines.append(f"  region {name}: {_pct(v)}")
    for name, v in result["by_subtask"].items():
        lines.append(f"  subtask {name}: {_pct(v)}")
    if result["skipped"]:
        lines.append(f"  skipped {len(result['skipped'])} episode(s) outside region {result['region']}")
    jerk = result["jerk_rms_mm"]
    lines.append(
        f"  action jerk (RMS 2nd difference of the tool translation): {'n/a' if jerk is None else f'{jerk:.4f} mm'}"
    )
    lat = result["latency_ms"]
    lines.append(f"  policy step latency: {'n/a' if lat is None else f'{lat:.1f} ms'}")
    return "\n".join(lines)
