"""Oracles for the tests: random points, and two flows whose flow map is known in closed form.

GaussianFlow: prior N(0, I) to data N(mu, sigma^2 I) on R^n under the straight conditional path
a_s = (1 - s) a_0 + s a_1. The marginal at s is N(m_s, sd_s^2 I) with m_s = s mu and
sd_s^2 = (1 - s)^2 + s^2 sigma^2; the marginal field E[a_1 - a_0 | a_s] is affine,
    v(a, s) = mu + (s sigma^2 - (1 - s)) / sd_s^2 (a - m_s),
and its flow is Phi_{s,t}(a) = m_t + sd_t / sd_s (a - m_s).

SphereRotation: on S^2 the field v(a, tau) = omega(tau) k x a with omega(tau) = w0 + w1 tau rotates
about the fixed axis k; its flow Phi_{s,t} is the rotation about k by Omega(t) - Omega(s),
Omega(tau) = w0 tau + w1 tau^2 / 2. Off the equator the orbits are not geodesics, so the average
velocity differs from the field.

ExactNet plays h_theta for a flow: under head "v" its output is the exact average velocity, under
head "x1" the point Exp_a((1 - s) u(a, s, t)), so u_theta is exact under either head.
"""
import torch

from manifolds import Euclidean, Power, Product, Sphere, as_time


def random_point(manifold, shape, dtype=torch.float64, generator=None):
    if isinstance(manifold, Power):
        return random_point(manifold.factor, (*shape, manifold.n), dtype, generator)
    if isinstance(manifold, Product):
        return torch.cat([random_point(f, shape, dtype, generator) for f in manifold.factors], -1)
    x = torch.randn(*shape, manifold.ambient_dim, dtype=dtype, generator=generator)
    return manifold.proj(x)


def random_tangent(manifold, x, scale=1.0, generator=None):
    return scale * manifold.proj_tangent(x, torch.randn(x.shape, dtype=x.dtype, generator=generator))


class GaussianFlow:
    def __init__(self, mu, sigma, horizon):
        self.mu, self.sigma = mu, sigma  # mu (D,)
        self.manifold = Power(Euclidean(mu.shape[-1]), horizon)

    def sd(self, s):
        return torch.sqrt((1 - s) ** 2 + s ** 2 * self.sigma ** 2)

    def flow_map(self, a, s, t):
        s, t = as_time(s, a), as_time(t, a)
        return t * self.mu + self.sd(t) / self.sd(s) * (a - s * self.mu)

    def velocity(self, a, s):
        s = as_time(s, a)
        return self.mu + (s * self.sigma ** 2 - (1 - s)) / self.sd(s) ** 2 * (a - s * self.mu)

    def average_velocity(self, a, s, t):
        same = as_time(t == s, a)
        chord = (self.flow_map(a, s, t) - a) / as_time(torch.where(t == s, torch.ones_like(t), t - s), a)
        return torch.where(same, self.velocity(a, s), chord)


class SphereRotation:
    def __init__(self, axis, w0=0.7, w1=1.1, horizon=4):
        self.axis, self.w0, self.w1 = axis / axis.norm(), w0, w1
        self.manifold = Power(Sphere(2), horizon)

    def angle(self, s, t):
        return self.w0 * (t - s) + self.w1 * (t ** 2 - s ** 2) / 2

    def flow_map(self, a, s, t):
        theta, k = as_time(self.angle(s, t), a), self.axis.to(a.dtype)
        k_x_a = torch.cross(k.expand_as(a), a, dim=-1)
        return a * torch.cos(theta) + k_x_a * torch.sin(theta) + k * (a * k).sum(-1, keepdim=True) * (1 - torch.cos(theta))

    def velocity(self, a, s):
        k = self.axis.to(a.dtype)
        return as_time(self.w0 + self.w1 * s, a) * torch.cross(k.expand_as(a), a, dim=-1)

    def average_velocity(self, a, s, t):
        same = as_time(t == s, a)
        step = as_time(torch.where(t == s, torch.ones_like(t), t - s), a)
        return torch.where(same, self.velocity(a, s), self.manifold.log(a, self.flow_map(a, s, t)) / step)


class ExactNet(torch.nn.Module):
    """h_theta whose head reads off the exact average velocity of `flow`; records its calls."""

    def __init__(self, flow, head):
        super().__init__()
        self.flow, self.head, self.calls = flow, head, []

    def forward(self, a, times, cond):
        s, t = times if len(times) == 2 else (times[0], times[0])
        self.calls.append((a.detach().clone(), s.clone(), t.clone()))
        u = self.flow.average_velocity(a, s, t)
        if self.head == "v":
            return u
        return self.flow.manifold.exp(a, as_time(1 - s, a) * u)
