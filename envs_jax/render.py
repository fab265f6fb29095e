"""Pictures and GIFs of the worlds.

:func:`frame` draws any grid-world state as an RGB image from the engine's id map: walls dark grey,
empty cells light, cells of the grid's kinds (water, balls, ...) pale tints of their own, every live
body a filled square of its ``width`` cells in its group's colour (group 0, the wolves, red; group 1,
the sheep, blue; further groups further colours), each body outlined so that touching bodies stay
apart. Dead and inactive slots are not drawn. A world without a grid draws itself: its ``draw(state) -> uint8
[H, W, 3]`` (the continuous intersection: roads and vehicles). :func:`rollout` plays an episode under
``jax.jit`` (random legal actions by default) and :func:`save_gif` writes the frames with pillow.

    python -m envs_jax.render pursuit --out pursuit.gif [--steps 100] [--seed 0] [--cell 4] [--set n_wolves=20]
"""

from __future__ import annotations

import argparse
import ast
import colorsys
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from envs_jax.core import Discrete, Env, TimeStep, sample_actions
from envs_jax.grid import Bodies, Grid

WALL = (64, 64, 64)
EMPTY = (236, 236, 230)
PALETTE = (
    (214, 48, 39),  # group 0: wolves
    (38, 110, 214),  # group 1: sheep
    (46, 160, 67),
    (240, 140, 20),
    (142, 68, 173),
    (22, 160, 160),
    (200, 60, 150),
    (140, 100, 50),
)
KIND_PALETTE = (
    (150, 205, 240),  # kind 0 (water in find-water): pale blue
    (245, 215, 120),
    (170, 225, 160),
    (235, 170, 200),
)
_EDGE = 0.55  # brightness of a body's outline relative to its fill


def kind_colour(i: int) -> tuple[int, int, int]:
    """Colour of the cells of kind ``i``: the fixed palette, then pale spread hues."""
    if i < len(KIND_PALETTE):
        return KIND_PALETTE[i]
    h = (i * 0.618033988749895 + 0.3) % 1.0
    return tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, 0.3, 0.95))


def group_colour(i: int) -> tuple[int, int, int]:
    """Colour of group ``i``: the fixed palette, then evenly spread hues."""
    if i < len(PALETTE):
        return PALETTE[i]
    h = (i * 0.618033988749895) % 1.0
    return tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, 0.75, 0.85))


def _bodies(state: Any) -> Bodies:
    """The :class:`Bodies` inside a state: ``state`` itself, ``.bodies``, or under ``.world`` / ``.inner``."""
    seen = [state]
    while seen:
        s = seen.pop(0)
        if isinstance(s, Bodies):
            return s
        b = getattr(s, "bodies", None)
        if isinstance(b, Bodies):
            return b
        seen += [c for c in (getattr(s, "world", None), getattr(s, "inner", None)) if c is not None]
    raise TypeError(f"no Bodies found in {type(state).__name__} (looked at .bodies, .world, .inner)")


def _lut(grid: Grid, alive: np.ndarray) -> np.ndarray:
    """Colour of every map id ``[n + 2, 3]``: slots by group (empty when not alive), then wall, empty."""
    lut = np.empty((grid.n + 2, 3), np.uint8)
    for gi, g in enumerate(grid.groups):
        lut[g.start: g.stop] = group_colour(gi)
    lut[: grid.n][~alive] = EMPTY
    lut[grid.wall] = WALL
    lut[grid.empty] = EMPTY
    return lut


def _inner(state: Any) -> Any:
    """The world state inside wrapper states (``EpisodeStats``' ``.inner``)."""
    while hasattr(state, "inner"):
        state = state.inner
    return state


def frame(env: Any, state: Any, cell: int = 6, outline: bool = True) -> np.ndarray:
    """RGB ``uint8 [H*cell, W*cell, 3]`` picture of a grid-world state (``env.grid`` gives the geometry).

    ``state`` may be the world state, a ``Match``, a wrapper's state or a bare :class:`Bodies`. With
    ``outline`` (and ``cell >= 3``) each body's border pixels are darkened. A world without ``grid`` draws
    itself with its ``draw(state)`` (``cell`` and ``outline`` are then unused); a world with neither raises
    ``NotImplementedError``.
    """
    if cell < 1:
        raise ValueError(f"cell must be >= 1, got {cell}")
    if not hasattr(env, "grid"):
        draw = getattr(env, "draw", None)
        if draw is None:
            raise NotImplementedError(f"{env.name} is not a grid world and has no draw(state): no frames to render")
        img = np.asarray(draw(_inner(state)))
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"{env.name}.draw must give uint8 [H, W, 3], got {img.dtype} {img.shape}")
        return img
    g: Grid = env.grid
    b = _bodies(state)
    flat = np.asarray(b.map)
    if flat.shape != (g.cells,):
        raise ValueError(f"map of shape {flat.shape} does not match the grid's {(g.cells,)} (batched state?)")
    alive = np.asarray(b.alive, bool)
    m = g.unpad(flat)
    m = m.astype(np.int64)
    lut = _lut(g, alive)
    h, w = m.shape
    img = np.empty((h, cell, w, cell, 3), np.uint8)
    rgb = lut[m]
    if g.kinds and b.kinds is not None:
        codes = g.unpad(np.asarray(b.kinds)).astype(np.int64)
        kind_lut = np.asarray([EMPTY, *(kind_colour(i) for i in range(len(g.kinds)))], np.uint8)
        floor = (m == g.empty) | ((m < g.n) & ~alive[np.minimum(m, g.n - 1)])
        rgb = np.where((floor & (codes > 0))[..., None], kind_lut[codes], rgb)
    img[...] = rgb[:, None, :, None, :]
    if outline and cell >= 3:
        body = (m < g.n) & alive[np.minimum(m, g.n - 1)]
        ids = np.where(body, m, -1)
        edge = (lut[m] * _EDGE).astype(np.uint8)
        pad = np.pad(ids, 1, constant_values=-2)
        sides = {  # a body cell whose neighbour on that side is another id
            "left": body & (pad[1:-1, :-2] != ids),
            "right": body & (pad[1:-1, 2:] != ids),
            "top": body & (pad[:-2, 1:-1] != ids),
            "bottom": body & (pad[2:, 1:-1] != ids),
        }
        for side, mask in sides.items():
            if side in ("left", "right"):
                j = 0 if side == "left" else cell - 1
                img[:, :, :, j] = np.where(mask[:, None, :, None], edge[:, None], img[:, :, :, j])
            else:
                i = 0 if side == "top" else cell - 1
                img[:, i] = np.where(mask[:, :, None, None], edge[:, :, None], img[:, i])
    return img.reshape(h * cell, w * cell, 3)


