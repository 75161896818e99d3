import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmirror as jm


def _surface_points(mirror, rng, n=20, rho_max=0.02):
    """Points of the mirror's sheet found by intersecting vertical rays from below (independent of the
    surface formulas: a numpy root of the quadratic along the ray)."""
    A, B, C = float(mirror.A), float(mirror.B), float(mirror.C)
    out = []
    for _ in range(n):
        x1, x2 = rng.uniform(-rho_max, rho_max, 2) / np.sqrt(2)
        roots = np.roots([A, B, x1**2 + x2**2 - C]) if A != 0 else [(C - x1**2 - x2**2) / B]
        roots = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-14]
        sheet = [r for r in roots if mirror.opening * (2 * A * r + B) < 0]
        out.append([x1, x2, sheet[0]])
    return np.array(out)


def test_named_constructors_describe_the_stated_geometry():
    rng = np.random.default_rng(0)
    sphere = jm.Conic.sphere(0.09, 0.03)
    x = _surface_points(sphere, rng)
    np.testing.assert_allclose(np.linalg.norm(x - [0, 0, 0.09], axis=1), 0.03, atol=1e-15)
    assert np.all(x[:, 2] < 0.09)  # the lower half

    ell = jm.Conic.ellipsoid(0.10, 0.03, 0.04)
    x = _surface_points(ell, rng)
    np.testing.assert_allclose((x[:, 0] ** 2 + x[:, 1] ** 2) / 0.03**2 + (x[:, 2] - 0.1) ** 2 / 0.04**2, 1.0)
    # Focal property of the ellipse: distances to the foci sum to the major axis 2b.
    f = np.asarray(ell.foci)
    np.testing.assert_allclose(f[:, 2], [0.1 - np.sqrt(0.04**2 - 0.03**2), 0.1 + np.sqrt(0.04**2 - 0.03**2)])
    d = np.linalg.norm(x[:, None, :] - f[None], axis=2)
    np.testing.assert_allclose(d.sum(axis=1), 0.08, atol=1e-15)

    hyp = jm.Conic.hyperboloid(0.04, 0.02, 0.025)
    x = _surface_points(hyp, rng)
    assert np.all(x[:, 2] >= 0.06 - 1e-15)  # the upper sheet, vertex at z0 + a
    f = np.asarray(hyp.foci)
    d = np.linalg.norm(x[:, None, :] - f[None], axis=2)
    np.testing.assert_allclose(np.abs(d[:, 0] - d[:, 1]), 0.04, atol=1e-15)  # |d1 − d2| = 2a
    np.testing.assert_allclose(f[:, 2], 0.04 + np.array([-1, 1]) * np.hypot(0.02, 0.025))

    par = jm.Conic.paraboloid(0.06, 0.015)
    x = _surface_points(par, rng)
    f = np.asarray(par.foci)
    assert f.shape == (1, 3)
    # Focus–directrix property: distance to the focus equals distance to the plane x3 = vertex − p.
    np.testing.assert_allclose(np.linalg.norm(x - f[0], axis=1), x[:, 2] - (0.06 - 0.015), atol=1e-15)

    assert [m.kind for m in (sphere, ell, hyp, par)] == ["sphere", "ellipsoid", "hyperboloid", "paraboloid"]
    assert jm.Conic(-1.0, 0.0, 1.0).kind == "hyperboloid of one sheet"


def test_hyperboloid_from_foci_has_those_foci_and_vertex():
    hyp = jm.Conic.hyperboloid_from_foci(0.07, 0.01, 0.06)
    np.testing.assert_allclose(np.asarray(hyp.foci)[:, 2], [0.01, 0.07], atol=1e-15)
    assert abs(float(hyp.implicit(jnp.array([0.0, 0.0, 0.06])))) < 1e-15
    assert bool(hyp.on_sheet(jnp.array([0.0, 0.0, 0.06])))


def test_normal_is_the_normalised_gradient_by_finite_differences():
    rng = np.random.default_rng(1)
    mirrors = [jm.rigs.mirror(name) for name in jm.rigs.MIRRORS]
    for mirror in mirrors:
        for x in rng.uniform(-0.03, 0.03, (4, 3)) + [0, 0, 0.07]:
            h = 1e-6
            g = np.array(
                [(mirror.implicit(x + h * e) - mirror.implicit(x - h * e)) / (2 * h) for e in np.eye(3)]
            )
            np.testing.assert_allclose(mirror.normal(x), g / np.linalg.norm(g), atol=1e-8)
            # The reflection keeps length and flips the normal component.
            d = rng.normal(size=3)
            r = mirror.reflect(x, d)
            n = mirror.normal(x)
            np.testing.assert_allclose(np.linalg.norm(r), np.linalg.norm(d))
            np.testing.assert_allclose(np.dot(r, n), -np.dot(d, n), atol=1e-14)


