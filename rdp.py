"""The diffusion baselines (paper Sec. IV-A-2): Riemannian Diffusion Policy (RDP-eps, RDP-x) and Diffusion Policy (DP).

Schedule: Diffusion Policy's, the cosine schedule with T = 100 training levels k = 0..T-1,
    beta_k = min(1 - f((k+1)/T) / f(k/T), 0.999),  f(u) = cos^2((u + 0.008)/1.008 * pi/2),
    abar_k = prod_{i <= k} (1 - beta_i).
The network reads the level as its time input k / T (0 clean, towards 1 noise; the embedding's factor
100 turns it into DP's integer timestep). The NFE budget K visits K levels, noisiest first, then the clean
level, abar = 1 (`sampling_levels`), on one of two grids:
    "leading" (the default)  (K - 1 - j) floor(T / K), j = 0..K-1: [0] at K = 1, [50, 0] at K = 2; the default
                             of the diffusers DDIMScheduler that Diffusion Policy samples with. At K = 1 the
                             network reads pure noise as the clean level 0, which explains the paper's DP at 0.0
                             on Robomimic at 1 NFE.
    "trailing"               T - 1 - round(j T / K): [99] at K = 1, [99, 49] at K = 2; the first evaluation sees
                             the level its input was drawn at, but DP's a1_hat there divides by sqrt(abar_99) =
                             5e-4, and its samples stay as poor at 10 NFEs as at 1.
On LASA (`git show ae17340:RESULTS.md`) leading is the better grid in 5 of the 8 (method, NFE) cells of DP and RDP-eps, trailing in
DP's at 1 NFE and, by less, RDP-eps's at 5 and 10.

DP, on the ambient coordinates taken as a Euclidean space (then Pi_M onto a curved M):
    x_k = sqrt(abar_k) a_1 + sqrt(1 - abar_k) eps,  eps ~ N(0, I),  loss ||eps_theta(x_k, k) - eps||^2;
    DDIM (eta = 0) from k to k':  a1_hat = (x_k - sqrt(1 - abar_k) eps_hat) / sqrt(abar_k),
                                  x_k' = sqrt(abar_k') a1_hat + sqrt(1 - abar_k') eps_hat.

RDP, the same variance-preserving process on M. Each factor has a reference point o: the origin of a
Euclidean factor, the prior's centre (the Frechet mean of the demonstrations) on a sphere. The mean
contracts along the geodesic from o to the clean chunk a_1, and a tangent Gaussian there goes through Exp:
    m_k(a_1) = Exp_o(sqrt(abar_k) Log_o(a_1)),     a_k = Exp_{m_k}(sqrt(1 - abar_k) xi),  xi ~ N(0, I) on T_{m_k}M.
On Euclidean factors this is DP's x_k; the top level is N(0, I) there and the wrapped Gaussian of
scale 1 around o on spheres, the paper's default prior, and sampling starts from it (a sphere has no
variance-exploding version: Exp of an ever wider tangent Gaussian piles up at a_1 and -a_1).
    RDP-eps: h is the tangent perturbation seen from the noisy point, eps = -Log_{a_k}(m_k) / sqrt(1 - abar_k)
             (DP's eps on Euclidean factors); loss ||Pi_T h - eps||^2_{a_k};
             m_hat = Exp_{a_k}(-sqrt(1 - abar_k) Pi_T h),  a1_hat = Exp_o(Log_o(m_hat) / sqrt(abar_k)).
    RDP-x:   h is the clean chunk, a1_hat = Pi_M h; loss ||Log_{a_1}(a1_hat)||^2_{a_1} = dist(a1_hat, a_1)^2.
    DDIM-style deterministic step from k to k': the noise xi_hat = Log_{m_k(a1_hat)}(a_k) / sqrt(1 - abar_k),
             carried by parallel transport along the geodesic through o and a1_hat to the next mean,
             a_k' = Exp_{m_k'(a1_hat)}(sqrt(1 - abar_k') Gamma(xi_hat)); on a Euclidean manifold this is DDIM.

Exports: alphas_cumprod, SPACINGS, sampling_levels, RDP (heads "eps" and "x"), DP.
"""
import math

import torch

from manifolds import Euclidean, Power, Product, Sphere, as_time
from priors import make_prior

T = 100