def random_policy(key: jax.Array, ts: TimeStep) -> jax.Array:
    """Uniformly random legal actions from ``ts.action_mask``."""
    logits = jnp.where(ts.action_mask, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits).astype(jnp.int32)


def rollout(env: Env, key: jax.Array, steps: int, policy: Callable[..., Any] | None = None, *,
            carry: Any = None, stateful: bool = False) -> list[Any]:
    """States of one episode: the reset state then one per step, up to ``steps`` steps or ``done``.

    ``policy(key, timestep) -> actions`` (random legal actions of the world's spec by default) runs inside ``jax.jit``
    together with ``env.step``, so it must be traceable. With ``stateful``, ``policy(key, timestep,
    carry) -> (actions, carry)`` carries a state from step to step (a recurrent agent's), starting
    from ``carry``.
    """
    if stateful and policy is None:
        raise ValueError("a stateful rollout needs a policy")
    if not stateful:
        def any_spec(k, ts):  # the world's action spec: discrete, continuous or mixed
            return sample_actions(env.action_spec, k, env.n_max, ts.action_mask)

        plain = (random_policy if isinstance(env.action_spec, Discrete) else any_spec) if policy is None else policy

        def policy(k, ts, c):
            return plain(k, ts), c

    @jax.jit
    def step(key, state, ts, carry):
        k_act, k_step = jax.random.split(key)
        actions, carry = policy(k_act, ts, carry)
        return *env.step(k_step, state, actions), carry

    k_reset, key = jax.random.split(key)
    state, ts = jax.jit(env.reset)(k_reset)
    states = [state]
    for k in jax.random.split(key, steps):
        state, ts, carry = step(k, state, ts, carry)
        states.append(state)
        if bool(ts.done):
            break
    return states


def save_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float = 10) -> int:
    """Write RGB frames as a looping GIF at ``path`` (atomically); returns the number of GIF frames.

    Consecutive identical frames become one longer frame (pillow would merge them anyway).
    """
    if not frames:
        raise ValueError("no frames to save")
    step_ms = 1000.0 / fps
    kept: list[np.ndarray] = []
    counts: list[int] = []
    for f in frames:
        if kept and np.array_equal(f, kept[-1]):
            counts[-1] += 1
        else:
            kept.append(np.asarray(f, np.uint8))
            counts.append(1)
    durations = [max(10, int(round(c * step_ms))) for c in counts]
    images = [Image.fromarray(f) for f in kept]
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".gif")
    try:
        with os.fdopen(fd, "wb") as fh:
            images[0].save(fh, format="GIF", save_all=True, append_images=images[1:],
                           duration=durations if len(durations) > 1 else durations[0], loop=0)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return len(images)


def _value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _overrides(items: Sequence[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        out[key.strip()] = _value(val.strip())
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: play one episode of a registered world and write it as a GIF."""
    from envs_jax.registry import list_envs, make

    p = argparse.ArgumentParser(prog="python -m envs_jax.render", description=__doc__.split("\n\n")[0])
    p.add_argument("env", choices=list_envs())
    p.add_argument("--out", default=None, help="GIF path (default: <env>.gif)")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cell", type=int, default=4, help="pixels per map cell")
    p.add_argument("--fps", type=float, default=10)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="world option, parsed as a Python literal (else a string); repeatable")
    args = p.parse_args(argv)
    out = args.out or f"{args.env}.gif"
    t0 = time.perf_counter()
    env = make(args.env, **_overrides(args.overrides))
    states = rollout(env, jax.random.PRNGKey(args.seed), args.steps)
    frames = [frame(env, s, cell=args.cell) for s in states]
    n = save_gif(frames, out, fps=args.fps)
    print(f"{out}: {n} frames ({len(states) - 1} steps, {time.perf_counter() - t0:.1f}s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
