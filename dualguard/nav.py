"""The paper's planar-navigation example (Sec. IV): a Dubins car among circular obstacles.

Everything here is a library function; ``dualguard nav`` (``tools/nav_tool.py``) wires
it to the command line. Episodes run as one jitted closed loop: ``lax.scan`` over
control steps inside ``vmap`` over episodes, so no host round trip per step.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import mppi, reach
from dualguard.dynamics import DubinsCar, coerce_number_fields, is_integer
from dualguard.grid import GridSpec, ValueGrid
from dualguard.reach import SolverConfig
from dualguard.tasks import NavigationTask


OBSTACLE_FORMAT = ('{"x": [...], "y": [...], "r": [...]} or {"obstacles": [[x, y, r], ...]}, '
                   'optionally with "half_size": h')


def default_model() -> DubinsCar:
    """The authors' Dubins set-up: 2 m/s, turn rate within +-3 rad/s, no disturbance."""
    return DubinsCar(speed=2.0, turn_rate_max=3.0)


@dataclasses.dataclass(frozen=True)
class NavWorld:
    """A square arena with circular obstacles.

    Attributes:
        obstacles: ``(n, 3)`` rows ``(x, y, r)``.
        half_size: the arena is ``[-half_size, half_size]^2``; its walls are failure too.
    """

    obstacles: np.ndarray
    half_size: float = 5.0
    source: str = "random"

    def __post_init__(self):
        obs = np.asarray(self.obstacles, np.float64)
        if obs.ndim != 2 or obs.shape[1] != 3 or obs.shape[0] == 0:
            raise ValueError(f"{self.source}: obstacles must be a non-empty list of (x, y, r), got shape {obs.shape}")
        if not np.all(np.isfinite(obs)) or np.any(obs[:, 2] <= 0):
            raise ValueError(f"{self.source}: obstacles must be finite with positive radii")
        try:
            coerce_number_fields(self, ("half_size",))
        except ValueError as err:
            raise ValueError(f"{self.source}: {err}") from None
        if not (math.isfinite(self.half_size) and self.half_size > 0):
            raise ValueError(f"{self.source}: half_size must be finite and positive, got {self.half_size!r}")
        object.__setattr__(self, "obstacles", obs)

    @property
    def arena(self) -> tuple[float, float, float, float]:
        h = self.half_size
        return (-h, -h, h, h)

    @classmethod
    def random(cls, seed: int, num_obstacles: int = 25, size: float = 10.0,
               radius_range: tuple[float, float] = (0.2, 0.9)) -> "NavWorld":
        """``num_obstacles`` discs placed uniformly in a ``size x size`` arena (deterministic per seed)."""
        if not is_integer(num_obstacles) or num_obstacles < 1:
            raise ValueError(f"num_obstacles must be an integer >= 1, got {num_obstacles!r}")
        rng = np.random.default_rng(seed)
        h = size / 2
        xy = rng.uniform(-h * 0.9, h * 0.9, size=(num_obstacles, 2))
        r = rng.uniform(*radius_range, size=(num_obstacles, 1))
        return cls(np.concatenate([xy, r], 1), h, f"random(seed={seed}, num_obstacles={num_obstacles})")

    @classmethod
    def from_file(cls, path) -> "NavWorld":
        """JSON with ``{"x": [...], "y": [...], "r": [...]}`` (the authors' format) or
        ``{"obstacles": [[x, y, r], ...]}``, either with an optional ``"half_size": h``."""
        path = pathlib.Path(path)
        try:
            data = json.loads(path.read_text(), parse_int=float)  # a huge integer becomes inf
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: cannot read obstacle file ({err})") from err

        def bad(problem):
            return ValueError(f"{path}: {problem}; expected {OBSTACLE_FORMAT}")

        if not isinstance(data, dict):
            raise bad(f"the top level must be a JSON object, got {json.dumps(data)[:40]}")
        if "obstacles" in data:
            rows = data["obstacles"]
            if not (isinstance(rows, list) and all(_numbers(row, 3) for row in rows)):
                raise bad("'obstacles' must be a list of [x, y, r] number triples")
            obs = np.asarray(rows, np.float64).reshape(-1, 3)
        elif {"x", "y", "r"} <= set(data):
            if not all(_numbers(data[k]) for k in ("x", "y", "r")):
                raise bad("'x', 'y' and 'r' must be lists of numbers")
            if not len(data["x"]) == len(data["y"]) == len(data["r"]):
                raise bad("the x, y and r lists differ in length")
            obs = np.stack([np.asarray(data[k], np.float64) for k in ("x", "y", "r")], -1)
        else:
            raise bad("no key 'obstacles' nor keys 'x', 'y', 'r'")
        half_size = data.get("half_size", 5.0)
        if not _numbers([half_size]):
            raise bad(f"'half_size' must be a number, got {half_size!r}")
        return cls(obs, float(half_size), str(path))

    def task(self, goal, **weights) -> NavigationTask:
        weights = {"position_weight": 1.0, "control_weight": 0.0, **weights}
        return NavigationTask.create(goal, self.obstacles, arena=self.arena, **weights)

    def describe(self) -> dict:
        return {"obstacles": self.obstacles.tolist(), "half_size": self.half_size}


