"""The RBF network: layouts, and the vectorised evaluation against a plain loop."""

import numpy as np
import pytest

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.rbf import RBFNetwork, RBFParams


def naive(params, centers, Z):
    s = np.empty(len(centers))
    for j, mu in enumerate(centers):
        d = (Z - mu) * params.input_scale
        s[j] = np.exp(-np.dot(d, d) / params.width)
    return s


@pytest.mark.parametrize('layout', ['literal', 'grid', 'halton', 'random'])
def test_vectorised_evaluation_matches_the_definition(layout):
    kw = dict(grid_inputs=(1, 2)) if layout == 'grid' else {}
    p = RBFParams(nodes=64, centers=layout, width=2.0, input_scale=np.linspace(0.5, 1.5, 12),
                  range_low=-np.ones(12), range_high=2 * np.ones(12), seed=3, **kw)
    net = RBFNetwork(p)
    Z = np.random.default_rng(0).normal(size=(5, 12))
    S = net(Z)
    assert S.shape == (5, 64)
    for k in range(5):
        assert np.allclose(S[k], naive(p, net.centers, Z[k]), rtol=1e-12, atol=1e-300)


def test_literal_layout_makes_every_node_the_same_node():
    net = RBFNetwork(RBFParams())
    S = net(np.full(12, 0.3))
    assert np.all(S == S[0]) and S[0] == pytest.approx(np.exp(-12 * 0.09 / 25))


def test_spread_layouts_stay_in_their_box_and_are_reproducible():
    for layout in ('halton', 'random'):
        p = RBFParams(nodes=100, centers=layout, range_low=np.arange(12.0),
                      range_high=np.arange(12.0) + 1, seed=7)
        c = p.make_centers()
        assert np.all(c >= p.range_low) and np.all(c <= p.range_high)
        assert np.array_equal(c, p.make_centers())
        assert len(np.unique(c, axis=0)) == 100


def test_grid_spans_the_chosen_inputs():
    p = RBFParams(nodes=16, centers='grid', grid_inputs=(1, 2), range_low=-np.ones(12),
                  range_high=np.ones(12))
    c = p.make_centers()
    assert sorted(set(c[:, 1])) == pytest.approx([-1, -1 / 3, 1 / 3, 1])
    assert np.all(c[:, 0] == 0) and np.all(c[:, 3:] == 0)


@pytest.mark.parametrize('kw,msg', [
    (dict(nodes=0), 'nn.nodes must be an integer >= 1, got 0'),
    (dict(centers='ring'), "nn.centers must be one of .* got 'ring'"),
    (dict(width=-1.0), r'nn.width \(eta\^2\) must be finite and > 0, got -1.0'),
    (dict(input_scale=np.ones(3)), 'nn.input_scale must have length 12, got length 3'),
    (dict(centers='grid', nodes=10, grid_inputs=(0, 1)), 'perfect power'),
])
def test_bad_settings_name_the_field(kw, msg):
    with pytest.raises(ParameterError, match=msg):
        RBFParams(**kw)


def test_params_compare_by_value_with_array_fields():
    a = RBFParams(input_scale=np.ones(12))
    assert a == RBFParams(input_scale=np.ones(12))
    assert a != RBFParams(input_scale=np.full(12, 2.0))


def test_input_scale_multiplies_zero_ignores_an_input_and_two_halves_the_width():
    """nn.input_scale is the multiplier w of s = exp(-||w o (Z - mu)||^2 / eta^2)."""
    def s_along(scale, k, dz):
        w = np.ones(12)
        w[k] = scale
        net = RBFNetwork(RBFParams(nodes=1, width=1.0, input_scale=w))
        Z = np.zeros(12)
        Z[k] = dz
        return float(net(Z)[0])
    assert s_along(0.0, 4, 1e3) == 1.0                          # 0: input 4 ignored
    assert s_along(1.0, 4, 1.0) == pytest.approx(np.exp(-1.0), rel=1e-15)
    # w = 2 reaches at dz = 0.5 what w = 1 reaches at dz = 1: half as wide along that input
    assert s_along(2.0, 4, 0.5) == pytest.approx(s_along(1.0, 4, 1.0), rel=1e-15)
    assert s_along(2.0, 4, 1.0) < s_along(1.0, 4, 1.0)


def test_the_layout_is_the_evaluated_form():
    """What a compiled engine reads: s_j(Z) = exp(-|k o Z - c_j|^2), from the public layout."""
    p = RBFParams(nodes=27, centers='grid', grid_inputs=(0, 1, 2), width=4.0,
                  input_scale=np.linspace(0.5, 2.0, 12))
    net = RBFNetwork(p)
    lay = net.layout()
    assert lay.scale.shape == (12,) and lay.centres.shape == (27, 12)
    Z = np.random.default_rng(3).normal(size=(5, 12))
    direct = np.exp(-np.sum((Z[:, None, :] * lay.scale - lay.centres) ** 2, axis=-1))
    np.testing.assert_allclose(net(Z), direct, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(lay.centres_sq, np.sum(lay.centres ** 2, axis=1), rtol=1e-15)
    lay.centres[:] = 0.0                                   # a copy: the network is untouched
    np.testing.assert_allclose(net(Z), direct, rtol=1e-12, atol=1e-300)
