"""Mirrors of revolution about the x3 axis: conics `Conic(A, B, C)` and surfaces from a profile `x3 = g(ρ²)`.

Every mirror is an implicit surface `F(x) = 0` restricted to the one sheet that is the mirror (`on_sheet`),
with a unit normal `∇F / ‖∇F‖` and a ray intersection that returns the first hit on that sheet.
"""

import abc
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._misc import check_finite, check_positive, check_shape, float_array, is_concrete, safe_sqrt, unit


class MirrorOfRevolution(eqx.Module):
    """A smooth mirror, rotationally symmetric about the x3 axis (abstract).

    Subclasses give the implicit function, which points of its zero set form the mirror, and the first
    intersection of a ray with the mirror.
    """

    @abc.abstractmethod
    def implicit(self, x: Float[ArrayLike, "3"]) -> Float[Array, ""]:
        """The implicit function `F(x)`, zero on the surface.

        **Arguments:**

        - `x`: a point, shape `(3,)`.

        **Returns:** `F(x)`.
        """

    @abc.abstractmethod
    def on_sheet(self, x: Float[ArrayLike, "3"]) -> Bool[Array, ""]:
        """Whether a point of the surface `F = 0` belongs to the mirror (its sheet, its rim).

        **Arguments:**

        - `x`: a point on `F = 0`, shape `(3,)`.

        **Returns:** a boolean scalar.
        """

    @abc.abstractmethod
    def intersect(
        self, origin: Float[ArrayLike, "3"], direction: Float[ArrayLike, "3"], *, t_min: float = 0.0
    ) -> tuple[Float[Array, ""], Bool[Array, ""]]:
        """First intersection of the ray `origin + t direction`, `t > t_min`, with the mirror.

        **Arguments:**

        - `origin`: the ray's origin, shape `(3,)`.
        - `direction`: its direction, shape `(3,)` (need not be unit; `t` is in its units).
        - `t_min`: only hits with `t > t_min` count (pass a small positive value from a mirror point).

        **Returns:** `(t, hit)`: the ray parameter of the hit and whether there is one (`t` is finite and
        meaningless when `hit` is false).
        """

    def gradient(self, x: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
        """`∇F(x)`.

        **Arguments:**

        - `x`: a point, shape `(3,)`.

        **Returns:** the gradient of the implicit function.
        """
        return jax.grad(self.implicit)(x)

    def normal(self, x: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
        """The unit normal `∇F / ‖∇F‖` (pointing to the mirror's convex side for a camera below it).

        **Arguments:**

        - `x`: a point, shape `(3,)`.

        **Returns:** the unit normal.
        """
        return unit(self.gradient(x))

    def reflect(self, x: Float[ArrayLike, "3"], direction: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
        """Mirror a direction at the surface point `x`: `d − 2 ⟨N, d⟩ N` (the paper's [17]).

        **Arguments:**

        - `x`: a point on the mirror, shape `(3,)`.
        - `direction`: the incoming direction, shape `(3,)`.

        **Returns:** the reflected direction (same length as `direction`).
        """
        n = self.normal(x)
        return direction - 2 * jnp.dot(n, direction) * n


def _quadratic_roots(a, b, c):
    """Both real roots of `a t² + b t + c`, numerically stable; `inf` for missing roots, never NaN."""
    disc = b * b - 4 * a * c
    real = disc >= 0
    sqrt_disc = safe_sqrt(disc)
    q = -0.5 * (b + jnp.where(b >= 0, 1.0, -1.0) * sqrt_disc)
    inf = jnp.inf
    t1 = jnp.where(real & (a != 0), q / jnp.where(a != 0, a, 1.0), inf)
    t2 = jnp.where(real & (q != 0), c / jnp.where(q != 0, q, 1.0), inf)
    return t1, t2


class Conic(MirrorOfRevolution):
    """The quadric of revolution `x1² + x2² + A x3² + B x3 = C` (the paper's [13]), one sheet of it.

    `A > 0` is an ellipsoid (`A = 1` a sphere), `A = 0` a paraboloid, `A < 0` a hyperboloid. The mirror is the
    part of the surface that opens towards `opening · x3` (where x3 grows away from the axis for
    `opening = +1`), i.e. the points with `opening · ∂F/∂x3 < 0`: for `+1` the lower half of an ellipsoid or
    sphere, the upper sheet of a two-sheet hyperboloid, a paraboloid cupped upwards; all convex to a camera
    below the mirror looking up. `opening = -1` selects the other half (the concave cap a camera at the lower
    focus of an ellipsoid sees).

    **Arguments:**

    - `A`, `B`, `C`: the coefficients (B in metres, C in square metres).
    - `opening`: `+1` or `-1` (static), see above.

    Parameters that describe no such mirror (not finite, an empty ellipsoid, a cone, a cylinder, a paraboloid
    opening the other way) raise `ValueError` when they are concrete.
    """

    A: Float[Array, ""] = eqx.field(converter=float_array)
    B: Float[Array, ""] = eqx.field(converter=float_array)
    C: Float[Array, ""] = eqx.field(converter=float_array)
    opening: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        for name in ("A", "B", "C"):
            check_shape(name, getattr(self, name), ())
        if self.opening not in (1, -1):
            raise ValueError(f"opening must be +1 or -1, got {self.opening!r}")
        check_finite("Conic", A=self.A, B=self.B, C=self.C)
        if is_concrete(self.A, self.B, self.C):
            self._classify()

    def _classify(self) -> str:
        A, B, C = float(self.A), float(self.B), float(self.C)
        if A == 0:
            if B == 0:
                raise ValueError(
                    f"Conic with A = B = 0 is a cylinder, not a mirror facing the x3 axis (C = {C})"
                )
            if self.opening * B > 0:
                raise ValueError(
                    f"Conic paraboloid with B = {B} opens towards {'-' if B > 0 else '+'}x3; pass "
                    f"opening={-self.opening} for it"
                )
            return "paraboloid"
        K = C + B * B / (4 * A)
        if A > 0:
            if K <= 0:
                raise ValueError(f"Conic(A={A}, B={B}, C={C}) is empty: C + B²/(4A) = {K} must be positive")
            return "sphere" if A == 1 else "ellipsoid"
        if K == 0:
            raise ValueError(f"Conic(A={A}, B={B}, C={C}) is a cone (C + B²/(4A) = 0), not a smooth mirror")
        return "hyperboloid" if K < 0 else "hyperboloid of one sheet"

    @property
    def kind(self) -> str:
        """`"sphere"`, `"ellipsoid"`, `"paraboloid"`, `"hyperboloid"` (two sheets) or `"hyperboloid of one
        sheet"`; needs concrete parameters."""
        if not is_concrete(self.A, self.B, self.C):
            raise ValueError("Conic.kind needs concrete A, B, C (it was called under a JAX transformation)")
        return self._classify()

    @property
    def centre(self) -> Float[Array, ""]:
        """The x3 coordinate of the centre, `−B/(2A)` (the vertex for a paraboloid)."""
        safe_A = jnp.where(self.A == 0, 1.0, self.A)
        return jnp.where(self.A == 0, self.C / jnp.where(self.B == 0, 1.0, self.B), -self.B / (2 * safe_A))

    @property
    def foci(self) -> Float[Array, "k 3"]:
        """The foci on the axis, by increasing x3: two for an ellipsoid (prolate) or a two-sheet hyperboloid
        (both at the centre for a sphere), one for a paraboloid (`k = 1`, known only from a concrete `A = 0`:
        under a JAX transformation two are returned, meaningful for `A ≠ 0` only).

        Raises `ValueError` for an oblate ellipsoid or a one-sheet hyperboloid, whose foci are circles.
        """
        if is_concrete(self.A, self.B, self.C):
            kind = self.kind
            if kind == "paraboloid":
                # x3 = C/B − ρ²/B = vertex + ρ²/(4p), focal length p = −B/4.
                z = self.C / self.B - self.B / 4
                return jnp.stack([jnp.zeros(()), jnp.zeros(()), z])[None, :]
            if kind == "hyperboloid of one sheet" or (kind == "ellipsoid" and float(self.A) > 1):
                raise ValueError(
                    f"a {'oblate ellipsoid' if kind == 'ellipsoid' else kind} has a focal circle"
                )
        # ρ² + A (x3 − z0)² = K: ellipsoid e² = K/A − K, hyperboloid e² = K/A − K as well (K, A < 0). Under a
        # transformation A is assumed non-zero; A = 0 gives finite nonsense rather than NaN.
        A = jnp.where(self.A == 0, 1.0, self.A)
        K = self.C + self.B**2 / (4 * A)
        e2 = K / A - K
        e = safe_sqrt(e2)
        z0 = self.centre
        zeros = jnp.zeros(())
        return jnp.stack([jnp.stack([zeros, zeros, z0 - e]), jnp.stack([zeros, zeros, z0 + e])])

    @classmethod
    def sphere(cls, centre: ArrayLike, radius: ArrayLike, *, opening: int = 1) -> "Conic":
        """A sphere of `radius` centred at `(0, 0, centre)`.

        **Arguments:**

        - `centre`: the x3 coordinate of the centre.
        - `radius`: the radius (positive).
        - `opening`: `+1` the lower half (default), `-1` the upper half.

        **Returns:** the `Conic`.
        """
        return cls.ellipsoid(centre, radius, radius, opening=opening)

    @classmethod
    def ellipsoid(
        cls, centre: ArrayLike, radial_semi_axis: ArrayLike, axial_semi_axis: ArrayLike, *, opening: int = 1
    ) -> "Conic":
        """An ellipsoid of revolution `ρ²/a² + (x3 − z0)²/b² = 1`.

        **Arguments:**

        - `centre`: `z0`, the x3 coordinate of the centre.
        - `radial_semi_axis`: `a`, the semi-axis across the x3 axis.
        - `axial_semi_axis`: `b`, the semi-axis along x3 (`b > a`: prolate, foci at `z0 ± √(b² − a²)`).
        - `opening`: `+1` the lower half (default), `-1` the upper half.

        **Returns:** the `Conic` with `A = a²/b²`, `B = −2 A z0`, `C = a² − A z0²`.
        """
        z0, a, b = (float_array(v) for v in (centre, radial_semi_axis, axial_semi_axis))
        A = a**2 / b**2
        return cls(A, -2 * A * z0, a**2 - A * z0**2, opening=opening)

    @classmethod
    def hyperboloid(
        cls, centre: ArrayLike, axial_semi_axis: ArrayLike, radial_semi_axis: ArrayLike, *, opening: int = 1
    ) -> "Conic":
        """A two-sheet hyperboloid of revolution `(x3 − z0)²/a² − ρ²/b² = 1`.

        **Arguments:**

        - `centre`: `z0`, the x3 coordinate of the centre (between the sheets).
        - `axial_semi_axis`: `a`; the vertices are at `z0 ± a`.
        - `radial_semi_axis`: `b`; the foci are at `z0 ± √(a² + b²)`.
        - `opening`: `+1` the upper sheet (default), `-1` the lower sheet.

        **Returns:** the `Conic` with `A = −b²/a²`, `B = −2 A z0`, `C = −b² − A z0²`.
        """
        z0, a, b = (float_array(v) for v in (centre, axial_semi_axis, radial_semi_axis))
        A = -(b**2) / a**2
        return cls(A, -2 * A * z0, -(b**2) - A * z0**2, opening=opening)

    @classmethod
    def hyperboloid_from_foci(
        cls, inner_focus: ArrayLike, outer_focus: ArrayLike, vertex: ArrayLike
    ) -> "Conic":
        """The hyperboloid sheet with the given foci on the axis and vertex between them, nearer `inner_focus`.

        The Baker–Nayar central camera sits at `outer_focus`; reflected rays then pass through `inner_focus`.

        **Arguments:**

        - `inner_focus`, `outer_focus`: x3 of the foci (the focus behind the mirror sheet, and the other).
        - `vertex`: x3 of the mirror's vertex, strictly between the foci and nearer `inner_focus`.

        **Returns:** the `Conic`; its opening faces `outer_focus`.
        """
        fi, fo, v = (float(x) for x in (inner_focus, outer_focus, vertex))
        if not (min(fi, fo) < v < max(fi, fo) and abs(v - fi) < abs(v - fo)):
            raise ValueError(f"vertex {v} must lie between the foci, nearer inner_focus {fi} (outer {fo})")
        z0 = (fi + fo) / 2
        a = abs(v - z0)
        return cls.hyperboloid(z0, a, (abs(fi - z0) ** 2 - a**2) ** 0.5, opening=1 if fi > fo else -1)

    @classmethod
    def paraboloid(cls, vertex: ArrayLike, focal_length: ArrayLike) -> "Conic":
        """The paraboloid `x3 = vertex + ρ² / (4 p)` with focus at `vertex + p`.

        **Arguments:**

        - `vertex`: x3 of the vertex.
        - `focal_length`: `p`; positive opens upwards (`opening = +1`), negative downwards.

        **Returns:** the `Conic` with `A = 0`, `B = −4p`, `C = −4p · vertex`.
        """
        v, p = float_array(vertex), float_array(focal_length)
        opening = -1 if is_concrete(p) and np.asarray(p) < 0 else 1
        return cls(jnp.zeros_like(p), -4 * p, -4 * p * v, opening=opening)

    def implicit(self, x):
        return x[0] ** 2 + x[1] ** 2 + self.A * x[2] ** 2 + self.B * x[2] - self.C

    def gradient(self, x):
        return jnp.stack([2 * x[0], 2 * x[1], 2 * self.A * x[2] + self.B])

    def on_sheet(self, x):
        return self.opening * (2 * self.A * x[2] + self.B) < 0

    def intersect(self, origin, direction, *, t_min=0.0):
        o, d = origin, direction
        a = d[0] ** 2 + d[1] ** 2 + self.A * d[2] ** 2
        b = 2 * (o[0] * d[0] + o[1] * d[1] + self.A * o[2] * d[2]) + self.B * d[2]
        t1, t2 = _quadratic_roots(a, b, self.implicit(o))

        def valid(t):
            finite = jnp.isfinite(t)
            t_safe = jnp.where(finite, t, 0.0)
            return finite & (t_safe > t_min) & self.on_sheet(o + t_safe * d)

        v1, v2 = valid(t1), valid(t2)
        t = jnp.where(v1 & v2, jnp.minimum(t1, t2), jnp.where(v1, t1, t2))
        hit = v1 | v2
        return jnp.where(hit, t, 0.0), hit


class Polynomial(eqx.Module):
    """The polynomial `g(s) = c0 + c1 s + c2 s² + …`, a differentiable profile for `RevolutionSurface`.

    **Arguments:**

    - `coefficients`: `(c0, c1, …)`, shape `(k,)`, `k ≥ 1`.
    """

    coefficients: Float[Array, " k"] = eqx.field(converter=float_array)

    def __check_init__(self):
        if self.coefficients.ndim != 1 or self.coefficients.shape[0] < 1:
            raise ValueError(f"coefficients must have shape (k,), k ≥ 1, got {self.coefficients.shape}")
        check_finite("Polynomial", coefficients=self.coefficients)

    def __call__(self, s: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return jnp.polyval(self.coefficients[::-1], s)


# Ray intersection with a RevolutionSurface: the default number of samples that bracket the first sign change
# of F along the ray, and the bisections that then refine it (60 halve any bracket below float64's resolution).
_BRACKET_SAMPLES = 64
_BISECTIONS = 60
# Profile samples over [0, radius²] that bound the surface's heights (the slab the ray is clipped to).
_HEIGHT_SAMPLES = 65


class RevolutionSurface(MirrorOfRevolution):
    """The mirror `x3 = g(x1² + x2²)` for `x1² + x2² ≤ radius²`, with `g` any differentiable function.

    The implicit function is `F(x) = g(x1² + x2²) − x3`, so the normal points towards −x3 (towards a camera
    below the mirror). Ray intersection brackets the first sign change of `F` along the ray on `samples`
    points of the part of the ray inside the mirror's bounding cylinder, then bisects; it can miss a ray that
    enters and leaves the surface between two samples (grazing rays).

    **Arguments:**

    - `profile`: `g`, a callable from `ρ²` (a scalar) to x3 (a scalar); make it an `eqx.Module` (for example
      `Polynomial`) to differentiate with respect to its parameters.
    - `radius`: the rim radius (positive): points farther from the axis are not part of the mirror.
    - `samples`: number of bracketing samples along a ray (static).
    """

    profile: Callable[[Float[Array, ""]], Float[Array, ""]]
    radius: Float[Array, ""] = eqx.field(converter=float_array)
    samples: int = eqx.field(static=True, default=_BRACKET_SAMPLES)

    def __check_init__(self):
        check_shape("radius", self.radius, ())
        check_finite("RevolutionSurface", radius=self.radius)
        check_positive(radius=self.radius)
        if not callable(self.profile):
            raise ValueError(f"profile must be callable, got {type(self.profile)}")
        out = jax.eval_shape(self.profile, jax.ShapeDtypeStruct((), self.radius.dtype))
        if getattr(out, "shape", None) != ():
            raise ValueError(f"profile must map a scalar ρ² to a scalar x3, it returned {out}")
        if self.samples < 2:
            raise ValueError(f"samples must be at least 2, got {self.samples}")

    @classmethod
    def polynomial(
        cls, coefficients: Float[ArrayLike, " k"] | Sequence[float], radius: Float[ArrayLike, ""]
    ) -> "RevolutionSurface":
        """The mirror `x3 = c0 + c1 ρ² + c2 ρ⁴ + …`.

        **Arguments:**

        - `coefficients`: `(c0, c1, …)` in metres, 1/metre, 1/metre³, ….
        - `radius`: the rim radius in metres.

        **Returns:** the `RevolutionSurface`.
        """
        return cls(Polynomial(coefficients), radius)

    def implicit(self, x):
        return self.profile(x[0] ** 2 + x[1] ** 2) - x[2]

    def on_sheet(self, x):
        return x[0] ** 2 + x[1] ** 2 <= self.radius**2

    def _height_range(self):
        s = jnp.linspace(0.0, 1.0, _HEIGHT_SAMPLES) * self.radius**2
        z = jax.vmap(self.profile)(s)
        pad = 0.1 * (jnp.max(z) - jnp.min(z)) + 1e-3 * self.radius
        return jnp.min(z) - pad, jnp.max(z) + pad

    def intersect(self, origin, direction, *, t_min=0.0):
        o, d = origin, direction
        # The part of the ray inside the cylinder ρ ≤ radius and the slab the profile spans.
        a = d[0] ** 2 + d[1] ** 2
        b = 2 * (o[0] * d[0] + o[1] * d[1])
        c = o[0] ** 2 + o[1] ** 2 - self.radius**2
        r1, r2 = _quadratic_roots(a, b, c)
        vertical = a == 0
        cyl_lo = jnp.where(vertical, -jnp.inf, jnp.minimum(r1, r2))
        cyl_hi = jnp.where(vertical, jnp.where(c <= 0, jnp.inf, -jnp.inf), jnp.maximum(r1, r2))
        cyl_hi = jnp.where(jnp.isfinite(r1) | vertical, cyl_hi, -jnp.inf)
        zlo, zhi = self._height_range()
        flat = d[2] == 0
        d3 = jnp.where(flat, 1.0, d[2])
        s1, s2 = (zlo - o[2]) / d3, (zhi - o[2]) / d3
        inside_slab = (o[2] >= zlo) & (o[2] <= zhi)
        slab_lo = jnp.where(flat, jnp.where(inside_slab, -jnp.inf, jnp.inf), jnp.minimum(s1, s2))
        slab_hi = jnp.where(flat, jnp.where(inside_slab, jnp.inf, -jnp.inf), jnp.maximum(s1, s2))
        lo = jnp.maximum(jnp.maximum(cyl_lo, slab_lo), t_min)
        hi = jnp.minimum(cyl_hi, slab_hi)
        nonempty = jnp.isfinite(lo) & jnp.isfinite(hi) & (hi > lo)
        lo, hi = jnp.where(nonempty, lo, 0.0), jnp.where(nonempty, hi, 1.0)

        F = lambda t: self.implicit(o + t * d)
        ts = lo + (hi - lo) * jnp.linspace(0.0, 1.0, self.samples)
        Fs = jax.vmap(F)(ts)
        change = (Fs[:-1] * Fs[1:] <= 0) & (Fs[:-1] != 0)
        k = jnp.argmax(change)
        found = nonempty & jnp.any(change)

        def bisect(_, bracket):
            left, right, f_left = bracket
            mid = 0.5 * (left + right)
            f_mid = F(mid)
            go_left = f_left * f_mid <= 0
            return (
                jnp.where(go_left, left, mid),
                jnp.where(go_left, mid, right),
                jnp.where(go_left, f_left, f_mid),
            )

        left, right, _ = jax.lax.fori_loop(0, _BISECTIONS, bisect, (ts[k], ts[k + 1], Fs[k]))
        t = 0.5 * (left + right)
        hit = found & self.on_sheet(o + t * d)
        return jnp.where(hit, t, 0.0), hit
