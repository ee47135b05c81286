"""envs/lasa.py: the projection, the windows, the rollout and the two metrics against hand-computed cases."""
import numpy as np
import pytest

import envs
from envs import lasa


def on_great_circle(angles, latitude=0.0):
    """Points at the given longitudes (radians) on the circle of the given latitude, (n, 3)."""
    angles = np.asarray(angles, dtype=np.float64)
    return np.stack([np.cos(latitude) * np.cos(angles), np.cos(latitude) * np.sin(angles),
                     np.full_like(angles, np.sin(latitude))], -1)


def test_dtw_hand_computed():
    path = on_great_circle(np.linspace(0, 1, 50))
    assert lasa.dtw(path, path) == 0.0
    # every point moved 0.05 rad north: the diagonal alignment costs the shift at each of its n steps
    assert lasa.dtw(on_great_circle(np.linspace(0, 1, 50), latitude=0.05), path) == pytest.approx(0.05, rel=1e-9)
    # x = (0, 0.1, 0.2) against y = (0, 0.2): the best warping (0,0) (1,0) (2,1) costs 0 + 0.1 + 0 over 3 steps
    assert lasa.dtw(on_great_circle([0, 0.1, 0.2]), on_great_circle([0, 0.2])) == pytest.approx(0.1 / 3, rel=1e-9)
    # a path that lingers at its start: zero cost, warping path of 4 steps
    assert lasa.dtw(on_great_circle([0, 0, 0, 0.2]), on_great_circle([0, 0.2])) == pytest.approx(0.0, abs=1e-12)


def test_jerk():
    v = np.array([0.3, -0.1, 0.2])
    k = np.arange(20, dtype=np.float64)[:, None]
    assert lasa.jerk(k ** 3 * v) == pytest.approx(6 * np.linalg.norm(v))  # the third difference of k^3 is 6
    assert lasa.jerk(k ** 2 * v + 4.0) == pytest.approx(0.0, abs=1e-12)
    demos = lasa.load_demos("CShape")
    scores = lasa.score(demos, demos)
    assert scores["dtw"] == 0.0 and scores["jerk"] == pytest.approx(1.0)


def test_projection_lands_on_the_sphere_and_round_trips():
    raw = lasa.planar_demos("Angle")
    mean = raw.reshape(-1, 2).mean(0)
    p = lasa.project(raw, mean)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(lasa.unproject(p, mean), raw, atol=1e-9)
    # centred and scaled: the mean of all points maps to the pole, and (x, y) scales by 0.08 before the lift
    np.testing.assert_allclose(lasa.project(mean, mean), [0.0, 0.0, 1.0])
    q = raw[0, 0]
    expected = np.append(0.08 * (q - mean), 1.0)
    np.testing.assert_allclose(lasa.project(q, mean), expected / np.linalg.norm(expected))
    demos = lasa.load_demos("Angle")
    assert demos.shape == (7, 200, 3)
    np.testing.assert_allclose(demos[:, 7], p[:, 35])  # every 5th point


def test_shapes_and_the_multimodal_l():
    # M = 7 as the paper's: LShape's first four demonstrations and the mirror images in x of its last three
    lshape, multi = lasa.planar_demos("LShape"), lasa.planar_demos(lasa.MULTIMODAL)
    assert multi.shape == (7, 1000, 2) and lasa.load_demos(lasa.MULTIMODAL).shape == (7, 200, 3)
    np.testing.assert_array_equal(multi[:4], lshape[:4])
    np.testing.assert_array_equal(multi[4:], lshape[4:] * np.array([-1.0, 1.0]))
    # two modes: the starts lie on opposite sides of the common end point
    assert multi[:4, 0, 0].max() < 0 < multi[4:, 0, 0].min() and np.abs(multi[:, -1]).max() < 1.0
    assert set(lasa.BENCHMARK) <= set(lasa.SHAPES) | {lasa.MULTIMODAL} and len(lasa.BENCHMARK) == 10
    assert all(lasa.load_demos(shape).shape == (7, 200, 3) for shape in ("heee", "Multi_Models_4", "Zshape"))
    with pytest.raises(ValueError, match="unknown LASA shape 'Wshape'.*WShape"):
        lasa.load_demos("Wshape")


def test_windows_and_padding():
    demo = np.arange(10, dtype=np.float64)[None, :, None] * np.ones(3)  # point k has every coordinate equal to k
    obs, chunks = lasa.windows(demo, obs_horizon=2, horizon=4)
    assert obs.shape == (10, 2, 3) and chunks.shape == (10, 4, 3)
    np.testing.assert_array_equal(obs[0, :, 0], [0, 0])  # padded with the first point
    np.testing.assert_array_equal(chunks[0, :, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(obs[5, :, 0], [4, 5])
    np.testing.assert_array_equal(chunks[7, :, 0], [8, 9, 9, 9])  # padded with the last point
    np.testing.assert_array_equal(chunks[9, :, 0], [9, 9, 9, 9])


def test_rollout_with_the_demonstrations_as_policy_reproduces_them():
    demos = lasa.load_demos("GShape")
    obs, chunks = lasa.windows(demos)
    calls = []

    def oracle(o):  # look up the chunk that follows the observed window in the demonstrations
        calls.append(o.shape)
        index = [np.flatnonzero((np.abs(obs - w).max((1, 2)) < 1e-12))[0] for w in o]
        return chunks[index]

    paths = lasa.rollout(oracle, demos[:, 0])
    assert paths.shape == (7, 200, 3) and len(calls) == 25  # 199 new points, 8 per chunk
    np.testing.assert_array_equal(paths, demos)
    assert lasa.evaluate(oracle, envs.load("lasa").options(data="GShape"))["dtw"] == 0.0


def test_the_picture_explains_itself():
    demos = lasa.load_demos("GShape")
    results = [{"nfe": n, "demos": demos, "paths": demos, "dtw": 0.0, "jerk": 1.0} for n in (1, 10)]
    fig = lasa.figure(results, "RMF-x1")
    bars = [ax for ax in fig.axes if ax.get_ylabel().startswith("rollout step (of 200, 8 per chunk)")]
    assert len(fig.axes) == 3 and len(bars) == 1  # two hemispheres, one colour bar for both
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["demonstrations", "north pole (the shape's mean)",
                                                         "generated (colour: step)"]
    assert [ax.get_title() for ax in fig.axes[:2]] == ["RMF-x1, NFE 1: DTW 0.000, Jerk 1.0",
                                                       "RMF-x1, NFE 10: DTW 0.000, Jerk 1.0"]