def alphas_cumprod(n_levels=T, dtype=torch.float64):
    """abar_k for k = 0..n_levels-1 under the capped cosine schedule."""
    def f(u):
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = torch.tensor([min(1 - f((k + 1) / n_levels) / f(k / n_levels), 0.999) for k in range(n_levels)], dtype=dtype)
    return torch.cumprod(1 - betas, 0)


SPACINGS = ("leading", "trailing")  # the DDIM grids of sampling_levels


def sampling_levels(nfe, n_levels=T, spacing="leading"):
    """The K = nfe levels the sampler visits, noisiest first, on the "leading" (the default) or "trailing" grid."""
    if not 1 <= nfe <= n_levels:
        raise ValueError(f"nfe must be between 1 and {n_levels}, got {nfe}")
    if spacing == "trailing":
        return [n_levels - 1 - round(j * n_levels / nfe) for j in range(nfe)]
    if spacing == "leading":
        return [(nfe - 1 - j) * (n_levels // nfe) for j in range(nfe)]
    raise ValueError(f"DDIM spacing must be one of {', '.join(SPACINGS)}, got {spacing!r}")


class RDP:
    """Riemannian Diffusion Policy with the noise head ("eps") or the clean-chunk head ("x").

    `centers`: the reference point of each spherical factor of the action manifold, in order
    (priors.sphere_means of the demonstrated actions)."""

    n_times = 1

    def __init__(self, manifold, head="x", centers=(), spacing="leading"):
        if head not in ("eps", "x"):
            raise ValueError(f"head must be 'eps' or 'x', got {head!r}")
        sampling_levels(1, spacing=spacing)  # an unknown spacing fails here, not at the first sample
        action = manifold.factor if isinstance(manifold, Power) else manifold
        factors = action.factors if isinstance(action, Product) else (action,)
        if sum(isinstance(f, Sphere) for f in factors) != len(centers):
            raise ValueError(f"RDP on {action!r} needs one centre per spherical factor, got {len(centers)}")
        centers = [torch.as_tensor(c, dtype=torch.float64) for c in centers]
        remaining = list(centers)
        self.origin = torch.cat([torch.zeros(f.ambient_dim, dtype=torch.float64) if isinstance(f, Euclidean)
                                 else remaining.pop(0) for f in factors])  # o, (D,)
        self.manifold, self.head, self.spacing = manifold, head, spacing
        self.terminal = make_prior(action, sphere="wrapped", scale=1.0, means=[c.float() for c in centers])
        abar = alphas_cumprod()
        self.abar = torch.cat([abar, torch.ones(1, dtype=abar.dtype)])  # index T: the clean level

    def _coefficients(self, k, like):
        abar = as_time(self.abar.to(like.device)[k].to(like.dtype), like)  # k may live on a GPU, abar on the CPU
        return abar.sqrt(), (1 - abar).sqrt()

    def mean(self, a1, k):
        """m_k(a_1) = Exp_o(sqrt(abar_k) Log_o(a_1))."""
        o = self.origin.to(a1.device, a1.dtype).expand_as(a1)
        return self.manifold.exp(o, self._coefficients(k, a1)[0] * self.manifold.log(o, a1))

    def forward_process(self, a1, k, noise=None):
        """a_k = Exp_{m_k}(sqrt(1 - abar_k) xi) for clean chunks a1 (B, Tp, D) at levels k (B,), with xi the
        ambient Gaussian `noise` projected onto T_{m_k}M; returns (a_k, m_k)."""
        m = self.mean(a1, k)
        xi = self.manifold.proj_tangent(m, torch.randn_like(a1) if noise is None else noise)
        return self.manifold.exp(m, self._coefficients(k, a1)[1] * xi), m

    def estimate_clean(self, net, a_k, k, cond):
        """a1_hat from one NFE at levels k (B,)."""
        h = net(a_k, (k.to(a_k.dtype) / T,), cond)
        if self.head == "x":
            return self.manifold.proj(h)
        root_abar, root_rest = self._coefficients(k, a_k)
        m_hat = self.manifold.exp(a_k, -root_rest * self.manifold.proj_tangent(a_k, h))
        o = self.origin.to(a_k.device, a_k.dtype).expand_as(a_k)
        return self.manifold.exp(o, self.manifold.log(o, m_hat) / root_abar)

    def draw(self, shape, dtype=torch.float32, device=None):
        """The random draws of one loss for chunks of `shape`: a uniform level and ambient Gaussian noise."""
        return {"k": torch.randint(0, T, shape[:1], device=device), "noise": torch.randn(shape, dtype=dtype, device=device)}

    def loss(self, net, a0, a1, cond, draws=None):
        """Denoising loss at a uniform level; a0 is unused (the forward process brings its own noise)."""
        M, d = self.manifold, draws if draws is not None else self.draw(a1.shape, a1.dtype, a1.device)
        k = d["k"]
        a_k, m_k = self.forward_process(a1, k, d["noise"])
        h = net(a_k, (k.to(a1.dtype) / T,), cond)
        if self.head == "x":
            residual = M.log(a1, M.proj(h))
            loss = M.inner(a1, residual, residual).mean()
        else:
            eps = -M.log(a_k, m_k) / self._coefficients(k, a1)[1]
            residual = M.proj_tangent(a_k, h) - eps
            loss = M.inner(a_k, residual, residual).mean()
        return loss, {self.head: loss.detach()}

    def initial_point(self, prior, shape, generator=None):
        """The top level of the forward process, whatever the configured prior: N(0, I) on Euclidean
        factors, the wrapped Gaussian of scale 1 around the centre on spheres."""
        return self.terminal.sample(shape, generator)

    @torch.no_grad()
    def sample(self, net, a0, cond, nfe):
        M, a = self.manifold, a0
        levels = [torch.full((a0.shape[0],), k, dtype=torch.long, device=a0.device) for k in sampling_levels(nfe, spacing=self.spacing)]
        for k, k_next in zip(levels, levels[1:] + [torch.full_like(levels[0], T)]):
            a1_hat = self.estimate_clean(net, a, k, cond)
            m_now, m_next = self.mean(a1_hat, k), self.mean(a1_hat, k_next)
            xi_hat = M.log(m_now, a) / self._coefficients(k, a)[1]
            a = M.exp(m_next, self._coefficients(k_next, a)[1] * M.transport(m_now, m_next, xi_hat))
        return a


class DP:
    """Diffusion Policy: DDPM with eps-prediction on the ambient coordinates, DDIM sampling, then Pi_M."""

    n_times = 1

    def __init__(self, manifold, spacing="leading"):
        sampling_levels(1, spacing=spacing)
        self.manifold, self.spacing = manifold, spacing
        self.abar = alphas_cumprod()

    def draw(self, shape, dtype=torch.float32, device=None):
        """The random draws of one loss for chunks of `shape`: a uniform level and eps ~ N(0, I)."""
        return {"k": torch.randint(0, T, shape[:1], device=device), "noise": torch.randn(shape, dtype=dtype, device=device)}

    def loss(self, net, a0, a1, cond, draws=None):
        """||eps_theta(x_k, k) - eps||^2 at a uniform level k; a0 is unused."""
        d = draws if draws is not None else self.draw(a1.shape, a1.dtype, a1.device)
        k, eps = d["k"], d["noise"]
        abar = as_time(self.abar.to(a1.device)[k].to(a1.dtype), a1)
        x = abar.sqrt() * a1 + (1 - abar).sqrt() * eps
        loss = ((net(x, (k.to(a1.dtype) / T,), cond) - eps) ** 2).sum((-2, -1)).mean()
        return loss, {"eps": loss.detach()}

    def initial_point(self, prior, shape, generator=None):
        """x at the top level: N(0, I) on every ambient coordinate."""
        return torch.randn(*shape, self.manifold.ambient_dim, generator=generator)

    @torch.no_grad()
    def sample(self, net, a0, cond, nfe):
        levels = sampling_levels(nfe, spacing=self.spacing)
        x = a0
        for k, k_next in zip(levels, levels[1:] + [None]):
            abar = self.abar[k].to(x.dtype)
            abar_next = self.abar[k_next].to(x.dtype) if k_next is not None else torch.ones((), dtype=x.dtype)
            eps_hat = net(x, (torch.full((x.shape[0],), k / T, dtype=x.dtype, device=x.device),), cond)
            a1_hat = (x - (1 - abar).sqrt() * eps_hat) / abar.sqrt()
            x = abar_next.sqrt() * a1_hat + (1 - abar_next).sqrt() * eps_hat
        return self.manifold.proj(x)
