"""toy_world.py: a LIBERO-shaped tabletop in numpy, the embedded default behind `python train.py --tiny`.

A 2-D table with named, coloured objects and one gripper (two for the bimanual task), rendered to a
small RGB image in robosuite's upside-down convention. Four target suites vary what LIBERO's suites
vary; six auxiliary tasks differ from them the way GR00T differs from LIBERO (a side camera, a second
arm with 14-D actions). A scripted expert solves every task; each task has 50 fixed initial states; an
environment offers the part of LIBERO's `OffScreenRenderEnv` that a rollout loop uses.

Read top to bottom:
  1. constants: scale of the world, the expert's controller, episode limits
  2. the catalogue of object kinds (shape, colour, size)
  3. tasks: a subtask is "object i onto object j"; layout samplers; the four suites and the aux tasks
  4. the world: state vector, the rules of one step, success
  5. rendering: sprites pasted onto a precomputed background, front and side views
  6. the environment, the benchmark object (LIBERO's API) and the scripted expert

What it leaves out: physics (closing within GRASP_RADIUS of an object snaps it into the gripper;
opening drops it where it is), height and orientation (dz and the three rotation deltas are part of
every action and are ignored), collisions, arm joints (joint states are zeros).

Why it is easy on purpose: a tiny VLA (64 px image + instruction, no proprioception) trained for minutes
on a CPU must reach a useful success rate. Objects are large, saturated and well apart; the gripper
looks different open, closed and holding (a held object is drawn small, inside closed fingers); the
expert is a proportional controller whose dx, dy saturate at +-1 far away; success tolerances and the
grasp radius are several pixels wide; demos are recorded DART-style (noise on the moves and now and then a
flipped gripper command executed, the clean action recorded), so they also show how to recover from a drift,
a grasp closed too early and a drop.

Why the instruction is necessary: spatial tasks come in pairs that share one layout distribution with two
identical bowls ("the left bowl" / "the right bowl"); an object task names one of three objects; all ten
goal tasks share one fixed layout. Success also fails when the other bowl or a distractor lies on the
destination (a departure from LIBERO's predicates), so moving every candidate does not pay.

References: LIBERO's `libero/libero/benchmark` and `envs` (benchmark API, OffScreenRenderEnv, observation
keys, action meaning and scale, 50 initial states), docs/design.md "The toy world", the paper's table "Context Task
Details" (GR00T task names the auxiliary tasks are named after).

Coordinates: table units, x to the right, y away from the camera (up in the upright image), both in
[0, 1]. Shape legend: H W image size, N objects, S state length, A action width (7 or 14).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

# ----------------------------------------------------------------------------------------------------
# 1. Constants

TOY_IMAGE_SIZE = 64  # default render size; the tiny model consumes 64 px images
TOY_SUITES = ("toy_spatial", "toy_object", "toy_goal", "toy_long")
TOY_AUX = "toy_aux"  # the auxiliary tasks as one pseudo-suite (make_toy_demos writes them to toy_aux/)
# Written next to the demos (VERSION) and checked before cached demos are reused; bumped whenever the demos
# would change. 2: DART demos, close radius 0.04 (see the expert's constants below). 3: DART on the gripper too.
# 4: 100 demos per task.
TOY_WORLD_VERSION = 4
# Demos per task: twice LIBERO's 50, since with 50 the tiny policy learnt the layouts by heart (docs/tiny_run.md,
# "Finding"). One seeded stream per task makes them, so a task's first 50 are the demos a make of 50 writes.
TOY_DEMOS_PER_TASK = 100
N_INIT_STATES = 50  # LIBERO ships 50 initial states per task (libero/libero/init_files)
ACTION_DIM = 7  # [dx, dy, dz, dax, day, daz, grip] per arm, LIBERO's OSC_POSE delta layout (robosuite)
GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0  # LIBERO's gripper convention on disk and in env actions (OpenVLA robot_utils.py)
MAX_STEP = 0.04  # table units moved per step at |action| = 1 (the role of LIBERO's 0.05 m per step)
ARM_LIMITS = (0.02, 0.98)  # the gripper stays on the table
GRASP_RADIUS = 0.06  # closing within this distance of an object's centre grasps it (about 4 px at 64 px)
PLACE_TOLERANCE = 0.8  # "on / in" = within this fraction of the destination's radius (several px)
TABLE_AREA = ((0.14, 0.86), (0.26, 0.86))  # object centres: clear of the 0.9 centre crop and of HOME
HOME = ((0.5, 0.1),)  # the gripper's start (one arm); jittered by HOME_JITTER in initial states
HOME_BIMANUAL = ((0.3, 0.1), (0.7, 0.1))
HOME_JITTER = 0.02
# The scripted expert: a proportional controller, a = clip(EXPERT_GAIN * (target - gripper) / MAX_STEP),
# so |dx|, |dy| saturate at 1 farther than MAX_STEP / EXPERT_GAIN and shrink geometrically near the target.
EXPERT_GAIN = 0.5
# It closes (and opens to place) within 0.04 of the target's centre (2.5 px at 64 px): inside GRASP_RADIUS and
# every place tolerance. Demos follow DART (Laskey et al. 2017, "DART: noise injection for robust imitation
# learning"): the recorded label is the expert's clean action, the executed one adds noise to dx, dy, so the
# demos visit the states a learner drifts into (past a target, beside it) and show the way back.
# A policy given the gripper's exact state instead of the frame solved four times as many toy_goal episodes
# with the 0.04 radius and DART as with a 0.02 radius and the noise recorded in the labels.
EXPERT_CLOSE_RADIUS = 0.04
DEMO_NOISE = 0.15  # std of the executed noise on dx, dy while recording demos
# ... and the chance, per step, that the executed gripper command is the opposite one: a grasp closed too early
# (an empty closed gripper) or an object dropped on the way. Without it the demos never show a closed empty
# gripper, and a policy that closed too early carried on as if it held the object.
DEMO_GRIP_FLIP = 0.05
# dz and the rotations are exactly 0, not noise: BOUNDS_Q99 stretches any noise, however small, over the
# whole [-1, 1] range, so noise there would make 5 of the 7 action tokens unpredictable; constant dims
# are mapped to 0 instead (OpenVLA action_tokenizer.py), a token the model learns at once.
# Episode limits: about twice the expert's longest episode over the 50 initial states (docs/design.md, "The toy
# world"); tests/test_data.py checks the expert within MAX_STEPS / 1.5.
MAX_STEPS = {"toy_spatial": 80, "toy_object": 80, "toy_goal": 70, "toy_long": 150, TOY_AUX: 80}


# ----------------------------------------------------------------------------------------------------
# 2. Object kinds: shape, colour (saturated, RGB), radius (half size, table units), movable


@dataclass(frozen=True)
class Kind:
    name: str
    shape: str  # "box" | "can" | "bowl" | "plate" | "basket" | "region" | "stove"
    colour: tuple
    radius: float
    movable: bool = True


KINDS = (
    Kind("black bowl", "bowl", (25, 25, 25), 0.075),
    Kind("plate", "plate", (245, 245, 245), 0.095),
    Kind("basket", "basket", (140, 80, 25), 0.105, movable=False),
    Kind("stove", "stove", (55, 55, 60), 0.1, movable=False),
    Kind("blue mat", "region", (60, 90, 210), 0.12, movable=False),
    Kind("green mat", "region", (50, 150, 70), 0.12, movable=False),
    # the object suite's pool: colour and shape both tell them apart
    Kind("red box", "box", (225, 30, 30), 0.065),
    Kind("blue can", "can", (30, 70, 235), 0.065),
    Kind("green box", "box", (30, 175, 40), 0.065),
    Kind("yellow can", "can", (245, 215, 20), 0.065),
    Kind("purple box", "box", (130, 40, 185), 0.065),
    Kind("orange can", "can", (250, 130, 10), 0.065),
    Kind("white box", "box", (250, 250, 250), 0.065),
    Kind("cyan can", "can", (20, 205, 215), 0.065),
    Kind("pink box", "box", (250, 120, 185), 0.065),
    Kind("black can", "can", (20, 20, 20), 0.065),
    # auxiliary scenes (kitchen-like, after GR00T's single_panda_gripper tasks)
    Kind("mug", "can", (235, 235, 235), 0.06),
    Kind("saucer", "plate", (120, 200, 240), 0.09),
    Kind("drawer handle", "box", (190, 190, 200), 0.055),
    Kind("open mark", "region", (230, 180, 60), 0.09, movable=False),
    Kind("cup", "can", (240, 60, 120), 0.06),
    Kind("cabinet", "region", (100, 60, 40), 0.1, movable=False),
    Kind("counter", "region", (170, 170, 150), 0.1, movable=False),
    Kind("potato", "can", (160, 110, 50), 0.06),
    Kind("microwave", "basket", (70, 70, 80), 0.1, movable=False),
    Kind("sink spout", "box", (160, 200, 220), 0.055),
    Kind("left mark", "region", (90, 200, 160), 0.09, movable=False),
    Kind("needle", "box", (220, 220, 230), 0.05),
    Kind("ring", "bowl", (230, 170, 20), 0.065),
    Kind("centre mark", "region", (200, 60, 60), 0.09, movable=False),
)
KIND_ID = {k.name: i for i, k in enumerate(KINDS)}
OBJECT_POOL = ("red box", "blue can", "green box", "yellow can", "purple box", "orange can", "white box",
               "cyan can", "pink box", "black can")


# ----------------------------------------------------------------------------------------------------
# 3. Tasks and layouts


@dataclass(frozen=True)
class ToyTask:
    """One task: LIBERO's Task fields (`name`, `language`, ...) plus what the toy world needs."""

    suite: str
    index: int
    name: str  # file-name form, as LIBERO's task.name (make_toy_demos writes <name>_demo.hdf5)
    language: str
    subtasks: tuple  # ((arm, object index, destination index), ...): "put object on/in destination"
    sample: Callable  # rng -> (positions (N, 2), kind ids (N,)): one random layout
    n_arms: int = 1
    view: str = "front"  # "front" | "side"
    # Departure from LIBERO's predicates: placements that must NOT hold at success (the other bowl on the
    # plate, a distractor in the basket), so moving every candidate cannot stand in for reading the text.
    forbidden: tuple = ()

    @property
    def action_dim(self) -> int:
        return ACTION_DIM * self.n_arms

    @property
    def problem_folder(self) -> str:
        return self.suite

    @property
    def bddl_file(self) -> str:  # no BDDL behind a toy task; the name keeps LIBERO's env_args shape
        return f"{self.name}.bddl"


