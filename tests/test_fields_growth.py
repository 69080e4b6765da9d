"""Growth from the base (inf3dp_ros.fields.growth): the distance through the part from its base band."""

import numpy as np
import torch

from inf3dp_ros.fields.growth import base_distance
from inf3dp_ros.fields.guidance import grow_term


def _box(x, c, hw):
    q = np.abs(x - np.asarray(c)) - np.asarray(hw)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def _table(x):
    """Two legs (x = -0.6, 0.6, z -1..0) under a slab (z 0..0.3, x -0.8..0.8), and a floating block."""
    legs = np.minimum(_box(x, [-0.6, 0, -0.5], [0.1, 0.1, 0.5]), _box(x, [0.6, 0, -0.5], [0.1, 0.1, 0.5]))
    slab = _box(x, [0, 0, 0.15], [0.8, 0.2, 0.15])
    island = _box(x, [0, 0.6, 0.7], [0.1, 0.1, 0.1])
    return np.minimum(np.minimum(legs, slab), island)


def test_growth_goes_up_the_legs_and_in_from_them_under_the_slab():
    bd = base_distance(_table, -0.95, res=80)
    d = bd.direction(np.array([[-0.6, 0, -0.5], [0.6, 0, -0.5], [-0.3, 0, 0.05], [0.3, 0, 0.05]]))
    assert d[0, 2] > 0.95 and d[1, 2] > 0.95  # up the legs
    assert d[2, 0] > 0.7 and d[3, 0] < -0.7  # under the slab's middle: in from each leg, not out from the middle
    # distance through the part: up a leg (about 1.0 from the band at -0.95 plus the leg top) then across
    dist = bd.distance(np.array([[-0.6, 0, -0.5], [0.0, 0, 0.05]]))
    assert abs(dist[0] - 0.45) < 0.06
    assert dist[1] + 0.1 > 0.95 + 0.5 and dist[1] < 0.95 + 0.7  # longer than straight up: it goes round
    # a piece not connected to the base has no growth direction (the term leaves it alone)
    assert np.all(bd.direction(np.array([[0, 0.6, 0.7]])) == 0)
    assert np.isnan(bd.distance(np.array([[0, 0.6, 0.7]])))[0]


def test_grow_term_penalises_only_growth_back_towards_the_base():
    grow = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
    gr = torch.tensor([[2.0, 0, 0], [0, 3.0, 0], [-1.0, 0, 0], [-1.0, 0, 0]])
    t = grow_term(gr, grow)
    assert torch.allclose(t, torch.tensor([0.0, 0.0, 1.0, 0.0]))