def _numbers(value, length: int | None = None) -> bool:
    """``value`` is a JSON list of numbers (not booleans), of ``length`` items if given."""
    return (isinstance(value, list) and (length is None or len(value) == length)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))


def check_resolution(resolution, name: str = "resolution") -> tuple[int, int, int]:
    """``resolution`` as three node counts (x, y, theta), each >= 2, at most ``reach.MAX_GRID_NODES`` in all;
    ``name`` is what an error calls it."""
    res = tuple(resolution)
    if len(res) != 3 or not all(is_integer(n) and n >= 2
                                for n in res):
        raise ValueError(f"{name} must be three node counts (x, y, theta), each >= 2, got {res}")
    total = math.prod(int(n) for n in res)
    if total > reach.MAX_GRID_NODES:
        raise ValueError(f"{name} {' x '.join(str(n) for n in res)} is {total:,} grid nodes, "
                         f"more than the limit of {reach.MAX_GRID_NODES:,}")
    return tuple(int(n) for n in res)


def grid_spec(world: NavWorld, resolution: tuple[int, int, int]) -> GridSpec:
    """The BRT grid: the arena plus 0.5 m margin, theta periodic."""
    resolution = check_resolution(resolution)
    m = world.half_size + 0.5
    return GridSpec.from_bounds((-m, -m, -math.pi), (m, m, math.pi), resolution, (False, False, True))


def check_grid_covers(world: NavWorld, spec: GridSpec, source) -> None:
    """Raises ValueError (naming ``source``) unless ``spec`` spans the arena's x-y box (theta is periodic)."""
    h, tol = world.half_size, 1e-6 * (1.0 + world.half_size)
    if all(spec.lo[a] <= -h + tol and spec.hi[a] >= h - tol for a in (0, 1)):
        return
    raise ValueError(f"{source}: value grid covers x [{spec.lo[0]:.4g}, {spec.hi[0]:.4g}], "
                     f"y [{spec.lo[1]:.4g}, {spec.hi[1]:.4g}], but the arena is x, y in [{-h:.4g}, {h:.4g}]; "
                     "the grid must cover the whole arena")


def failure_values(world: NavWorld, spec: GridSpec) -> np.ndarray:
    """``l`` at the grid nodes (obstacles and walls)."""
    task = world.task((0.0, 0.0))
    nodes = spec.nodes()
    parts = tuple(jnp.asarray(nodes[..., i], jnp.float32) for i in range(3))
    return np.asarray(task.failure_margin(parts), np.float32)


def brt_recipe(world: NavWorld, model, spec: GridSpec, solver: SolverConfig) -> dict:
    return {"kind": "nav_brt", "algorithm": reach.BRT_ALGORITHM,
            "solver_library": reach.SOLVER_LIBRARY, "world": world.describe(), "model": model.reach_params(),
            "grid": spec.to_dict(), "solver": dataclasses.asdict(solver)}


_EPISODE_STREAM = 1  # sample_episodes' random stream, apart from NavWorld.random's (stream 0: the bare seed)