def _kinds(*names) -> np.ndarray:  # (N,)
    return np.array([KIND_ID[n] for n in names])


def _radius(kind_id) -> float:
    return KINDS[int(kind_id)].radius


def _scatter(rng, kinds, margin=0.04, tries=100) -> np.ndarray:  # -> (N, 2)
    """Uniform centres in TABLE_AREA, no two objects closer than their radii plus `margin`
    (sequential placement; a layout that gets stuck starts over)."""
    (x0, x1), (y0, y1) = TABLE_AREA
    for _ in range(tries):
        pos = np.zeros((len(kinds), 2))
        for i, kind in enumerate(kinds):
            for _ in range(tries):
                p = rng.uniform((x0, y0), (x1, y1))
                if all(np.hypot(*(p - pos[j])) > _radius(kind) + _radius(kinds[j]) + margin for j in range(i)):
                    pos[i] = p
                    break
            else:
                break
        else:
            return pos
    raise RuntimeError(f"layout: no room for {[KINDS[k].name for k in kinds]} with margin {margin}")


def _apart(pos, kinds, margin=0.03) -> bool:
    return all(np.hypot(*(pos[i] - pos[j])) > _radius(kinds[i]) + _radius(kinds[j]) + margin
               for i in range(len(pos)) for j in range(i))


