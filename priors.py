"""The priors rho_0 of the flows (paper Sec. III-C), on the action manifolds of manifolds.py.

`StandardGaussian` on Euclidean factors, `WrappedGaussian`, `UniformSphere` and `UniformHemisphere` on
spherical ones, `ProductPrior` to combine them, and `make_prior` to build the paper's default from the
demonstrated points (`sphere_means` gives the centres it uses). A prior's sample(shape) draws independent
points (*shape, D).

Exports: StandardGaussian, WrappedGaussian, UniformSphere, UniformHemisphere, ProductPrior, sphere_means,
SPHERE_PRIORS, make_prior.
"""
import torch

from manifolds import Euclidean, Product, Sphere, flip_to_hemisphere, frechet_mean


class StandardGaussian:
    """N(0, I) on Euclidean(n)."""

    def __init__(self, n, dtype=torch.float32):
        self.manifold, self.dtype = Euclidean(n), dtype

    def sample(self, shape, generator=None, device=None):
        return torch.randn(*shape, self.manifold.dim, generator=generator, dtype=self.dtype, device=device)


class WrappedGaussian:
    """Exp_mean(v) with v ~ N(0, scale^2 I) on the tangent space of the sphere at `mean`."""

    def __init__(self, mean, scale=1.0):
        self.manifold, self.mean, self.scale = Sphere(mean.shape[-1] - 1), mean, scale

    def sample(self, shape, generator=None, device=None):
        mean = self.mean.to(device) if device is not None else self.mean
        xi = torch.randn(*shape, mean.shape[-1], generator=generator, dtype=mean.dtype, device=mean.device)
        return self.manifold.exp(mean, self.scale * self.manifold.proj_tangent(mean, xi))


class UniformSphere:
    """The uniform distribution on S^n: a normalised standard Gaussian in R^(n+1)."""

    def __init__(self, n, dtype=torch.float32):
        self.manifold, self.dtype = Sphere(n), dtype

    def sample(self, shape, generator=None, device=None):
        xi = torch.randn(*shape, self.manifold.ambient_dim, generator=generator, dtype=self.dtype, device=device)
        return self.manifold.proj(xi)


class UniformHemisphere:
    """The uniform distribution on the closed hemisphere {x : <x, center> >= 0} of S^n."""

    def __init__(self, center):
        self.center = center
        self.uniform = UniformSphere(center.shape[-1] - 1, dtype=center.dtype)
        self.manifold = self.uniform.manifold

    def sample(self, shape, generator=None, device=None):
        center = self.center.to(device) if device is not None else self.center
        # x -> -x is an isometry that carries the other hemisphere onto this one, so uniformity is kept.
        return flip_to_hemisphere(self.uniform.sample(shape, generator, center.device), center)


class ProductPrior:
    """Independent priors on the factors of a Product, concatenated on the last axis."""

    def __init__(self, *priors):
        self.priors = priors
        self.manifold = Product(*(p.manifold for p in priors))

    def sample(self, shape, generator=None, device=None):
        return torch.cat([p.sample(shape, generator, device) for p in self.priors], -1)


def _factors_and_parts(manifold, points):
    if isinstance(manifold, Product):
        return manifold.factors, manifold.split(points)
    return (manifold,), (points,)


def sphere_means(manifold, points):
    """The Frechet mean of each spherical factor's demonstrated points (..., D), in factor order."""
    return [frechet_mean(f, x.reshape(-1, f.ambient_dim)) for f, x in zip(*_factors_and_parts(manifold, points))
            if isinstance(f, Sphere)]


SPHERE_PRIORS = ("wrapped", "uni", "hemi")  # make_prior's kinds of spherical prior


def make_prior(manifold, points=None, sphere="wrapped", scale=1.0, means=None):
    """The prior rho_0 of Sec. III-C on one action manifold A (a factor or a Product of factors).

    Euclidean factors get N(0, I). Spherical factors get, by `sphere`: "wrapped" (a wrapped Gaussian of
    the given scale centred at the Frechet mean of that factor's demonstrated points), "uni" (uniform on
    the sphere) or "hemi" (uniform on the closed hemisphere of that mean). `points` (..., D) are the
    demonstrated actions, or `means` gives those Frechet means (as `sphere_means` returns them). The
    prior of a chunk draws its Tp actions independently: sample((B, Tp))."""
    if sphere not in SPHERE_PRIORS:
        raise ValueError(f"sphere prior must be 'wrapped', 'uni' or 'hemi', got {sphere!r}")
    if means is None:
        if points is None and sphere != "uni":
            raise ValueError("make_prior needs the demonstrated points or their spherical means")
        means = sphere_means(manifold, points) if points is not None else []
    factors = manifold.factors if isinstance(manifold, Product) else (manifold,)
    dtype = means[0].dtype if means else (points.dtype if points is not None else torch.float32)
    priors, means = [], list(means)
    for factor in factors:
        if isinstance(factor, Euclidean):
            priors.append(StandardGaussian(factor.dim, dtype=dtype))
        elif isinstance(factor, Sphere) and sphere == "uni":
            priors.append(UniformSphere(factor.dim, dtype))
        elif isinstance(factor, Sphere):
            mean = means.pop(0)
            priors.append(WrappedGaussian(mean, scale) if sphere == "wrapped" else UniformHemisphere(mean))
        else:
            raise TypeError(f"make_prior has no prior for the factor {factor!r}")
    return priors[0] if len(priors) == 1 else ProductPrior(*priors)
