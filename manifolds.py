"""Action manifolds (paper Sec. III-A-1) and the Frechet mean (Sec. III-C).

A point is a torch tensor whose last axis holds the ambient coordinates of one point; every operation
broadcasts over the leading axes. An action chunk of horizon Tp is one point of the power manifold
A^Tp, stored as (..., Tp, D): `Power(A, Tp)`, where A is a factor or a `Product` of factors laid out
side by side on the last axis (Franka Kitchen: Product(Euclidean(3), Sphere(3), Euclidean(2)), D = 9).

Every manifold provides, in closed form:
    exp(x, v)                Exp_x(v)
    log(x, y)                Log_x(y), the inverse of exp inside the injectivity radius
    proj(x)                  Pi_M, the closest point of M (normalisation on spheres)
    proj_tangent(x, v)       Pi_{T_xM}, the orthogonal projection onto the tangent space at x
    inner(x, u, v), norm(x, v), dist(x, y)     the (product) metric; they reduce the point axes
    geodesic(x0, x1, tau)    (gamma(tau), gamma'(tau)) with gamma(tau) = Exp_x0(tau Log_x0(x1)):
                             gamma(0) = x0 and gamma(1) = x1, as the conditional path of the paper.
    transport(x, y, v)       parallel transport of v in T_xM to T_yM along the geodesic from x to y

`tau` is a float or a tensor that broadcasts against x0[..., :1]; `as_time` reshapes a batch of times.
Values and gradients stay finite for coincident, nearby and antipodal points, for zero tangent vectors
and for proj(0). At the cut locus (y = -x on a sphere) Log is not unique; we return one tangent vector of
length pi.

Statistics: `frechet_mean`, and `flip_to_hemisphere` and `pin_sign` (quaternion sign); the priors built on
them are priors.py's. `manifold_from_repr` rebuilds a manifold from its repr.
"""
import ast

import torch

# Below this angle the ratios sin(x)/x and x/sin(x) switch to their Taylor series, whose error there
# (x^6/5040 and 31x^6/15120) is under float64 rounding; this also keeps their gradients accurate.
_SMALL_ANGLE = 1e-2


def as_time(tau, x):
    """Reshape per-sample times (B,) so they broadcast against points x of shape (B, ...)."""
    return tau.reshape(tau.shape + (1,) * (x.dim() - tau.dim()))


def _sqrt(sq):
    """sqrt with gradient 0 (not inf, hence no NaN downstream) at 0."""
    if not sq.requires_grad:  # no gradient to guard (inference, frozen legs): the same values in one op
        return torch.sqrt(sq)
    nonzero = sq > 0
    return torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def _norm(v, keepdim=False):
    """Euclidean norm over the last axis, with gradient 0 at v = 0."""
    return _sqrt((v * v).sum(-1, keepdim=keepdim))


def _unit(v, fallback):
    """v / |v| over the last axis, or `fallback` where |v| < sqrt(tiny): there |v|^2 underflows and the gradient,
    of size 1 / |v|, nears overflow. Gradient 0 there (double where: no 0/0 in the backward pass)."""
    n = _norm(v, keepdim=True)
    usable = n > torch.finfo(v.dtype).tiny ** 0.5
    return torch.where(usable, v / torch.where(usable, n, 1), fallback)


def _sin_over(x):
    """sin(x) / x, equal to 1 at x = 0."""
    if not x.requires_grad:  # torch.sinc is accurate in value; its gradient near 0 is not, hence the series
        return torch.sinc(x / torch.pi)
    small = x < _SMALL_ANGLE
    safe = torch.where(small, torch.ones_like(x), x)
    x2 = x * x
    return torch.where(small, 1 - x2 / 6 * (1 - x2 / 20), torch.sin(safe) / safe)


def _angle_over_sin(theta, sin):
    """theta / sin, where sin = sin(theta) >= 0 is computed separately (it is more precise near pi); 1 at 0."""
    if not (theta.requires_grad or sin.requires_grad):  # theta = 0 wherever sin = 0 off the cut locus
        return theta / sin.clamp_min(torch.finfo(sin.dtype).tiny)
    small = theta < _SMALL_ANGLE
    t2 = theta * theta
    return torch.where(small, 1 + t2 / 6 + 7 * t2 * t2 / 360, theta / torch.where(small, 1, sin))


class Manifold:
    """Operations that follow from the closed forms of a subclass."""

    dim: int  # intrinsic dimension
    ambient_dim: int  # size of the last axis

    def norm(self, x, v):
        return _sqrt(self.inner(x, v, v))