def _inside(pos) -> bool:
    (x0, x1), (y0, y1) = TABLE_AREA
    return bool(np.all((pos[:, 0] >= x0) & (pos[:, 0] <= x1) & (pos[:, 1] >= y0) & (pos[:, 1] <= y1)))


# Spatial families: a draw returns (positions, kinds, score) or None when the relation is unclear; the two
# black bowls are objects 0 and 1 and the first phrase of a family names the bowl with the lower score.
def _two_bowls(rng, family):
    kinds = _kinds("black bowl", "black bowl", "plate")
    pos = _scatter(rng, kinds, margin=0.05)
    dx, dy = np.abs(pos[0] - pos[1])
    dist = np.hypot(*(pos[:2] - pos[2]).T)  # (2,) bowl to plate
    if family == "x" and dx > 0.2 and dy < 0.5 * dx:
        return pos, kinds, pos[:2, 0]  # left / right
    if family == "y" and dy > 0.2 and dx < 0.5 * dy:
        return pos, kinds, pos[:2, 1]  # front (nearer the camera) / back
    if family == "plate" and dist.max() > 1.6 * dist.min():
        return pos, kinds, dist  # nearest / farthest
    return None


LANDMARK_OFFSET = 0.18  # "next to": bowl centre this far from the landmark's (a 2 px gap at 64 px)


def _bowls_by_landmarks(rng, family):
    """Bowl 0 next to (or on) landmark 3, bowl 1 next to (or on) landmark 4."""
    if family == "mat":
        kinds = _kinds("black bowl", "black bowl", "plate", "blue mat", "green mat")
        pos = np.zeros((5, 2))
        pos[2:] = _scatter(rng, kinds[2:], margin=0.06)
        pos[:2] = pos[3:]
        return pos, kinds, np.array([0.0, 1.0])
    kinds = _kinds("black bowl", "black bowl", "plate", "red box", "yellow can")
    pos = np.zeros((5, 2))
    pos[2:] = _scatter(rng, kinds[2:], margin=0.25)
    angle = rng.uniform(0, 2 * np.pi, 2)
    pos[:2] = pos[3:] + LANDMARK_OFFSET * np.stack([np.cos(angle), np.sin(angle)], 1)
    own = np.hypot(*(pos[:2] - pos[3:]).T)
    other = np.hypot(*(pos[:2] - pos[[4, 3]]).T)
    if _inside(pos[:2]) and _apart(pos, kinds) and other.min() > 1.6 * own.max():
        return pos, kinds, np.array([0.0, 1.0])
    return None


def _spatial_sampler(family: str, pick: int) -> Callable:
    """Both tasks of a family (pick 0 or 1) share one layout distribution: a policy that ignores the
    instruction cannot tell which bowl is meant (right half the time). The named bowl becomes object 0."""
    draw = _bowls_by_landmarks if family in ("landmark", "mat") else _two_bowls

    def sample(rng):
        while (out := draw(rng, family)) is None:
            pass
        pos, kinds, score = out
        if np.argsort(score)[pick] == 1:
            pos[[0, 1]] = pos[[1, 0]]
        return pos, kinds

    return sample


def _object_sampler(target: str) -> Callable:
    """Basket (0), the named object (1) and two distractors from the pool: 1 in 3 by chance."""
    others = [n for n in OBJECT_POOL if n != target]
    return lambda rng: _scene(rng, "basket", target, *rng.choice(others, size=2, replace=False))


def _scene(rng, *names):
    kinds = _kinds(*names)
    return _scatter(rng, kinds), kinds


GOAL_LAYOUT = {"black bowl": (0.5, 0.47), "plate": (0.74, 0.74), "red box": (0.22, 0.42),
               "yellow can": (0.78, 0.42), "stove": (0.26, 0.74)}  # one fixed scene, as in LIBERO-goal
GOAL_JITTER = 0.02  # LIBERO-goal's initial states differ by small placement noise only


def _goal_sample(rng):
    kinds = _kinds(*GOAL_LAYOUT)
    return np.array(list(GOAL_LAYOUT.values())) + rng.uniform(-GOAL_JITTER, GOAL_JITTER, (len(kinds), 2)), kinds


def _cabinet_sample(rng):
    """The cup starts on the cabinet ('from the cabinet')."""
    kinds = _kinds("counter", "cup", "cabinet")
    pos = np.zeros((3, 2))
    pos[[0, 2]] = _scatter(rng, kinds[[0, 2]], margin=0.1)
    pos[1] = pos[2]
    return pos, kinds


def _threading_sample(rng):
    """The ring (left arm's) on the left, the needle (right arm's) on the right, the mark between them."""
    kinds = _kinds("centre mark", "ring", "needle")
    pos = np.array([[rng.uniform(0.42, 0.58), rng.uniform(0.6, 0.8)],
                    [rng.uniform(0.14, 0.28), rng.uniform(0.3, 0.8)],
                    [rng.uniform(0.72, 0.86), rng.uniform(0.3, 0.8)]])
    return pos, kinds


SPATIAL_FAMILIES = (("x", ("the left bowl", "the right bowl")), ("y", ("the front bowl", "the back bowl")),
                    ("plate", ("the bowl nearest the plate", "the bowl farthest from the plate")),
                    ("landmark", ("the bowl next to the red box", "the bowl next to the yellow can")),
                    ("mat", ("the bowl on the blue mat", "the bowl on the green mat")))