@pytest.mark.parametrize("name", jm.rigs.MIRRORS)
def test_intersect_finds_the_first_hit_on_the_sheet(name):
    mirror = jm.rigs.mirror(name)
    rng = np.random.default_rng(2)
    origins = rng.uniform([-0.01, -0.01, -0.01], [0.01, 0.01, 0.01], (30, 3))
    directions = rng.normal([0, 0, 1], [0.3, 0.3, 0.05], (30, 3))
    t, hit = jax.vmap(mirror.intersect)(jnp.asarray(origins), jnp.asarray(directions))
    assert bool(jnp.all(jnp.isfinite(t)))
    # Brute force: the first sign change of F along the ray on a fine grid, restricted to the sheet.
    ts = np.linspace(0, 0.5, 20_001)
    implicit, on_sheet = jax.jit(jax.vmap(mirror.implicit)), jax.jit(jax.vmap(mirror.on_sheet))
    for o, d, ti, hi in zip(origins, directions, np.asarray(t), np.asarray(hit), strict=True):
        pts = o[None] + ts[:, None] * d[None]
        F, on = np.asarray(implicit(pts)), np.asarray(on_sheet(pts))
        crossing = np.nonzero((np.sign(F[:-1]) != np.sign(F[1:])) & on[:-1] & on[1:])[0]
        assert hi == (crossing.size > 0)
        if hi:
            assert ts[crossing[0]] <= ti <= ts[crossing[0] + 1]
            assert abs(float(mirror.implicit(o + ti * d))) < 1e-12


def test_intersect_misses_are_flagged_and_finite():
    sphere = jm.Conic.sphere(0.09, 0.03)
    t, hit = sphere.intersect(jnp.zeros(3), jnp.array([1.0, 0.0, 0.1]))
    assert not bool(hit) and bool(jnp.isfinite(t))
    # From the centre outwards the first root is on the upper half, not the mirror.
    t, hit = sphere.intersect(jnp.array([0.0, 0.0, 0.09]), jnp.array([0.0, 0.0, 1.0]))
    assert not bool(hit)
    surface = jm.rigs.mirror("polynomial")
    t, hit = surface.intersect(jnp.zeros(3), jnp.array([1.0, 0.0, 0.5]))  # passes outside the rim
    assert not bool(hit) and bool(jnp.isfinite(t))


def test_revolution_surface_matches_the_equivalent_conic():
    # The paraboloid x3 = 0.06 + ρ²/(4·0.015) written as a profile: same surface, normals and hits.
    conic = jm.Conic.paraboloid(0.06, 0.015)
    surface = jm.RevolutionSurface.polynomial((0.06, 1 / 0.06), 0.05)
    rng = np.random.default_rng(3)
    for d in rng.normal([0, 0, 1], [0.15, 0.15, 0.01], (8, 3)):
        t1, h1 = conic.intersect(jnp.zeros(3), d)
        t2, h2 = surface.intersect(jnp.zeros(3), d)
        assert bool(h1) == bool(h2)
        if not h1:
            continue
        np.testing.assert_allclose(t2, t1, rtol=1e-12)
        x = t1 * d
        # Same surface, normals of opposite orientation conventions but the same line.
        np.testing.assert_allclose(np.abs(np.dot(conic.normal(x), surface.normal(x))), 1.0, atol=1e-14)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: jm.Conic(1.0, 0.0, -1.0), "empty"),
        (lambda: jm.Conic(-1.0, 0.0, 0.0), "cone"),
        (lambda: jm.Conic(0.0, 0.0, 1.0), "cylinder"),
        (lambda: jm.Conic(0.0, 1.0, 0.0), "opening"),
        (lambda: jm.Conic(1.0, 0.0, 1.0, opening=2), "opening"),
        (lambda: jm.Conic(jnp.ones(2), 0.0, 1.0), "A"),
        (lambda: jm.RevolutionSurface(lambda s: jnp.stack([s, s]), 0.03), "profile"),
        (lambda: jm.RevolutionSurface.polynomial((0.06, 1.0), -0.03), "radius"),
        (lambda: jm.Conic.ellipsoid(0.1, 0.04, 0.03).foci, "oblate"),
        # non-finite parameters: refused, not classified (NaN once read as a one-sheet hyperboloid)
        (lambda: jm.Conic(jnp.nan, -0.06, 0.002), "`A` must be finite"),
        (lambda: jm.Conic(-1.0, jnp.inf, 0.002), "`B` must be finite"),
        (lambda: jm.Conic(-1.0, -0.06, -jnp.inf), "`C` must be finite"),
        (lambda: jm.RevolutionSurface.polynomial((0.06, 1.0), jnp.inf), "`radius` must be finite"),
        (lambda: jm.Polynomial((0.06, jnp.nan)), "`coefficients` must be finite"),
    ],
)
def test_invalid_mirrors_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_conic_is_traceable_and_differentiable():
    x = jnp.array([0.01, 0.02, 0.065])

    def f(params):
        A, B, C = params
        m = jm.Conic(A, B, C)
        return m.normal(x)[0] + m.foci[1, 2]

    ell = jm.Conic.ellipsoid(0.1, 0.03, 0.04)
    params = (ell.A, ell.B, ell.C)
    g = jax.grad(f)(params)
    h = 1e-7
    for i in range(3):
        up = list(params)
        dn = list(params)
        up[i] = up[i] + h
        dn[i] = dn[i] - h
        np.testing.assert_allclose(g[i], (f(tuple(up)) - f(tuple(dn))) / (2 * h), rtol=1e-5)
    assert jnp.isfinite(jax.jit(f)(params))


def test_traced_conic_parameters_are_not_checked_by_value():
    out = jax.jit(lambda a: jm.Conic(a, -0.06, 0.002).A)(jnp.nan)
    assert bool(jnp.isnan(out))