class Euclidean(Manifold):
    """R^n with the standard metric; Pi_M and Pi_{T_xM} are the identity."""

    def __init__(self, n):
        self.dim = self.ambient_dim = n

    def __repr__(self):
        return f"Euclidean({self.dim})"

    def exp(self, x, v):
        return x + v

    def log(self, x, y):
        return y - x

    def proj(self, x):
        return x

    def proj_tangent(self, x, v):
        return v

    def inner(self, x, u, v):
        return (u * v).sum(-1)

    def dist(self, x, y):
        return _norm(y - x)

    def geodesic(self, x0, x1, tau):
        velocity = x1 - x0
        point = x0 + tau * velocity
        return point, velocity.expand_as(point)

    def transport(self, x, y, v):
        return v


class Sphere(Manifold):
    """The unit sphere S^n in R^(n+1) with the metric induced by the ambient space."""

    def __init__(self, n):
        self.dim, self.ambient_dim = n, n + 1

    def __repr__(self):
        return f"Sphere({self.dim})"

    def proj(self, x):
        return _unit(x, torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)[0])  # x ~ 0: the first axis

    def proj_tangent(self, x, v):
        return v - (x * v).sum(-1, keepdim=True) * x

    def inner(self, x, u, v):
        return (u * v).sum(-1)

    def dist(self, x, y):
        # 2 atan2(|x - y|, |x + y|) keeps full precision at 0 and at pi, where acos(<x, y>) loses it.
        return 2 * torch.atan2(_norm(x - y), _norm(x + y))

    def exp(self, x, v):
        theta = _norm(v, keepdim=True)
        z = torch.cos(theta) * x + _sin_over(theta) * v
        return z / _norm(z, keepdim=True)  # |z| = 1 up to rounding; dividing keeps repeated steps on the sphere

    def log(self, x, y):
        # u = Pi_x(y) = Pi_x(y - c x) for any c: with c = sign <x, y>, y - c x is an exact difference near x and
        # near -x alike, so that u, of length sin(theta), has full relative precision at every angle.
        cos = (x * y).sum(-1, keepdim=True)
        w = y - torch.sign(cos) * x
        u = w - (x * w).sum(-1, keepdim=True) * x
        sin = _norm(u, keepdim=True)
        theta = torch.atan2(sin, cos)
        # At the cut locus (y = -x up to rounding) u is rounding noise, possibly along x, and every direction is a
        # geodesic: we take that of the first axis, or of the second where x is near the first. Checking first
        # saves a third of Log's time on a CPU; on a GPU the check would wait for the device, and a graph being
        # traced (torch.compile, torch.export, ONNX) cannot branch on a value.
        cut = (sin <= torch.finfo(x.dtype).eps) & (cos < 0)
        if x.device.type != "cpu" or torch.compiler.is_compiling() or cut.any():
            near_first = x[..., :1].abs() > 0.7  # then |x_1| < 0.72: the second axis is 44 degrees or more from x
            x_axis = torch.where(near_first, x[..., 1:2], x[..., :1])  # <x, axis>; |Pi_x(axis)|^2 = 1 - x_axis^2
            eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
            u = torch.where(cut, torch.where(near_first, eye[1], eye[0]) - x_axis * x, u)
            sin = torch.where(cut, _sqrt(1 - x_axis * x_axis), sin)
        return _angle_over_sin(theta, sin) * u

    def geodesic(self, x0, x1, tau):
        v = self.log(x0, x1)
        theta = _norm(v, keepdim=True)
        point = self.exp(x0, tau * v)
        velocity = torch.cos(tau * theta) * v - theta * torch.sin(tau * theta) * x0
        return point, velocity

    def transport(self, x, y, v):
        # Along the minimal geodesic from x to y: the reflection of v across the hyperplane normal to s = x + y,
        # which is v - <y, v> / (1 + <x, y>) s for v in T_xM, but with 1 + <x, y> = |s|^2 / 2 it does not cancel
        # near y = -x. Where |x| != |y| in the last bit the reflection tilts the result out of T_yM by about
        # eps / |s|, which Pi_{T_yM} takes away. Undefined at y = -x (s = 0), where the result is Pi_{T_yM}(v).
        s = _unit(x + y, 0)
        return self.proj_tangent(y, v - 2 * (s * v).sum(-1, keepdim=True) * s)


class Product(Manifold):
    """M_1 x ... x M_k, the factors' coordinates side by side on the last axis; the product metric."""

    def __init__(self, *factors):
        if not factors:
            raise ValueError("Product needs at least one factor")
        self.factors = factors
        self.sizes = [f.ambient_dim for f in factors]
        self.dim = sum(f.dim for f in factors)
        self.ambient_dim = sum(self.sizes)

    def __repr__(self):
        return "Product(" + ", ".join(map(repr, self.factors)) + ")"

    def split(self, x):
        """The coordinates of each factor, in order."""
        if x.shape[-1] != self.ambient_dim:
            raise ValueError(f"{self!r} expects a last axis of size {self.ambient_dim}, got shape {tuple(x.shape)}")
        return torch.split(x, self.sizes, dim=-1)

    def _map(self, name, *args):
        return torch.cat([getattr(f, name)(*parts) for f, *parts in zip(self.factors, *map(self.split, args))], -1)

    def exp(self, x, v):
        return self._map("exp", x, v)

    def log(self, x, y):
        return self._map("log", x, y)

    def proj(self, x):
        return self._map("proj", x)

    def proj_tangent(self, x, v):
        return self._map("proj_tangent", x, v)

    def inner(self, x, u, v):
        return sum(f.inner(*p) for f, *p in zip(self.factors, self.split(x), self.split(u), self.split(v)))

    def dist(self, x, y):
        return _norm(torch.stack([f.dist(*p) for f, *p in zip(self.factors, self.split(x), self.split(y))], -1))

    def geodesic(self, x0, x1, tau):
        pairs = [f.geodesic(p0, p1, tau) for f, p0, p1 in zip(self.factors, self.split(x0), self.split(x1))]
        return torch.cat([p for p, _ in pairs], -1), torch.cat([v for _, v in pairs], -1)

    def transport(self, x, y, v):
        return self._map("transport", x, y, v)