GOAL_PAIRS = (("black bowl", "plate", "on"), ("black bowl", "stove", "on"), ("red box", "plate", "on"),
              ("red box", "stove", "on"), ("red box", "black bowl", "in"), ("yellow can", "plate", "on"),
              ("yellow can", "stove", "on"), ("yellow can", "black bowl", "in"), ("plate", "stove", "on"),
              ("yellow can", "red box", "on"))
LONG_TASKS = (  # (instruction, scene objects, (object, destination) pairs in the order the expert does them)
    ("put both the red box and the blue can in the basket", ("basket", "red box", "blue can", "green box"),
     ((1, 0), (2, 0))),
    ("put both the yellow can and the green box in the basket", ("basket", "yellow can", "green box", "purple box"),
     ((1, 0), (2, 0))),
    ("put the bowl on the plate and the red box in the basket", ("plate", "black bowl", "basket", "red box"),
     ((1, 0), (3, 2))),
    ("put the red box on the stove and the bowl on the plate", ("stove", "red box", "plate", "black bowl"),
     ((1, 0), (3, 2))),
    ("put both black bowls on the stove", ("stove", "black bowl", "black bowl", "plate"), ((1, 0), (2, 0))),
    ("put the blue can in the bowl and the red box on the plate", ("black bowl", "blue can", "plate", "red box"),
     ((1, 0), (3, 2))),
    ("put the green box on the plate and the can on the stove", ("plate", "green box", "stove", "yellow can"),
     ((1, 0), (3, 2))),
    ("put both the orange can and the white box on the plate", ("plate", "orange can", "white box", "cyan can"),
     ((1, 0), (2, 0))),
    ("put the purple box in the basket and the bowl on the stove", ("basket", "purple box", "stove", "black bowl"),
     ((1, 0), (3, 2))),
    ("put both the cyan can and the pink box in the bowl", ("black bowl", "cyan can", "pink box", "red box"),
     ((1, 0), (2, 0))),
)
# Auxiliary tasks, named after the paper's GR00T tasks: single-arm scenes seen from the side, the bimanual
# one from the front with 14-D actions (paper sec. "Auxiliary Tasks Selection"). Object 1 goes onto object 0.
AUX_SINGLE = (
    ("toy_single_serve_mug", "serve the mug on the saucer", ("saucer", "mug", "red box")),
    ("toy_single_open_drawer", "pull the drawer handle to the open mark", ("open mark", "drawer handle", "cup")),
    ("toy_single_cab_to_counter", "move the cup from the cabinet to the counter", None),
    ("toy_single_counter_to_microwave", "put the potato in the microwave", ("microwave", "potato", "mug")),
    ("toy_single_turn_spout", "turn the sink spout to the left mark", ("left mark", "sink spout", "potato")),
)


def _build_suites() -> dict:
    specs = {"toy_spatial": [], "toy_object": [], "toy_goal": [], "toy_long": []}
    for family, phrases in SPATIAL_FAMILIES:
        specs["toy_spatial"] += [(f"put {p} on the plate", ((0, 0, 2),), _spatial_sampler(family, pick), ((0, 1, 2),))
                                 for pick, p in enumerate(phrases)]
    specs["toy_object"] = [(f"put the {n} in the basket", ((0, 1, 0),), _object_sampler(n), ((0, 2, 0), (0, 3, 0)))
                           for n in OBJECT_POOL]
    g = {n: i for i, n in enumerate(GOAL_LAYOUT)}
    specs["toy_goal"] = [(f"put the {a} {rel} the {b}", ((0, g[a], g[b]),), _goal_sample, ())
                         for a, b, rel in GOAL_PAIRS]
    specs["toy_long"] = [(text, tuple((0, o, d) for o, d in pairs), lambda rng, n=names: _scene(rng, *n), ())
                         for text, names, pairs in LONG_TASKS]
    suites = {}
    for suite, tasks in specs.items():
        # LIBERO-10 file names carry a scene prefix (KITCHEN_SCENE3_turn_on_...); the long suite mimics it
        prefix = "TOY_SCENE{}_" if suite == "toy_long" else ""
        suites[suite] = tuple(ToyTask(suite, i, prefix.format(i + 1) + text.replace(" ", "_"), text, subs, sample,
                                      forbidden=forbidden)
                              for i, (text, subs, sample, forbidden) in enumerate(tasks))
    aux = [ToyTask(TOY_AUX, i, name, text, ((0, 1, 0),),
                   _cabinet_sample if names is None else (lambda rng, n=names: _scene(rng, *n)), view="side")
           for i, (name, text, names) in enumerate(AUX_SINGLE)]
    aux.append(ToyTask(TOY_AUX, len(aux), "toy_bimanual_threading", "thread the needle into the ring at the mark",
                       ((0, 1, 0), (1, 2, 0)), _threading_sample, n_arms=2))
    suites[TOY_AUX] = tuple(aux)
    return suites


SUITES = _build_suites()
AUX_SETTINGS = {  # the paper's auxiliary-task settings (table 1): indices into SUITES[TOY_AUX]
    "none": (),
    "1single+1bimanual": (0, 5),
    "3single": (0, 1, 2),
    "5single+1bimanual": (0, 1, 2, 3, 4, 5),
}


def aux_tasks(setting: str) -> list[str]:
    """Names of the auxiliary tasks of one of the paper's settings, e.g. '1single+1bimanual'."""
    if setting not in AUX_SETTINGS:
        raise ValueError(f"aux setting {setting!r}: expected one of {', '.join(AUX_SETTINGS)}")
    return [SUITES[TOY_AUX][i].name for i in AUX_SETTINGS[setting]]


def max_steps(suite: str) -> int:
    """Policy steps an episode of this suite may take."""
    if suite not in MAX_STEPS:
        raise ValueError(f"suite {suite!r}: expected one of {', '.join(MAX_STEPS)}")
    return MAX_STEPS[suite]


