"""Self-play (``PPOConfig.self_play``): the pool of past policies, the opponents drawn from it, and a tiny
coordination game that only self-play can learn.

``Meet`` is a one-step two-team game: each team's one agent picks one of three doors and both are paid 1 when
they pick the same door. Against a uniformly random opponent every door pays 1/3; against itself the policy
settles on one door and both are paid 1 every time, the game's optimum."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import envs_jax
from envs_jax.core import View
from envs_jax.teams import Team, TeamStep, TwoTeamEnv
from jaxmarl_lab.experiment.checkpoints import play_matches
from jaxmarl_lab.learners.evaluate import state_field
from jaxmarl_lab.learners.poca import POCAConfig
from jaxmarl_lab.learners.poca import make_train as make_poca
from jaxmarl_lab.learners.ppo import PPOConfig, make_train

DOORS = 3


@struct.dataclass
class MeetWorld:
    t: jax.Array


class Meet(TwoTeamEnv):
    """Two teams of one agent; both are paid 1 when they pick the same door (one step)."""

    name = "meet"
    obs_dtype = jnp.float32

    def __init__(self, opponent="random"):
        self.cfg = SimpleNamespace(max_steps=1)
        self.max_steps = 1
        teams = tuple(Team(name, 1, (2,), DOORS, (1, 1)) for name in ("a", "b"))
        self._set_teams(teams, "a", opponent)

    def init_world(self, key):
        return MeetWorld(t=jnp.zeros((), jnp.int32))

    def transition_teams(self, key, world, actions_0, actions_1):
        paid = (actions_0[0] == actions_1[0]).astype(jnp.float32)
        return world.replace(t=world.t + 1), TeamStep(rewards=(paid[None], paid[None]), terminated=jnp.asarray(True),
                                                      truncated=jnp.asarray(False), info={})

    def observe_team(self, world, team, with_obs=True):
        return View(obs=jnp.ones((1, 2), jnp.float32), active=jnp.ones(1, bool), action_mask=jnp.ones((1, DOORS), bool))


CFG = dict(num_envs=32, rollout_len=4, epochs=2, minibatches=2, lr=1e-2, hidden=16, torso="mlp", ent_coef=0.0,
           agent_id=False)


def test_only_self_play_learns_to_meet():
    """The optimum (1 per episode) is reached by self-play; against the random opponent the return stays 1/3."""
    late = {}
    for self_play in (0, 4):
        cfg = PPOConfig(**CFG, total_steps=10_000, self_play=self_play, self_play_save=256, self_play_swap=128)
        _, m = jax.jit(make_train(cfg, Meet()).train)(jax.random.key(0))
        late[self_play] = float(np.mean(m["return"][-len(m["return"]) // 5:]))
    assert late[4] > 0.9
    assert abs(late[0] - 1 / DOORS) < 0.1


def test_the_pool_keeps_the_newest_policies_and_the_opponents_come_from_it():
    cfg = PPOConfig(**CFG, total_steps=10_000, self_play=2, self_play_save=128, self_play_swap=128,
                    self_play_latest=0.0)
    tr = make_train(cfg, Meet())
    assert (tr.save_every, tr.swap_every) == (1, 1)
    update = jax.jit(lambda s: tr.update(s)[0])
    states = [jax.jit(tr.init)(jax.random.key(0))]
    for _ in range(3):
        states.append(update(states[-1]))
    pool = states[-1].pool  # saved at updates 1 and 2 into slots 1 and 0: the policies after 1 and 2 updates
    assert int(pool["count"]) == 3
    leaves = [[np.asarray(x) for x in jax.tree.leaves(tr.policy_params(s.params))] for s in states]
    stored = [np.asarray(x) for x in jax.tree.leaves(pool["params"])]
    for slot, after in ((1, 1), (0, 2)):
        for got, want in zip(stored, leaves[after], strict=True):
            np.testing.assert_array_equal(got[slot], want)
    # every env's opponent at the third update's draw: a policy of the pool, never the current one
    opponents = [np.asarray(x) for x in jax.tree.leaves(tr.env.opponent_params(states[-1].env_state))]
    for e in range(cfg.num_envs):
        assert any(all(np.array_equal(a[e], b) for a, b in zip(opponents, leaves[k], strict=True)) for k in (1, 2)), e
    # latest = 1: the current policy everywhere
    tr = make_train(PPOConfig(**{**cfg.to_dict(), "self_play_latest": 1.0}), Meet())
    s = jax.jit(tr._draw_opponents)(states[1])
    for got, want in zip(jax.tree.leaves(tr.env.opponent_params(s.env_state)), jax.tree.leaves(s.params["actor"]),
                         strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.broadcast_to(np.asarray(want), got.shape))


def test_self_play_on_the_swarm_plays_the_policy_on_the_green_side():
    env = envs_jax.make("swarm", opponent="charge", max_steps=50)
    tr = make_poca(POCAConfig(num_envs=4, rollout_len=8, total_steps=64, epochs=1, minibatches=2, hidden=16, embed=8,
                              heads=2, torso="mlp", agent_id=False, self_play=2), env)
    assert tr.base.opponent is env.opponent  # tested against the world's own opponent, trained against itself
    s = jax.jit(tr.init)(jax.random.key(0))
    assert jax.tree.structure(tr.env.opponent_params(s.env_state)) == jax.tree.structure(tr.policy_params(s.params))

    @jax.jit
    def both(s):  # the opponent's greedy actions on green's view, and the learner's own on the same view
        green = env.observe_team(state_field(jax.tree.map(lambda x: x[0], s.env_state), "world"), 1)
        theirs = tr.opponent_policy(greedy=True)(tr.policy_params(s.params), green.obs, green.action_mask,
                                                 jax.random.key(1))
        ts = SimpleNamespace(obs=green.obs[None], action_mask=green.action_mask[None], active=green.active[None])
        return theirs, tr.act(s.params, ts, jax.random.key(1), greedy=True)[0]

    theirs, mine = both(s)
    np.testing.assert_allclose(np.asarray(theirs["drive"]), np.asarray(mine["drive"][0]))
    assert np.abs(np.asarray(theirs["drive"])).max() <= 1.0


def test_self_play_options_are_checked():
    with pytest.raises(ValueError, match="self_play must be"):
        PPOConfig(self_play=-1)
    with pytest.raises(ValueError, match="self_play_latest"):
        PPOConfig(self_play=2, self_play_latest=1.5)
    with pytest.raises(ValueError, match="recurrent"):
        PPOConfig(self_play=2, recurrent="gru")
    with pytest.raises(ValueError, match="teams are alike"):
        make_train(PPOConfig(self_play=2), envs_jax.make("pursuit", map_size=12, n_max=2, n_wolves=2))
    with pytest.raises(ValueError, match="teams are alike"):
        make_train(PPOConfig(self_play=2), envs_jax.make("reach"))


def test_head_to_head_matches_play_each_pair_of_policies():
    """``play_matches``: pair m's first policy on the learning team, its second on the other, greedy both."""
    tr = make_train(PPOConfig(**CFG, total_steps=1_000), Meet())
    params = jax.jit(tr.init)(jax.random.key(0)).params

    def door(d):  # the policy that always picks door d: a large bias on its logit
        def set_bias(path, x):
            last = x.shape == (DOORS,) and "bias" in jax.tree_util.keystr(path)
            return x.at[d].add(20.0) if last else x
        return jax.tree_util.tree_map_with_path(set_bias, params)

    stack = lambda *ps: jax.tree.map(lambda *x: np.stack(x), *ps)  # noqa: E731
    out = play_matches(tr, tr, Meet(), stack(door(0), door(1), door(2)), stack(door(0), door(2), door(2)), 4, 0)
    np.testing.assert_array_equal(out["return"], [[1.0] * 4, [0.0] * 4, [1.0] * 4])
