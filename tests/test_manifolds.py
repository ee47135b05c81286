"""manifolds.py against closed forms, identities and finite differences (Sec. III-A-1, III-C)."""
import math

import mpmath
import pytest
import torch
from analytic import random_point, random_tangent
from conftest import run

from manifolds import Euclidean, Power, Product, Sphere, flip_to_hemisphere, frechet_mean, pin_sign
from priors import StandardGaussian, UniformHemisphere, UniformSphere, WrappedGaussian, make_prior

KITCHEN = Product(Euclidean(3), Sphere(3), Euclidean(2))
MANIFOLDS = [Euclidean(3), Sphere(2), Sphere(3), KITCHEN, Power(Sphere(2), 4), Power(KITCHEN, 3)]
IDS = [repr(m) for m in MANIFOLDS]


def spheres_of(manifold):
    """The spherical factors of a manifold and slices of the last axis where they live."""
    m = manifold.factor if isinstance(manifold, Power) else manifold
    factors, start, out = (m.factors if isinstance(m, Product) else (m,)), 0, []
    for f in factors:
        if isinstance(f, Sphere):
            out.append(slice(start, start + f.ambient_dim))
        start += f.ambient_dim
    return out


def short_tangent(manifold, x, gen, max_angle=2.5):
    """A tangent vector whose spherical parts are shorter than max_angle (inside the injectivity radius)."""
    v = random_tangent(manifold, x, generator=gen)
    for sl in spheres_of(manifold):
        part = v[..., sl]
        length = part.norm(dim=-1, keepdim=True)
        v[..., sl] = part / length * max_angle * torch.rand(length.shape, dtype=x.dtype, generator=gen)
    return v