# ----------------------------------------------------------------------------------------------------
# 4. The world: state and rules (no pixels; the expert test runs here, without rendering)

LAYER = {"region": 0, "stove": 0, "plate": 1, "basket": 1, "bowl": 2, "box": 3, "can": 3}  # initial draw order


class ToyWorld:
    """One scene. State vector (S,) = per arm [x, y, closed, held object or -1], per object [x, y, kind id],
    then the draw order (N,): an object dropped last is drawn on top of what it lands on."""

    def __init__(self, task: ToyTask):
        self.task = task
        self.n_arms = task.n_arms

    def set_state(self, state) -> None:
        s = np.asarray(state, dtype=np.float64)
        n = (s.size - 4 * self.n_arms) / 4
        if s.ndim != 1 or n != int(n) or n < 1:
            raise ValueError(f"{self.task.name}: state of shape {s.shape}, expected (4 * n_arms + 4 * N,)")
        n, arms = int(n), s[:4 * self.n_arms].reshape(self.n_arms, 4)
        self.arm, self.closed, self.held = arms[:, :2].copy(), arms[:, 2] > 0.5, arms[:, 3].astype(int)
        objects = s[4 * self.n_arms:4 * self.n_arms + 3 * n].reshape(n, 3)
        self.pos, self.kinds = objects[:, :2].copy(), objects[:, 2].astype(int)
        self.order = [int(j) for j in s[-n:]]
        self.movable = np.array([KINDS[k].movable for k in self.kinds])
        self.tolerance = np.array([PLACE_TOLERANCE * KINDS[k].radius for k in self.kinds])  # as a destination

    def get_state(self) -> np.ndarray:  # (S,)
        arms = np.column_stack([self.arm, self.closed, self.held])
        return np.concatenate([arms.ravel(), np.column_stack([self.pos, self.kinds]).ravel(), self.order])

    def step(self, action) -> None:
        """Move each gripper by clip(dx, dy) * MAX_STEP; closing grasps, opening drops (dz, rotations ignored)."""
        action = np.asarray(action, dtype=np.float64)  # float32 and float64 actions land on the same state
        for k in range(self.n_arms):
            a = action[ACTION_DIM * k:ACTION_DIM * (k + 1)]
            self.arm[k] = np.clip(self.arm[k] + np.clip(a[:2], -1, 1) * MAX_STEP, *ARM_LIMITS)
            close = a[6] > 0  # robosuite: a positive gripper command closes
            if close and not self.closed[k]:
                self.held[k] = self._graspable(k)
            elif not close and self.held[k] >= 0:
                j, self.held[k] = self.held[k], -1
                self.order.remove(j)
                self.order.append(j)
            self.closed[k] = close
            if self.held[k] >= 0:
                self.pos[self.held[k]] = self.arm[k]

    def _graspable(self, k) -> int:
        d = np.hypot(*(self.pos - self.arm[k]).T)  # (N,)
        d[~self.movable] = np.inf
        d[[j for j in self.held if j >= 0]] = np.inf  # not out of the other arm's hand
        j = int(np.argmin(d))
        return j if d[j] <= GRASP_RADIUS else -1

    def satisfied(self, subtask) -> bool:
        _, obj, dest = subtask
        return obj not in self.held and np.hypot(*(self.pos[obj] - self.pos[dest])) <= self.tolerance[dest]

    def success(self) -> bool:
        return all(self.satisfied(s) for s in self.task.subtasks) and not any(
            self.satisfied(s) for s in self.task.forbidden)


def sample_state(task: ToyTask, rng) -> np.ndarray:  # -> (S,)
    """A fresh layout, gripper(s) open at home (jittered); none of the task's goals already holds."""
    homes = np.array(HOME if task.n_arms == 1 else HOME_BIMANUAL)
    world = ToyWorld(task)
    while True:
        pos, kinds = task.sample(rng)
        arms = np.column_stack([homes + rng.uniform(-HOME_JITTER, HOME_JITTER, homes.shape),
                                np.zeros(task.n_arms), -np.ones(task.n_arms)])
        order = np.argsort([LAYER[KINDS[k].shape] for k in kinds], kind="stable")
        world.set_state(np.concatenate([arms.ravel(), np.column_stack([pos, kinds]).ravel(), order]))
        if not any(world.satisfied(s) for s in task.subtasks):
            return world.get_state()


# ----------------------------------------------------------------------------------------------------
# 5. Rendering: sprites pasted onto a precomputed background, straight into robosuite's upside-down
#    orientation (sprites and background are stored rotated by 180 degrees): flipping each finished
#    frame instead would cost a strided copy about as long as the rest of the render.

TABLE_COLOUR = (200, 170, 125)
SIDE_WALL, SIDE_COUNTER = (150, 165, 185), (105, 105, 115)
# Cameras as affine maps from table (x, y) to upright image (row, col), in fractions of the image size.
# Side camera: table x runs down the image and y across it, foreshortened, a wall above the counter.
CAMERAS = {"front": (np.array([[0.0, -1.0], [1.0, 0.0]]), np.array([1.0, 0.0])),
           "side": (np.array([[0.55, 0.10], [0.0, 0.84]]), np.array([0.25, 0.08]))}
SIDE_SCALE = 0.8  # objects look smaller from the side camera (farther away)
STOVE_BURNER = (210, 50, 20)
# The gripper, in pixels at 64 px (scaled with the image): fingers FINGER px wide, their inner edges GAP px
# from the centre; a held object is drawn as a HELD_RADIUS disc of its colour between the fingers, so the
# three looks (open: white and wide; closed on nothing: black and shut; holding: black around a colour)
# tell the gripper's phase from the image alone.
FINGER, FINGER_LENGTH, HELD_RADIUS = 2, 4, 2
GAP = {"open": 5, "holding": 3, "closed": 1}
GRIPPER_LOOK = {"open": ((245, 245, 250), (20, 20, 20)), "holding": ((20, 20, 20), (245, 245, 250)),
                "closed": ((20, 20, 20), (245, 245, 250))}  # (fill, outline)


