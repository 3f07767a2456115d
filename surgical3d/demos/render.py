"""Per-step stereo rendering of an episode. The endoscope is static within an episode, so the
static stage (tissue, the bed: nearly all of the shading cost) is composed, uploaded and shaded
once per eye into base layers; each step rebuilds only the instruments' meshes (the wrist and
jaws articulate), moves the task bodies, and draws those over the layers — the same pixels as a
full render (depth-tested against the layer's depth), for a fraction of its cost. The camera
head's auto-exposure gain is metered on the first step and then held for the episode (the scene
seen by a static scope barely changes). The sample's endoscope effects follow, with sensor noise
that differs per frame."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..assets.instruments import build_tool
from ..synth.effects import apply_effects_to_eye
from ..synth.raster import DrawMesh, DrawScene
from ..synth.records import Sample
from ..synth.render import EyeRender, StageRenderer
from ..synth.usd_read import stage_cameras, stage_to_scene
from ..synth.usd_write import build_stage
from . import kinematics as kin
from .world import Body, World


def part_arrays(part) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A :class:`~surgical3d.assets.geometry.Part` as the renderer draws it after the USD round
    trip (:func:`surgical3d.synth.usd_read.stage_to_scene`): per-corner positions, normals and
    uv (v flipped: texture row 0 is the top), and triangle indices."""
    corners = part.faces.ravel()
    pos = part.vertices[corners].astype(np.float32)
    nrm = part.normals[corners].astype(np.float32)
    uv = part.uv[corners].astype(np.float32)
    uv[:, 1] = 1.0 - uv[:, 1]
    n = len(part.faces)
    return pos, nrm, uv, np.arange(3 * n, dtype=np.uint32).reshape(n, 3)


class EpisodeRenderer:
    """Renders the world of one episode of ``sample`` with ``renderer``. The stage is built
    once from the sample (every randomised asset, light and camera head value); meshes of the
    arms' and bodies' instances are drawn from the world at each step instead."""

    def __init__(self, renderer: StageRenderer, sample: Sample, world: World):
        self.renderer, self.sample, self.world = renderer, sample, world
        textures: dict[str, np.ndarray] = {}
        with tempfile.TemporaryDirectory(prefix="surgical3d-demo-") as tmp:
            stage = build_stage(sample, Path(tmp), textures=textures)
            self.cams = stage_cameras(stage)
            scene = stage_to_scene(stage, textures)
        moving_ids = {a.instance_id for a in world.arms} | {b.instance_id for b in world.bodies.values()}
        self.templates: dict[int, list[DrawMesh]] = {i: [] for i in moving_ids}
        static: list[DrawMesh] = []
        for m in scene.meshes:
            (self.templates[m.instance_id] if m.instance_id in moving_ids else static).append(m)
        self.lights, self.ambient, self.background = scene.lights, scene.ambient, scene.background
        self.static_meshes = static
        self.static_items: list[dict[str, Any]] | None = renderer.upload(
            DrawScene(static, scene.lights, scene.ambient, scene.background)
        )
        self.layers: dict[str, int] | None = None
        self.gain = 1.0

    def moving_meshes(self) -> list[DrawMesh]:
        """The arms' meshes at their joints now and the bodies' meshes at their poses."""
        out: list[DrawMesh] = []
        for arm in self.world.arms:
            q = arm.q
            parts = build_tool(
                arm.geom.tool,
                arm.geom.scale,
                arm.albedo,
                arm.roughness,
                math.degrees(float(q[6])),
                math.degrees(float(q[4])),
                math.degrees(float(q[5])),
            )
            templates = self.templates[arm.instance_id]
            if len(templates) != len(parts):
                raise RuntimeError(f"{arm.name}: the stage has {len(templates)} meshes, the tool {len(parts)} parts")
            model = kin.fk_tool(arm.geom, q)
            for part, tm in zip(parts, templates, strict=True):
                pos, nrm, uv, idx = part_arrays(part)
                out.append(DrawMesh(pos, nrm, uv, idx, tm.material, arm.instance_id, model))
        moved: dict[int, dict[int, Body]] = {}
        for b in self.world.bodies.values():
            moved.setdefault(b.instance_id, {})[b.mesh_index] = b
        for iid, bodies in moved.items():
            for k, tm in enumerate(self.templates[iid]):
                body = bodies.get(k)
                if body is None:
                    out.append(tm)
                    continue
                pos, nrm = tm.positions, tm.normals
                if body.deform is not None:
                    verts, normals, faces = body.deform(body)
                    corners = np.asarray(faces).ravel()
                    if len(corners) != len(pos):
                        raise RuntimeError(
                            f"{body.name}: deformed mesh has {len(corners)} corners, the stage {len(pos)}"
                        )
                    pos = np.asarray(verts)[corners].astype(np.float32)
                    nrm = np.asarray(normals)[corners].astype(np.float32)
                out.append(DrawMesh(pos, nrm, tm.uv, tm.indices, tm.material, iid, body.pose))
        return out

    def render(self, mode: str = "layered") -> dict[str, EyeRender]:
        """Both eyes now. ``mode``: "layered" (moving meshes over the static base layers, the
        gain of the first step), "upload" (everything shaded again, only the moving meshes
        uploaded) or "full" (the whole scene uploaded and shaded again, gain metered per step:
        the baselines of ``benchmarks/demos.py``)."""
        moving = DrawScene(self.moving_meshes(), self.lights, self.ambient, self.background)
        if mode == "full":
            scene = DrawScene([*self.static_meshes, *moving.meshes], self.lights, self.ambient, self.background)
            return self.renderer.render_scene(scene, self.cams)
        if mode == "upload":
            return self.renderer.render_scene(moving, self.cams, static=self.static_items)
        if mode != "layered":
            raise ValueError(f"unknown render mode {mode!r} (known: layered, upload, full)")
        assert self.static_items is not None, "this EpisodeRenderer was closed"
        if self.layers is None:
            self.gain = self.renderer.exposure_gain(moving, self.cams, static=self.static_items)
            static = DrawScene([], self.lights, self.ambient, self.background)
            self.layers = self.renderer.base_layers(static, self.static_items, self.cams, self.gain)
        return self.renderer.render_over(self.layers, moving, self.cams, self.gain)

    def rgb(self, eyes: dict[str, EyeRender], frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) uint8 RGB with the sample's effects; the sensor noise differs per frame."""
        params = dict(self.sample.effects)
        params["noise_seed"] = (int(params.get("noise_seed", 0)) + frame) % 2**31
        left, right = eyes["left"], eyes["right"]
        return (
            apply_effects_to_eye(left, params, 0),
            apply_effects_to_eye(right, params, 1),
        )

    def close(self) -> None:
        """Free the static meshes' buffers and the base layers."""
        if self.layers is not None:
            self.renderer.release_layers(self.layers)
            self.layers = None
        if self.static_items is not None:
            self.renderer.release(self.static_items)
            self.static_items = None