@pytest.mark.parametrize("manifold", MANIFOLDS, ids=IDS)
def test_exp_log_inverse(manifold):
    gen = torch.Generator().manual_seed(0)
    x = random_point(manifold, (64,), generator=gen)
    v = short_tangent(manifold, x, gen)
    torch.testing.assert_close(manifold.log(x, manifold.exp(x, v)), v, atol=1e-9, rtol=1e-9)  # Log o Exp = id
    y = random_point(manifold, (64,), generator=gen)
    torch.testing.assert_close(manifold.exp(x, manifold.log(x, y)), y, atol=1e-9, rtol=1e-9)  # Exp o Log = id
    torch.testing.assert_close(manifold.norm(x, manifold.log(x, y)), manifold.dist(x, y), atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("manifold", MANIFOLDS, ids=IDS)
def test_geodesic_endpoints_speed_and_velocity(manifold):
    gen = torch.Generator().manual_seed(1)
    x0, x1 = random_point(manifold, (32,), generator=gen), random_point(manifold, (32,), generator=gen)
    extra = (1,) * (x0.dim() - 1)
    for tau, expected in ((0.0, x0), (1.0, x1)):
        torch.testing.assert_close(manifold.geodesic(x0, x1, torch.full(extra, tau, dtype=x0.dtype))[0], expected)
    tau = torch.rand(32, *extra, dtype=x0.dtype, generator=gen)
    point, velocity = manifold.geodesic(x0, x1, tau)
    torch.testing.assert_close(manifold.norm(point, velocity), manifold.dist(x0, x1))  # constant speed = length
    torch.testing.assert_close(manifold.proj_tangent(point, velocity), velocity)  # tangent at gamma(tau)
    h = 1e-6
    fd = (manifold.geodesic(x0, x1, tau + h)[0] - manifold.geodesic(x0, x1, tau - h)[0]) / (2 * h)
    torch.testing.assert_close(velocity, fd, atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(point, manifold.exp(x0, tau * manifold.log(x0, x1)))


@pytest.mark.parametrize("manifold", MANIFOLDS, ids=IDS)
def test_projections_idempotent(manifold):
    gen = torch.Generator().manual_seed(2)
    shape = (16, manifold.n, manifold.ambient_dim) if isinstance(manifold, Power) else (16, manifold.ambient_dim)
    ambient = 3 * torch.randn(shape, dtype=torch.float64, generator=gen)
    x = manifold.proj(ambient)
    torch.testing.assert_close(manifold.proj(x), x)
    for sl in spheres_of(manifold):
        torch.testing.assert_close(x[..., sl].norm(dim=-1), torch.ones(x.shape[:-1], dtype=x.dtype))
        # the closest point of the sphere is the radial one
        torch.testing.assert_close(x[..., sl], ambient[..., sl] / ambient[..., sl].norm(dim=-1, keepdim=True))
    v = manifold.proj_tangent(x, ambient)
    torch.testing.assert_close(manifold.proj_tangent(x, v), v)
    for sl in spheres_of(manifold):
        torch.testing.assert_close((x[..., sl] * v[..., sl]).sum(-1), torch.zeros(x.shape[:-1], dtype=x.dtype))
    # orthogonal projection: the residual is orthogonal to every tangent vector
    w = random_tangent(manifold, x, generator=gen)
    torch.testing.assert_close(((ambient - v) * w).sum(-1), torch.zeros(x.shape[:-1], dtype=x.dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sphere_distance_precision(dtype):
    sphere = Sphere(2)
    angles = torch.tensor([0.0, 1e-7, 1e-4, 0.3, 2.0, math.pi - 1e-4, math.pi], dtype=torch.float64)
    x = torch.tensor([1.0, 0.0, 0.0], dtype=dtype).expand(len(angles), 3)
    y = torch.stack([angles.cos(), angles.sin(), torch.zeros_like(angles)], -1).to(dtype)
    torch.testing.assert_close(sphere.dist(x, y).double(), angles, rtol=1e-5, atol=1e-12)
    torch.testing.assert_close(sphere.log(x, y).norm(dim=-1).double(), angles, rtol=1e-5, atol=1e-12)


CASES = ["identical", "1e-7 apart", "antipodal", "zero tangent"]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("manifold", [Sphere(2), Sphere(3), KITCHEN, Power(KITCHEN, 2)], ids=repr)
def test_finite_values_and_gradients(manifold, case, dtype):
    gen = torch.Generator().manual_seed(3)
    x = random_point(manifold, (8,), dtype=dtype, generator=gen)
    y = {"identical": x.clone(), "1e-7 apart": manifold.exp(x, random_tangent(manifold, x, 1e-7, gen)),
         "antipodal": manifold.proj(-x), "zero tangent": random_point(manifold, (8,), dtype, gen)}[case]
    v = torch.zeros_like(x) if case == "zero tangent" else random_tangent(manifold, x, generator=gen)
    x, y, v = x.requires_grad_(), y.requires_grad_(), v.requires_grad_()
    tau = torch.full(x.shape[:-1] + (1,), 0.3, dtype=dtype, requires_grad=True)
    outputs = [manifold.exp(x, v), manifold.log(x, y), manifold.dist(x, y), manifold.norm(x, v), manifold.proj(x),
               manifold.proj_tangent(x, v), manifold.inner(x, v, v), *manifold.geodesic(x, y, tau)]
    for out in outputs:
        assert torch.isfinite(out).all()
    weights = [torch.randn(o.shape, dtype=dtype, generator=gen) for o in outputs]
    grads = torch.autograd.grad(sum((w * o).sum() for w, o in zip(weights, outputs)), (x, y, v, tau))
    for g in grads:
        assert torch.isfinite(g).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", CASES)
def test_inference_path_gives_the_training_values(case, dtype):
    """Without autograd, sqrt and sin(x)/x take one-op forms (torch.sqrt, torch.sinc): the same values."""
    manifold, gen = Power(KITCHEN, 2), torch.Generator().manual_seed(5)
    x = random_point(manifold, (8,), dtype=dtype, generator=gen)
    y = {"identical": x.clone(), "1e-7 apart": manifold.exp(x, random_tangent(manifold, x, 1e-7, gen)),
         "antipodal": manifold.proj(-x), "zero tangent": random_point(manifold, (8,), dtype, gen)}[case]
    v = torch.zeros_like(x) if case == "zero tangent" else random_tangent(manifold, x, generator=gen)
    v = torch.cat([v[:4], 1e-5 * v[4:]])  # angles on both sides of the series' switch

    def maps(x, y, v):
        return manifold.exp(x, v), manifold.log(x, y), manifold.dist(x, y), manifold.norm(x, v)
    fast = maps(x, y, v)
    slow = maps(*(z.clone().requires_grad_() for z in (x, y, v)))
    tol = {"rtol": 0, "atol": 4 * torch.finfo(dtype).eps}
    for f, s in zip(fast, slow):
        torch.testing.assert_close(f, s.detach(), **tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_values_at_degenerate_inputs(dtype):
    sphere = Sphere(3)
    x = random_point(sphere, (8,), dtype, torch.Generator().manual_seed(4))
    zero = torch.zeros_like(x)
    torch.testing.assert_close(sphere.exp(x, zero), x)
    torch.testing.assert_close(sphere.log(x, x), zero, atol=1e-6, rtol=0)
    torch.testing.assert_close(sphere.dist(x, x), zero[..., 0])
    torch.testing.assert_close(sphere.dist(x, -x), torch.full_like(zero[..., 0], math.pi))
    torch.testing.assert_close(sphere.log(x, -x).norm(dim=-1), torch.full_like(zero[..., 0], math.pi), rtol=1e-5, atol=0)


def test_gradients_at_zero_are_the_derivative():
    """d Exp_x(v)/dv at v = 0 and d Log_x(y)/dy at y = x are the tangent projection I - x x^T."""
    sphere = Sphere(2)
    gen = torch.Generator().manual_seed(5)
    x, w = random_point(sphere, (6,), generator=gen), torch.randn(6, 3, dtype=torch.float64, generator=gen)
    expected = w - (w * x).sum(-1, keepdim=True) * x
    v = torch.zeros_like(x, requires_grad=True)
    torch.testing.assert_close(torch.autograd.grad((w * sphere.exp(x, v)).sum(), v)[0], expected)
    y = x.clone().requires_grad_()
    torch.testing.assert_close(torch.autograd.grad((w * sphere.log(x, y)).sum(), y)[0], expected)


def test_frechet_mean():
    sphere, pole = Sphere(2), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    # a ring around the pole: the mean is the pole, by symmetry
    phi = torch.arange(7, dtype=torch.float64) * 2 * math.pi / 7
    ring = torch.stack([0.5 * phi.cos(), 0.5 * phi.sin(), torch.ones_like(phi)], -1)
    torch.testing.assert_close(frechet_mean(sphere, sphere.proj(ring)), pole, atol=1e-10, rtol=0)
    # a random cluster: the Riemannian gradient vanishes and every nearby point has a larger cost
    gen = torch.Generator().manual_seed(6)
    cluster = sphere.exp(pole, random_tangent(sphere, pole.expand(50, 3), 0.4, gen))
    m = frechet_mean(sphere, cluster)
    assert sphere.log(m, cluster).mean(0).norm() < 1e-10
    cost = (sphere.dist(m, cluster) ** 2).sum()
    for _ in range(20):
        nearby = sphere.exp(m, random_tangent(sphere, m, 1e-3, gen))
        assert (sphere.dist(nearby, cluster) ** 2).sum() > cost
    # on a Euclidean space it is the arithmetic mean; on a product it is taken factor by factor
    points = random_point(KITCHEN, (40,), generator=gen)
    m = frechet_mean(KITCHEN, points)
    torch.testing.assert_close(m[:3], points[:, :3].mean(0))
    torch.testing.assert_close(m[3:7], frechet_mean(Sphere(3), points[:, 3:7]))


def test_pin_sign_is_independent_of_order_and_signs():
    # a wide cluster (0.4 rad per tangent direction) has pairs more than pi/2 apart, so a reference taken from
    # whichever quaternion comes first splits it differently: before pin_sign, 20 orderings gave means 0.3 rad apart
    sphere, gen = Sphere(3), torch.Generator().manual_seed(0)
    centre = sphere.proj(torch.tensor([1.0, 2.0, -1.0, 0.5]))
    q = sphere.exp(centre, random_tangent(sphere, centre.expand(200, 4), 0.4, gen))
    q = q * torch.where(torch.rand(200, 1, generator=gen) < 0.5, -1.0, 1.0)
    pinned, mean = pin_sign(q)
    assert torch.all((pinned * mean).sum(-1) >= 0)
    torch.testing.assert_close((pinned * q).sum(-1).abs(), torch.ones(200))  # the same rotations
    for _ in range(20):
        order = torch.randperm(200, generator=gen)
        other = pin_sign(-q[order])[1]
        assert sphere.dist(mean, other) < 1e-5
    assert sphere.dist(mean, centre) < 0.15  # near the centre the cluster was drawn around (not -centre)


def test_flip_to_hemisphere():
    gen = torch.Generator().manual_seed(7)
    q, center = random_point(Sphere(3), (200,), generator=gen), random_point(Sphere(3), (), generator=gen)
    flipped = flip_to_hemisphere(q, center)
    assert ((flipped * center).sum(-1) >= 0).all()
    same = (flipped == q).all(-1)
    assert (same | (flipped == -q).all(-1)).all() and same.any() and not same.all()
    torch.testing.assert_close(flipped[same], q[same])
    assert (same == ((q * center).sum(-1) >= 0)).all()


def ks_uniform(samples):
    """Kolmogorov-Smirnov distance of samples in [0, 1] from U[0, 1]."""
    s, _ = samples.sort()
    n = len(s)
    grid = torch.arange(1, n + 1, dtype=s.dtype) / n
    return torch.maximum(grid - s, s - (grid - 1 / n)).max().item()


def test_priors():
    torch.manual_seed(8)
    n = 40000
    g = StandardGaussian(3, torch.float64).sample((n,))
    assert g.mean(0).abs().max() < 0.03 and (torch.cov(g.T) - torch.eye(3, dtype=g.dtype)).abs().max() < 0.03
    # uniform on S^2: by Archimedes each coordinate is uniform on [-1, 1]
    u = UniformSphere(2, torch.float64).sample((n,))
    torch.testing.assert_close(u.norm(dim=-1), torch.ones(n, dtype=u.dtype))
    assert ks_uniform((u[:, 2] + 1) / 2) < 0.01
    # uniform on the closed hemisphere of S^2: <x, c> is uniform on [0, 1]; on S^3, E<x, c> = 4 / (3 pi)
    c2 = Sphere(2).proj(torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    h = UniformHemisphere(c2).sample((n,))
    assert ((h * c2).sum(-1) >= 0).all() and ks_uniform((h * c2).sum(-1)) < 0.01
    c3 = Sphere(3).proj(torch.tensor([1.0, -2.0, 0.5, 0.3], dtype=torch.float64))
    assert abs((UniformHemisphere(c3).sample((n,)) * c3).sum(-1).mean() - 4 / (3 * math.pi)) < 0.005
    # wrapped Gaussian: on the sphere, and its Log at the mean is N(0, scale^2) on the tangent space
    sphere, scale = Sphere(2), 0.3
    w = WrappedGaussian(c2, scale).sample((n,))
    torch.testing.assert_close(w.norm(dim=-1), torch.ones(n, dtype=w.dtype))
    tangent = sphere.log(c2.expand_as(w), w)
    assert (tangent @ c2).abs().max() < 1e-12 and tangent.mean(0).abs().max() < 0.01
    cov = torch.cov(tangent.T)
    torch.testing.assert_close(cov, scale ** 2 * (torch.eye(3, dtype=cov.dtype) - torch.outer(c2, c2)), atol=0.003, rtol=0)
    assert sphere.dist(frechet_mean(sphere, w), c2) < 0.01


def test_make_prior():
    torch.manual_seed(9)
    centre = Sphere(3).proj(torch.tensor([0.2, 0.9, -0.3, 0.1], dtype=torch.float64))
    quats = WrappedGaussian(centre, 0.2).sample((300,))
    demos = torch.cat([torch.randn(300, 3, dtype=torch.float64), quats, torch.rand(300, 2, dtype=torch.float64)], -1)
    for kind, expected in (("wrapped", WrappedGaussian), ("uni", UniformSphere), ("hemi", UniformHemisphere)):
        prior = make_prior(KITCHEN, demos, sphere=kind, scale=0.5)
        assert [type(p) for p in prior.priors] == [StandardGaussian, expected, StandardGaussian]
        chunk = prior.sample((1000, 16))
        assert chunk.shape == (1000, 16, 9)
        torch.testing.assert_close(KITCHEN.proj(chunk), chunk)
        if kind != "uni":
            mean = prior.priors[1].mean if kind == "wrapped" else prior.priors[1].center
            torch.testing.assert_close(mean, frechet_mean(Sphere(3), quats))
            assert Sphere(3).dist(mean, centre) < 0.05
        if kind == "hemi":
            assert ((chunk[..., 3:7] @ mean) >= 0).all()
    with pytest.raises(ValueError, match="sphere prior"):
        make_prior(KITCHEN, demos, sphere="gauss")
    with pytest.raises(ValueError, match="last axis of size 9"):
        make_prior(KITCHEN, demos[:, :8])


@pytest.mark.parametrize("manifold", MANIFOLDS, ids=IDS)
def test_parallel_transport(manifold):
    """Along the geodesic from x to y: the velocity at x goes to the velocity at y, the metric is kept, and
    transporting back returns the vector."""
    gen = torch.Generator().manual_seed(10)
    x, y = random_point(manifold, (32,), generator=gen), random_point(manifold, (32,), generator=gen)
    u, w = random_tangent(manifold, x, generator=gen), random_tangent(manifold, x, generator=gen)
    extra = (1,) * (x.dim() - 1)
    start, end = (manifold.geodesic(x, y, torch.full(extra, tau, dtype=x.dtype))[1] for tau in (0.0, 1.0))
    torch.testing.assert_close(manifold.transport(x, y, start), end)
    tu, tw = manifold.transport(x, y, u), manifold.transport(x, y, w)
    torch.testing.assert_close(manifold.proj_tangent(y, tu), tu)
    torch.testing.assert_close(manifold.inner(y, tu, tw), manifold.inner(x, u, w))
    torch.testing.assert_close(manifold.transport(y, x, tu), u)


# High-precision references (mpmath comes with torch, through sympy). The float inputs are taken as exact and
# normalised at 40 digits, so that the reference is the map at the points the floats stand for.
mpmath.mp.dps = 40


def mp_unit(a):
    a = [mpmath.mpf(float(c)) for c in a]
    n = mpmath.sqrt(mpmath.fsum(c * c for c in a))
    return [c / n for c in a]


def mp_dot(a, b):
    return mpmath.fsum(p * q for p, q in zip(a, b))


def mp_log(x, y):
    x, y = mp_unit(x), mp_unit(y)
    cos = mp_dot(x, y)
    u = [b - cos * a for a, b in zip(x, y)]
    sin = mpmath.sqrt(mp_dot(u, u))
    return [mpmath.atan2(sin, cos) / sin * c for c in u]


def mp_transport(x, y, v):
    """Parallel transport of Pi_x(v) from x to y: v - <y, v> / (1 + <x, y>) (x + y)."""
    x, y, v = mp_unit(x), mp_unit(y), [mpmath.mpf(float(c)) for c in v]
    radial = mp_dot(x, v)
    v = [b - radial * a for a, b in zip(x, v)]
    k = mp_dot(y, v) / (1 + mp_dot(x, y))
    return [c - k * (a + b) for c, a, b in zip(v, x, y)]


def max_relative_error(got, references):
    ref = torch.tensor([[float(c) for c in r] for r in references], dtype=torch.float64)
    return ((got.double() - ref).norm(dim=-1) / ref.norm(dim=-1)).max().item()


def unit_tangents(x, gen):
    """A unit tangent vector at each of the points x (float64)."""
    v = random_tangent(Sphere(x.shape[-1] - 1), x, generator=gen)
    return v / v.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [2, 3])
def test_log_is_tangent_at_and_near_the_cut_locus(n, dtype):
    """Issue 18 item 5: Log_x(y) for y = -x (up to rounding) is a tangent vector of length pi, whatever |x| is in
    the last bit; before, it pointed along x for 21% of exactly antipodal pairs (float32 and float64)."""
    sphere, gen = Sphere(n), torch.Generator().manual_seed(11)
    x64 = random_point(sphere, (500,), generator=gen)
    axes = torch.eye(n + 1, dtype=torch.float64)  # the fallback's two axes, and points where the choice switches
    x64 = torch.cat([x64, axes, -axes, sphere.proj(torch.ones(n + 1, dtype=torch.float64)).expand(1, n + 1),
                     sphere.proj(torch.tensor([0.7, 0.71, 0.05, 0.0][:n + 1], dtype=torch.float64)).expand(1, n + 1)])
    x = x64.to(dtype)
    eps = torch.finfo(dtype).eps
    v = unit_tangents(x64, gen)
    exact = {"-x": -x, "proj(-x)": sphere.proj(-x), "-x one ulp off": torch.nextafter(-x, torch.zeros_like(x))}
    near = {f"pi - {d:g}": (math.cos(math.pi - d) * x64 + math.sin(math.pi - d) * v).to(dtype)
            for d in (1e-2, 1e-4, 1e-6, 1e-8, 1e-12)}
    for case, y in {**exact, **near}.items():
        log = sphere.log(x, y)
        assert (x * log).sum(-1).abs().max() < 1e-6, case
        torch.testing.assert_close(log.norm(dim=-1), sphere.dist(x, y), rtol=4 * eps, atol=0, msg=case)
        torch.testing.assert_close(sphere.exp(x, log), y, rtol=0, atol=8 * eps if case in exact else 1e-3)
    # the geodesic to the antipode: its midpoint is pi/2 from both ends (before, it was one of the ends)
    for x0 in (x, sphere.proj(torch.tensor([1.0, 0.0, 2.0, 1.0][:n + 1], dtype=dtype))):
        mid = sphere.geodesic(x0, -x0, 0.5)[0]
        for end in (x0, -x0):
            torch.testing.assert_close(sphere.dist(end, mid), torch.full_like(mid[..., 0], math.pi / 2))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_log_relative_error_at_short_distances(dtype):
    """Issue 18 item 6: Log_x(y) to a few eps of relative error at any angle (float32 before: 1.3e-4 at 1e-3 rad,
    0.16 at 1e-6 rad), and Log_x(x) = 0 exactly (before: 1.5e-7)."""
    sphere, gen, eps = Sphere(3), torch.Generator().manual_seed(12), torch.finfo(dtype).eps
    x64 = random_point(sphere, (50,), generator=gen)
    v, x = unit_tangents(x64, gen), x64.to(dtype)
    for theta in (1e-3, 1e-4, 1e-5, 1e-6):
        y = (math.cos(theta) * x64 + math.sin(theta) * v).to(dtype)
        assert max_relative_error(sphere.log(x, y), map(mp_log, x, y)) < 8 * eps, theta
    assert (sphere.log(x, x) == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_parallel_transport_near_antipodal_points(dtype):
    """Issue 18 item 7: transport from x to y at pi - delta from x to a few eps, where 1 + <x, y> cancels (float32
    before: 0.57 at pi - 1e-3); the result is tangent at y."""
    sphere, gen, eps = Sphere(3), torch.Generator().manual_seed(13), torch.finfo(dtype).eps
    x64 = random_point(sphere, (50,), generator=gen)
    d, w = unit_tangents(x64, gen), random_tangent(sphere, x64, generator=gen)
    x, w = x64.to(dtype), w.to(dtype)
    for delta in (1e-1, 1e-2, 1e-3, 1e-4):
        y = (math.cos(math.pi - delta) * x64 + math.sin(math.pi - delta) * d).to(dtype)
        moved = sphere.transport(x, y, w)
        assert max_relative_error(moved, map(mp_transport, x, y, w)) < 10 * eps, delta
        assert ((moved * y).sum(-1).abs() / moved.norm(dim=-1)).max() < 2 * eps


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_proj_of_tiny_vectors_and_its_gradient_at_zero(dtype):
    """Issue 18 item 8: proj(1e-25 v) is a unit vector (float32 before: of norm 2e13), proj is scale-invariant
    above sqrt(tiny), and the gradient of |Log_a(proj(h))|^2 is 0 at h = 0 (before: inf) and (I - z z^T) / |h|
    times the gradient at z = proj(h) elsewhere."""
    sphere, gen = Sphere(3), torch.Generator().manual_seed(14)
    v, a = torch.randn(8, 4, dtype=dtype, generator=gen), random_point(sphere, (8,), dtype, gen)
    torch.testing.assert_close(sphere.proj(1e-25 * v).norm(dim=-1), torch.ones(8, dtype=dtype))
    torch.testing.assert_close(sphere.proj(1e-10 * v), sphere.proj(v))

    def loss(y):
        return (sphere.log(a, y) ** 2).sum()
    h = torch.zeros(8, 4, dtype=dtype, requires_grad=True)
    assert (torch.autograd.grad(loss(sphere.proj(h)), h)[0] == 0).all()
    h = (1e-10 * v).requires_grad_()
    z = sphere.proj(h).detach().requires_grad_()
    outer = torch.autograd.grad(loss(z), z)[0]
    expected = (outer - (outer * z).sum(-1, keepdim=True) * z) / h.detach().norm(dim=-1, keepdim=True)
    torch.testing.assert_close(torch.autograd.grad(loss(sphere.proj(h)), h)[0], expected)


def test_frechet_mean_float32_stops_at_its_tolerance():
    """Issue 18 item 9: in float32 the default tolerance is reached, in a few steps; before, the fixed 1e-10 was
    not, and every call ran all 200 steps."""
    class CountingSphere(Sphere):
        steps = 0

        def log(self, x, y):
            CountingSphere.steps += 1
            return super().log(x, y)
    sphere, gen = CountingSphere(3), torch.Generator().manual_seed(15)
    centre = sphere.proj(torch.tensor([0.2, 0.9, -0.3, 0.1], dtype=torch.float64))
    points = sphere.exp(centre, random_tangent(sphere, centre.expand(500, 4), 0.4, gen)).float()
    m = frechet_mean(sphere, points)
    assert CountingSphere.steps <= 20
    assert sphere.log(m, points).mean(0).norm() < 8 * torch.finfo(torch.float32).eps
    assert sphere.dist(m.double(), frechet_mean(Sphere(3), points.double())) < 1e-6


def test_gradients_match_finite_differences():
    """Autograd through exp, log, transport and proj (float64), far from, near and almost opposite each other."""
    sphere, gen = Sphere(3), torch.Generator().manual_seed(16)
    x = random_point(sphere, (6,), generator=gen)
    d = unit_tangents(x, gen)
    for angle in (1.0, 3e-3, math.pi - 1e-3):  # 3e-3 rad: the series of Log's ratio
        y = math.cos(angle) * x + math.sin(angle) * d
        w = random_tangent(sphere, x, generator=gen)
        for f, inputs in ((sphere.log, (x, y)), (sphere.exp, (x, angle * d)), (sphere.transport, (x, y, w)),
                          (sphere.proj, (2 * y,))):
            assert torch.autograd.gradcheck(f, tuple(t.clone().requires_grad_() for t in inputs)), (f, angle)


def test_speed_benchmark_runs():
    """python -m benchmarks.manifold_speed, as a user types it, at a tiny size; --baseline times a copy of ours."""
    out = run("-m", "benchmarks.manifold_speed", "--batch", "4", "--repeats", "3", "--warmup", "1",
              "--baseline", "manifolds.py").stdout
    table = {line.split("|")[0].strip(): line.split("|")[1:] for line in out.splitlines() if "|" in line}
    assert set(table) >= {"Exp", "Log", "Exp(Log)", "Exp(Log/2) fwd+bwd"}
    assert all(float(table[row][0]) > 0 for row in ("Exp", "Log"))