def _shape_sprite(kind: Kind, r: float):  # r radius in pixels -> (rgb (d, d, 3) uint8, mask (d, d) bool)
    h = int(np.ceil(r))
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1] + 0.0
    rho, box = np.hypot(yy, xx), np.maximum(abs(yy), abs(xx))
    colour = np.array(kind.colour, dtype=float)
    rgb = np.zeros(rho.shape + (3,))
    rgb[:] = colour
    if kind.shape in ("box", "region", "stove", "basket"):
        mask = box <= 0.88 * r
        edge = box > 0.88 * r - 1.2
        rgb[edge] = colour * 0.6
        if kind.shape == "basket":  # a rim around a lighter inside
            rgb[box <= 0.55 * r] = np.minimum(colour * 1.5 + 30, 255)
        if kind.shape == "stove":
            rgb[(rho > 0.3 * r) & (rho < 0.55 * r)] = STOVE_BURNER
    else:
        mask = rho <= r
        rgb[rho > r - 1.2] = colour * 0.6
        if kind.shape == "bowl":
            rgb[rho <= 0.55 * r] = colour * 0.5 + 70
        if kind.shape == "plate":
            rgb[(rho > 0.65 * r) & (rho <= r - 1.2)] = colour * 0.85
    return rgb.astype(np.uint8), mask


def _gripper_sprite(scale: float, look: str):
    """Top view of two fingers joined by a palm bar (away from the camera); the grasp point is the centre."""
    fw, length, gap = (max(1, round(v * scale)) for v in (FINGER, FINGER_LENGTH, GAP[look]))
    h = round(GAP["open"] * scale) + fw + 1
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1]
    fingers = (abs(xx) >= gap) & (abs(xx) < gap + fw) & (abs(yy) <= length)
    palm = (yy < -length) & (yy >= -length - fw) & (abs(xx) < gap + fw)
    body = fingers | palm
    outline = ~body & np.any([np.roll(body, s, axis) for s in (-1, 1) for axis in (0, 1)], axis=0)
    fill, line = GRIPPER_LOOK[look]
    rgb = np.zeros(body.shape + (3,), np.uint8)
    rgb[body], rgb[outline] = fill, line
    return rgb, body | outline


def _held_sprite(kind: Kind, scale: float):
    r = max(1, round(HELD_RADIUS * scale))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    rgb = np.zeros(yy.shape + (3,), np.uint8)
    rgb[:] = kind.colour
    return rgb, np.hypot(yy, xx) <= r + 0.3


def gripper_look(world: ToyWorld, k: int) -> str:
    return "holding" if world.held[k] >= 0 else ("closed" if world.closed[k] else "open")


