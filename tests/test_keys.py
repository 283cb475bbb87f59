"""Keys round trip and describe themselves."""

import pytest

from hiball_graph import keys


@pytest.mark.parametrize(
    ("make", "kind"), [(keys.X, "pose"), (keys.L, "led"), (keys.V, "velocity"), (keys.T, "bar")]
)
def test_round_trip(make, kind):
    for i in (0, 1, 2799, 123456):
        assert keys.parse(make(i)) == (kind, i)


def test_distinct_and_described():
    assert len({keys.X(3), keys.L(3), keys.V(3), keys.T(3)}) == 4
    assert keys.describe(keys.L(1393)) == "LED 1393"


def test_foreign_key_rejected():
    import gtsam

    with pytest.raises(ValueError, match="not a hiball-graph key"):
        keys.parse(gtsam.symbol("q", 1))
