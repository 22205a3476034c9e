"""EDM core: preconditioning identities, the loss, the schedule and samplers.

The samplers are checked against distributions whose exact denoiser is known
in closed form, so "the sampler works" means "it integrates the true
probability-flow ODE", not "the output looks plausible". A short training run
closes the loop: EDMLoss + EDMPrecond + Heun recover a 4-mode toy distribution.
"""

import math

import pytest
import torch
from torch import nn

from ucap.core.errors import UcapError
from ucap.models.planner.edm import (
    SAMPLERS,
    DistillationLoss,
    EDMConfig,
    EDMLoss,
    EDMPrecond,
    dpmpp_2m_sample,
    euler_sample,
    heun_sample,
    karras_sigmas,
    nfe,
    sample,
    steps_for_nfe,
)

SIGMAS = torch.logspace(math.log10(0.002), math.log10(80.0), 50)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def per_sample(sigma, x):
    return sigma.reshape(-1, *([1] * (x.ndim - 1)))


def two_point_denoiser(x, sigma, center=None):
    """Exact E[y | y + n = x] for y uniform on {c - 1, c + 1}, n ~ N(0, sigma^2):
    the posterior log-odds of +1 over -1 is 2 (x - c) / sigma^2, so the mean is
    c + tanh((x - c) / sigma^2). Data std is 1: use sigma_data = 1."""
    c = 0.0 if center is None else center
    return c + torch.tanh((x - c) / per_sample(sigma, x) ** 2)


def exact_two_point_flow(z, sigma):
    """Where the probability-flow ODE takes latent ``z`` at noise level ``sigma``
    (for the +-1 distribution): the flow is monotone, so it maps quantiles to
    quantiles; solve 0.5 Phi((x-1)/s) + 0.5 Phi((x+1)/s) = Phi(z) by bisection."""
    q = torch.special.ndtr(z.double())
    lo, hi = torch.full_like(q, -1 - 12 * sigma), torch.full_like(q, 1 + 12 * sigma)
    for _ in range(100):
        mid = (lo + hi) / 2
        below = 0.5 * torch.special.ndtr((mid - 1) / sigma) + 0.5 * torch.special.ndtr((mid + 1) / sigma) < q
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return ((lo + hi) / 2).float()


class Counter:
    def __init__(self, denoiser):
        self.denoiser, self.calls = denoiser, 0

    def __call__(self, x, sigma, **cond):
        self.calls += 1
        return self.denoiser(x, sigma, **cond)


# --- preconditioning ---------------------------------------------------------


@pytest.mark.parametrize("sd", [0.5, 1.0])
def test_preconditioning_identities(sd):
    c_skip, c_out, c_in, c_noise = EDMPrecond(nn.Identity(), sigma_data=sd).coefficients(SIGMAS)
    s = SIGMAS
    torch.testing.assert_close(c_in**2 * (s**2 + sd**2), torch.ones_like(s))  # unit-variance input
    torch.testing.assert_close(c_skip + c_out**2 / sd**2, torch.ones_like(s))
    torch.testing.assert_close(c_noise, s.log() / 4)
    weight = (s**2 + sd**2) / (s * sd) ** 2
    torch.testing.assert_close(weight * c_out**2, torch.ones_like(s))  # lambda = 1 / c_out^2
    # At low noise the input is (almost) the answer; at high noise the net is.
    assert c_skip[0] > 0.9999 and c_out[0] < 0.0021
    assert c_skip[-1] < 1e-3 and abs(c_out[-1] / sd - 1) < 1e-3


@pytest.mark.parametrize("sigma", [0.01, 0.3, 2.0, 50.0])
def test_network_input_and_target_have_unit_variance(sigma):
    """Data of std sigma_data (non-Gaussian: +-sd coin flips): the net's input
    c_in (y + n) and its effective target (y - c_skip (y + n)) / c_out are unit variance."""
    sd = 0.5
    g = torch.Generator().manual_seed(0)
    y = sd * (torch.randint(0, 2, (200_000,), generator=g) * 2 - 1).float()
    x = y + sigma * torch.randn(y.shape, generator=g)
    c_skip, c_out, c_in, _ = EDMPrecond(nn.Identity(), sigma_data=sd).coefficients(torch.tensor(sigma))
    assert abs((c_in * x).std().item() - 1) < 0.01
    assert abs(((y - c_skip * x) / c_out).std().item() - 1) < 0.01


