"""Behaviour cloning: demonstrations recorded from a model, written and read back in the documented format (and
refused for a world they do not fit); ml-agents' separate BC step copies an expert's actions from a tiny dataset;
training with BC mixed in, separately or as one combined loss, with the strength annealed."""

import jax
import numpy as np
import pytest

import envs_jax
from jaxmarl_lab import demos
from jaxmarl_lab.learners.poca import POCAConfig
from jaxmarl_lab.learners.poca import make_train as make_poca
from jaxmarl_lab.learners.ppo import PPOConfig, make_train

SMALL = dict(num_envs=4, rollout_len=5, total_steps=60, epochs=1, minibatches=2, hidden=16, torso="mlp")


def _reach(**kw):
    return envs_jax.make("reach", n_agents=(1, 2), n_max=3, max_steps=5, **kw)


@pytest.fixture(scope="module")
def expert(tmp_path_factory):
    """A model (a PPO actor at its random initialisation: a policy another actor of its shape can copy exactly)
    and 480 steps of its greedy play on the mixed-action reach world, saved."""
    env = _reach()
    tr = make_train(PPOConfig(**SMALL), env)
    params = jax.jit(tr.init)(jax.random.key(3)).params
    path = tmp_path_factory.mktemp("demos") / "expert.npz"
    rec = demos.record(tr, params, jax.random.key(4), steps=480, path=path, num_envs=16)
    return dict(env=env, trainer=tr, params=params, path=path, recorded=rec)


def test_recorded_demonstrations_round_trip_in_the_documented_format(expert):
    env, rec = expert["env"], expert["recorded"]
    with np.load(expert["path"]) as f:
        assert {"obs", "active", "mask", "action.move", "action.stop", "world", "spec", "episodes",
                "returns"} <= set(f.files)
        assert str(f["world"]) == "reach" and int(f["episodes"]) == 96  # 16 envs x 30 steps
    back = demos.load(expert["path"], env)
    rows = back["obs"].shape[0]
    assert rows == 480  # every step has an active agent
    assert back["obs"].shape == (rows, 3, 4) and back["active"].shape == (rows, 3)
    assert back["mask"].shape == (rows, 3, 2)
    assert back["action"]["move"].shape == (rows, 3, 2) and back["action"]["stop"].dtype == np.int32
    np.testing.assert_array_equal(back["action"]["stop"], rec["action"]["stop"])
    assert np.abs(back["action"]["move"]).max() <= 1.0  # as the world got them: clipped to the box


def test_demonstrations_that_do_not_fit_the_world_are_refused(expert, tmp_path):
    with pytest.raises(ValueError, match="action spec"):
        demos.load(expert["path"], _reach(continuous_only=True))
    with pytest.raises(ValueError, match="shape"):
        demos.load(expert["path"], envs_jax.make("reach", n_agents=(1, 2), n_max=4, max_steps=5))
    with pytest.raises(ValueError, match="no demonstrations file"):
        demos.load(tmp_path / "nothing.npz", expert["env"])
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a file written"):
        demos.load(tmp_path / "other.npz", expert["env"])


def test_the_bc_step_reaches_the_experts_actions(expert):
    env = expert["env"]
    tr = make_train(PPOConfig(**SMALL, bc_demos=str(expert["path"]), lr=3e-3), env)
    state = jax.jit(tr.init)(jax.random.key(11))  # another initialisation than the expert's

    @jax.jit
    def clone(params, opt, key):
        def step(carry, k):
            params, opt = carry
            params, opt, info = tr.bc_update(params, opt, k, 3e-3)
            return (params, opt), info["bc_loss"].mean()
        return jax.lax.scan(step, (params, opt), jax.random.split(key, 150))

    (params, _), losses = clone(state.params, state.bc_opt, jax.random.key(12))
    assert float(losses[-10:].mean()) < float(losses[:10].mean())
    d = tr.demos
    got = tr.policy(params, d["obs"], d["mask"])
    active = np.asarray(d["active"])
    stop = np.asarray(got["stop"].mode())[active]
    assert (stop == np.asarray(d["action"]["stop"])[active]).mean() > 0.97
    err = np.asarray(got["move"].mean - d["action"]["move"])[active]
    assert float(np.sqrt((err**2).mean())) < 0.1  # the expert's moves are spread over [-1, 1]


@pytest.mark.parametrize("combined", [False, True])
def test_training_with_bc_mixed_in_anneals_its_strength(expert, combined):
    cfg = POCAConfig(**dict(SMALL, total_steps=100), embed=8, heads=2, bc_demos=str(expert["path"]),
                     bc_strength=0.5, bc_steps=60, bc_combined=combined)
    tr = make_poca(cfg, expert["env"])
    state, m = jax.jit(tr.train)(jax.random.key(0))
    np.testing.assert_allclose(m["bc_weight"], [0.5, 1 / 3, 1 / 6, 0.0, 0.0], atol=1e-6)  # 20 env-steps an update
    assert np.isfinite(np.asarray(m["bc_loss"])).all() and np.isfinite(np.asarray(m["loss"])).all()
    assert (state.bc_opt is None) == combined


def test_bad_bc_configs_are_refused(expert):
    for kw, field in ((dict(bc_strength=-1.0), "bc_strength"), (dict(bc_batch=0), "bc_batch"),
                      (dict(bc_demos="x.npz", recurrent="gru"), "recurrent")):
        with pytest.raises(ValueError, match=field):
            PPOConfig(**kw)
    with pytest.raises(ValueError, match="no demonstrations file"):
        make_train(PPOConfig(bc_demos="/nonexistent.npz"), expert["env"])


def test_a_scripted_policy_is_recorded_driving_the_learning_team(tmp_path):
    env = envs_jax.make("swarm", opponent="idle", max_steps=8)
    rec = demos.record_scripted(env, "charge", jax.random.key(0), steps=32, path=tmp_path / "charge.npz", num_envs=4)
    back = demos.load(tmp_path / "charge.npz", env)
    assert back["obs"].shape == (32, 3, env.obs_shape[0]) and set(back["action"]) == {"drive", "fire"}
    # the script's actions: the drive within its box, fire only where the mask allows it; 4 fights of 8 steps, ties
    assert np.abs(back["action"]["drive"]).max() <= 1.0
    assert np.take_along_axis(back["mask"], back["action"]["fire"][..., None], -1).all()
    assert rec["episodes"] == 4 and rec["metrics"]["tie"] == 1.0
    with pytest.raises(ValueError, match="no scripted policy 'flee' for either team"):
        demos.record_scripted(envs_jax.make("pursuit", map_size=20, n_wolves=2, n_max=2), "flee", jax.random.key(0), 8)
    with pytest.raises(ValueError, match="not a two-team world"):
        demos.record_scripted(_reach(), "charge", jax.random.key(0), 8)


def test_bc_leaves_out_demonstrated_actions_the_mask_forbids():
    import jax.numpy as jnp

    from jaxmarl_lab.learners.losses import bc_loss
    from jaxmarl_lab.networks.policy import NEG, Categorical

    dist = Categorical.from_logits(jnp.array([[0.0, NEG], [0.0, 0.0]]))  # agent 0 may not fire
    loss = bc_loss(dist, jnp.array([1, 1]), jnp.array([True, True]), jax.random.key(0))
    np.testing.assert_allclose(loss, np.log(2.0) / 2, rtol=1e-6)  # agent 1's -log 0.5, agent 0's left out