class Power(Manifold):
    """A^n over points (..., n, D): n copies of A under the product metric, e.g. the chunk manifold A^Tp.

    The closed forms of A act on each copy; the metric sums over the copies."""

    def __init__(self, factor, n):
        self.factor, self.n = factor, n
        self.dim, self.ambient_dim = n * factor.dim, factor.ambient_dim

    def __repr__(self):
        return f"Power({self.factor!r}, {self.n})"

    def exp(self, x, v):
        return self.factor.exp(x, v)

    def log(self, x, y):
        return self.factor.log(x, y)

    def proj(self, x):
        return self.factor.proj(x)

    def proj_tangent(self, x, v):
        return self.factor.proj_tangent(x, v)

    def inner(self, x, u, v):
        return self.factor.inner(x, u, v).sum(-1)

    def dist(self, x, y):
        return _norm(self.factor.dist(x, y))

    def geodesic(self, x0, x1, tau):
        return self.factor.geodesic(x0, x1, tau)

    def transport(self, x, y, v):
        return self.factor.transport(x, y, v)


def frechet_mean(manifold, points, steps=200, tol=None):
    """argmin_m sum_i dist(m, x_i)^2 over points (N, D), by Riemannian gradient descent.

    The step m <- Exp_m(mean_i Log_m(x_i)) is the gradient step of half the mean squared distance
    with unit step size; on a Euclidean space it lands on the arithmetic mean at once. It stops when that
    gradient is shorter than tol, by default 8 eps of the points' dtype (times their largest coordinate where
    that exceeds 1): rounding holds it near eps, so that a fixed 1e-10 would never be reached in float32."""
    if points.dim() != 2 or points.shape[0] == 0:
        raise ValueError(f"frechet_mean expects points shaped (N, D) with N > 0, got {tuple(points.shape)}")
    if tol is None:
        tol = 8 * torch.finfo(points.dtype).eps * max(1.0, points.abs().max().item())
    m = points[_norm(points - points.mean(0)).argmin()]  # start at the point nearest the ambient mean
    for _ in range(steps):
        grad = manifold.log(m, points).mean(0)
        m = manifold.exp(m, grad)
        if manifold.norm(m, grad) < tol:
            break
    return m


def flip_to_hemisphere(q, center):
    """Replace q by -q wherever <q, center> < 0: pins unit quaternions to the hemisphere of `center`."""
    return torch.where((q * center).sum(-1, keepdim=True) < 0, -q, q)


def pin_sign(q):
    """Unit quaternions q (N, 4) of either sign -> (the same rotations on the hemisphere of their Frechet mean,
    that mean). The first flip uses the principal axis of sum_i q_i q_i^T (the eigenvector of its largest
    eigenvalue, signed so that its largest coordinate is positive): it sees q and -q alike, so neither result
    depends on the order or the signs of the quaternions."""
    if q.dim() != 2 or q.shape[0] == 0:
        raise ValueError(f"pin_sign expects quaternions shaped (N, 4) with N > 0, got {tuple(q.shape)}")
    _, vectors = torch.linalg.eigh(q.T @ q)
    axis = vectors[:, -1]
    axis = axis * torch.sign(axis[axis.abs().argmax()])
    mean = frechet_mean(Sphere(q.shape[-1] - 1), flip_to_hemisphere(q, axis))
    return flip_to_hemisphere(q, mean), mean


def manifold_from_repr(text):
    """Rebuild a manifold from its repr, e.g. 'Product(Euclidean(3), Sphere(3), Euclidean(2))'."""
    classes = {c.__name__: c for c in (Euclidean, Sphere, Product, Power)}

    def build(node):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in classes and not node.keywords:
            return classes[node.func.id](*map(build, node.args))
        if isinstance(node, ast.Constant) and isinstance(node.value, int):
            return node.value
        raise ValueError(f"not a manifold description: {text!r}")

    try:
        return build(ast.parse(text, mode="eval").body)
    except SyntaxError:
        raise ValueError(f"not a manifold description: {text!r}") from None