def sample_episodes(world: NavWorld, guard: ValueGrid, n: int, seed: int, min_distance: float = 4.0,
                    start_value: float = 0.3):
    """Random start states (``V > start_value``) and goals (free, ``>= min_distance`` away).

    Returns:
        ``starts (n, 3)`` and ``goals (n, 2)`` float32.

    Raises:
        RuntimeError: ``1000 n`` draws found fewer than ``n`` pairs; it names the world's
            source (obstacle file, or random field and its seed) and ``seed``.
    """
    # A stream of its own: with the bare seed, a random world of the same seed would
    # hand its obstacle coordinates out again as start and goal coordinates.
    rng = np.random.default_rng((seed, _EPISODE_STREAM))
    task = world.task((0.0, 0.0))
    h = world.half_size * 0.9
    starts, goals = [], []
    tries = 0
    while len(starts) < n:
        tries += 1
        if tries > 1000 * n:
            raise RuntimeError(f"{world.source}: could not place {n} start/goal pairs with episode seed {seed} "
                               f"(start V > {start_value:g}, goal {min_distance:g} m away and clear of obstacles): "
                               f"the arena is too cluttered")
        s = np.array([*rng.uniform(-h, h, 2), rng.uniform(-math.pi, math.pi)])
        g = rng.uniform(-h, h, 2)
        if np.hypot(*(s[:2] - g)) < min_distance:
            continue
        if float(guard.value(jnp.asarray(s, jnp.float32))) <= start_value:
            continue
        if float(task.failure_margin(tuple(jnp.asarray([g[0], g[1], 0.0]))) ) <= 0.3:
            continue
        starts.append(s)
        goals.append(g)
    return np.asarray(starts, np.float32), np.asarray(goals, np.float32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """Per-episode outcome arrays (leading axis = episodes).

    Attributes:
        crashed, reached: ``(N,)`` bool.
        steps: ``(N,)`` control steps taken until the episode ended.
        cost: ``(N,)`` accumulated running cost of the executed trajectory.
        min_margin: ``(N,)`` smallest failure margin along the run.
        interventions: ``(N,)`` steps where the output filter acted.
        trajectory: ``(N, T + 1, 3)`` states (frozen after the episode ends).
    """

    crashed: jax.Array
    reached: jax.Array
    steps: jax.Array
    cost: jax.Array
    min_margin: jax.Array
    interventions: jax.Array
    trajectory: jax.Array


def run_episodes(config: mppi.MPPIConfig, guard: ValueGrid, world: NavWorld, starts, goals, num_steps: int,
                 seed: int = 0, goal_radius: float = 0.1, disturbance: bool = False) -> EpisodeResult:
    """Closed loop of ``config`` on every (start, goal) pair ``(N, 3)``, ``(N, 2)``, batched
    and jitted (:data:`run_batch`)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), np.shape(starts)[0])
    return run_batch(config, num_steps, float(goal_radius), bool(disturbance), jnp.asarray(starts),
                     jnp.asarray(goals), keys, guard, world.task((0.0, 0.0)))


def _run_batch_impl(config, num_steps, goal_radius, disturbance, starts, goals, keys, guard, base_task):
    """The episodes of :func:`run_episodes`, one ``vmap`` lane each; the planner runs as
    ``config.for_batch`` of their number (the GPU kernel's layout for a large batch)."""
    config = config.for_batch(starts.shape[0])
    model = config.model
    dmax = jnp.asarray(model.disturbance_max, jnp.float32)

    def one(start, goal, key, guard, base_task):
        task = dataclasses.replace(base_task, goal=goal)
        state = mppi.init(config, key)

        def body(carry, step_key):
            x, st, done, crashed, reached, steps, cost, min_margin, interventions = carry
            st_new, u, info = mppi.plan(config, st, x, guard, task)
            d = jax.random.uniform(step_key, (model.nd,), minval=-1.0, maxval=1.0) * dmax if disturbance else None
            x_new = model.step(x, u, d, config.dt)
            xp = tuple(x_new[i] for i in range(3))
            margin = task.failure_margin(xp)
            live = ~done
            x_out = jnp.where(live, x_new, x)
            crashed_new = crashed | (live & (margin <= 0))
            reached_new = reached | (live & (jnp.sqrt(task.goal_distance_sq(xp)) < goal_radius))
            cost = cost + jnp.where(live, task.stage_cost(xp, tuple(u[i] for i in range(model.nu))), 0.0)
            carry = (x_out, st_new, done | crashed_new | reached_new, crashed_new, reached_new,
                     steps + live.astype(jnp.int32), cost, jnp.where(live, jnp.minimum(min_margin, margin), min_margin),
                     interventions + (live & info.output_filtered).astype(jnp.int32))
            return carry, x_out

        init_carry = (start, state, jnp.array(False), jnp.array(False), jnp.array(False), jnp.int32(0),
                      jnp.float32(0.0), jnp.float32(jnp.inf), jnp.int32(0))
        step_keys = jax.random.split(jax.random.fold_in(key, 1), num_steps)
        final, xs = jax.lax.scan(body, init_carry, step_keys)
        _, _, _, crashed, reached, steps, cost, min_margin, interventions = final
        return EpisodeResult(crashed, reached, steps, cost, min_margin, interventions,
                             jnp.concatenate([start[None], xs], 0))

    return jax.vmap(one, in_axes=(0, 0, 0, None, None))(starts, goals, keys, guard, base_task)


run_batch = jax.jit(_run_batch_impl, static_argnums=(0, 1, 2, 3))
