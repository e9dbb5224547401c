"""Aliased 2D toy manipulation tasks (a tiny AliasBench) with a gymnasium API.

What lives here
    * A top-down table simulated with pymunk 7: one agent disc (the "gripper") driven by a
      speed-limited controller toward the commanded target, one dynamic object, static walls,
      a fixed control rate (10 Hz) with physics substeps. Grasping is a pymunk ``PivotJoint``
      between agent and object, created when the gripper closes over the object and removed
      on release: the object is pulled under the gripper by the joint, never teleported.
    * A numpy rasteriser (no pygame, no OpenCV) that draws small square RGB uint8 frames.
    * Eight tasks in the paper's four families (AliasBench, Sec. 3 and Appendix tables):
        back-and-forth (latent factor: the current phase)
            MoveBlockOutAndBack   pad A -> pad B, release, pick up again, back to A
            CookAndReturn         plate -> skillet, leave it DWELL_STEPS steps, back to plate
        crossing-path (latent factor: the recent source)
            MoveBlockToOtherGrid     one of two identical grids -> the other one   (M = 2)
            MoveBlockToOppositeGrid  one of four grids in a 2x2 -> the diagonal one (M = 4)
        multi-goal (latent factor: a transient cue)
            PickFlashedBlock      three identical blocks, one flashes FLASH_STEPS frames (M = 3)
            InspectLabelAndPlace  a label shows LABEL_STEPS frames: left or right pad (M = 2)
        bimanual (latent factor: the handoff direction; two grippers, 6-value actions)
            HandOverPillBottle    outer pad -> centre pad (one hand), -> opposite pad (other hand)
            HandOverRoller        a long roller held by both hands at the centre line    (M = 2)
    * The cue lag (CUE_LAG_NOTE): ``make_env(task, cue_lag=L)`` puts a stationary stretch of
      L intent-free frames between the last frame that reveals the intent and the decision
      that needs it; L = 1 (the default) is the original tasks, bit for bit. On the bimanual
      tasks the stretch is the handoff wait.
    * Scripted experts (``expert_action``: each task's own ``expert_action`` method), the one
      expert-episode loop (``expert_steps``), the demo collector (``collect_demos``, ``Demos``),
      and a command line that draws a filmstrip of one expert episode.

Adding a task
    Write one subclass of ``AliasedTableEnv`` (or of a family's base: ``_BackAndForthEnv``,
    ``MoveBlockToOtherGridEnv``, ``_TransientCueEnv``, ``_HandoffEnv``) that declares
    ``task = TaskSpec(name, family, instruction, num_intents, phases, max_episode_steps,
    benchmark_cue_lag=..., holds=...)`` and implements the required hooks: ``_sample_layout``
    (places and start place), ``_is_success``, ``current_intent``, ``intent_destinations`` and
    ``_phase``. Defining the class registers it (``register_task``): its spec in ``TASKS``, the
    class in ``ENV_CLASSES``, its family in ``FAMILIES`` and the gymnasium id
    ``IntentVLAMini/<name>-v0``. The scripted expert is the class's ``expert_action``; the
    default one (reach, grasp, carry to ``next_destination``, release) fits a one-gripper
    pick-and-place, steered by ``expert_hold`` and ``expert_pauses``. ``AliasedTableEnv``'s
    docstring lists every hook with its default (the cue-lag hold, the aliasing count, drawing,
    the geometry, the chunk classifier).

What does not live here: models (intentvla_mini.py), training (train_toy.py), evaluation
(evaluation.py), the notebooks' helpers (notebooks/lesson_helpers.py).

Why the aliasing is real
    The places between which the object travels look identical, the expert carries the object
    along the straight line between their centres in both directions, and the object is held
    centred under the gripper, so a frame in mid-carry is (up to sub-pixel offsets) the same
    on the way out and on the way back, or coming from either source. The observation holds
    only the image and ``proprio = [x, y, gripper]``: no velocity, no step counter, no colour
    that changes with the phase, and one instruction string per task for every intent. The
    bimanual tasks are mirror-symmetric about the centre line instead: their two grippers look
    the same, and at the handoff both wait in mirror-image poses around the centred object, so
    those frames are the same (bit for bit) whichever side the object came from.

Coordinates and actions
    The table is the square [-1, 1]^2 (y up). An action is ``[target_x, target_y, grip]`` in
    [-1, 1]: the first two are a *target position* on the table (not a velocity); each control
    step the agent moves straight toward it by at most ``MAX_SPEED``. ``grip > 0`` closes the
    gripper, ``grip <= 0`` opens it. Out-of-range actions are clipped; NaN or infinite actions
    raise ``ValueError``. Targets are further kept ``AGENT_LIMIT`` inside the walls, so a held
    object never touches them.

    Bimanual tasks have two grippers, left (index 0) and right (index 1), each with that
    triple: the action is ``[left_x, left_y, left_grip, right_x, right_y, right_grip]`` and
    ``proprio = [left_x, left_y, left_gripper, right_x, right_y, right_gripper]`` (6 values
    each, ``ACTION_LAYOUT``). The left gripper's targets are kept at x <= 0 and the right
    one's at x >= 0: each works its own half of the table.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
import warnings
import zipfile
import zlib
from typing import Any, Iterator

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from run_utils import atomic_write, code_hash

# ----------------------------------------------------------------------------- constants
CONTROL_DT = 0.1  # seconds per control step (10 Hz, as gym-pusht)
PHYSICS_SUBSTEPS = 5  # pymunk steps per control step
MAX_SPEED = 0.07  # table units the agent may move per control step
AGENT_RADIUS = 0.12  # drawn ring radius of the gripper
AGENT_RING_WIDTH = 0.035  # the ring is hollow, so a held object shows through it
GRASP_RADIUS = AGENT_RADIUS  # a closed gripper holds an object whose centre is under its ring
BLOCK_HALF = 0.08  # half side of the square object
PLACE_HALF = 0.17  # half side of a pad / grid / plate / skillet
WALL_RADIUS = 0.03
AGENT_LIMIT = 1.0 - WALL_RADIUS - BLOCK_HALF - 0.03  # targets are clipped to +-AGENT_LIMIT
AT_TOL = 1e-3  # the expert counts as "at" a point closer than this
REST_TOL = PLACE_HALF  # a released object rests on a place if its centre lies on it (Chebyshev)
DWELL_STEPS = 8  # CookAndReturn: steps the item must rest on the skillet
CENTRE_RADIUS = 0.4 * MAX_SPEED  # OppositeGrid: 4-way alias here (carries hit the centre exactly)
# Multi-goal and bimanual tasks, closed-loop evaluation of a learned policy (``make_env(...,
# closed_loop_windows=True)``): a frame counts as aliased while the scene is within half a
# control step of the pose the expert waits in. The expert sits there exactly (its frames are
# the same for every intent, and its demos mark only those), but a learned policy drifts a
# little while it waits; any first step out of the pose moves MAX_SPEED, so a gripper nearer
# than half a step is nearer the pose than to any intent's first step.
WAIT_ALIAS_RADIUS = 0.5 * MAX_SPEED
DEFAULT_IMAGE_SIZE = 48
CUE_START = 1  # multi-goal tasks: the first frame of the transient cue (frame 0 shows none)
FLASH_STEPS = 2  # PickFlashedBlock: frames the marker shows (fewer than a stride of 4)
LABEL_STEPS = 3  # InspectLabelAndPlace: frames the label shows
# Bimanual handoff tasks (all relative to the line y = cy the three places lie on):
HANDOFF_HOME = (0.3, 0.4)  # the grippers' homes (+-x, cy + y): where both wait at the handoff
HANDOFF_REST = (0.3, -0.4)  # their start poses (+-x, cy + y): the receiver's pose in the first leg
BIMANUAL_GEOMETRY_DIM = 14  # both grippers' [x, y, closed], object xy, three place centres
SEATED_TOL = 1e-12  # the expert sets the bottle down only once it sits this exactly under the ring
ROLLER_HALF = (0.25, 0.06)  # half length and half width of the roller
ROLLER_HANDLE = 0.15  # the roller's two grasp points lie this far left and right of its centre
DEMO_FORMAT_VERSION = 4
# The expert leaves an object it released on the far place there for this many steps (the
# release counts) before it grasps it again. With a one-step release the policy had to emit a
# one-step "open" pulse between two "closed" stretches: flow-matching samples often skipped
# it and carried the block back without ever setting it down (seen in traces). A short pause
# also puts more than one open-gripper frame into the history that tells the legs apart.
EXPERT_PAUSE_STEPS = 3
GEOMETRY_DIM = 13  # length of AliasedTableEnv.geometry(), the geometry pretraining's target
ACTION_LAYOUT = {  # gripper count -> the meaning of the action values (and of the proprio)
    1: "[target_x, target_y, grip]",
    2: "[left_x, left_y, left_grip, right_x, right_y, right_grip]",
}
NAMESPACE = "IntentVLAMini"
PRESENTATION = ("draw_strip_cell", "draw_filmstrip", "main")  # left out of the code version

# Colours (RGB). Distinct for a reader: the gripper ring is green when open, purple when
# closed; places are blue; the object is red. None of them changes with the latent phase.
TABLE_RGB = np.array([236, 232, 220], np.float32)
WALL_RGB = np.array([80, 80, 80], np.float32)
PLACE_RGB = np.array([170, 200, 236], np.float32)
PLACE_EDGE_RGB = np.array([50, 90, 170], np.float32)
OBJECT_RGB = np.array([212, 38, 38], np.float32)
AGENT_OPEN_RGB = np.array([30, 170, 60], np.float32)
AGENT_CLOSED_RGB = np.array([120, 30, 170], np.float32)
CUE_RGB = np.array([250, 200, 20], np.float32)  # the transient cue (flash marker, label)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static description of one task, declared on its env class (``task = TaskSpec(...)``)."""

    name: str
    family: str  # "back_and_forth", "crossing_path", "multi_goal" or "bimanual" (FAMILIES)
    instruction: str  # the same for every intent of the task
    num_intents: int  # M: the most continuations one frame can alias
    phases: tuple[str, ...]  # names of info["phase"] values
    max_episode_steps: int  # 1.5 x the longest of 200 expert episodes (see STEP_LIMIT_NOTE)
    benchmark_cue_lag: int  # the cue lag AliasBench-mini measures this task at (see CUE_LAG_NOTE)
    holds: int  # stretches per expert episode that hide the cue (each lasts cue_lag steps)
    n_grippers: int = 1  # bimanual tasks: 2 (a left and a right gripper)
    geometry_dim: int = GEOMETRY_DIM  # length of the env's geometry() vector

    @property
    def action_dim(self) -> int:
        """Action values: [target_x, target_y, grip] per gripper (ACTION_LAYOUT)."""
        return 3 * self.n_grippers

    @property
    def proprio_dim(self) -> int:
        """Proprio values: [x, y, gripper] per gripper."""
        return 3 * self.n_grippers

    def step_limit(self, cue_lag: int = 1) -> int:
        """The step limit at ``cue_lag``: each of the ``holds`` stretches lengthens every
        expert episode by exactly cue_lag - 1 steps, so the limit grows by 1.5 x that (the
        same 1.5 x the longest expert episode as at cue lag 1)."""
        return self.max_episode_steps + math.ceil(1.5 * self.holds * (check_cue_lag(cue_lag) - 1))