class Renderer:
    """Sprites and background of one (view, size), built once. `render` returns a new frame UPSIDE DOWN
    (robosuite's convention); `upright(frame)` turns it the right way up."""

    def __init__(self, view: str, size: int):
        self.view, self.size = view, size
        self.camera = CAMERAS[view]
        scale = size * (SIDE_SCALE if view == "side" else 1.0)
        turn = lambda sprite: (sprite[0][::-1, ::-1].copy(), sprite[1][::-1, ::-1].copy())  # noqa: E731
        self.sprites = [turn(_shape_sprite(k, k.radius * scale)) for k in KINDS]
        self.held_sprites = [turn(_held_sprite(k, scale / 64)) for k in KINDS]
        self.grippers = {look: turn(_gripper_sprite(scale / 64, look)) for look in GAP}
        background = np.empty((size, size, 3), np.uint8)
        background[:] = TABLE_COLOUR
        if view == "side":  # pixels whose inverse projection lands on the table show the counter
            m, b = self.camera
            rows, cols = np.mgrid[0:size, 0:size] + 0.5
            xy = np.linalg.solve(m, np.stack([rows.ravel() / size - b[0], cols.ravel() / size - b[1]]))
            background[:] = SIDE_WALL
            background[np.all((xy >= 0) & (xy <= 1), axis=0).reshape(size, size)] = SIDE_COUNTER
        self.background = background[::-1, ::-1].copy()
        # eye-in-hand camera: the quarter of the image around the first gripper, shown twice as large
        self.half = size // 2
        self._zoom = self.half - 1 - (np.arange(size) * self.half // size)[::-1]

    def pixels(self, xy) -> np.ndarray:  # (..., 2) table -> (..., 2) integer (row, col) in the turned image
        m, b = self.camera
        upright = np.floor((np.asarray(xy) @ m.T + b) * self.size).astype(int)
        return self.size - 1 - upright

    def render(self, world: ToyWorld) -> np.ndarray:  # -> (H, W, 3) uint8, upside down
        img = self.background.copy()
        centres = self.pixels(world.pos)  # (N, 2)
        for j in world.order:
            if j not in world.held:
                self._paste(img, self.sprites[world.kinds[j]], centres[j])
        for k, at in enumerate(self.pixels(world.arm)):
            look = gripper_look(world, k)
            if look == "holding":
                self._paste(img, self.held_sprites[world.kinds[world.held[k]]], at)
            self._paste(img, self.grippers[look], at)
        return img

    def eye_in_hand(self, img: np.ndarray, world: ToyWorld) -> np.ndarray:  # (H, W, 3) -> (H, W, 3), both turned
        """The role of robot0_eye_in_hand_image (a zoom of the same frame, not a real wrist camera)."""
        r, c = np.clip(self.pixels(world.arm[0]) - self.half // 2, 0, self.size - self.half)
        crop = img[r:r + self.half, c:c + self.half]  # (H/2, W/2, 3)
        return crop.take(self._zoom, axis=0).take(self._zoom, axis=1)

    @staticmethod
    def upright(frame: np.ndarray) -> np.ndarray:
        return frame[::-1, ::-1]

    @staticmethod
    def _paste(img, sprite, centre) -> None:
        rgb, mask = sprite
        d = mask.shape[0]
        r0, c0 = centre[0] - d // 2, centre[1] - d // 2
        r1, c1 = max(r0, 0), max(c0, 0)
        r2, c2 = min(r0 + d, img.shape[0]), min(c0 + d, img.shape[1])
        if r1 < r2 and c1 < c2:
            m = mask[r1 - r0:r2 - r0, c1 - c0:c2 - c0]
            np.copyto(img[r1:r2, c1:c2], rgb[r1 - r0:r2 - r0, c1 - c0:c2 - c0], where=m[..., None])


# What the tiny tower is pre-trained to see (toy_curriculum.py, "Stage 0"): for each patch of the model's input,
# which things have their centre in it, and where they are in *table* units. An absolute position makes a patch
# feature say "the red box is at (0.31, 0.62)", which one attention head of the decoder can copy as it is.
LOOKS = tuple(GAP)  # the gripper's three looks as class indices: open 0, holding 1, closed 2


def patch_targets(world: ToyWorld, frame: int, grid: int, box=(0.0, 0.0, 1.0, 1.0)):
    """Per-patch targets of one front-camera scene: the model sees the part `box` (y1, x1, y2, x2, fractions as
    TF's crop_and_resize takes them: data.crop_boxes) of a `frame` px render, resampled to `frame` px and cut
    into grid x grid patches (data.preprocess_images at evaluation).
    -> present (P, 1 + K) float32: slot 0 a gripper, slot 1 + k an object of kind k, centred in patch p;
       xy (P, 1 + K, 2) float32: its table position (0 where absent; one of two alike in one patch);
       look (P,) int64: the gripper's look in the patch of its centre, -100 (ignored) elsewhere.
    A held object is drawn small between the fingers: it shows as the gripper's look, not as its kind."""
    if world.task.view != "front":
        raise ValueError(f"{world.task.name}: patch targets exist for the front camera only, not {world.task.view!r}")
    m, b = CAMERAS["front"]
    start = np.array(box[:2]) * (frame - 1)  # (row, col): the input index output pixel 0 samples
    span = (np.array(box[2:]) - np.array(box[:2])) * (frame - 1)  # input indices from first to last output pixel
    things = [(0, xy, LOOKS.index(gripper_look(world, k))) for k, xy in enumerate(world.arm)]
    things += [(1 + int(kind), xy, -100) for j, (xy, kind) in enumerate(zip(world.pos, world.kinds))
               if j not in world.held]
    present = np.zeros((grid * grid, 1 + len(KINDS)), np.float32)
    xy_out = np.zeros(present.shape + (2,), np.float32)
    look = np.full(grid * grid, -100, np.int64)
    for slot, xy, how in things:
        pixel = np.floor((xy @ m.T + b) * frame)  # the upright pixel its sprite is pasted on (Renderer.pixels)
        out = (pixel - start) / span * (frame - 1)  # where crop_and_resize puts it in the model's frame
        row, col = np.clip(np.floor((out + 0.5) * grid / frame), 0, grid - 1).astype(int)
        present[row * grid + col, slot] = 1
        xy_out[row * grid + col, slot] = xy
        if slot == 0:
            look[row * grid + col] = how
    return present, xy_out, look


# ----------------------------------------------------------------------------------------------------
# 6. Environment (LIBERO's OffScreenRenderEnv subset), benchmark (LIBERO's API), scripted expert

EEF_HEIGHT = 0.1  # robot0_eef_pos z: constant, the world is flat
EEF_QUAT = (0.0, 0.0, 0.0, 1.0)  # robosuite's xyzw identity: the gripper never turns
FINGER_QPOS = {"open": (0.04, -0.04), "holding": (0.02, -0.02), "closed": (0.0, 0.0)}  # Panda fingers (m)


class ToyEnv:
    """`seed`, `reset`, `set_init_state`, `step -> (obs, reward, done, info)` with done = success, `close`.
    Images in obs are upside down, as robosuite renders them."""

    def __init__(self, task: ToyTask, image_size: int = TOY_IMAGE_SIZE):
        self.task, self.language = task, task.language
        self.world = ToyWorld(task)
        self.renderer = Renderer(task.view, image_size)
        self._rng = np.random.default_rng(0)

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self) -> dict:
        """A new random layout (LIBERO resamples placements; set_init_state then overrides them)."""
        return self.set_init_state(sample_state(self.task, self._rng))

    def set_init_state(self, state) -> dict:
        self.world.set_state(state)
        return self._obs()

    def get_sim_state(self) -> np.ndarray:  # (S,), what the HDF5 `states` dataset stores
        return self.world.get_state()

    def check_success(self) -> bool:
        return self.world.success()

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.task.action_dim,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{self.task.name}: action of shape {a.shape}, expected ({self.task.action_dim},) finite")
        self.world.step(a)
        done = self.world.success()
        return self._obs(), float(done), done, {"success": done}

    def close(self) -> None:
        """Nothing to release (no simulator process, no GL context)."""

    def _obs(self) -> dict:
        w = self.world
        img = self.renderer.render(w)  # upside down, as robosuite renders
        obs = {"agentview_image": img, "robot0_eye_in_hand_image": self.renderer.eye_in_hand(img, w)}
        for k in range(w.n_arms):
            obs[f"robot{k}_eef_pos"] = np.array([*w.arm[k], EEF_HEIGHT])
            obs[f"robot{k}_eef_quat"] = np.array(EEF_QUAT)
            obs[f"robot{k}_gripper_qpos"] = np.array(FINGER_QPOS[gripper_look(w, k)])
            obs[f"robot{k}_joint_pos"] = np.zeros(7)  # no arm kinematics in the toy world
        return obs


def task_seed(task: ToyTask, purpose: str) -> int:
    """Stable seeds per task (initial states, demos): the same on every machine and Python version."""
    return zlib.crc32(f"{task.suite}/{task.name}/{purpose}".encode())


class ToyBenchmark:
    """LIBERO's benchmark object: `name`, `n_tasks`, `get_task(i)`, `get_task_names()`,
    `get_task_init_states(i)` (50 fixed states), plus `make_env(i, image_size)`."""

    def __init__(self, suite: str):
        if suite not in SUITES:
            raise ValueError(f"toy suite {suite!r}: expected one of {', '.join(SUITES)}")
        self.name, self.tasks = suite, SUITES[suite]
        self._init_states = {}

    @property
    def n_tasks(self) -> int:
        return len(self.tasks)

    def get_task(self, i: int) -> ToyTask:
        return self.tasks[i]

    def get_task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def get_task_init_states(self, i: int) -> np.ndarray:  # -> (50, S)
        if i not in self._init_states:
            rng = np.random.default_rng(task_seed(self.tasks[i], "init"))
            self._init_states[i] = np.stack([sample_state(self.tasks[i], rng) for _ in range(N_INIT_STATES)])
        return self._init_states[i].copy()

    def make_env(self, i: int, image_size: int = TOY_IMAGE_SIZE) -> ToyEnv:
        return ToyEnv(self.tasks[i], image_size)


def toy_benchmark(suite: str) -> ToyBenchmark:
    return ToyBenchmark(suite)


class ToyExpert:
    """Scripted expert: per arm, go to the next unfinished subtask's object, close, carry it to the
    destination, open. A proportional controller on dx, dy (saturating far away); dz and rotations 0;
    gripper exactly -1 / +1. It acts from the world state alone, so it recovers from any state (a dropped
    object, a gripper closed on nothing). `act` is the clean action; `perturb` adds the DART noise that
    recording demos executes: std `noise` on dx, dy and a flipped gripper command with chance `grip_flip`
    (both 0 by default: the expert the evaluation loop runs)."""

    def __init__(self, noise: float = 0.0, seed: int = 0, grip_flip: float = 0.0):
        self.noise, self.grip_flip = noise, grip_flip
        self._rng = np.random.default_rng(seed)

    def act(self, env) -> np.ndarray:  # env: ToyEnv or ToyWorld -> (A,) float32, LIBERO convention
        w = getattr(env, "world", env)
        action = np.zeros(ACTION_DIM * w.n_arms)
        for k in range(w.n_arms):
            target, grip, _ = self.plan(w, k)
            a = action[ACTION_DIM * k:ACTION_DIM * (k + 1)]
            a[:2] = EXPERT_GAIN * (target - w.arm[k]) / MAX_STEP
            a[6] = grip
        return np.clip(action, -1, 1).astype(np.float32)

    def perturb(self, action: np.ndarray) -> np.ndarray:  # (A,) -> (A,): every arm's dx, dy and gripper
        out = np.array(action, dtype=np.float64).reshape(-1, ACTION_DIM)  # (arms, 7)
        if self.noise:
            out[:, :2] += self.noise * self._rng.standard_normal((len(out), 2))
        if self.grip_flip:
            flip = self._rng.random(len(out)) < self.grip_flip  # (arms,)
            out[flip, 6] = -out[flip, 6]
        return np.clip(out.ravel(), -1, 1).astype(np.float32)

    @staticmethod
    def plan(w: ToyWorld, k: int):
        """-> (where arm k heads next (2,), its gripper command, the index of the object there or -1 for none):
        the next unfinished subtask's object, or the destination of the object it holds; -1 when the arm stays
        where it is (done, opening an empty closed gripper, or putting down what no subtask wants). The tiny
        run's plan tokens name that object's kind and where it is (toy_curriculum.py, "Plans")."""
        mine = [s for s in w.task.subtasks if s[0] == k]
        if w.held[k] >= 0:
            sub = next((s for s in mine if s[1] == w.held[k]), None)
            if sub is None:  # holding something no subtask wants: put it down here
                return w.arm[k], GRIP_OPEN, -1
            dest = w.pos[sub[2]]
            near = np.hypot(*(dest - w.arm[k])) <= EXPERT_CLOSE_RADIUS
            return dest, GRIP_OPEN if near else GRIP_CLOSE, sub[2]
        sub = next((s for s in mine if not w.satisfied(s)), None)
        if sub is None or w.closed[k]:  # done, or an empty closed gripper: open it first
            return w.arm[k], GRIP_OPEN, -1
        obj = w.pos[sub[1]]
        return obj, GRIP_CLOSE if np.hypot(*(obj - w.arm[k])) <= EXPERT_CLOSE_RADIUS else GRIP_OPEN, sub[1]


def run_expert(env_or_world, expert: ToyExpert, limit: int, obs: dict | None = None) -> dict:
    """Roll the expert out from the current state until success or `limit` steps. Given `obs` (an env
    and the observation of its current state), records the demo: obs before each action, the clean
    actions (the labels) and states; the perturbed action is the one executed (DART). Without `obs`, it
    is the fast path (a ToyWorld, no pixels) and only the outcome comes back."""
    world = getattr(env_or_world, "world", env_or_world)
    record = obs is not None
    frames, actions, states = [], [], []
    for t in range(limit):
        label = expert.act(world)
        executed = expert.perturb(label)
        if record:
            frames.append(obs)
            states.append(world.get_state())
            actions.append(label)
            obs, _, done, _ = env_or_world.step(executed)
        else:
            world.step(executed)
            done = world.success()
        if done:
            return {"success": True, "steps": t + 1, "obs": frames, "actions": actions, "states": states}
    return {"success": False, "steps": limit, "obs": frames, "actions": actions, "states": states}
