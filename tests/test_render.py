"""The renderer: frames match the engine's map, rollouts stop at done, the CLI writes a GIF."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from PIL import Image

from envs_jax import AutoReset, EpisodeStats, make
from envs_jax.render import EMPTY, WALL, _bodies, frame, group_colour, main, rollout, save_gif

CELL = 5
SMALL = dict(map_size=16, n_max=4, n_wolves=3, n_sheep=2, walls=0.05)


@pytest.fixture(scope="module")
def env():
    return make("pursuit", **SMALL)


@pytest.fixture(scope="module")
def state(env):
    return env.init_state(jax.random.PRNGKey(0))


def _cropped(env, bodies):
    return env.grid.unpad(np.asarray(bodies.map))


def _centres(img, cell=CELL):
    return img[cell // 2:: cell, cell // 2:: cell]


def test_frame_shape_and_dtype(env, state):
    img = frame(env, state, cell=CELL)
    assert img.shape == (16 * CELL, 16 * CELL, 3) and img.dtype == np.uint8
    assert frame(env, state, cell=1).shape == (16, 16, 3)


def test_every_cell_has_the_colour_of_the_map(env, state):
    g = env.grid
    m = _cropped(env, state.world.bodies)
    centres = _centres(frame(env, state, cell=CELL))
    assert (m == g.wall).sum() > 4 * 15  # the border ring at least
    assert (centres[m == g.wall] == WALL).all()
    assert (centres[m == g.empty] == EMPTY).all()
    for gi, grp in enumerate(g.groups):
        on = (m >= grp.start) & (m < grp.stop)
        assert on.any()
        assert (centres[on] == group_colour(gi)).all()


def test_known_bodies_drawn_at_their_position(env, state):
    b = state.world.bodies
    img = frame(env, state, cell=CELL)
    wolf = env.grid.groups[0].body.width
    x, y = np.asarray(b.pos[0])
    block = img[y * CELL: (y + wolf) * CELL, x * CELL: (x + wolf) * CELL]
    inner = block[1:-1, 1:-1]  # the outline is darker
    assert (inner == group_colour(0)).all()
    assert (block[0, 0] < np.array(group_colour(0))).any()
    sx, sy = np.asarray(b.pos[env.grid.groups[1].start])
    assert tuple(img[sy * CELL + CELL // 2, sx * CELL + CELL // 2]) == group_colour(1)


def test_inactive_and_dead_slots_not_drawn(env, state):
    g = env.grid
    centres = _centres(frame(env, state, cell=CELL))
    # 3 of 4 wolf slots and 2 of 4 sheep slots are active
    assert (centres == group_colour(0)).all(-1).sum() == 3 * g.groups[0].body.width ** 2
    assert (centres == group_colour(1)).all(-1).sum() == 2
    # a slot marked dead is not drawn even if its id were still on the map
    b = state.world.bodies
    dead = b.replace(alive=b.alive.at[0].set(False))
    x, y = np.asarray(b.pos[0])
    c2 = _centres(frame(env, dead, cell=CELL))
    assert (c2[y: y + 2, x: x + 2] == EMPTY).all()
    assert (c2 == group_colour(0)).all(-1).sum() == 2 * 4


def test_bodies_found_under_wrappers(env):
    wrapped = EpisodeStats(AutoReset(env))
    st, _ = wrapped.reset(jax.random.PRNGKey(1))
    assert isinstance(_bodies(st), type(st.inner.world.bodies))
    np.testing.assert_array_equal(frame(wrapped, st), frame(env, st.inner))
    with pytest.raises(TypeError):
        _bodies(object())


def test_rollout_stops_at_done():
    env = make("pursuit", **SMALL, max_steps=4)
    states = rollout(env, jax.random.PRNGKey(0), steps=10)
    assert len(states) == 5
    assert [int(s.world.t) for s in states] == [0, 1, 2, 3, 4]


def test_rollout_with_policy(env):
    stay = env.grid.groups[0].body.noop
    policy = lambda key, ts: jax.numpy.full(ts.active.shape, stay, jax.numpy.int32)
    states = rollout(env, jax.random.PRNGKey(0), steps=3, policy=policy)
    np.testing.assert_array_equal(states[0].world.bodies.pos[:4], states[-1].world.bodies.pos[:4])


def test_save_gif_merges_repeats(tmp_path):
    a = np.zeros((4, 4, 3), np.uint8)
    b = np.full((4, 4, 3), 200, np.uint8)
    path = tmp_path / "x.gif"
    assert save_gif([a, a, b], path, fps=10) == 2
    with Image.open(path) as im:
        assert im.n_frames == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.gif"]  # no temp file left


def test_cli_writes_multi_frame_gif(tmp_path, capsys):
    out = tmp_path / "pursuit.gif"
    sets = [f"{k}={v}" for k, v in SMALL.items()] + ["opponent=flee"]
    assert main(["pursuit", "--out", str(out), "--steps", "10", "--cell", "3",
                 *[a for s in sets for a in ("--set", s)]]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed
    n = int(printed.split(": ")[1].split()[0])
    with Image.open(out) as im:
        assert im.size == (16 * 3, 16 * 3)
        assert im.n_frames == n > 1
        im.seek(0)
        rgb = np.asarray(im.convert("RGB"))
    assert tuple(rgb[1, 1]) == WALL  # the border ring survives the GIF palette