TASKS: dict[str, TaskSpec] = {}  # env id -> spec, in the order the task classes are defined
ENV_CLASSES: dict[str, type] = {}  # bare task name -> its env class
FAMILIES: tuple[str, ...] = ()  # the families of the tasks in TASKS, sorted
STEP_LIMIT_NOTE = """The paper sets each step limit to twice the training horizon. Here an
uncommitted policy (one that, while carrying, re-draws its destination uniformly among the
plausible ones every 4 steps and otherwise acts like the expert) then still finished by
random walk in 13-58% of episodes; with 1.5 x the longest expert episode it finishes in 3-32%
(benchmarks/aliasing_ceiling.py: 9%, 3%, 32%, 10% of 200 held-out episodes per task, in
TASKS order), while the expert needs at most 2/3 of the limit. The multi-goal and bimanual
limits follow the same rule (1.5 x the longest of 200 expert episodes)."""


CUE_LAG_NOTE = """The cue lag L of a task is how many steps separate the last frame that
reveals the intent from the aliased decision that needs it: at that decision (step t) the L
frames t-L+1 .. t are the same for every intent (same pixels, same proprio), and frame t-L is
the newest one that tells them apart. A history window must reach back L steps (last-K needs
K >= L). The lag is realised by a stationary stretch of L frames, not by hiding anything: the
expert holds the carried object still at a staging point on the aliased line (back-and-forth,
crossing-path), waits at home after the flash (PickFlashedBlock) or holds the block at the
scanner after the label has gone (InspectLabelAndPlace), or waits at the handoff (bimanual:
both grippers at home around the bottle on the centre pad, or both holding the centred
roller), then goes on. Cue lag 1 (the default)
is no stretch at all: one previous frame resolves the decision, and the four original tasks
behave exactly as they did before the option existed."""


def check_cue_lag(cue_lag) -> int:
    """``cue_lag`` as an int (None -> 1, no hold), or a ``ValueError`` naming the value."""
    if cue_lag is None:
        return 1
    if isinstance(cue_lag, bool) or not isinstance(cue_lag, (int, np.integer)) or not 1 <= cue_lag <= 100:
        raise ValueError(f"cue_lag={cue_lag!r}; accepted: None or an int in [1, 100] (1 = no hold)")
    return int(cue_lag)


def resolve_task(task: str) -> str:
    """Return the full env id for ``task`` (a full id or a bare name such as ``CookAndReturn``)."""
    if task in TASKS:
        return task
    for env_id, spec in TASKS.items():
        if spec.name == task:
            return env_id
    raise ValueError(f"unknown task {task!r}; accepted: {sorted(TASKS)} (or their bare names)")


def register_task(cls) -> None:
    """Make the task class ``cls`` known: its spec (``cls.task``) in TASKS, the class in
    ENV_CLASSES, its family in FAMILIES and its env id in gymnasium's registry. Defining a
    subclass of AliasedTableEnv that declares its own ``task`` calls it: a task is added in
    one place, its class."""
    global FAMILIES
    spec = cls.__dict__.get("task")
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"{cls.__name__}.task = {spec!r}; accepted: a TaskSpec declared on the class")
    env_id = f"{NAMESPACE}/{spec.name}-v0"
    if env_id in TASKS:
        raise ValueError(f"{cls.__name__} declares task {spec.name!r}, which "
                         f"{ENV_CLASSES[spec.name].__name__} already declares; accepted: a name not in "
                         f"{[s.name for s in TASKS.values()]}")
    TASKS[env_id] = spec
    ENV_CLASSES[spec.name] = cls
    FAMILIES = tuple(sorted({s.family for s in TASKS.values()}))
    if env_id not in gym.registry:  # the module run as a script registers its classes first
        # No TimeLimit wrapper: the env truncates at TaskSpec.step_limit(cue_lag) itself.
        gym.register(id=env_id, entry_point=cls)


def unregister_task(task: str) -> None:
    """Undo ``register_task`` for ``task`` (a full id or bare name), so that a task class that
    lives for a while only (one a test defines) leaves TASKS, ENV_CLASSES, FAMILIES and
    gymnasium's registry as they were."""
    global FAMILIES
    env_id = resolve_task(task)
    cls = ENV_CLASSES.pop(TASKS.pop(env_id).name)
    FAMILIES = tuple(sorted({s.family for s in TASKS.values()}))
    if env_id in gym.registry and gym.registry[env_id].entry_point is cls:
        del gym.registry[env_id]


