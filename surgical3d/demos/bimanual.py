"""The two bimanual tasks of POLICY.md §4.5, kinematic versions (no contact physics).

- ``suture_grasp_loop`` (knot tying): a 2-0 thread lies on the pad; the left arm (``psm1``) and
  the right arm (``psm2``) each grasp it at a point of their own (*grasp*), then the right tip
  winds a full turn about the left jaw's shaft axis (*loop*: accumulated angle ≥ 2π within
  :data:`LOOP_RADIUS_M` of the axis, in the plane normal to it, while the right jaw holds the
  thread). The thread is a deformable body: its centreline follows the grasp points
  (:func:`thread_centreline`) and the tube of the asset is rebuilt round it with the same
  sample count and sides, so the mesh keeps its topology.
- ``retract_and_cut`` (gallbladder dissection): the left forceps grasp the fundus point and
  pull it at least ``retract_m`` towards camera −x (image left) (*grasp*); the right scissors
  reach the gallbladder–liver interface target within :data:`CUT_REACH_M` and close from
  ≥ :data:`CUT_OPEN_DEG` to ≤ :data:`CUT_CLOSED_DEG` there (*dissection*). The gallbladder
  deforms by a truncated Gaussian falloff (σ = :data:`SIGMA_M`) of the grasp point's
  displacement (:func:`gaussian_falloff`).

A grasp point is a *handle*: a body with no mesh of its own (``mesh_index`` −1, never drawn)
that a closed jaw takes like any rigid body; the drawn body's ``deform`` reads the handles.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from ..assets.geometry import tube, welded_normals
from ..errors import RecipeError
from ..recipe import DemoConfig
from . import kinematics as kin
from .control import command, reached, step_towards
from .episode import Episode, point_in_region, tissue_depth, yaw_pose
from .registry import Task, register_task
from .world import Arm, Body, World, se3_inv

LOOP_RADIUS_M = 0.010  # the right tip counts turns within this distance of the left shaft axis
LOOP_CIRCLE_M = (0.005, 0.007)  # the expert circles at a radius drawn from this range ...
LOOP_ABOVE_GRIP_M = 0.004  # ... about the axis point this far up the shaft from the left grip
LOOP_EXTRA_RAD = 1.2  # the expert's circle goes this far past the full turn
LOOP_WAYPOINTS = 16  # waypoints on the expert's circle
THREAD_GRASP_AT = (0.35, 0.65)  # grasp points: fractions of the thread's samples
THREAD_LIFT_M = 0.008  # the left jaw lifts the thread this far before the right one circles it
THREAD_TAIL_M = 0.01  # a free tail follows its grasp point with this falloff length
THREAD_SIDES = 6  # gen_suture_thread's tube sides

SIGMA_M = 0.015  # the gallbladder's displacement falloff
FALLOFF_SIGMAS = 3.0  # the falloff is zero beyond this many σ
RETRACT_EXTRA_M = (0.003, 0.008)  # the expert pulls this much past retract_m
RETRACT_LIFT_M = 0.004  # and lifts the fundus this much
CUT_REACH_M = 0.002  # the scissors' grip point within this of the interface target ...
CUT_OPEN_DEG = 30.0  # ... open at least this wide ...
CUT_CLOSED_DEG = 5.0  # ... then closed to at most this
CUT_OPEN_TARGET_DEG = 40.0  # the expert opens the scissors this wide
MAX_LIVER_POINTS = 4000  # liver vertices used to find the interface
MAX_PLACE_TRIES = 40  # placements (grasp points) tried until every waypoint is reachable
REACH_MARGIN_RAD = math.radians(5.0)  # a reachable pose keeps this far inside the angle limits
REACH_MARGIN_M = 0.003  # and this far inside the insertion range


# --------------------------------------------------------------------------------------------
# shared


def handle(name: str, instance_id: int, point: np.ndarray) -> Body:
    """A grasp point as a body of its own: no mesh (``mesh_index`` −1), pose = the point."""
    T = np.eye(4)
    T[:3, 3] = point
    return Body(name, instance_id, -1, T, lambda pose, p: float(np.linalg.norm(p - pose[:3, 3])), T.copy())


def grip_pose(arm: Arm, p: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """^W T_E putting the arm's grip point at ``p`` with E's z towards the trocar (the wrist
    nearly straight) and E's x (the jaws' hinge, across what they take) as near ``x_hint``."""
    z = arm.geom.rcm - p
    z = z / np.linalg.norm(z)
    x = x_hint - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    out[:3, 3] = p - out[:3, :3] @ kin.grasp_point_E(arm.geom)
    return out


def reachable(arm: Arm, T: np.ndarray) -> bool:
    """Whether the arm reaches ^W T_E = ``T`` exactly with its joints inside the limits by
    :data:`REACH_MARGIN_RAD` / :data:`REACH_MARGIN_M`."""
    res = kin.ik(arm.geom, T, arm.q)
    if not res.converged:
        return False
    g, q = arm.geom, res.q
    lo, hi = g.insertion_range_m
    return bool(
        max(abs(q[0]), abs(q[1])) <= g.pan_tilt_limit_rad - REACH_MARGIN_RAD
        and max(abs(q[4]), abs(q[5])) <= g.wrist_limit_rad - REACH_MARGIN_RAD
        and lo + REACH_MARGIN_M <= q[2] <= hi - REACH_MARGIN_M
    )


def above(arm: Arm, T: np.ndarray, height: float) -> np.ndarray:
    """``T`` moved ``height`` back along E's z (towards the trocar)."""
    out = T.copy()
    out[:3, 3] += height * T[:3, 2]
    return out