def test_precond_with_the_ideal_raw_net_is_the_exact_denoiser():
    """A raw net that returns the ideal F, rebuilding x and sigma from only
    (c_in x, c_noise) with coefficients written here from the paper, makes
    EDMPrecond the exact posterior mean: checks every coefficient's wiring."""
    sd = 1.0

    def ideal_net(x_in, c_noise, center):
        assert c_noise.shape == (x_in.shape[0],)
        s = per_sample((4 * c_noise).exp(), x_in)  # c_noise = ln(sigma) / 4
        x = x_in * (s**2 + sd**2).sqrt()  # c_in = 1 / sqrt(sigma^2 + sd^2)
        c_skip, c_out = sd**2 / (s**2 + sd**2), s * sd / (s**2 + sd**2).sqrt()
        return (two_point_denoiser(x, s.reshape(-1), center) - c_skip * x) / c_out

    D = EDMPrecond(ideal_net, sigma_data=sd)
    g = torch.Generator().manual_seed(0)
    x = 3 * torch.randn(6, 2, 3, generator=g)
    center = torch.randn(6, 1, 1, generator=g)
    sigma = torch.tensor([0.05, 0.3, 0.7, 1.0, 4.0, 20.0])
    torch.testing.assert_close(D(x, sigma, center=center), two_point_denoiser(x, sigma, center), atol=1e-4, rtol=1e-4)
    # A float or 0-d sigma broadcasts over the batch.
    for s in (0.7, torch.tensor(0.7)):
        torch.testing.assert_close(D(x, s, center=center), two_point_denoiser(x, torch.full((6,), 0.7), center))