# ----------------------------------------------------------------------------- rasteriser
_GRID_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _pixel_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Table coordinates (x, y) of every pixel centre of a ``size`` x ``size`` image."""
    if size not in _GRID_CACHE:
        c = (np.arange(size, dtype=np.float32) + 0.5) * (2.0 / size) - 1.0
        _GRID_CACHE[size] = (c[None, :], -c[:, None])  # x grows right, y grows up
    return _GRID_CACHE[size]


def _bbox(size: int, cx: float, cy: float, half: float) -> tuple[slice, slice]:
    """Rows and columns of the pixels within ``half`` (plus a pixel) of (cx, cy)."""
    s = size / 2.0
    c0 = max(int(math.floor((cx - half + 1.0) * s)) - 1, 0)
    c1 = min(int(math.ceil((cx + half + 1.0) * s)) + 1, size)
    r0 = max(int(math.floor((1.0 - cy - half) * s)) - 1, 0)
    r1 = min(int(math.ceil((1.0 - cy + half) * s)) + 1, size)
    return slice(r0, max(r0, r1)), slice(c0, max(c0, c1))


def _paint(img: np.ndarray, rows: slice, cols: slice, alpha: np.ndarray, rgb: np.ndarray) -> None:
    """Alpha-blend ``rgb`` into ``img[rows, cols]`` with per-pixel coverage ``alpha``."""
    patch = img[rows, cols]
    patch += alpha[..., None] * (rgb - patch)


def _coverage(signed_inside: np.ndarray, size: int) -> np.ndarray:
    """Anti-aliased coverage from a signed distance (table units, > 0 inside)."""
    return np.clip(0.5 + signed_inside * (size / 2.0), 0.0, 1.0)


def draw_square(img: np.ndarray, cx: float, cy: float, half: float, rgb: np.ndarray) -> None:
    size = img.shape[0]
    rows, cols = _bbox(size, cx, cy, half)
    gx, gy = _pixel_grid(size)
    d = half - np.maximum(np.abs(gx[:, cols] - cx), np.abs(gy[rows, :] - cy))
    _paint(img, rows, cols, _coverage(d, size), rgb)


def draw_rect(img: np.ndarray, cx: float, cy: float, half_x: float, half_y: float,
              rgb: np.ndarray) -> None:
    size = img.shape[0]
    rows, cols = _bbox(size, cx, cy, max(half_x, half_y))
    gx, gy = _pixel_grid(size)
    d = np.minimum(half_x - np.abs(gx[:, cols] - cx), half_y - np.abs(gy[rows, :] - cy))
    _paint(img, rows, cols, _coverage(d, size), rgb)


def draw_ring(img: np.ndarray, cx: float, cy: float, r_out: float, width: float,
              rgb: np.ndarray) -> None:
    size = img.shape[0]
    rows, cols = _bbox(size, cx, cy, r_out)
    gx, gy = _pixel_grid(size)
    dist = np.sqrt((gx[:, cols] - cx) ** 2 + (gy[rows, :] - cy) ** 2)
    alpha = _coverage(r_out - dist, size) * _coverage(dist - (r_out - width), size)
    _paint(img, rows, cols, alpha, rgb)


def draw_place(img: np.ndarray, cx: float, cy: float, style: str) -> None:
    """A pad (plain) or a grid (3 x 3 cells); every place of one task is drawn the same."""
    draw_square(img, cx, cy, PLACE_HALF, PLACE_EDGE_RGB)
    if style == "grid":  # 3 x 3 light cells on the dark edge colour
        cell = 2 * (PLACE_HALF - 0.02) / 3
        for i in (-1, 0, 1):
            for j in (-1, 0, 1):
                draw_square(img, cx + i * cell, cy + j * cell, cell / 2 - 0.012, PLACE_RGB)
    else:
        draw_square(img, cx, cy, PLACE_HALF - 0.03, PLACE_RGB)


def draw_background(size: int, places: np.ndarray, style: str) -> np.ndarray:
    """The static part of a frame (table, walls, places) as float32 (size, size, 3)."""
    img = np.empty((size, size, 3), np.float32)
    img[:] = WALL_RGB
    draw_square(img, 0.0, 0.0, 1.0 - WALL_RADIUS, TABLE_RGB)
    for px, py in places:
        draw_place(img, float(px), float(py), style)
    return img


# ----------------------------------------------------------------------------- environment
def move_toward(pos: np.ndarray, target) -> np.ndarray:
    """The controller, one control step: the move from ``pos`` straight toward ``target``
    (kept AGENT_LIMIT inside the walls), at most MAX_SPEED long. ``step`` executes it;
    ``chunk_intent`` and the notebooks' planned paths replay it without physics (the gripper
    is kinematic)."""
    delta = np.clip(target, -AGENT_LIMIT, AGENT_LIMIT) - pos
    dist = float(np.hypot(*delta))
    return delta * (MAX_SPEED / dist) if dist > MAX_SPEED else delta


# ----------------------------------------------------------------------------- environment
class AliasedTableEnv(gym.Env):
    """Base class of the toy tasks: physics, rendering, grasping, the cue-lag hold, the info
    dict and the one-gripper expert.

    A task is one subclass that declares ``task = TaskSpec(...)``; defining it registers the
    task (``register_task``). A subclass without a ``task`` of its own (the base of a family)
    is not registered and cannot be made. The base calls the hooks below; the required ones
    raise ``NotImplementedError``, the others have the default given in brackets.

    Class attributes
        task                 the TaskSpec (required on a task class)
        place_style          how the places are drawn: "pad" or "grid" ["pad"]
        intent_option        the reset option that fixes the intent in a layout, for
                             ``intent_options`` [None]. The base reset takes "start_place"
                             (a task whose intent is its start place); a task that names
                             another option takes it out of ``options`` in its own ``reset``
        grasp_while_holding  the expert closes the gripper during its cue-lag hold [False]
        object_half          half sizes (x, y) of the object's box [the block's]
        grasp_offsets        points on the object (its frame) a gripper can hold [its centre]
        _hold_resets_on_release  a release starts the cue-lag hold afresh [True]

    Required hooks
        _sample_layout(rng)    (places (P, 2), start place index); may set layout attributes
        _is_success()          whether the task is done
        current_intent()       the episode's latent intent id now
        intent_destinations()  (M, 2): the place each intent id carries the object to
        _phase()               an index into ``task.phases``

    Hooks with a default
        _agent_start(rng)      where the grippers start [anywhere on the table]
        _init_progress()       set the task's flags at reset [nothing]
        _update_progress()     update them after each step [nothing]
        next_destination()     the place the object must go next [the current intent's]
        _alias_count()         continuations the frame alone leaves plausible [M while the
                               object is held, else 1]
        staging_point()        where a carry's cue-lag hold takes place [None: no hold]
        _in_hold()             whether this frame belongs to the hold [the object held at the
                               staging point]
        cue_visible()          whether a transient cue shows [False]
        expert_hold()          where the expert stays for the cue lag [the staging point while
                               it holds the object and the hold is not done]
        expert_pauses()        whether the expert leaves the released object where it is this
                               step [False]
        expert_action()        the scripted expert [reach, grasp, carry to next_destination(),
                               release; see the method]
        _confine(k, target)    the target gripper k may head for [the target]
        _arrival(k, pos, delta, target)  where gripper k ends a step [pos + delta]
        _draw_fixtures(img), _draw_cue(img)  static extras, the cue [nothing]
        _draw_object(img)      [a red square of the block's size]
        geometry()             the geometry pretraining's target [GEOMETRY_DIM values]
        chunk_intent(actions)  the intent a proposed chunk heads for [carry and release rules]
        _idle_intent()         that of a chunk that leaves the object where it is [-1]
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / CONTROL_DT))}
    task: TaskSpec | None = None
    place_style = "pad"
    intent_option: str | None = None
    grasp_while_holding = False
    object_half = (BLOCK_HALF, BLOCK_HALF)
    grasp_offsets = ((0.0, 0.0),)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "task" in cls.__dict__:
            register_task(cls)

    @property
    def n_grippers(self) -> int:
        """Grippers of the task: each takes 3 action values and shows 3 proprio values."""
        return self.task.n_grippers

    def __init__(self, render_mode: str | None = None, image_size: int = DEFAULT_IMAGE_SIZE,
                 render_size: int = 256, cue_lag: int | None = None, closed_loop_windows: bool = False):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; accepted: None or 'rgb_array'")
        if not isinstance(closed_loop_windows, bool):
            raise ValueError(f"closed_loop_windows={closed_loop_windows!r}; accepted: True or False")
        # What info["ambiguous"] marks. False (the demos): the frames that are the same for
        # every intent. True (closed-loop evaluation, where ICC-L2 and P_switch are measured):
        # on multi-goal and bimanual tasks the wait up to a learned policy's drift
        # (WAIT_ALIAS_RADIUS), and on multi-goal tasks only the wait after the cue (a chunk
        # planned before the cue and one planned after it differ by what the cue told: that
        # is not a switch of intent).
        self.closed_loop_windows = closed_loop_windows
        self._wait_tol = WAIT_ALIAS_RADIUS if closed_loop_windows else AT_TOL
        for name, value in (("image_size", image_size), ("render_size", render_size)):
            if not isinstance(value, (int, np.integer)) or not 16 <= value <= 1024:
                raise ValueError(f"{name}={value!r}; accepted: an int in [16, 1024]")
        if self.task is None:
            raise TypeError(f"{type(self).__name__} declares no task; accepted: a task class (one of "
                            f"{sorted(ENV_CLASSES)})")
        self.cue_lag = check_cue_lag(cue_lag)  # see CUE_LAG_NOTE
        # The env truncates by itself (it is registered without a TimeLimit), so that
        # gymnasium.make(id, cue_lag=L) gets the step limit of that lag.
        self.max_episode_steps = self.task.step_limit(self.cue_lag)
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.render_size = int(render_size)
        s, n = self.image_size, self.n_grippers
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (s, s, 3), np.uint8),
            "proprio": spaces.Box(np.array([-1, -1, 0] * n, np.float32),
                                  np.array([1, 1, 1] * n, np.float32), dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (3 * n,), np.float32)
        self._space: pymunk.Space | None = None
        self._backgrounds: dict[int, np.ndarray] = {}

    # --- episode set-up -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. On a task whose intent is its start place (``intent_option`` is
        "start_place") ``options={"start_place": k}`` fixes where the object starts (the layout
        still comes from ``seed``), which puts two intents into one layout. Any other option
        key is refused (the cue lag, for one, is set when the env is made: ``make_env(task,
        cue_lag=L)``)."""
        taken = {"start_place"} if self.intent_option == "start_place" else set()
        unknown = sorted(set(options or {}) - taken, key=str)
        if unknown:
            keys = ", ".join(map(repr, unknown))
            accepted = f"{{{self.intent_option!r}: ...}}" if self.intent_option else "None (this task takes no option)"
            raise ValueError(f"reset options {keys} on {self.task.name}; accepted: {accepted}"
                             + ("; the cue lag is set when the env is made: make_env(task, cue_lag=L)"
                                if "cue_lag" in unknown else ""))
        super().reset(seed=seed)
        rng = self.np_random
        self.places, start = self._sample_layout(rng)
        if options and "start_place" in options:
            k = options["start_place"]
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < len(self.places):
                raise ValueError(f"start_place={k!r}; accepted: an integer 0..{len(self.places) - 1}")
            start = int(k)
        self.start_place = start
        self._build_space(self._agent_start(rng), self.places[start])
        self.grippers_closed = [False] * self.n_grippers
        self.elapsed = 0
        self.rested_on = np.zeros(len(self.places), dtype=np.int64)  # consecutive rest steps
        self.hold_steps = 0  # frames so far of the stretch that hides the cue (CUE_LAG_NOTE)
        self.hold_done = False  # that stretch has lasted cue_lag frames: the expert goes on
        self._backgrounds = {}
        self._init_progress()
        self.ended = ""
        return self._observation(), self._info()

    def _agent_start(self, rng: np.random.Generator) -> np.ndarray:
        """Where the gripper starts: anywhere on the table (multi-goal tasks: a fixed pose);
        (n_grippers, 2) or (2,) for one gripper."""
        return rng.uniform(-AGENT_LIMIT, AGENT_LIMIT, size=2)

    def _build_space(self, agent_xy: np.ndarray, object_xy: np.ndarray) -> None:
        space = pymunk.Space()
        space.damping = 0.02  # top-down table: a released object loses 98% of its speed per s
        walls = [((-1, -1), (1, -1)), ((1, -1), (1, 1)), ((1, 1), (-1, 1)), ((-1, 1), (-1, -1))]
        for a, b in walls:
            seg = pymunk.Segment(space.static_body, a, b, WALL_RADIUS)
            seg.friction = 0.5
            space.add(seg)
        # The gripper hovers above the table: a kinematic body with no collision shape, so it
        # never pushes objects; it moves them only through the grasp joint.
        self.agents = []
        for xy in np.reshape(agent_xy, (self.n_grippers, 2)):
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            body.position = tuple(map(float, xy))
            self.agents.append(body)
        self.agent = self.agents[0]  # the gripper of a one-gripper task (bimanual: the left one)
        # The object: mass 1 and an infinite moment, so it slides but never spins (its drawn
        # square would otherwise reveal how it was carried).
        self.obj = pymunk.Body(1.0, float("inf"))
        self.obj.position = tuple(map(float, object_xy))
        box = pymunk.Poly.create_box(self.obj, tuple(2 * h for h in self.object_half))
        box.friction = 0.5
        space.add(*self.agents, self.obj, box)
        self._space = space
        self.joints: list[pymunk.PivotJoint | None] = [None] * self.n_grippers

    # --- stepping -------------------------------------------------------------------------
    def step(self, action):
        if self._space is None:
            raise RuntimeError("call reset() before step()")
        if self.ended:
            raise RuntimeError(f"{self.task.name}: the episode has ended ({self.ended}); accepted: reset() "
                               "before the next step()")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        dim = self.action_space.shape[0]
        if action.shape != (dim,):
            raise ValueError(f"action has shape {action.shape}; accepted: ({dim},) = "
                             + ACTION_LAYOUT[self.n_grippers])
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action {action.tolist()} is not finite; accepted: finite values "
                             "in [-1, 1] (larger ones are clipped)")
        action = np.clip(action, -1.0, 1.0).reshape(self.n_grippers, 3)
        moves = []
        for k, (body, a) in enumerate(zip(self.agents, action)):
            self._set_gripper(a[2] > 0, k)
            pos = np.array(body.position)
            delta = move_toward(pos, self._confine(k, a[:2]))
            body.velocity = tuple(delta / CONTROL_DT)
            moves.append((pos, delta, a[:2]))
        h = CONTROL_DT / PHYSICS_SUBSTEPS
        for _ in range(PHYSICS_SUBSTEPS):
            self._space.step(h)
        # The gripper stops at the end of each control step, and so does what it holds
        # (otherwise a released object would slide on with the carrying speed).
        for k, (body, (pos, delta, target)) in enumerate(zip(self.agents, moves)):
            body.velocity = (0.0, 0.0)
            body.position = tuple(self._arrival(k, pos, delta, target))
        if self.holding:
            self.obj.velocity = (0.0, 0.0)
        self.elapsed += 1
        self._update_rest()
        self._update_progress()
        self._update_hold()
        success = self._is_success()
        truncated = not success and self.elapsed >= self.max_episode_steps
        # Why the episode has ended ('' while it runs): a step after it is refused.
        self.ended = (f"terminated at step {self.elapsed}: success" if success else
                      f"truncated at step {self.elapsed}, the step limit" if truncated else "")
        return self._observation(), float(success), bool(success), truncated, self._info()

    def _confine(self, k: int, target: np.ndarray) -> np.ndarray:
        """The target gripper k may head for (bimanual tasks: kept on its own half)."""
        return target

    def _arrival(self, k: int, pos: np.ndarray, delta: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Where gripper k ends the step (``pos + delta``, which also removes the float drift
        of the integration)."""
        return pos + delta

    def _set_gripper(self, close: bool, k: int = 0) -> None:
        """Open or close gripper k. A closed gripper that holds nothing grasps the object as
        soon as a grasp point of the object (its centre; the roller: a handle) is inside its
        ring (closing a step early is not fatal: the gripper grasps on arrival); opening
        releases it."""
        agent = self.agents[k]
        if close and self.joints[k] is None:
            d = [(self.obj.position + off - agent.position).length for off in self.grasp_offsets]
            if min(d) <= GRASP_RADIUS:
                # Anchors at the gripper's centre and the grasp point: the joint pulls that
                # point under the gripper.
                off = self.grasp_offsets[int(np.argmin(d))]
                joint = pymunk.PivotJoint(agent, self.obj, (0, 0), off)
                joint.max_force = 500.0
                joint.error_bias = 0.1 ** 60  # fix 90% of the offset in 1/60 s
                self._space.add(joint)
                self.joints[k] = joint
        elif not close and self.joints[k] is not None:
            self._space.remove(self.joints[k])
            self.joints[k] = None
        self.grippers_closed[k] = bool(close)

    @property
    def holding(self) -> bool:
        """Whether any gripper holds the object."""
        return any(j is not None for j in self.joints)

    @property
    def is_success(self) -> bool:
        """Whether the task is done now (``info["is_success"]``; at the end of an episode: how
        it ended)."""
        return bool(self._is_success())

    @property
    def gripper_closed(self) -> bool:
        """Whether the (first) gripper is closed."""
        return self.grippers_closed[0]

    def _update_rest(self) -> None:
        """Count, for every place, the consecutive steps the released object rests on it."""
        obj = np.array(self.obj.position)
        # A released object never moves (nothing pushes it), so "resting" is "not held".
        for k, p in enumerate(self.places):
            if not self.holding and np.abs(obj - p).max() <= REST_TOL:
                self.rested_on[k] += 1
            else:
                self.rested_on[k] = 0

    def _update_hold(self) -> None:
        """Count the frames of the stretch that hides the cue; once it has lasted cue_lag
        frames the decision that needs the cue is due (the expert goes on). A carry's hold
        starts afresh when the object is released (a dropped and regrasped object is held
        at the staging point again)."""
        if self._in_hold():
            self.hold_steps += 1
            self.hold_done = self.hold_done or self.hold_steps >= self.cue_lag
        else:
            self.hold_steps = 0
        if self._hold_resets_on_release and not self.holding:
            self.hold_done = False

    _hold_resets_on_release = True

    def _in_hold(self) -> bool:
        """Whether the current frame belongs to the stretch that hides the cue: here, the
        object held at the staging point of the current carry."""
        stage = self.staging_point()
        return (self.holding and not self.hold_done and stage is not None
                and np.hypot(*(np.array(self.agent.position) - stage)) < AT_TOL)

    def staging_point(self) -> np.ndarray | None:
        """Where on the aliased carry line the expert holds the object for the cue lag: the
        position nearest the midpoint of the carry that both directions visit exactly."""
        return None

    def expert_hold(self) -> np.ndarray | None:
        """Where the expert must stay now to make the cue lag (None: no hold due). With
        cue lag 1 there is never a hold, so the expert is the one of the original tasks."""
        if self.cue_lag > 1 and self.holding and not self.hold_done:
            return self.staging_point()
        return None

    def expert_pauses(self) -> bool:
        """Whether the expert leaves the released object where it is this step, its gripper
        open over it (a task that makes the expert wait on a place says when)."""
        return False

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the true state now (memoryless), one gripper.

        It stays where ``expert_hold`` says while a cue-lag hold is due, reaches the object,
        closes over it, carries it straight to ``next_destination``, opens there, and waits
        while ``expert_pauses``; then it goes on to the next destination the same way. A task
        with other moves (two grippers) overrides it."""
        hold = self.expert_hold()
        if hold is not None:  # the stretch that makes the cue lag: stay (or go) there
            grip = 1.0 if self.holding or self.grasp_while_holding else -1.0
            return np.array([hold[0], hold[1], grip], np.float32)
        agent = np.array(self.agent.position)
        obj = np.array(self.obj.position)
        if self.holding:
            dest = self.next_destination()
            if np.hypot(*(agent - dest)) < AT_TOL:
                return np.array([dest[0], dest[1], -1.0], np.float32)  # arrived: release
            return np.array([dest[0], dest[1], 1.0], np.float32)
        if self.expert_pauses() or np.hypot(*(agent - obj)) >= AT_TOL:
            return np.array([obj[0], obj[1], -1.0], np.float32)  # reach (or pause)
        return np.array([obj[0], obj[1], 1.0], np.float32)  # over the object: grasp

    def cue_visible(self) -> bool:
        """Whether a transient cue shows in the current frame."""
        return False

    def next_destination(self) -> np.ndarray:
        """The visible place the object must go to next (what ``info['destination']`` names)."""
        return self.intent_destinations()[self.current_intent()]

    # --- task hooks (overridden) ----------------------------------------------------------
    def _sample_layout(self, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        raise NotImplementedError

    def _init_progress(self) -> None:
        pass

    def _update_progress(self) -> None:
        pass

    def _is_success(self) -> bool:
        raise NotImplementedError

    def current_intent(self) -> int:
        raise NotImplementedError

    def intent_destinations(self) -> np.ndarray:
        """(num intents, 2): the place each intent id carries the object to."""
        raise NotImplementedError

    def _phase(self) -> int:
        raise NotImplementedError

    def _alias_count(self) -> int:
        """How many continuations the current frame alone leaves plausible.

        While the object is held, the frame never shows which leg or source the carry
        belongs to, wherever the gripper is (so on a learned policy's rollouts held frames off
        the expert's line count too). Frames with the object on a place and the gripper open
        over it are not counted (except during CookAndReturn's dwell): the continuation is the
        same in every leg ("grasp it, carry it to the other place"), although in
        back-and-forth tasks the intent id of the start (0) and of the far pad (1) differ."""
        return self.task.num_intents if self.holding else 1

    # --- observation and info -------------------------------------------------------------
    def _frame(self, size: int) -> np.ndarray:
        if size not in self._backgrounds:
            self._backgrounds[size] = draw_background(size, self.places, self.place_style)
            self._draw_fixtures(self._backgrounds[size])
        img = self._backgrounds[size].copy()
        self._draw_cue(img)
        self._draw_object(img)
        for body, closed in zip(self.agents, self.grippers_closed):
            ax, ay = body.position
            rgb = AGENT_CLOSED_RGB if closed else AGENT_OPEN_RGB
            draw_ring(img, ax, ay, AGENT_RADIUS, AGENT_RING_WIDTH, rgb)
        return np.round(img).astype(np.uint8)

    def _draw_object(self, img: np.ndarray) -> None:
        ox, oy = self.obj.position
        draw_square(img, ox, oy, BLOCK_HALF, OBJECT_RGB)

    def _draw_fixtures(self, img: np.ndarray) -> None:
        """Static things drawn over the places (PickFlashedBlock: the two other blocks)."""

    def _draw_cue(self, img: np.ndarray) -> None:
        """The transient cue, while it shows (multi-goal tasks), under the object."""

    def _observation(self) -> dict[str, np.ndarray]:
        proprio = np.array([v for body, closed in zip(self.agents, self.grippers_closed)
                            for v in (*body.position, float(closed))], np.float32)
        return {"image": self._frame(self.image_size), "proprio": proprio}

    def _info(self) -> dict[str, Any]:
        m = self._alias_count()
        return {
            "intent": int(self.current_intent()),
            "destination": int(self.destination_id()),
            "num_intents": int(m),
            "ambiguous": bool(m > 1),
            "phase": int(self._phase()),
            "is_success": bool(self._is_success()),
        }

    def destination_id(self) -> int:
        """Where the object must go next, as an index into the places sorted by (x, y) (the order
        ``geometry`` uses). Unlike ``intent`` (out / back on a back-and-forth task, relative to an
        episode start the frame does not show), this id names a place the frame does show: the
        oracle variant is given it (the true intent, grounded in the frame)."""
        order = np.lexsort((self.places[:, 1], self.places[:, 0]))
        dest = self.next_destination()
        return int(np.flatnonzero(np.all(self.places[order] == dest, axis=1))[0])

    def geometry(self) -> np.ndarray:
        """(13,) float32, a function of the frame alone, for geometry pretraining: agent xy,
        object xy, up to four place centres sorted by (x, y), zero-padded, and whether the
        gripper is closed (the ring's colour). Sorting makes it independent of which place the
        episode started from."""
        out = np.zeros(GEOMETRY_DIM, np.float32)
        out[0:2] = self.agent.position
        out[2:4] = self.obj.position
        order = np.lexsort((self.places[:, 1], self.places[:, 0]))
        flat = self.places[order].reshape(-1)
        out[4:4 + flat.size] = flat
        out[12] = float(self.gripper_closed)
        return out

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._frame(self.render_size)

    # --- analysis -------------------------------------------------------------------------
    def chunk_intent(self, actions) -> int:
        """Which intent id a proposed chunk of actions (H, 3) heads for, judged from the true
        state now (the mode-switching analysis uses it).

        The chunk is run through the gripper and the controller (``move_toward``; no physics:
        a held object moves with the gripper). The first decisive event names the intent:
        releasing the held object on the destination of intent z gives z; otherwise, if the
        object is held at the chunk's end, the intent whose destination the carry got closest
        to (by more than 0.02 table units). A chunk that never holds the object gives
        ``_idle_intent()`` (CookAndReturn: "leave it cooking" = 0 while the item rests on the
        skillet; -1 elsewhere). -1 also means: released off every destination, or no
        progress toward any."""
        actions = self._checked_chunk(actions)
        dests = self.intent_destinations()
        pos = np.array(self.agent.position)
        obj = np.array(self.obj.position)
        holding = self.holding
        held_from = pos.copy() if holding else None
        for a in actions:
            close = a[2] > 0
            if close and not holding and np.hypot(*(obj - pos)) <= GRASP_RADIUS:
                holding, held_from = True, pos.copy()
            elif not close and holding:
                off = np.abs(dests - pos).max(axis=1)
                return int(np.argmin(off)) if off.min() <= REST_TOL else -1
            pos = pos + move_toward(pos, a[:2])
        if not holding:  # it never held the object (a release returned above)
            return self._idle_intent()
        progress = np.hypot(*(held_from - dests).T) - np.hypot(*(pos - dests).T)
        best = int(np.argmax(progress))
        return best if progress[best] > 0.02 else -1

    def _idle_intent(self) -> int:
        """The intent of a chunk that leaves the object where it is."""
        return -1

    def _checked_chunk(self, actions) -> np.ndarray:
        if self._space is None:
            raise RuntimeError("chunk_intent: call reset() first (the episode has no state yet)")
        actions = np.asarray(actions, dtype=np.float64)
        dim = self.action_space.shape[0]
        if actions.ndim != 2 or actions.shape[1] != dim or len(actions) == 0:
            raise ValueError(f"actions have shape {actions.shape}; accepted: (H, {dim}) with H >= 1")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions contain NaN or inf; accepted: finite values")
        return np.clip(actions, -1.0, 1.0)


def _two_places(rng: np.random.Generator) -> np.ndarray:
    """Two place centres 1.0 to 1.4 apart, inside [-0.65, 0.65]^2.

    The distance is a whole number of expert steps (MAX_SPEED), so the positions visited on
    the way from one place to the other coincide with those on the way back: frames of the two
    directions are identical, not merely close (no sub-pixel offset can tell them apart)."""
    while True:
        a = rng.uniform(-0.65, 0.65, size=2)
        angle = rng.uniform(0.0, 2 * math.pi)
        dist = round(rng.uniform(1.0, 1.4) / MAX_SPEED) * MAX_SPEED
        b = a + dist * np.array([math.cos(angle), math.sin(angle)])
        if np.all(np.abs(b) <= 0.65):
            return np.stack([a, b])


def _line_midpoint(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The expert position nearest the middle of the carry a <-> b. The carry is a whole
    number n of MAX_SPEED steps long, so the point n // 2 steps from a is also n - n // 2 steps
    from b: carries in both directions pass it, and a hold there looks the same either way."""
    n = int(round(np.hypot(*(b - a)) / MAX_SPEED))
    return a + (b - a) * ((n // 2) / n)


class _BackAndForthEnv(AliasedTableEnv):
    """Carry the object from place 0 (A) to place 1 (B), release it there, bring it back.

    intent 0 = outbound (toward B), 1 = return (toward A). The intent switches once the object
    has rested on B (for CookAndReturn: for ``dwell`` consecutive steps)."""

    dwell = 1

    def _sample_layout(self, rng):
        return _two_places(rng), 0

    def staging_point(self):
        return _line_midpoint(self.places[0], self.places[1])

    def _init_progress(self):
        self.done_far = False  # the object has rested on B long enough

    def _update_progress(self):
        if self.rested_on[1] >= self.dwell:
            self.done_far = True

    def expert_pauses(self):
        # After a release on B the expert waits EXPERT_PAUSE_STEPS (or while the item cooks).
        return 0 < self.rested_on[1] < max(self.dwell, EXPERT_PAUSE_STEPS)

    def current_intent(self):
        return int(self.done_far)

    def intent_destinations(self):
        return self.places[[1, 0]]

    def _is_success(self):
        return bool(self.done_far and self.rested_on[0] > 0)

    def _phase(self):
        if self.holding:
            return 3 if self.done_far else 1
        return 2 if (self.done_far or self.rested_on[1] > 0) else 0


class MoveBlockOutAndBackEnv(_BackAndForthEnv):
    task = TaskSpec(
        "MoveBlockOutAndBack", "back_and_forth",
        "move the block to the other pad and then bring it back", 2,
        ("reach", "carry_out", "at_far_pad", "carry_back"), 102, benchmark_cue_lag=8, holds=2)


class CookAndReturnEnv(_BackAndForthEnv):
    """Plate (place 0) -> skillet (place 1), left there ``DWELL_STEPS`` steps, back to the plate.

    The dwell adds identical static frames: how long the item has cooked is visible only to a
    history window that reaches back to its release."""

    task = TaskSpec(
        "CookAndReturn", "back_and_forth",
        "cook the item on the other pad and then bring it back", 2,
        ("reach", "carry_to_skillet", "on_skillet", "carry_to_plate"), 110, benchmark_cue_lag=8,
        holds=2)
    dwell = DWELL_STEPS

    def _on_skillet(self) -> bool:
        return (not self.holding) and self.rested_on[1] > 0

    def _alias_count(self):
        # The dwell frames are identical: "keep waiting" (intent 0) and "take it back now"
        # (intent 1, once it has cooked DWELL_STEPS steps) look the same.
        return 2 if self._on_skillet() else super()._alias_count()

    def _idle_intent(self):
        return 0 if self._on_skillet() else -1


class MoveBlockToOtherGridEnv(AliasedTableEnv):
    """The block starts on one of two identical grids and must go to the other.

    intent = index of the destination grid (0 = the left one)."""

    task = TaskSpec(
        "MoveBlockToOtherGrid", "crossing_path",
        "move the block to the other grid", 2, ("reach", "carry"), 70, benchmark_cue_lag=8, holds=1)
    place_style = "grid"
    intent_option = "start_place"

    def _sample_layout(self, rng):
        p = _two_places(rng)
        # Left grid first, so that intent ids mean the same across layouts.
        return p[np.argsort(p[:, 0])], int(rng.integers(2))

    def destination_place(self) -> int:
        return 1 - self.start_place

    def staging_point(self):
        return _line_midpoint(self.places[0], self.places[1])

    def current_intent(self):
        return self.destination_place()

    def intent_destinations(self):
        return self.places

    def _is_success(self):
        return bool(self.rested_on[self.destination_place()] > 0)

    def _phase(self):
        return int(self.holding)


class MoveBlockToOppositeGridEnv(MoveBlockToOtherGridEnv):
    """The block starts on one of four grids in a 2 x 2 layout and must go to the diagonally
    opposite one. All carries cross the centre, where the alias is 4-way.

    Places are indexed 2 * row + column, so the opposite of k is 3 - k."""

    task = TaskSpec(
        "MoveBlockToOppositeGrid", "crossing_path",
        "move the block to the opposite grid", 4, ("reach", "carry"), 75, benchmark_cue_lag=8,
        holds=1)
    # Benchmark lag 8, its family's: the main table measures inside the paper's scope ("choose the
    # shortest window that covers the key disambiguating event"), and by the window-coverage table
    # (results/window_coverage_opposite_grid.md, measured before any result at this lag) 16 frames
    # cover every decision here at L = 8, 12 and 16 and 0.90 of them at L = 20 (24 frames: all).
    # The limit past K = 16 is what the lag sweep teaches (MoveBlockToOtherGrid, L up to 28).

    def _sample_layout(self, rng):
        centre = rng.uniform(-0.1, 0.1, size=2)
        # Half a diagonal (sqrt(2) * half) is a whole number of expert steps, so every carry
        # passes exactly through the centre and the four carries meet in identical frames.
        half = int(rng.integers(9, 12)) * MAX_SPEED / math.sqrt(2)
        p = np.array([[-half, half], [half, half], [-half, -half], [half, -half]]) + centre
        self.centre = centre
        return p, int(rng.integers(4))

    def destination_place(self):
        return 3 - self.start_place

    def staging_point(self):
        return self.centre  # every carry passes it exactly; the alias is 4-way there

    def _alias_count(self):
        if not self.holding:
            return 1
        near_centre = np.hypot(*(np.array(self.agent.position) - self.centre)) <= CENTRE_RADIUS
        return 4 if near_centre else 2


class _TransientCueEnv(AliasedTableEnv):
    """Multi-goal tasks: a cue shows for ``cue_steps`` frames, from step CUE_START on, and
    then vanishes for good; it alone says which of M candidates the episode is about.

    Before the cue (step 0) and after it, until the expert acts on it, the frames of all
    intents are the same: the gripper waits in a fixed pose that does not depend on the
    intent, and nothing that stays (no colour, no layout change, no counter) records the cue.
    The first frame has no cue on purpose: a history window padded at the episode start with
    its first frame must not see the cue through the padding. The cue lag is the wait after
    the cue (``cue_lag`` frames, the decision frame included); the expert then goes on."""

    cue_steps = 2
    intent_option = "start_place"
    _hold_resets_on_release = False  # one cue per episode, so one wait

    def cue_visible(self) -> bool:
        return CUE_START <= self.elapsed < CUE_START + self.cue_steps

    def cue_over(self) -> bool:
        return self.elapsed >= CUE_START + self.cue_steps

    def _waiting_pose(self, tol: float = AT_TOL) -> bool:
        """Whether the scene is in the intent-free pose the expert waits in (grippers and the
        object within ``tol`` of it)."""
        raise NotImplementedError

    def _in_hold(self):
        return self.cue_over() and not self.hold_done and self._waiting_pose()

    def _alias_count(self):
        # Before the cue and after it, while the expert waits, every intent's frame is the same
        # (before the cue no history can tell either: the cue is still to come).
        if self.closed_loop_windows and not self.cue_over():
            return 1
        return self.task.num_intents if self._waiting_pose(self._wait_tol) and not self.cue_visible() else 1

    def _phase(self):
        if self.cue_visible():
            return 1
        return 0 if not self.cue_over() else (2 if self._waiting_pose() and not self.hold_done else 3)


class PickFlashedBlockEnv(_TransientCueEnv):
    """Three identical blocks stand on three pads in a row; a marker flashes under one of them
    for FLASH_STEPS frames, and that block must go to the empty pad below the row (M = 3).

    The gripper starts at a fixed home point between the row and the target pad and waits
    there through the flash and the cue lag, so until it moves, the frames of the three
    intents are identical. intent = index of the flashed block from the left = its start place.

    Departure (toy): only the flashed block is a pymunk body; the other two are drawn into the
    static scene, so closing over one of them holds nothing (the paper's blocks are all real)."""

    task = TaskSpec(
        "PickFlashedBlock", "multi_goal",
        "put the flashed block on the empty pad", 3, ("before_cue", "cue", "wait", "act"), 47,
        benchmark_cue_lag=12, holds=1)
    cue_steps = FLASH_STEPS

    def _sample_layout(self, rng):
        c = rng.uniform(-0.1, 0.1, size=2)
        self.home = c.copy()
        row = [c + np.array([dx, 0.45]) for dx in (-0.5, 0.0, 0.5)]
        self.target_pad = c + np.array([0.0, -0.5])
        return np.stack([*row, self.target_pad]), int(rng.integers(3))

    def _agent_start(self, rng):
        return self.home.copy()

    def _draw_fixtures(self, img):
        for k in range(3):
            if k != self.start_place:
                draw_square(img, *self.places[k], BLOCK_HALF, OBJECT_RGB)

    def _draw_cue(self, img):
        if self.cue_visible():  # a marker ring around the block, under it
            draw_square(img, *self.places[self.start_place], PLACE_HALF, CUE_RGB)

    def _block_untouched(self) -> bool:
        return not self.holding and np.abs(np.array(self.obj.position) - self.places[self.start_place]).max() < 1e-9

    def geometry(self) -> np.ndarray:
        """As ``ToyTaskEnv.geometry``, but while the flashed block stands on its pad as drawn
        (not held, within half a pixel of the 48-px frame: untouched, or set back there) the
        object xy is the row's centre: the three blocks then look alike, so which one is the
        pymunk body is the intent, not frame content (giving its position taught g_phi the
        flash from the first frame on). Otherwise it is the one under the gripper or off its
        pad, and its position is what the frame shows."""
        out = super().geometry()
        half_pixel = 1.0 / DEFAULT_IMAGE_SIZE  # the table's 2 units span the frame
        at_pad = np.abs(np.array(self.obj.position) - self.places[self.start_place]).max() < half_pixel
        if at_pad and not self.holding:
            out[2:4] = self.places[:3].mean(axis=0)
        return out

    def _waiting_pose(self, tol=AT_TOL):
        return self._block_untouched() and np.hypot(*(np.array(self.agent.position) - self.home)) < tol

    def expert_hold(self):
        return self.home if not self.hold_done and self._block_untouched() else None

    def current_intent(self):
        return self.start_place

    def intent_destinations(self):
        return self.places[:3]  # intent k heads for block k first

    def next_destination(self):
        return self.places[self.start_place] if self._block_untouched() else self.target_pad

    def _is_success(self):
        return bool(self.rested_on[3] > 0)

    def chunk_intent(self, actions) -> int:
        """Which block a proposed chunk goes for: the first block it closes over, else the
        one it got closest to (by more than 0.02 table units); once the flashed block has been
        taken, a chunk that carries it toward the target pad is the episode's intent. -1: none."""
        actions = self._checked_chunk(actions)
        pos = np.array(self.agent.position)
        start = pos.copy()
        spots = self.places[:3]
        if not self._block_untouched():
            for a in actions:
                pos = pos + move_toward(pos, a[:2])
            gain = np.hypot(*(start - self.target_pad)) - np.hypot(*(pos - self.target_pad))
            return self.start_place if self.holding and gain > 0.02 else -1
        for a in actions:
            near = np.hypot(*(spots - pos).T)
            if a[2] > 0 and near.min() <= GRASP_RADIUS:
                return int(np.argmin(near))
            pos = pos + move_toward(pos, a[:2])
        gain = np.hypot(*(start - spots).T) - np.hypot(*(pos - spots).T)
        return int(np.argmax(gain)) if gain.max() > 0.02 else -1


class InspectLabelAndPlaceEnv(_TransientCueEnv):
    """The block rests on a scanner pad between two identical target pads (mirror images
    about the scanner); a label tag shows beside the scanner for LABEL_STEPS frames, on the
    side of the matching pad, and vanishes. The block must go to that pad (M = 2).

    The gripper starts over the block, grasps it and holds it on the scanner through the
    label and the cue lag; then the carry left or right starts. intent 0 = the left pad."""

    task = TaskSpec(
        "InspectLabelAndPlace", "multi_goal",
        "read the label and put the block on the matching pad", 2,
        ("before_cue", "cue", "wait", "act"), 23, benchmark_cue_lag=6, holds=1)
    cue_steps = LABEL_STEPS
    intent_option = "label"
    grasp_while_holding = True

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        label = options.pop("label", None)
        if label is not None and (isinstance(label, bool) or label not in (0, 1)):
            raise ValueError(f"label={label!r}; accepted: 0 (left pad) or 1 (right pad)")
        self._forced_label = label
        return super().reset(seed=seed, options=options)

    def _sample_layout(self, rng):
        c = rng.uniform(-0.15, 0.15, size=2)
        half = int(rng.integers(8, 11)) * MAX_SPEED  # whole expert steps (see _two_places)
        self.label = int(rng.integers(2))
        if self._forced_label is not None:
            self.label = int(self._forced_label)
        self.scanner = c.copy()
        return np.stack([c - [half, 0.0], c, c + [half, 0.0]]), 1

    def _agent_start(self, rng):
        return self.scanner.copy()

    def _draw_cue(self, img):
        if self.cue_visible():  # a tag beside the scanner, on the matching pad's side
            side = -1.0 if self.label == 0 else 1.0
            draw_square(img, self.scanner[0] + side * (PLACE_HALF + 0.07), self.scanner[1], 0.05, CUE_RGB)

    def _waiting_pose(self, tol=AT_TOL):
        return np.hypot(*(np.array(self.agent.position) - self.scanner)) < tol and \
            np.hypot(*(np.array(self.obj.position) - self.scanner)) < tol

    def expert_hold(self):
        if self.hold_done:
            return None
        return self.scanner  # grasp at once (the expert's grip is "closed" while it holds)

    def current_intent(self):
        return self.label

    def intent_destinations(self):
        return self.places[[0, 2]]

    def _is_success(self):
        return bool(self.rested_on[0 if self.label == 0 else 2] > 0)


class _HandoffEnv(AliasedTableEnv):
    """Bimanual handoff tasks: two identically drawn grippers hand the object across the
    centre line x = 0 (M = 2). intent = the handoff direction: 0 = left to right (the object
    starts on the left pad, the left gripper is the source, the right one the receiver),
    1 = right to left.

    The layout is mirror-symmetric about x = 0: three places on one horizontal line y = cy,
    the outer pads at (-X, cy) and (X, cy), the centre pad at (0, cy); each gripper starts at
    its rest pose below the line (HANDOFF_REST) and waits at its home above it (HANDOFF_HOME).
    The left gripper's targets are kept at x <= 0, the right one's at x >= 0 (each works its
    own half), and a gripper that comes within one step of its target ends exactly there, so
    that mirror-image moves end in the same poses bit for bit (``pos + (goal - pos)`` may
    miss ``goal`` by a rounding step).

    The handoff: both grippers at home, open, the object at the centre, nothing else on the
    table that remembers which side it came from (no colour, no counter). Those wait frames
    are the same for both directions, pixels and proprio; the expert waits there ``cue_lag``
    frames (the cue lag), then the receiver goes on. Outside the wait the frames tell the
    directions apart: in the first leg the idle gripper is at rest, in the second at home.
    ``options={"direction": d}`` fixes the direction (the layout still comes from the seed)."""

    intent_option = "direction"
    _hold_resets_on_release = False  # one handoff per episode, so one wait

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        direction = options.pop("direction", None)
        if direction is not None and (isinstance(direction, bool) or direction not in (0, 1)):
            raise ValueError(f"direction={direction!r}; accepted: 0 (left to right) or 1 (right to left)")
        self._forced_direction = direction
        return super().reset(seed=seed, options=options)

    def _sample_layout(self, rng):
        cy = rng.uniform(-0.2, 0.2)
        x = rng.uniform(0.5, 0.6)
        self.direction = int(rng.integers(2))
        if self._forced_direction is not None:
            self.direction = int(self._forced_direction)
        side = np.array([[-1.0, 1.0], [1.0, 1.0]])  # left, right: mirror images about x = 0
        self.homes = side * HANDOFF_HOME + [0.0, cy]
        self.rests = side * HANDOFF_REST + [0.0, cy]
        return np.array([[-x, cy], [0.0, cy], [x, cy]]), 2 * self.direction

    def _agent_start(self, rng):
        return self.rests.copy()

    def _confine(self, k, target):
        lo, hi = (-1.0, 0.0) if k == 0 else (0.0, 1.0)
        return np.array([min(max(target[0], lo), hi), target[1]])

    def _arrival(self, k, pos, delta, target):
        goal = np.clip(self._confine(k, target), -AGENT_LIMIT, AGENT_LIMIT)
        return goal if np.hypot(*(goal - pos)) <= MAX_SPEED else pos + delta

    def _init_progress(self):
        self.handed_over = False  # the source has passed the object on (set by each task)

    @property
    def source(self) -> int:
        """The gripper that brings the object to the centre (0: left)."""
        return self.direction

    def current_intent(self):
        return self.direction

    def intent_destinations(self):
        return self.places[[2, 0]]  # left to right ends on the right pad

    def next_destination(self):
        return self.intent_destinations()[self.direction] if self.handed_over else self.places[1]

    def _is_success(self):
        return bool(self.handed_over and self.rested_on[2 - 2 * self.direction] > 0)

    def _waiting_pose(self, tol: float = AT_TOL) -> bool:
        """Whether the scene is in the handoff pose the expert waits in (grippers within
        ``tol`` of their poses)."""
        raise NotImplementedError

    def _in_hold(self):
        return self.handed_over and not self.hold_done and self._waiting_pose()

    def _alias_count(self):
        return 2 if self._waiting_pose(self._wait_tol) else 1

    def _holders(self) -> list[int]:
        return [k for k, j in enumerate(self.joints) if j is not None]

    def _phase(self):
        if not self.handed_over:
            return int(self.holding)
        return 3 if len(self._holders()) == 1 else 2

    def _at(self, k: int, point, tol: float = AT_TOL) -> bool:
        return bool(np.hypot(*(np.array(self.agents[k].position) - point)) < tol)

    def expert_action(self) -> np.ndarray:
        """The expert's action for both grippers: each bimanual task scripts its own."""
        raise NotImplementedError

    def geometry(self) -> np.ndarray:
        """(14,) float32 (``BIMANUAL_GEOMETRY_DIM``), a function of the frame alone: each
        gripper's [x, y, closed] (left first), object xy, the three place centres from left to
        right. Longer than the one-gripper tasks' 13: a policy is trained on one action space,
        so one run never mixes the two layouts."""
        grippers = [v for b, c in zip(self.agents, self.grippers_closed) for v in (*b.position, float(c))]
        return np.array([*grippers, *self.obj.position, *self.places.reshape(-1)], np.float32)

    def chunk_intent(self, actions) -> int:
        """Which direction a proposed chunk (H, 6) hands the object in, judged from the true
        state now. Both grippers replay the chunk through the controller (``move_toward``,
        each kept on its half; no physics: a held object moves with its holder). The first
        decisive event names the intent: gripper k grasps the object from an outer pad (k is
        the source: intent k) or anywhere else (k is the receiver: intent 1 - k); k lets go
        while the other gripper holds it (k is the source: intent k); k sets it down on the
        centre pad (intent k) or on an outer pad (that pad's intent). Otherwise, at the chunk's
        end: a gripper carrying it alone toward the intent destination it approached most, or,
        with nothing held, the gripper that got closest to the object (the source before the
        handoff, the receiver after it), each by more than 0.02 table units. -1: none."""
        actions = self._checked_chunk(actions).reshape(len(actions), 2, 3)
        pos = np.array([b.position for b in self.agents])
        obj = np.array(self.obj.position)
        holders = set(self._holders())
        offsets = np.array(self.grasp_offsets)
        on_outer = lambda p: np.abs(self.places[[0, 2]] - p).max(axis=1).min() <= REST_TOL  # noqa: E731
        start_obj, start_pos = obj.copy(), pos.copy()
        for a in actions:
            for k in range(2):
                close = a[k, 2] > 0
                if close and k not in holders:
                    if np.hypot(*(obj + offsets - pos[k]).T).min() <= GRASP_RADIUS:
                        return k if not holders and on_outer(obj) else 1 - k
                elif not close and k in holders:
                    if len(holders) == 2:
                        return k
                    if np.abs(obj - self.places[1]).max() <= REST_TOL:
                        return k
                    off = np.abs(self.intent_destinations() - obj).max(axis=1)
                    return int(np.argmin(off)) if off.min() <= REST_TOL else -1
            new = pos + [move_toward(pos[k], self._confine(k, a[k, :2])) for k in range(2)]
            if len(holders) == 1:
                obj = obj + new[next(iter(holders))] - pos[next(iter(holders))]
            pos = new
        if len(holders) == 1:
            dests = self.intent_destinations()
            progress = np.hypot(*(start_obj - dests).T) - np.hypot(*(obj - dests).T)
            best = int(np.argmax(progress))
            if not self.handed_over:  # the source carrying to the centre
                gain = np.hypot(*(start_obj - self.places[1])) - np.hypot(*(obj - self.places[1]))
                return self.source if gain > 0.02 else -1
            return best if progress[best] > 0.02 else -1
        if not holders:
            gain = np.hypot(*(start_pos - obj).T) - np.hypot(*(pos - obj).T)
            k = int(np.argmax(gain))
            if gain[k] > 0.02:
                return k if not self.handed_over else 1 - k
        return -1


class HandOverPillBottleEnv(_HandoffEnv):
    """The bottle starts on the left or right outer pad. The gripper of that side (the source)
    carries it to the centre pad, sets it down once it sits exactly under its ring, and goes
    home; then the other gripper (the receiver) goes from its rest pose to its home, and the
    two wait there, the bottle on the centre pad (the handoff frames: the same for both
    directions). Then the receiver takes the bottle to the opposite outer pad.

    Departures (toy): the bottle is the red block of the other tasks, and the source lets go
    only once the joint has pulled the bottle under its ring to 1e-12 (SEATED_TOL), so that
    where it rests on the centre pad does not remember from which side it came."""

    task = TaskSpec(
        "HandOverPillBottle", "bimanual", "hand the bottle over to the other side", 2,
        ("reach", "carry_to_centre", "handoff", "carry_to_far_pad"), 90, benchmark_cue_lag=8,
        holds=1, n_grippers=2, geometry_dim=BIMANUAL_GEOMETRY_DIM)

    def _update_progress(self):
        if not self.holding and self.rested_on[1] > 0:
            self.handed_over = True

    def _waiting_pose(self, tol=AT_TOL):
        return (not self.holding and self.rested_on[1] > 0 and not any(self.grippers_closed)
                and self._at(0, self.homes[0], tol) and self._at(1, self.homes[1], tol))

    def expert_action(self):
        s, r = self.source, 1 - self.source
        obj = np.array(self.obj.position)
        targets, grips = [self.rests[0], self.rests[1]], [-1.0, -1.0]
        if not self.handed_over:  # the source fetches the bottle and sets it on the centre pad
            if self.joints[s] is not None:
                centre = self.places[1]
                under = np.hypot(*(obj - np.array(self.agents[s].position)))
                seated = self._at(s, centre) and under < SEATED_TOL
                targets[s], grips[s] = centre, (-1.0 if seated else 1.0)
            else:
                targets[s], grips[s] = obj, (1.0 if self._at(s, obj) else -1.0)
        elif not self.hold_done:  # the source goes home, then the receiver; they wait there
            targets[s] = self.homes[s]
            targets[r] = self.homes[r] if self._at(s, self.homes[s]) else self.rests[r]
        else:  # the receiver takes the bottle to the far pad
            targets[s] = self.homes[s]
            if self.joints[r] is not None:
                dest = self.next_destination()
                targets[r], grips[r] = dest, (-1.0 if self._at(r, dest) else 1.0)
            else:
                targets[r], grips[r] = obj, (1.0 if self._at(r, obj) else -1.0)
        return np.array([*targets[0], grips[0], *targets[1], grips[1]], np.float32)


class HandOverRollerEnv(_HandoffEnv):
    """A long roller starts on the left or right outer pad. The source grasps its handle on
    its own side and carries it until its centre is on the centre line (the source at
    -+ROLLER_HANDLE from it); the receiver comes from its rest pose and grasps the other
    handle. Both hold it there (the handoff frames: both grippers closed in mirror-image poses
    around the centred roller, the same for both directions) for ``cue_lag`` frames; then the
    source lets go and goes home, and the receiver places the roller on the opposite pad.

    Departure (toy): the roller is a flat bar drawn from above that never turns, held at two
    fixed grasp points (pymunk pivot joints on both handles during the handoff)."""

    task = TaskSpec(
        "HandOverRoller", "bimanual", "hand the roller over to the other side", 2,
        ("reach", "carry_to_centre", "handoff", "carry_to_far_pad"), 56, benchmark_cue_lag=8,
        holds=1, n_grippers=2, geometry_dim=BIMANUAL_GEOMETRY_DIM)
    object_half = ROLLER_HALF
    grasp_offsets = ((-ROLLER_HANDLE, 0.0), (ROLLER_HANDLE, 0.0))  # the left, the right handle

    def _draw_object(self, img):
        ox, oy = self.obj.position
        draw_rect(img, ox, oy, *ROLLER_HALF, OBJECT_RGB)

    def handoff_pose(self, k: int) -> np.ndarray:
        """Where gripper k holds the roller at the handoff (its handle, the roller centred)."""
        return np.array([(2 * k - 1) * ROLLER_HANDLE, self.places[1][1]])

    def _update_progress(self):
        if len(self._holders()) == 2:
            self.handed_over = True

    def _waiting_pose(self, tol=AT_TOL):
        return len(self._holders()) == 2 and self._at(0, self.handoff_pose(0), tol) and \
            self._at(1, self.handoff_pose(1), tol)

    def expert_action(self):
        s, r = self.source, 1 - self.source
        obj = np.array(self.obj.position)
        targets, grips = [self.rests[0], self.rests[1]], [-1.0, -1.0]
        if not self.handed_over:
            if self.joints[s] is None:  # the source reaches its handle
                handle = obj + self.grasp_offsets[s]
                targets[s], grips[s] = handle, (1.0 if self._at(s, handle) else -1.0)
            else:  # carries the roller to the centre line; then the receiver comes
                targets[s], grips[s] = self.handoff_pose(s), 1.0
                if self._at(s, self.handoff_pose(s)):
                    targets[r] = self.handoff_pose(r)
                    grips[r] = 1.0 if self._at(r, self.handoff_pose(r)) else -1.0
        elif not self.hold_done:  # both hold it still
            targets, grips = [self.handoff_pose(0), self.handoff_pose(1)], [1.0, 1.0]
        else:  # the source lets go and goes home; the receiver places the roller
            targets[s] = self.homes[s]
            if self.joints[r] is not None:
                goal = self.next_destination() + self.grasp_offsets[r]
                targets[r], grips[r] = goal, (-1.0 if self._at(r, goal) else 1.0)
            else:
                handle = obj + self.grasp_offsets[r]
                targets[r], grips[r] = handle, (1.0 if self._at(r, handle) else -1.0)
        return np.array([*targets[0], grips[0], *targets[1], grips[1]], np.float32)


def intent_options(task: str) -> list[dict | None]:
    """Reset options that, with one seed (one layout), give every intent of the task once:
    ``[None]`` where one episode holds them all (back-and-forth: out and back), else one
    ``{option: k}`` per intent (crossing-path: the start place). Aliasing tests and the
    window-coverage benchmark compare the episodes of one layout."""
    cls = ENV_CLASSES[TASKS[resolve_task(task)].name]
    if cls.intent_option is None:
        return [None]
    return [{cls.intent_option: k} for k in range(TASKS[resolve_task(task)].num_intents)]


def make_env(task: str, **kwargs) -> gym.Env:
    """``gymnasium.make`` for a task given by full id or bare name; keyword arguments go to the
    env (``image_size``, ``render_mode``, ``render_size``, ``cue_lag``)."""
    return gym.make(resolve_task(task), **kwargs)


# ----------------------------------------------------------------------------- expert
def expert_action(env: gym.Env) -> np.ndarray:
    """The scripted expert's action for the env's true state (memoryless): the task's own
    ``expert_action`` (``AliasedTableEnv.expert_action``: reach, grasp, carry straight to the
    destination of the episode's current intent, open, wait ``EXPERT_PAUSE_STEPS``, and again
    for a return leg). Episodes differ by layout and start, so demos are multimodal across
    episodes, yet each episode commits to one continuation."""
    e: AliasedTableEnv = env.unwrapped
    if e._space is None:
        raise RuntimeError("expert_action: call env.reset() first (the episode has no state yet)")
    return e.expert_action()


# ----------------------------------------------------------------------------- demos
DEMO_ARRAYS = {  # name -> (dtype, trailing shape given image size s and the TaskSpec)
    "images": (np.uint8, lambda s, spec: (s, s, 3)),
    "proprio": (np.float32, lambda s, spec: (spec.proprio_dim,)),
    "actions": (np.float32, lambda s, spec: (spec.action_dim,)),
    "episode": (np.int32, lambda s, spec: ()),
    "step": (np.int32, lambda s, spec: ()),
    "intent": (np.int8, lambda s, spec: ()),
    "destination": (np.int8, lambda s, spec: ()),
    "ambiguous": (np.bool_, lambda s, spec: ()),
    "num_intents": (np.int8, lambda s, spec: ()),
    "phase": (np.int8, lambda s, spec: ()),
    "geometry": (np.float32, lambda s, spec: (spec.geometry_dim,)),
}


class OutdatedDemos(ValueError):
    """A demo file of another format version (made by other code): collected again, silently."""


@dataclasses.dataclass
class Demos:
    """Expert demonstrations of one task, one row per (episode, step): the observation before
    the step and the expert's action. Array fields are listed in ``DEMO_ARRAYS``; ``demos[k]``
    and ``demos.k`` both work."""

    task_id: str
    instruction: str
    image_size: int
    seed: int
    cache_key: str  # what made them: task, episodes asked for, seed, size, toy_env.py's hash
    images: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    intent: np.ndarray
    destination: np.ndarray
    ambiguous: np.ndarray
    num_intents: np.ndarray
    phase: np.ndarray
    geometry: np.ndarray

    def __getitem__(self, key: str):
        return getattr(self, key)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self) else 0

    def save(self, path) -> None:
        """Write a compressed ``.npz`` (atomically: temporary file, then rename)."""
        path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        atomic_write(path, lambda f: np.savez_compressed(
            f, format_version=np.int64(DEMO_FORMAT_VERSION),
            task_id=np.str_(self.task_id), instruction=np.str_(self.instruction),
            image_size=np.int64(self.image_size), seed=np.int64(self.seed),
            cache_key=np.str_(self.cache_key), **{k: getattr(self, k) for k in DEMO_ARRAYS}))

    @classmethod
    def load(cls, path) -> "Demos":
        """Read a file written by ``save``; a file of another format version, with missing
        fields or with inconsistent shapes raises ``ValueError``. No pickled objects."""
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError(f"it holds a single {type(z).__name__}, not an .npz archive")
            with z:
                data = {k: z[k] for k in z.files}  # reads (and CRC-checks) every member
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
            raise ValueError(f"{path}: not a demo file, or a damaged one ({err})") from err
        version = int(data.get("format_version", -1))
        if version != DEMO_FORMAT_VERSION:
            raise OutdatedDemos(f"{path}: demo format version {version}; accepted: "
                             f"{DEMO_FORMAT_VERSION} (collect the demos again)")
        missing = [k for k in ("task_id", "instruction", "image_size", "seed", "cache_key",
                               *DEMO_ARRAYS) if k not in data]
        if missing:
            raise ValueError(f"{path}: missing fields {missing}")
        s = int(data["image_size"])
        n = len(data["actions"])
        if str(data["task_id"]) not in TASKS:
            raise ValueError(f"{path}: task {str(data['task_id'])!r} is not one of {sorted(TASKS)}")
        spec = TASKS[str(data["task_id"])]
        for k, (dtype, shape) in DEMO_ARRAYS.items():
            want = (n, *shape(s, spec))
            if data[k].shape != want or data[k].dtype != dtype:
                raise ValueError(f"{path}: field {k!r} has shape {data[k].shape} and dtype "
                                 f"{data[k].dtype}; expected {want} and {np.dtype(dtype)}")
        return cls(task_id=str(data["task_id"]), instruction=str(data["instruction"]),
                   image_size=s, seed=int(data["seed"]), cache_key=str(data["cache_key"]),
                   **{k: data[k] for k in DEMO_ARRAYS})


def _source_hash() -> str:
    """Short hash of this file's code that can change a demo (docstrings, comments and the
    filmstrip left out): demos cached by other task code are collected again."""
    return code_hash([__file__], PRESENTATION)


def episode_seeds(seed: int, n: int, split: str = "train") -> list[int]:
    """Reset seeds of ``n`` episodes; the "train" (demos) and "eval" ranges never overlap."""
    if split not in ("train", "eval"):
        raise ValueError(f"split={split!r}; accepted: 'train' or 'eval'")
    if not 0 <= seed < 1000:
        raise ValueError(f"seed={seed}; accepted: 0 <= seed < 1000")
    if not 0 <= n < 10**6:
        raise ValueError(f"n={n}; accepted: 0 <= n < 1000000")
    base = (0 if split == "train" else 10**9) + int(seed) * 10**6
    return [base + i for i in range(n)]


def perturbed_action(action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A mistake to execute in place of the expert's action (DART-style demo noise): the
    target pushed off by N(0, 0.1^2) per axis, and the gripper command flipped half of the
    time. The demos still record the expert's action, so the policy learns to recover from
    mistakes of its own (a grasp missed by closing early, a block dropped in mid-carry)."""
    out = action.copy()
    out[:2] += rng.normal(0.0, 0.1, size=2)
    if rng.random() < 0.5:
        out[2] = -out[2]
    return np.clip(out, -1.0, 1.0).astype(np.float32)


@dataclasses.dataclass
class ExpertStep:
    """One step of ``expert_steps``: the observation and info before the step, and the
    expert's action. ``executed`` is what the env will execute: the expert's action unless the
    consumer of the step replaces it (a perturbed demo, another policy's choice)."""

    t: int  # steps taken since the generator started
    obs: dict
    info: dict
    action: np.ndarray
    executed: np.ndarray


def expert_steps(env: gym.Env, obs: dict | None, info: dict) -> Iterator[ExpertStep]:
    """Run the expert on ``env`` from its state now until the episode ends, one ``ExpertStep``
    per step, yielded before the step is taken (``obs`` and ``info``: those the env returned
    last, from ``reset`` or a step). After the last step the generator ends; the env's
    ``is_success`` then says how the episode ended. The one expert-episode loop: demos,
    filmstrips, the benchmarks and the notebooks all step the expert through it."""
    for t in itertools.count():
        action = expert_action(env)
        step = ExpertStep(t, obs, info, action, action)
        yield step
        obs, _, terminated, truncated, info = env.step(step.executed)
        if terminated or truncated:
            return


def run_expert_episode(task: str, seed: int, image_size: int = DEFAULT_IMAGE_SIZE,
                       render_size: int | None = None, options: dict | None = None,
                       perturb: float = 0.0, cue_lag: int | None = None):
    """Roll out the expert once. Returns (list of per-step records, success). Each record
    holds the observation before the step, the expert's action, the info before the step,
    the geometry vector, whether a transient cue shows (``cue``) and, if ``render_size`` is
    given, a larger rendered frame. With
    ``perturb`` > 0 each step executes ``perturbed_action`` instead, with that probability
    (its own random stream, seeded by ``seed``)."""
    if not 0.0 <= perturb < 1.0:
        raise ValueError(f"perturb={perturb}; accepted: 0 <= perturb < 1")
    kwargs = {"image_size": image_size, "cue_lag": cue_lag}
    if render_size:
        kwargs.update(render_mode="rgb_array", render_size=render_size)
    env = make_env(task, **kwargs)
    obs, info = env.reset(seed=seed, options=options)
    noise = np.random.default_rng(seed)
    records = []
    for step in expert_steps(env, obs, info):
        rec = {"obs": step.obs, "action": step.action, "info": step.info,
               "geometry": env.unwrapped.geometry(), "cue": env.unwrapped.cue_visible()}
        if render_size:
            rec["frame"] = env.render()
        records.append(rec)
        if perturb and noise.random() < perturb:
            step.executed = perturbed_action(step.action, noise)
    success = env.unwrapped.is_success
    env.close()
    return records, success


def collect_demos(task_id: str, n_episodes: int, seed: int = 0,
                  image_size: int = DEFAULT_IMAGE_SIZE, path=None, perturb: float = 0.0,
                  cue_lag: int | None = None) -> Demos:
    """Roll out the expert on ``n_episodes`` seeded episodes (seeds from ``episode_seeds``),
    executing a ``perturbed_action`` with probability ``perturb`` per step (0: clean demos).

    If ``path`` is given and holds demos made with the same arguments by the same version of
    this file (its hash is part of the cache key), they are loaded instead; otherwise the new
    demos are saved there. Failed expert episodes are skipped."""
    task_id = resolve_task(task_id)
    if not 1 <= n_episodes < 10**6:
        raise ValueError(f"n_episodes={n_episodes}; accepted: 1 <= n_episodes < 1000000")
    cue_lag = check_cue_lag(cue_lag)
    key = f"{task_id}|{n_episodes}|{seed}|{image_size}|{perturb}|lag{cue_lag}|{_source_hash()}"
    if path is not None and os.path.exists(path):
        try:
            demos = Demos.load(path)
        except OutdatedDemos:  # another format: made again, as for other code (the cache key)
            demos = None
        except ValueError as err:  # a broken cache file is made again, and said so
            warnings.warn(f"demo cache damaged, collecting the demos again: {err}")
            demos = None
        if demos is not None and demos.cache_key == key:
            return demos
    cols: dict[str, list] = {k: [] for k in DEMO_ARRAYS}
    kept = 0
    for ep_seed in episode_seeds(seed, n_episodes):
        records, success = run_expert_episode(task_id, ep_seed, image_size, perturb=perturb,
                                              cue_lag=cue_lag)
        if not success:
            continue
        for t, rec in enumerate(records):
            cols["images"].append(rec["obs"]["image"])
            cols["proprio"].append(rec["obs"]["proprio"])
            cols["actions"].append(rec["action"])
            cols["episode"].append(kept)
            cols["step"].append(t)
            for k in ("intent", "destination", "ambiguous", "num_intents", "phase"):
                cols[k].append(rec["info"][k])
            cols["geometry"].append(rec["geometry"])
        kept += 1
    spec = TASKS[task_id]
    arrays = {k: np.asarray(v, dtype=DEMO_ARRAYS[k][0]).reshape(-1, *DEMO_ARRAYS[k][1](image_size, spec))
              for k, v in cols.items()}
    demos = Demos(task_id=task_id, instruction=TASKS[task_id].instruction,
                  image_size=image_size, seed=seed, cache_key=key, **arrays)
    if path is not None:
        demos.save(path)
    return demos


# ----------------------------------------------------------------------------- filmstrip
def draw_strip_cell(ax, image: np.ndarray, ambiguous: bool, title: str) -> None:
    """One frame of a filmstrip on a matplotlib axis: red border and title inside an
    ambiguity window (train_toy's rollout strips use it too)."""
    ax.imshow(image)
    ax.set_title(title, fontsize=6, color="red" if ambiguous else "black")
    for spine in ax.spines.values():
        spine.set_edgecolor("red" if ambiguous else "0.7")
        spine.set_linewidth(3 if ambiguous else 0.5)


def draw_filmstrip(tasks: list[str], out: str, seed: int = 0, every: int = 4,
                   size: int = 128, max_frames: int = 16, cue_lag: str | int = "benchmark") -> None:
    """One row per task: every ``every``-th frame of an expert episode (at the task's
    benchmark cue lag, or at ``cue_lag``), plus every frame of a transient cue (titled "cue"),
    each titled with the step and the latent intent; frames inside an ambiguity window get a
    red border."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for task in tasks:
        lag = TASKS[resolve_task(task)].benchmark_cue_lag if cue_lag == "benchmark" else cue_lag
        records, _ = run_expert_episode(task, seed, render_size=size, cue_lag=lag)
        cue = [t for t, r in enumerate(records) if r["cue"]]
        idx = sorted(set(range(0, len(records), every)[:max_frames - len(cue)]) | set(cue))
        if idx[-1] != len(records) - 1 and len(idx) < max_frames:
            idx.append(len(records) - 1)
        rows.append((resolve_task(task), records, idx, lag))
    ncols = max(len(r[2]) for r in rows)
    fig, axes = plt.subplots(len(rows), ncols, figsize=(1.25 * ncols, 1.55 * len(rows)),
                             squeeze=False)
    for r, (env_id, records, idx, lag) in enumerate(rows):
        for c in range(ncols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(idx):
                ax.axis("off")
                continue
            rec = records[idx[c]]
            amb, m = rec["info"]["ambiguous"], rec["info"]["num_intents"]
            draw_strip_cell(ax, rec["frame"], amb, f"t={idx[c]} z={rec['info']['intent']}"
                            + (f" M={m}" if amb else "") + (" cue" if rec["cue"] else ""))
            if rec["cue"]:
                ax.set_title(ax.get_title(), fontsize=6, color="darkorange")
        axes[r][0].set_ylabel(f"{TASKS[env_id].name}\nlag {lag}", fontsize=6)
    fig.suptitle("Expert episodes (seed %d) at the cue lag on the left. Red border: ambiguity "
                 "window (the frame alone leaves M continuations plausible); z: latent intent; "
                 "orange 'cue': the transient cue shows" % seed, fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=150)
    plt.close(fig)


def main(argv=None) -> None:
    """The filmstrip command line; a bad flag ends with one line ``error: ...`` and exit 2."""
    import cli_checks

    def lag(text: str):
        return text if text == "benchmark" else cli_checks.int_range(1, 100, "or 'benchmark'")(text)

    def draw(argv):
        parser = cli_checks.ArgumentParser(
            description="Draw a filmstrip of one expert episode per task, with the ambiguity "
                        "windows marked (red borders).")
        parser.add_argument("--task", default="all",
                            help="a task id or bare name, a family (%s), or 'all' (default)"
                                 % ", ".join(FAMILIES))
        parser.add_argument("--out", default="strip.png", help="PNG file to write")
        parser.add_argument("--seed", type=cli_checks.int_range(0, 2**32 - 1), default=0,
                            help="reset seed of the episode")
        parser.add_argument("--every", type=cli_checks.int_range(1), default=4, help="draw every N-th step")
        parser.add_argument("--size", type=cli_checks.int_range(16, 1024), default=128,
                            help="pixels per frame in the strip")
        parser.add_argument("--cue-lag", default="benchmark", type=lag,
                            help="'benchmark' (each task's benchmark_cue_lag, default) or an int in [1, 100]")
        args = parser.parse_args(argv)
        if args.task == "all":
            tasks = list(TASKS)
        elif args.task in FAMILIES:
            tasks = [k for k, s in TASKS.items() if s.family == args.task]
        elif args.task in TASKS or args.task in {s.name for s in TASKS.values()}:
            tasks = [resolve_task(args.task)]
        else:
            raise cli_checks.UsageError(f"--task={args.task!r}; accepted: 'all', a family ({', '.join(FAMILIES)}) "
                                        f"or a task ({', '.join(s.name for s in TASKS.values())}, or their ids)")
        cli_checks.check_output(args.out, cli_checks.IMAGE_FORMATS)
        draw_filmstrip(tasks, args.out, seed=args.seed, every=args.every, size=args.size,
                       cue_lag=args.cue_lag)
        print(f"wrote {args.out}")

    cli_checks.command(draw)(argv)


if __name__ == "__main__":
    main()