def with_grip_at(arm: Arm, T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T``'s orientation with the grip point at ``p``."""
    out = T.copy()
    out[:3, 3] = p - T[:3, :3] @ kin.grasp_point_E(arm.geom)
    return out


def shaft_axis(arm: Arm) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit direction) of the jaw's shaft axis: through the grip point, along the
    shaft (towards the trocar)."""
    return arm.grip_point(), kin.fk_tool(arm.geom, arm.q)[:3, 2].copy()


class GraspFSM:
    """One arm's approach → descend → close on a moving grasp target; a close that took
    nothing reopens and approaches again. ``target(world) -> ^W T_E`` at the grasp."""

    def __init__(self, arm: Arm, body: str, target: Callable[[World], np.ndarray], height: float, jaw_open: float):
        self.arm, self.body, self.target, self.height, self.open = arm, body, target, height, jaw_open
        self.phase = "approach"
        self.retries = 0

    @property
    def done(self) -> bool:
        return self.phase == "held"

    def goal(self, world: World) -> tuple[np.ndarray, float]:
        T = self.target(world)
        if self.phase == "approach":
            return above(self.arm, T, self.height), self.open
        return T, (self.open if self.phase == "descend" else 0.0)

    def advance(self, world: World) -> tuple[np.ndarray, float] | None:
        """The goal now (None once held), moving to the next phase where reached."""
        if self.done:
            return None
        arm = self.arm
        goal = self.goal(world)
        if reached(arm.ee(), float(arm.q[6]), *goal):
            if self.phase == "approach":
                self.phase = "descend"
            elif self.phase == "descend":
                self.phase = "close"
            elif arm.holding == self.body:
                self.phase = "held"
                return None
            else:
                self.phase, self.retries = "approach", self.retries + 1
            goal = self.goal(world)
        return goal


def _noisy(episode: Episode, demo: DemoConfig, T: np.ndarray) -> np.ndarray:
    if demo.execution_noise_m > 0:
        T = T.copy()
        T[:3, 3] += episode.rng.normal(0.0, demo.execution_noise_m, 3)
    return T


def _jaw_open(arm: Arm, deg: float) -> float:
    return math.radians(min(deg, 0.8 * math.degrees(arm.geom.max_jaw_rad)))


# --------------------------------------------------------------------------------------------
# suture_grasp_loop


class Winding:
    """The accumulated signed angle (rad) of a path about an axis, counted in the plane normal
    to the axis while the path stays within ``max_radius`` of it; leaving that radius (or a
    step that does not count) starts the count again from 0. ``best`` is the largest |angle|."""

    def __init__(self, max_radius: float):
        self.max_radius = max_radius
        self.angle = 0.0
        self.best = 0.0
        self.prev: np.ndarray | None = None

    def add(self, p: np.ndarray, axis_point: np.ndarray, axis_dir: np.ndarray, counts: bool = True) -> float:
        u = axis_dir / np.linalg.norm(axis_dir)
        v = np.asarray(p, np.float64) - axis_point
        v = v - np.dot(v, u) * u
        r = float(np.linalg.norm(v))
        if not counts or r > self.max_radius or r < 1e-9:
            self.prev, self.angle = None, 0.0
            return self.angle
        if self.prev is not None:
            prev = self.prev - np.dot(self.prev, u) * u
            self.angle += math.atan2(float(np.dot(u, np.cross(prev, v))), float(np.dot(prev, v)))
        self.prev = v
        self.best = max(self.best, abs(self.angle))
        return self.angle


def winding_angle(points: Sequence[np.ndarray], axis_point, axis_dir, max_radius: float = LOOP_RADIUS_M) -> float:
    """The signed angle a path (points (T, 3)) winds about a fixed axis (see :class:`Winding`)."""
    w = Winding(max_radius)
    a, u = np.asarray(axis_point, np.float64), np.asarray(axis_dir, np.float64)
    for p in points:
        w.add(p, a, u)
    return w.angle


def thread_centreline(
    rest: np.ndarray, anchors: Sequence[int], moved: Sequence[np.ndarray], tail_m: float = THREAD_TAIL_M
) -> np.ndarray:
    """The thread's centreline (N, 3) with sample ``anchors[k]`` moved to ``moved[k]`` (object
    frame, anchors increasing): between two anchors the displacement blends linearly along
    the samples and the span sags by its slack (a parabola whose length matches the span's
    rest length, kept above the rest height); past the end anchors it fades with arclength
    (:func:`gaussian_falloff` of scale ``tail_m``), so the far tails lie still."""
    rest = np.asarray(rest, np.float64)
    seg = np.linalg.norm(np.diff(rest, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    d = np.array([np.asarray(m, np.float64) - rest[i] for i, m in zip(anchors, moved, strict=True)])
    out = rest.copy()
    i0, i1 = anchors[0], anchors[-1]
    zero = np.zeros(1)
    out[:i0] += d[0] * gaussian_falloff((s[i0] - s[:i0])[:, None], zero, tail_m)[:, None]
    out[i1 + 1 :] += d[-1] * gaussian_falloff((s[i1 + 1 :] - s[i1])[:, None], zero, tail_m)[:, None]
    for k in range(len(anchors) - 1):
        a, b = anchors[k], anchors[k + 1]
        idx = np.arange(a, b + 1)
        w = (s[idx] - s[a]) / max(s[b] - s[a], 1e-12)
        out[idx] = rest[idx] + (1 - w)[:, None] * d[k] + w[:, None] * d[k + 1]
        chord = float(np.linalg.norm(out[b] - out[a]))
        length = s[b] - s[a]
        if chord > 1e-9 and length > chord:
            h = math.sqrt(3.0 * chord * (length - chord) / 8.0)
            out[idx, 2] -= 4.0 * h * w * (1 - w)
        out[idx, 2] = np.maximum(out[idx, 2], rest[idx, 2])
    return out


def _thread_setup(sample, demo, region, arms, rng):
    threads = [i for i in sample.instances if i.parts and i.parts[0].name == "thread"]
    if not threads:
        raise RecipeError("scene.assets", None, 'suture_grasp_loop needs a thread asset (kind = "suture_thread")')
    thread = threads[0]
    part = thread.parts[0]
    radius = float(part.meta["diameter_m"]) / 2.0
    n = (len(part.vertices) - 2) // THREAD_SIDES
    rest = part.vertices[: n * THREAD_SIDES].reshape(n, THREAD_SIDES, 3).mean(axis=1)  # the ring centres
    depth, Kg = tissue_depth(sample)
    anchors = [round(f * (n - 1)) for f in THREAD_GRASP_AT]
    tang_obj = [rest[min(i + 1, n - 1)] - rest[max(i - 1, 0)] for i in anchors]
    C_inv = se3_inv(sample.cam2world_left)
    cx = sample.cam2world_left[:3, 0]
    heights = (demo.approach_height_m.sample(rng), float(rng.uniform(*LOOP_CIRCLE_M)))
    for _ in range(MAX_PLACE_TRIES):
        p = point_in_region(sample, demo, region, rng, depth, Kg)
        # Lay the thread roughly along image x, so that one grasp point lies left of the other.
        T = yaw_pose(math.atan2(cx[1], cx[0]) + rng.uniform(-0.5, 0.5), p)
        pts = [T[:3, :3] @ rest[i] + T[:3, 3] for i in anchors]
        tangents = [T[:3, :3] @ (t / np.linalg.norm(t)) for t in tang_obj]
        # The left arm takes the grasp point further to image left.
        xs = [float((C_inv[:3, :3] @ q + C_inv[:3, 3])[0]) for q in pts]
        order = (0, 1) if xs[0] <= xs[1] else (1, 0)
        if _thread_reachable(arms, [pts[k] for k in order], [tangents[k] for k in order], *heights):
            break
    thread.object2world = T
    names = ("thread_left", "thread_right")
    handles = [handle(names[k], thread.instance_id, pts[order[k]]) for k in range(2)]
    anchor_of = {names[k]: anchors[order[k]] for k in range(2)}
    faces = part.faces.copy()

    def deform(body: Body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Ti = se3_inv(body.pose)
        moved = {anchor_of[h.name]: Ti[:3, :3] @ h.pose[:3, 3] + Ti[:3, 3] for h in handles}
        ks = sorted(moved)
        centre = thread_centreline(rest, ks, [moved[k] for k in ks])
        v, _, _ = tube(centre, radius, THREAD_SIDES)
        return v, welded_normals(v, faces), faces

    body = Body("thread", thread.instance_id, 0, T.copy(), lambda pose, q: math.inf, T.copy(), deform=deform)
    world = World(arms, [*handles, body], demo.grasp_tolerance_m)
    params = {
        "object_m": p.tolist(),
        "thread_radius_m": radius,
        "thread_anchors": [anchor_of[nm] for nm in names],
        "thread_tangents": [tangents[order[k]].tolist() for k in range(2)],
        "approach_height_m": heights[0],
        "loop_radius_m": heights[1],
        "loop_direction": int(rng.choice([-1, 1])),
        "left_arm": arms[0].name,
        "right_arm": arms[1].name,
    }
    return world, params


def _thread_reachable(arms: list[Arm], pts, tangents, height: float, radius: float) -> bool:
    """Whether both arms reach their grasp poses and the poses above them, the left arm its
    lifted pose, and the right arm four points of the loop about the lifted left jaw."""
    left, right = arms[0], arms[1]
    poses = [grip_pose(a, q, t) for a, q, t in zip(arms, pts, tangents, strict=True)]
    if not all(reachable(a, T) and reachable(a, above(a, T, height)) for a, T in zip(arms, poses, strict=True)):
        return False
    lift = poses[0].copy()
    lift[2, 3] += THREAD_LIFT_M
    if not reachable(left, lift):
        return False
    c = pts[0] + np.array([0.0, 0.0, THREAD_LIFT_M])
    u = left.geom.rcm - c
    u /= np.linalg.norm(u)
    c = c + LOOP_ABOVE_GRIP_M * u
    e1 = np.cross(u, [1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.cross(u, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return all(
        reachable(right, with_grip_at(right, poses[1], c + radius * (math.cos(a) * e1 + math.sin(a) * e2)))
        for a in (0.0, math.pi / 2, math.pi, 1.5 * math.pi)
    )


def _thread_grip(arm: Arm, name: str, tangent: np.ndarray) -> Callable[[World], np.ndarray]:
    """The arm's grasp pose on handle ``name`` now, the jaws across the thread's tangent."""
    return lambda world: grip_pose(arm, world.bodies[name].pose[:3, 3], tangent)


class SutureExpert:
    """Both arms approach, descend and close on their grasp points together; the left jaw then
    lifts the thread and holds; the right tip circles the left jaw's shaft axis (waypoints on a
    circle about the axis near its tip) a little more than one full turn, then holds."""

    def __init__(self, episode: Episode, demo: DemoConfig):
        self.episode, self.demo, self.speeds = episode, demo, episode.speeds
        world = episode.world
        P = episode.params
        self.left, self.right = world.arm(P["left_arm"]), world.arm(P["right_arm"])
        h = P["approach_height_m"]
        self.fsm: dict[str, GraspFSM] = {}
        for arm, name, tangent in zip(
            (self.left, self.right), ("thread_left", "thread_right"), P["thread_tangents"], strict=True
        ):
            self.fsm[arm.name] = GraspFSM(
                arm, name, _thread_grip(arm, name, np.array(tangent)), h, _jaw_open(arm, 45.0)
            )
        self.phase = "approach"
        self.hold: dict[str, np.ndarray] = {}
        self.circle: list[np.ndarray] = []

    def act(self, world: World) -> dict[str, np.ndarray]:
        goals: dict[str, tuple[np.ndarray, float]] = {}
        if self.phase in ("approach", "descend", "close"):
            for arm in (self.left, self.right):
                g = self.fsm[arm.name].advance(world)
                goals[arm.name] = g if g is not None else (self.hold.setdefault(arm.name, arm.ee()), 0.0)
            phases = [f.phase for f in self.fsm.values()]
            if all(p == "held" for p in phases):
                self.phase = "lift"
                lift = self.left.ee()
                lift[2, 3] += THREAD_LIFT_M
                self.hold["lift"] = lift
                self.hold[self.right.name] = self.right.ee()
            else:
                order = ("approach", "descend", "close")
                self.phase = min((p for p in phases if p != "held"), key=order.index)
        if self.phase == "lift":
            goals = {self.left.name: (self.hold["lift"], 0.0), self.right.name: (self.hold[self.right.name], 0.0)}
            if reached(self.left.ee(), float(self.left.q[6]), self.hold["lift"], 0.0):
                self.phase = "loop"
                self._plan_circle()
        if self.phase == "loop":
            while self.circle and reached(self.right.ee(), float(self.right.q[6]), self.circle[0], 0.0):
                self.circle.pop(0)
            if not self.circle:
                self.phase = "hold"
                self.hold[self.right.name] = self.right.ee()
            else:
                goals = {self.left.name: (self.hold["lift"], 0.0), self.right.name: (self.circle[0], 0.0)}
        if self.phase == "hold":
            goals = {self.left.name: (self.hold["lift"], 0.0), self.right.name: (self.hold[self.right.name], 0.0)}
        out = {}
        for arm in (self.left, self.right):
            T_goal, jaw_goal = goals[arm.name]
            T_cmd, jaw_cmd = step_towards(arm.ee(), float(arm.q[6]), T_goal, jaw_goal, self.speeds)
            if self.phase != "hold":
                T_cmd = _noisy(self.episode, self.demo, T_cmd)
            out[arm.name] = command(arm.geom, arm.q, T_cmd, jaw_cmd)
        return out

    def _plan_circle(self) -> None:
        """Waypoints (^W T_E of the right jaw, its orientation kept) whose grip points lie on a
        circle about the left shaft axis, starting at the right grip point's bearing."""
        a, u = shaft_axis(self.left)
        c = a + LOOP_ABOVE_GRIP_M * u
        v = self.right.grip_point() - c
        e1 = v - np.dot(v, u) * u
        if np.linalg.norm(e1) < 1e-6:
            e1 = np.cross(u, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        R = self.episode.params["loop_radius_m"]
        sign = self.episode.params["loop_direction"]
        T0 = self.right.ee()
        total = 2 * math.pi + LOOP_EXTRA_RAD
        angles = [sign * total * k / LOOP_WAYPOINTS for k in range(LOOP_WAYPOINTS + 1)]
        self.circle = [with_grip_at(self.right, T0, c + R * (math.cos(t) * e1 + math.sin(t) * e2)) for t in angles]


class SutureMonitor:
    """*grasp*: both jaws hold the thread at once; *loop*: the right grip point winds ≥ 2π
    about the left jaw's shaft axis within :data:`LOOP_RADIUS_M` while the right jaw holds the
    thread. Success: both."""

    def __init__(self, episode: Episode, demo: DemoConfig):
        P = episode.params
        self.left, self.right = P["left_arm"], P["right_arm"]
        self.winding = Winding(LOOP_RADIUS_M)
        self.success = False
        self.subtasks = {"grasp": False, "loop": False}

    def update(self, world: World) -> None:
        left, right = world.arm(self.left), world.arm(self.right)
        held_l = left.holding is not None and left.holding.startswith("thread")
        held_r = right.holding is not None and right.holding.startswith("thread")
        self.subtasks["grasp"] |= held_l and held_r
        a, u = shaft_axis(left)
        self.winding.add(right.grip_point(), a, u, counts=held_r)
        self.subtasks["loop"] |= abs(self.winding.angle) >= 2 * math.pi
        self.success = self.subtasks["grasp"] and self.subtasks["loop"]


register_task(
    Task(
        "suture_grasp_loop",
        "grasp the suture with both arms and loop it once around the left arm",
        2,
        _thread_setup,
        SutureExpert,
        SutureMonitor,
        ("approach", "descend", "close", "lift", "loop", "hold"),
    )
)


# --------------------------------------------------------------------------------------------
# retract_and_cut


def gaussian_falloff(points: np.ndarray, centre: np.ndarray, sigma: float = SIGMA_M) -> np.ndarray:
    """(N,) weights of a Gaussian falloff about ``centre``, truncated at :data:`FALLOFF_SIGMAS`
    σ and rescaled so that the weight is exactly 1 at the centre and exactly 0 from there on."""
    r2 = np.sum((np.asarray(points, np.float64) - centre) ** 2, axis=-1)
    floor = math.exp(-0.5 * FALLOFF_SIGMAS**2)
    return np.maximum(np.exp(-0.5 * r2 / sigma**2) - floor, 0.0) / (1.0 - floor)


def _interface_vertices(gb, liver, rng: np.random.Generator) -> np.ndarray:
    """Gallbladder vertices at its interface with the liver, the most likely first: of the
    neck half's vertices that do not face down, the ten nearest the liver's surface in random
    order, then the next ones by distance."""
    part = gb.parts[0]
    R = gb.object2world[:3, :3]
    v_w = part.vertices @ R.T + gb.object2world[:3, 3]
    n_w = part.normals @ R.T
    x = part.vertices[:, 0]
    cand = np.flatnonzero((x < 0.3 * x.min()) & (n_w[:, 2] > -0.2))
    if len(cand) == 0:
        cand = np.arange(len(x))
    if liver is None:
        d = v_w[cand, 2]
    else:
        lv = np.concatenate([p.vertices for p in liver.parts]) @ liver.object2world[:3, :3].T
        lv = (lv + liver.object2world[:3, 3])[:: max(1, len(lv) // MAX_LIVER_POINTS)]
        d = np.array([float(np.min(np.sum((lv - p) ** 2, axis=1))) for p in v_w[cand]])
    ranked = cand[np.argsort(d, kind="stable")[: 5 * MAX_PLACE_TRIES]]
    return np.concatenate([rng.permutation(ranked[:10]), ranked[10:]])


def _fundus_vertices(gb, sample, rng: np.random.Generator) -> np.ndarray:
    """Fundus vertices (the wide end's part), the preferred first, each group in random
    order: facing up and seen inside the left image; facing up; the rest."""
    part = gb.parts[0]
    R = gb.object2world[:3, :3]
    v_w = part.vertices @ R.T + gb.object2world[:3, 3]
    n_w = part.normals @ R.T
    x = part.vertices[:, 0]
    up = (x > 0.4 * x.max()) & (n_w[:, 2] > 0.5)
    C_inv = se3_inv(sample.cam2world_left)
    pc = v_w @ C_inv[:3, :3].T + C_inv[:3, 3]
    uvw = pc @ sample.K_left.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    seen = (pc[:, 2] > 0) & (u > 0.1 * sample.width) & (u < 0.9 * sample.width)
    seen &= (v > 0.1 * sample.height) & (v < 0.9 * sample.height)
    fundus = x > 0.4 * x.max()
    groups = (up & seen, up & ~seen, fundus & ~up)
    return np.concatenate([rng.permutation(np.flatnonzero(g)) for g in groups])


def _gb_setup(sample, demo, region, arms, rng):
    gbs = [
        i for i in sample.instances if i.class_name == "gallbladder" or (i.parts and i.parts[0].name == "gallbladder")
    ]
    if not gbs:
        raise RecipeError("scene.assets", None, 'retract_and_cut needs a gallbladder asset (kind = "gallbladder")')
    gb = gbs[0]
    livers = [i for i in sample.instances if i.class_name == "liver"]
    part = gb.parts[0]
    T = gb.object2world.copy()
    left, right = arms[0], arms[1]
    left_dir = -sample.cam2world_left[:3, 0]
    height = demo.approach_height_m.sample(rng)
    pull = demo.retract_m + float(rng.uniform(*RETRACT_EXTRA_M))
    x_l, x_r = left.ee()[:3, 0], right.ee()[:3, 0]
    g_obj = c_obj = None
    for k in _fundus_vertices(gb, sample, rng)[: 5 * MAX_PLACE_TRIES]:
        g = part.vertices[k]
        G = grip_pose(left, T[:3, :3] @ g + T[:3, 3], x_l)
        R = G.copy()
        R[:3, 3] += pull * left_dir + np.array([0.0, 0.0, RETRACT_LIFT_M])
        if all(reachable(left, X) for X in (G, above(left, G, height), R)):
            g_obj = g.copy()
            break
    for k in _interface_vertices(gb, livers[0] if livers else None, rng):
        c = part.vertices[k]
        C = grip_pose(right, T[:3, :3] @ c + T[:3, 3], x_r)
        if reachable(right, C) and reachable(right, above(right, C, height)):
            c_obj = c.copy()
            break
    reach = g_obj is not None and c_obj is not None
    if g_obj is None:
        g_obj = part.vertices[_fundus_vertices(gb, sample, rng)[0]].copy()
    if c_obj is None:
        c_obj = part.vertices[_interface_vertices(gb, livers[0] if livers else None, rng)[0]].copy()
    fundus = handle("fundus", gb.instance_id, T[:3, :3] @ g_obj + T[:3, 3])
    faces = part.faces.copy()

    def displacement(body: Body) -> np.ndarray:
        """The fundus handle's displacement in the gallbladder's object frame."""
        return body.pose[:3, :3].T @ (fundus.pose[:3, 3] - fundus.rest[:3, 3])

    def deform(body: Body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = part.vertices + gaussian_falloff(part.vertices, g_obj)[:, None] * displacement(body)
        return v, welded_normals(v, faces), faces

    body = Body("gallbladder", gb.instance_id, 0, T.copy(), lambda pose, q: math.inf, T.copy(), deform=deform)

    world = World(arms, [fundus, body], demo.grasp_tolerance_m)
    params = {
        "object_m": fundus.rest[:3, 3].tolist(),
        "interface_m": (T[:3, :3] @ c_obj + T[:3, 3]).tolist(),
        "fundus_obj_m": g_obj.tolist(),
        "interface_obj_m": c_obj.tolist(),
        "sigma_m": SIGMA_M,
        "retract_dir": left_dir.tolist(),
        "retract_to_m": pull,
        "reachable": reach,  # False: no fundus or interface point within the arms' reach
        "approach_height_m": height,
        "left_arm": arms[0].name,
        "right_arm": arms[1].name,
    }
    return world, params


def cut_target(world: World, params: dict) -> np.ndarray:
    """The interface target now (world): the interface point moved by the gallbladder's
    deformation."""
    b, f = world.bodies["gallbladder"], world.bodies["fundus"]
    c, g = np.array(params["interface_obj_m"]), np.array(params["fundus_obj_m"])
    d = b.pose[:3, :3].T @ (f.pose[:3, 3] - f.rest[:3, 3])
    return b.pose[:3, :3] @ (c + float(gaussian_falloff(c[None], g)[0]) * d) + b.pose[:3, 3]


class RetractExpert:
    """The left forceps approach, descend and close on the fundus point, then pull it towards
    image left (and a little up) and hold; meanwhile the right scissors wait above the
    interface target with the jaws open; once the retraction is done they descend onto the
    target and close."""

    def __init__(self, episode: Episode, demo: DemoConfig):
        self.episode, self.demo, self.speeds = episode, demo, episode.speeds
        world = episode.world
        P = episode.params
        self.left, self.right = world.arm(P["left_arm"]), world.arm(P["right_arm"])
        self.h = P["approach_height_m"]
        self.dir = np.array(P["retract_dir"])
        self.pull = P["retract_to_m"]
        x_l = self.left.ee()[:3, 0]
        self.grasp = GraspFSM(
            self.left,
            "fundus",
            lambda w: grip_pose(self.left, w.bodies["fundus"].pose[:3, 3], x_l),
            self.h,
            _jaw_open(self.left, 45.0),
        )
        self.x_r = self.right.ee()[:3, 0]
        self.cut_open = _jaw_open(self.right, CUT_OPEN_TARGET_DEG)
        self.phase = "approach"
        self.retract_T: np.ndarray | None = None
        self.cut_phase = "wait"

    def _cut_pose(self, world: World) -> np.ndarray:
        return grip_pose(self.right, cut_target(world, self.episode.params), self.x_r)

    def act(self, world: World) -> dict[str, np.ndarray]:
        goals: dict[str, tuple[np.ndarray, float]] = {}
        if self.retract_T is None:
            g = self.grasp.advance(world)
            if g is None:
                T = self.left.ee()
                T[:3, 3] += self.pull * self.dir + np.array([0.0, 0.0, RETRACT_LIFT_M])
                self.retract_T = T
                self.phase = "retract"
            else:
                goals[self.left.name] = g
                self.phase = self.grasp.phase
        if self.retract_T is not None:
            goals[self.left.name] = (self.retract_T, 0.0)
            if self.phase == "retract" and reached(self.left.ee(), float(self.left.q[6]), self.retract_T, 0.0):
                self.phase = "cut_descend"
        arm = self.right
        if self.phase == "cut_descend":
            goal = (self._cut_pose(world), self.cut_open)
            if reached(arm.ee(), float(arm.q[6]), *goal):
                self.phase = "cut"
        if self.phase in ("cut", "done"):
            goal = (self._cut_pose(world), 0.0)
            if reached(arm.ee(), float(arm.q[6]), *goal):
                self.phase = "done"
        if self.phase not in ("cut_descend", "cut", "done"):
            goal = (above(arm, self._cut_pose(world), self.h), self.cut_open)
        goals[arm.name] = goal
        out = {}
        for a in (self.left, self.right):
            T_cmd, jaw_cmd = step_towards(a.ee(), float(a.q[6]), *goals[a.name], self.speeds)
            if self.phase != "done":
                T_cmd = _noisy(self.episode, self.demo, T_cmd)
            out[a.name] = command(a.geom, a.q, T_cmd, jaw_cmd)
        return out


class RetractMonitor:
    """*grasp*: the left jaw holds the fundus point and it lies ≥ ``retract_m`` from its rest
    position towards camera −x; *dissection*: the right grip point within :data:`CUT_REACH_M`
    of the interface target with the jaw ≥ :data:`CUT_OPEN_DEG` open, then, without leaving,
    closed to ≤ :data:`CUT_CLOSED_DEG`. Success: both."""

    def __init__(self, episode: Episode, demo: DemoConfig):
        P = episode.params
        self.left, self.right = P["left_arm"], P["right_arm"]
        self.params = P
        self.dir = np.array(P["retract_dir"])
        self.need = demo.retract_m
        self.opened = False
        self.retracted_m = 0.0
        self.success = False
        self.subtasks = {"grasp": False, "dissection": False}

    def update(self, world: World) -> None:
        fundus = world.bodies["fundus"]
        if world.arm(self.left).holding == "fundus":
            self.retracted_m = float(np.dot(fundus.pose[:3, 3] - fundus.rest[:3, 3], self.dir))
            self.subtasks["grasp"] |= self.retracted_m >= self.need
        right = world.arm(self.right)
        near = float(np.linalg.norm(right.grip_point() - cut_target(world, self.params))) <= CUT_REACH_M
        if not near:
            self.opened = False
        elif right.jaw_deg >= CUT_OPEN_DEG:
            self.opened = True
        elif self.opened and right.jaw_deg <= CUT_CLOSED_DEG:
            self.subtasks["dissection"] = True
        self.success = self.subtasks["grasp"] and self.subtasks["dissection"]


register_task(
    Task(
        "retract_and_cut",
        "grasp the gallbladder, retract it to the left and cut at the interface",
        2,
        _gb_setup,
        RetractExpert,
        RetractMonitor,
        ("approach", "descend", "close", "retract", "cut_descend", "cut", "done"),
    )
)
