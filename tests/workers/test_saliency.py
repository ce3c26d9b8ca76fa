import numpy as np
import pytest

from workers.covariance import region_covariance
from workers.errors import ShapeError
from workers.neighbours import radius_neighbourhoods
from workers.saliency import normalised_saliency, saliency


def test_eq_3_1_and_3_2_on_hand_values():
    w = np.array([[4.0, 2.0, 0.5]])
    np.testing.assert_allclose(saliency(w), [[0.5, 1.5, 2.0]])
    ns = normalised_saliency(w, np.array([2.0]))
    np.testing.assert_allclose(ns, [[np.log(0.5), np.log(2.0 / 2 - 0.5), np.log(4 / 2 - 2 / 2)]])


def test_guarding_gives_finite_values():
    w = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 1e-3, 1.0e-3]])
    ns = normalised_saliency(w, np.array([0.0, 1.0, 1.0, 1.0]))
    assert np.isfinite(ns).all()
    assert ns[0].tolist() == [np.log(1e-12)] * 3
    with pytest.raises(ShapeError):
        normalised_saliency(w, np.ones(3))
    with pytest.raises(ShapeError):
        saliency(np.array([[np.nan, 0, 0]]))


def _plane(n, extent, rng):
    return np.c_[rng.uniform(0, extent, (n, 2)), rng.normal(0, 0.01, n)]


def test_normalised_saliency_is_invariant_to_the_support_radius():
    """The same plane, support radii 4x apart: eq 3-2 moves far less than eq 3-1."""
    rng = np.random.default_rng(3)
    xyz = _plane(20_000, 40.0, rng)
    q = xyz[np.linalg.norm(xyz[:, :2] - 20.0, axis=1) < 10]
    plain, normed = {}, {}
    for r in (0.5, 2.0):
        nb = radius_neighbourhoods(xyz, radius=r, query=q)
        rc = region_covariance(xyz, neighbourhoods=nb, centres=q)
        plain[r] = np.median(saliency(rc.eigenvalues), axis=0)
        normed[r] = np.median(normalised_saliency(rc.eigenvalues, rc.radius), axis=0)
    # surface-ness: eq 3-1 grows with r^2 (16x, a change of log 16 = 2.8 in log terms);
    # eq 3-2 (a log already) moves by about log 4 = 1.4 at most
    plain_change = abs(np.log(plain[2.0][1] / plain[0.5][1]))
    normed_change = abs(normed[2.0][1] - normed[0.5][1])
    assert plain_change > 2.5
    assert normed_change < 0.6 * plain_change
    # curve-ness of a plane: (l1 - l2)/r is flat in r, l1 - l2 is not (measured: 4.2x)
    assert abs(normed[2.0][2] - normed[0.5][2]) < 0.1
    assert plain[2.0][2] / plain[0.5][2] > 3.0


def _section_3_2_2(seed):
    """Thesis 3.2.2: 600 planar points (noise variance 0.05), 600 clutter (variance 3)."""
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(0, 20, (600, 2)), rng.normal(0, np.sqrt(0.05), 600)]
    clutter = rng.normal([30.0, 10.0, 0.0], np.sqrt(3.0), (600, 3))
    return np.r_[plane, clutter], np.r_[np.zeros(600, int), np.ones(600, int)]


def _right(features, label):
    """Fraction of points whose largest saliency is the right one (plane: surface)."""
    top = np.argmax(features, axis=1)
    ok = np.where(label == 0, top == 1, top == 0)
    return ok.mean(), ok[label == 0].mean(), ok[label == 1].mean()


def test_normalised_saliency_separates_plane_and_clutter_better():
    from workers.neighbours import knn

    rows = []
    for seed in range(3):
        xyz, label = _section_3_2_2(seed)
        rc = region_covariance(xyz, neighbourhoods=knn(xyz, k=16))
        plain = _right(saliency(rc.eigenvalues), label)
        normed = _right(normalised_saliency(rc.eigenvalues, rc.radius), label)
        rows.append((plain, normed))
        print(
            f"seed {seed}: right-largest fraction plain {plain[0]:.3f} "
            f"(plane {plain[1]:.3f}, clutter {plain[2]:.3f}); normalised {normed[0]:.3f} "
            f"(plane {normed[1]:.3f}, clutter {normed[2]:.3f})"
        )
    plain_all = np.mean([r[0][0] for r in rows])
    normed_all = np.mean([r[1][0] for r in rows])
    assert normed_all > plain_all + 0.03
    assert np.mean([r[1][2] for r in rows]) > np.mean([r[0][2] for r in rows]) + 0.1  # clutter
