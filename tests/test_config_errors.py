"""Bad configurations raise ``ValueError`` naming the offending field, at construction."""

from __future__ import annotations

import pytest

from envs_jax import make

BAD = [
    # (overrides, a word the message must contain)
    (dict(n_wolves=(8, 30), n_max=20), "n_wolves"),  # range above n_max
    (dict(n_wolves=0), "n_wolves"),
    (dict(n_wolves=(5, 3)), "n_wolves"),  # lo > hi
    (dict(n_wolves=(1.0, 2.0)), "n_wolves"),
    (dict(n_sheep=(1, 30)), "n_sheep"),
    (dict(n_max_sheep=5), "n_max_sheep"),  # fewer sheep slots than wolves to match
    (dict(n_max=0), "n_max"),
    (dict(map_size=10), "map_size"),  # 20 wolves of 2x2 do not fit
    (dict(map_size=2), "map_size"),
    (dict(map_size=16, n_max=4, n_wolves=4, walls=0.5), "map_size"),  # too many walls
    (dict(wolf_view=-1), "view"),
    (dict(sheep_view=-1), "view"),
    (dict(wolf_speed=-1), "speed"),
    (dict(sheep_speed=-0.5), "speed"),
    (dict(wolf_attack=-1), "attack"),
    (dict(wolf_width=0), "width"),
    (dict(walls=1.0), "walls"),
    (dict(walls=-0.1), "walls"),
    (dict(max_steps=0), "max_steps"),
    (dict(opponent="bogus"), "opponent"),
    (dict(opponent=3), "opponent"),
]


@pytest.mark.parametrize("overrides,word", BAD, ids=[f"{next(iter(o))}-{i}" for i, (o, _) in enumerate(BAD)])
def test_bad_config_raises(overrides, word):
    with pytest.raises(ValueError, match=word):
        make("pursuit", **overrides)


def test_unknown_option():
    with pytest.raises(ValueError, match="unknown") as e:
        make("pursuit", n_wolfs=3)
    assert "n_wolfs" in str(e.value)


def test_unknown_environment():
    with pytest.raises(ValueError, match="unknown environment") as e:
        make("no-such-world")
    assert "no-such-world" in str(e.value) and "pursuit" in str(e.value)


def test_good_configs_construct():
    # the boundaries of the checks above are accepted
    make("pursuit", n_wolves=(1, 20), n_max=20)
    make("pursuit", map_size=20, n_max=8, n_wolves=(2, 5))
    make("pursuit", wolf_view=0.0, walls=0.0, max_steps=1, opponent="flee")


NOT_INTEGERS = [
    (dict(n_wolves=2.5), "n_wolves"),  # TypeError: 'float' object is not iterable
    (dict(n_wolves=(2,)), "n_wolves"),  # ValueError: not enough values to unpack
    (dict(n_wolves=(1, 2, 3)), "n_wolves"),  # ValueError: too many values to unpack
    (dict(map_size=50.5), "map_size"),  # accepted; fails later inside reset
]


@pytest.mark.parametrize("overrides,word", NOT_INTEGERS, ids=[f"{next(iter(o))}-{i}" for i, (o, _) in
                                                               enumerate(NOT_INTEGERS)])
def test_malformed_sizes_raise_valueerror_naming_the_field(overrides, word):
    with pytest.raises(ValueError, match=word):
        make("pursuit", **overrides)