def test_precond_casts_autocast_output_back_to_float32():
    net = nn.Linear(3, 3)
    D = EDMPrecond(lambda x_in, c_noise: net(x_in), sigma_data=0.5)
    x = torch.randn(4, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert net(x).dtype == torch.bfloat16
        out = D(x, torch.full((4,), 1.0))
    assert out.dtype == torch.float32
    D64 = EDMPrecond(lambda x_in, c_noise: x_in.double(), sigma_data=0.5)
    assert D64(x, 1.0).dtype == torch.float32
    assert list(EDMPrecond(net).parameters()) == list(net.parameters())  # the optimiser sees the net


# --- loss --------------------------------------------------------------------


def test_loss_is_weighted_squared_error_at_lognormal_sigma():
    """Record what the loss hands the denoiser and rebuild it by hand."""
    cfg = EDMConfig()
    seen = {}

    def spy(x_noisy, sigma):
        seen.update(x_noisy=x_noisy, sigma=sigma)
        return 0.5 * x_noisy

    y = torch.randn(20_000, 3, generator=torch.Generator().manual_seed(1))
    loss = EDMLoss(cfg.P_mean, cfg.P_std, cfg.sigma_data)(spy, y, generator=torch.Generator().manual_seed(2))
    assert loss.shape == y.shape
    s, sd = seen["sigma"], cfg.sigma_data
    assert s.shape == (20_000,)
    assert abs(s.log().mean().item() - cfg.P_mean) < 0.03 and abs(s.log().std().item() - cfg.P_std) < 0.03
    eps = (seen["x_noisy"] - y) / s[:, None]
    assert abs(eps.mean().item()) < 0.02 and abs(eps.std().item() - 1) < 0.02
    weight = (s**2 + sd**2) / (s * sd) ** 2
    torch.testing.assert_close(loss, weight[:, None] * (0.5 * seen["x_noisy"] - y) ** 2)


def test_loss_is_one_at_the_optimum_for_gaussian_data():
    """For y ~ N(0, sd^2) the exact denoiser is c_skip x, and the EDM weighting
    makes its expected loss exactly 1 at every sigma (lambda c_out^2 = 1)."""
    sd = 0.5
    y = sd * torch.randn(200_000, 2, generator=torch.Generator().manual_seed(0))

    def gaussian_denoiser(x, sigma):
        return sd**2 / (per_sample(sigma, x) ** 2 + sd**2) * x

    loss = EDMLoss(sigma_data=sd)(gaussian_denoiser, y, generator=torch.Generator().manual_seed(1))
    assert abs(loss.mean().item() - 1) < 0.01
    assert EDMLoss(sigma_data=sd)(lambda x, s: y, y).abs().max() == 0  # a perfect oracle scores 0


def test_loss_generator_and_mask():
    D = EDMPrecond(lambda x_in, c_noise: x_in.flip(-1), sigma_data=0.5)
    x = torch.randn(8, 4, 5)
    a = EDMLoss()(D, x, generator=torch.Generator().manual_seed(3))
    b = EDMLoss()(D, x, generator=torch.Generator().manual_seed(3))
    c = EDMLoss()(D, x, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)
    mask = torch.zeros(1, 4, 1)
    mask[:, 1:] = 1  # e.g. train only on the frames that can change
    masked = EDMLoss()(D, x, mask=mask, generator=torch.Generator().manual_seed(3))
    assert masked.shape == x.shape
    assert masked[:, 0].abs().max() == 0
    torch.testing.assert_close(masked[:, 1:], a[:, 1:])


# --- schedule and NFE bookkeeping ----------------------------------------------


def test_karras_sigmas():
    cfg = EDMConfig()
    t = karras_sigmas(64, cfg.sigma_min, cfg.sigma_max, cfg.rho)
    assert t.shape == (65,) and t.dtype == torch.float32
    torch.testing.assert_close(t[[0, 63, 64]], torch.tensor([80.0, 0.002, 0.0]))
    assert (t[1:] < t[:-1]).all()
    # rho = 1 is linear spacing; eq. (5) interpolates sigma^(1/rho) linearly.
    torch.testing.assert_close(karras_sigmas(5, 1.0, 5.0, rho=1.0), torch.tensor([5.0, 4, 3, 2, 1, 0]))
    root = karras_sigmas(10, 0.002, 80.0, 7.0)[:-1] ** (1 / 7)
    torch.testing.assert_close(root.diff(), root.diff()[:1].expand(9))
    torch.testing.assert_close(karras_sigmas(1), torch.tensor([80.0, 0.0]))
    with pytest.raises(UcapError, match="at least one step"):
        karras_sigmas(0)


def test_nfe_and_steps_for_nfe_agree():
    assert nfe("heun", 64) == 127  # the reference preset
    assert nfe("dpmpp_2m", 10) == 10 and nfe("euler", 10) == 10
    for name in SAMPLERS:
        for budget in range(1, 200):
            n = steps_for_nfe(name, budget)
            assert nfe(name, n) <= budget < nfe(name, n + 1)
    assert steps_for_nfe("heun", 127) == 64 and steps_for_nfe("heun", 10) == 5
    with pytest.raises(UcapError, match="unknown sampler 'ddim'"):
        nfe("ddim", 10)
    with pytest.raises(UcapError, match="NFE budget must be at least 1"):
        steps_for_nfe("heun", 0)


@pytest.mark.parametrize("name,steps", [("heun", 64), ("heun", 5), ("dpmpp_2m", 10), ("euler", 7)])
def test_samplers_spend_the_advertised_nfe(name, steps):
    counter = Counter(two_point_denoiser)
    SAMPLERS[name](counter, torch.randn(4, 2), num_steps=steps, config=EDMConfig(sigma_data=1.0))
    assert counter.calls == nfe(name, steps)
    counter = Counter(two_point_denoiser)
    sample(counter, (4, 2), sampler=name, nfe=nfe(name, steps))
    assert counter.calls == nfe(name, steps)


# --- samplers on the exact denoiser ------------------------------------------


@pytest.mark.parametrize(
    "sampler,num_steps", [(heun_sample, 32), (dpmpp_2m_sample, 8), (dpmpp_2m_sample, 10), (euler_sample, 10)]
)
def test_samplers_land_on_the_two_points(sampler, num_steps):
    z = torch.randn(4000, 3, generator=torch.Generator().manual_seed(0))
    x = sampler(two_point_denoiser, z, num_steps=num_steps, config=EDMConfig(sigma_data=1.0))
    assert x.shape == z.shape and x.dtype == torch.float32
    assert ((x.abs() - 1).abs() < 1e-2).all()
    assert abs((x > 0).float().mean().item() - 0.5) < 0.03
    assert ((x > 0) == (z > 0)).all()  # the flow never crosses the symmetry plane x = 0


@pytest.mark.parametrize("sampler,num_steps,tol", [(heun_sample, 32, 1e-2), (dpmpp_2m_sample, 40, 1e-2)])
def test_samplers_follow_the_exact_probability_flow(sampler, num_steps, tol):
    """Stop at sigma = 0.5 (custom schedule without the final 0) and compare
    with the exact flow map: the sampler solves the right ODE."""
    z = torch.randn(2000, 1, generator=torch.Generator().manual_seed(0))
    sigmas = karras_sigmas(num_steps, 0.5, 80.0, 7.0)[:-1]
    x = sampler(two_point_denoiser, z, sigmas=sigmas)
    assert (x - exact_two_point_flow(z, 0.5)).abs().mean() < tol


def test_dpmpp_2m_matches_lu_et_al_algorithm_2_on_uneven_steps():
    """Three steps of very different log-SNR lengths, computed by hand from
    Lu et al. 2022 (alpha = 1, lambda = -ln sigma, r_i = h_{i-1} / h_i)."""
    sigmas = torch.tensor([8.0, 2.0, 1.5, 0.2, 0.0], dtype=torch.float64)

    def denoiser(x, sigma):
        return 0.3 * x + torch.cos(per_sample(sigma, x))

    z = torch.randn(5, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    lam = -sigmas[:-1].log()
    x = z * sigmas[0]
    D0 = denoiser(x, sigmas[0:1])
    h1 = lam[1] - lam[0]
    x = (sigmas[1] / sigmas[0]) * x - (torch.exp(-h1) - 1) * D0  # first order
    D_prev, h_prev = D0, h1
    for i in (2, 3):
        D_i = denoiser(x, sigmas[i - 1 : i])
        h = lam[i] - lam[i - 1]
        r = h_prev / h
        x = (sigmas[i] / sigmas[i - 1]) * x - (torch.exp(-h) - 1) * ((1 + 1 / (2 * r)) * D_i - 1 / (2 * r) * D_prev)
        D_prev, h_prev = D_i, h
    expected = denoiser(x, sigmas[3:4])  # last step, to sigma = 0: the data prediction
    torch.testing.assert_close(dpmpp_2m_sample(denoiser, z, sigmas=sigmas), expected)


def test_convergence_order():
    """Doubling the steps divides the error by ~4 for the 2nd-order solvers
    (Heun, DPM-Solver++(2M)) and by ~2 for Euler."""
    z = torch.randn(2000, 1, generator=torch.Generator().manual_seed(0))
    exact = exact_two_point_flow(z, 0.5)

    def error(sampler, n):
        x = sampler(two_point_denoiser, z, sigmas=karras_sigmas(n, 0.5, 80.0, 7.0)[:-1])
        return (x - exact).abs().mean().item()

    for sampler, lo, hi in [(heun_sample, 3.0, 6.0), (dpmpp_2m_sample, 3.0, 6.0), (euler_sample, 1.6, 2.5)]:
        ratio = error(sampler, 20) / error(sampler, 40)
        assert lo < ratio < hi, (sampler.__name__, ratio)


def test_batched_cond_reaches_the_denoiser():
    """Each sample gets its own condition: points {c - 1, c + 1} around its own c."""
    center = torch.tensor([-3.0, 0.0, 2.5, 10.0]).repeat_interleave(50)[:, None]
    for name in SAMPLERS:
        x = sample(two_point_denoiser, (200, 1), sampler=name, nfe=10, config=EDMConfig(sigma_data=1.0), center=center)
        assert ((x - center).abs() - 1).abs().max() < 1e-2, name


def test_sample_is_reproducible_with_a_generator():
    D = EDMPrecond(lambda x_in, c_noise: torch.sin(3 * x_in) * c_noise[:, None], sigma_data=0.5)
    a = sample(D, (16, 2), sampler="heun", num_steps=6, generator=torch.Generator().manual_seed(0))
    b = sample(D, (16, 2), sampler="heun", num_steps=6, generator=torch.Generator().manual_seed(0))
    c = sample(D, (16, 2), sampler="heun", num_steps=6, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)
    latents = torch.randn(16, 2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(sample(D, latents, sampler="heun", num_steps=6), a)
    assert not a.requires_grad
    with pytest.raises(UcapError, match="either nfe or num_steps"):
        sample(D, (16, 2), "heun", nfe=10, num_steps=5)
    with pytest.raises(UcapError, match="unknown sampler 'ddpm'"):
        sample(D, (16, 2), sampler="ddpm")


# --- a short training run -------------------------------------------------------

MODES = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])


class ToyNet(nn.Module):
    """F(x_in, c_noise): an MLP on x and Fourier features of c_noise. ReLU, not
    SiLU: SiLU is near-linear at these small inputs and stalls on a saddle."""

    def __init__(self, width=128, freqs=8):
        super().__init__()
        self.register_buffer("freqs", torch.arange(1, freqs + 1).float())
        self.mlp = nn.Sequential(
            nn.Linear(2 + 2 * freqs, width), nn.ReLU(),
            nn.Linear(width, width), nn.ReLU(),
            nn.Linear(width, width), nn.ReLU(),
            nn.Linear(width, 2),
        )  # fmt: skip

    def forward(self, x_in, c_noise):
        angle = c_noise[:, None] * self.freqs
        return self.mlp(torch.cat([x_in, angle.sin(), angle.cos()], dim=1))


def test_brief_training_recovers_four_modes():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = EDMConfig(sigma_data=1.0)  # the data below has std ~1
    denoiser = EDMPrecond(ToyNet(), sigma_data=cfg.sigma_data)
    loss_fn = EDMLoss(cfg.P_mean, cfg.P_std, cfg.sigma_data)
    opt = torch.optim.Adam(denoiser.parameters(), lr=2e-3)

    def nearest_mode(x):
        dist, mode = torch.cdist(x, MODES).min(dim=1)
        return dist, mode

    untrained = sample(denoiser, (1000, 2), sampler="heun", num_steps=18, generator=g, config=cfg)
    assert (nearest_mode(untrained)[0] < 0.3).float().mean() < 0.3

    for _ in range(600):
        y = MODES[torch.randint(0, 4, (256,), generator=g)] + 0.05 * torch.randn(256, 2, generator=g)
        loss = loss_fn(denoiser, y, generator=g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    for sampler, steps, min_near in [("heun", 18, 0.9), ("dpmpp_2m", 10, 0.8)]:
        x = sample(denoiser, (1000, 2), sampler=sampler, num_steps=steps, generator=g, config=cfg)
        dist, mode = nearest_mode(x)
        near = dist < 0.3
        assert near.float().mean() > min_near, sampler
        counts = torch.bincount(mode[near], minlength=4)
        assert (counts > 100).all(), (sampler, counts)  # all four modes, none starved


class _Constant(nn.Module):
    """A denoiser whose data prediction is ``value`` whatever its input: every sampler's sample is ``value``."""

    def __init__(self, value: float):
        super().__init__()
        self.value = nn.Parameter(torch.tensor(value))
        object.__setattr__(self, "net", self)  # (not a submodule of itself)
        self.calls = 0

    def prepare(self, **cond):
        return cond

    def forward(self, x, sigma, **cond):
        self.calls += 1
        return torch.zeros_like(x) + self.value


def test_distillation_regresses_the_students_one_step_output_onto_the_teachers_sample():
    config = EDMConfig()
    teacher = _Constant(0.3)
    loss = DistillationLoss(teacher, nfe=5, config=config)
    x = torch.zeros(4, 2, 3)
    assert float(loss(_Constant(0.3), x).detach().max()) == pytest.approx(0.0, abs=1e-10)  # the same end point
    weight = (config.sigma_max**2 + config.sigma_data**2) / (config.sigma_max * config.sigma_data) ** 2
    student = _Constant(0.5)
    assert torch.allclose(loss(student, x), torch.full_like(x, weight * 0.2**2))
    assert teacher.calls == 10 and student.calls == 1  # nfe evaluations of the teacher, one of the student
    loss(student, x).mean().backward()
    assert student.value.grad is not None and teacher.value.grad is None  # the teacher is frozen
