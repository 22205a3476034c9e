"""EDM: the diffusion core of the planner (Karras et al. 2022, "Elucidating the
Design Space of Diffusion-Based Generative Models").

Data ``y`` is corrupted by Gaussian noise of standard deviation ``sigma``; a
denoiser ``D(x; sigma)`` is trained to return ``E[y | x]``. Sampling integrates
the probability-flow ODE ``dx/dsigma = (x - D(x; sigma)) / sigma`` from
``sigma_max`` down to 0.

* :class:`EDMPrecond` -- preconditioning (Table 1, "Ours"): the raw network
  sees unit-variance inputs and predicts a unit-variance target.
* :class:`EDMLoss` -- the training loss (eq. 2 with the weighting of Table 1).
* :func:`karras_sigmas` -- the time discretisation (eq. 5).
* :func:`heun_sample` -- the deterministic 2nd-order sampler (Algorithm 1;
  Algorithm 2 with ``S_churn = 0``), the reference planner sampler.
* :func:`dpmpp_2m_sample`, :func:`euler_sample` -- few-step samplers
  (DPM-Solver++(2M), Lu et al. 2022, arXiv 2211.01095; and plain Euler).

A *denoiser* everywhere here is any callable ``denoiser(x, sigma, **cond)``
with ``x`` of shape ``(B, ...)`` and ``sigma`` a tensor of shape ``(B,)``
returning ``D(x; sigma)`` of the shape of ``x``; :class:`EDMPrecond` is one.
Reference settings: those of the authors' code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import nn

from ucap.core.errors import UcapError

Denoiser = Callable[..., torch.Tensor]


@dataclass(frozen=True)
class EDMConfig:
    """Noise levels of the reference planner (Karras et al. 2022, Table 1)."""

    sigma_min: float = 0.002  # lowest noise level the sampler visits
    sigma_max: float = 80.0  # highest; latents are N(0, sigma_max^2)
    sigma_data: float = 0.5  # standard deviation of the (normalised) data
    rho: float = 7.0  # schedule curvature: spend more steps at low noise
    P_mean: float = -1.2  # training noise: ln(sigma) ~ N(P_mean, P_std^2)
    P_std: float = 1.2


def _per_sample(sigma, x: torch.Tensor) -> torch.Tensor:
    """``sigma`` (float, 0-d or ``(B,)``) as a ``(B, 1, ..., 1)`` tensor that
    broadcasts over the trailing dims of ``x``."""
    sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device)
    sigma = sigma.reshape(-1).expand(x.shape[0])
    return sigma.reshape(-1, *([1] * (x.ndim - 1)))


class EDMPrecond(nn.Module):
    """``D(x; sigma) = c_skip x + c_out F(c_in x, c_noise)`` around a raw net.

    The raw network ``net(x_in, c_noise, **cond) -> F`` only ever sees inputs
    and targets of unit variance, whatever sigma is: ``c_in`` scales the noisy
    input, ``c_skip`` lets it pass the part of ``x`` that is already signal,
    and ``c_out`` scales its prediction so the training target is unit
    variance. ``c_noise`` is what the net gets to know the noise level.
    """

    def __init__(self, net: nn.Module, sigma_data: float = EDMConfig.sigma_data):
        super().__init__()
        self.net = net
        self.sigma_data = sigma_data

    def coefficients(self, sigma) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(c_skip, c_out, c_in, c_noise)`` at ``sigma`` (same shape as sigma)."""
        sigma = torch.as_tensor(sigma)
        sigma = sigma if sigma.is_floating_point() else sigma.float()
        sd = self.sigma_data
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / (sigma**2 + sd**2).sqrt()
        c_in = 1 / (sigma**2 + sd**2).sqrt()
        c_noise = sigma.log() / 4
        return c_skip, c_out, c_in, c_noise

    def forward(self, x: torch.Tensor, sigma, **cond) -> torch.Tensor:
        sigma = _per_sample(sigma, x)
        c_skip, c_out, c_in, c_noise = self.coefficients(sigma)
        F_x = self.net(c_in * x, c_noise.reshape(-1), **cond)
        return c_skip * x + c_out * F_x.to(x.dtype)  # F may come out of autocast


class EDMLoss:
    """``lambda(sigma) ||D(y + n; sigma) - y||^2`` with ``ln(sigma) ~ N(P_mean, P_std^2)``.

    The weight ``lambda = 1 / c_out^2`` makes this the unit-variance loss on
    the raw net's output. Returns the per-element loss (shape of ``x``), so a
    ``mask`` (broadcastable to ``x``) can keep the condition frames out of it;
    the caller reduces.
    """

    def __init__(
        self,
        P_mean: float = EDMConfig.P_mean,
        P_std: float = EDMConfig.P_std,
        sigma_data: float = EDMConfig.sigma_data,
    ):
        self.P_mean = P_mean
        self.P_std = P_std
        self.sigma_data = sigma_data

    def __call__(self, denoiser: Denoiser, x: torch.Tensor, mask=None, generator=None, **cond) -> torch.Tensor:
        rnd_normal = torch.randn(x.shape[0], generator=generator, device=x.device, dtype=x.dtype)
        sigma = (self.P_mean + self.P_std * rnd_normal).exp()
        weight = (sigma**2 + self.sigma_data**2) / (sigma * self.sigma_data) ** 2
        y = x
        n = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype) * _per_sample(sigma, x)
        D_yn = denoiser(y + n, sigma, **cond)
        loss = _per_sample(weight, x) * (D_yn - y) ** 2
        return loss if mask is None else loss * mask


class DistillationLoss:
    """A sampler distilled into one network evaluation (knowledge distillation, Luhman & Luhman 2021).

    From noise ``z``, the teacher's deterministic ``nfe``-evaluation sample is where the probability-flow ODE
    ends; the student's denoised output at ``sigma_max`` from the same ``z`` regresses onto it. A one-step
    sampler from ``sigma_max`` (``--nfe 1``: Euler and DPM-Solver++ alike return that denoised output) then
    draws the plan in one evaluation. Weighted like :class:`EDMLoss` at ``sigma_max`` (unit variance on the
    raw net's output); the clean plan ``x`` gives only the shape: the student learns the teacher, not the data.
    """

    def __init__(self, teacher: Denoiser, nfe: int, config: EDMConfig, sampler: str = "dpmpp_2m"):
        self.teacher = teacher.eval().requires_grad_(False)
        self.nfe, self.config, self.sampler = nfe, config, sampler

    def __call__(self, student: Denoiser, x: torch.Tensor, mask=None, generator=None, **cond) -> torch.Tensor:
        if next(self.teacher.parameters()).device != x.device:
            self.teacher.to(x.device)
        z = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        with torch.no_grad():
            prepared = self.teacher.net.prepare(**cond)  # once for all its evaluations
            target = sample(self.teacher, z, self.sampler, nfe=self.nfe, config=self.config, **prepared).float()
        sigma, sd = self.config.sigma_max, self.config.sigma_data
        weight = (sigma**2 + sd**2) / (sigma * sd) ** 2
        loss = weight * (student(z * sigma, torch.full((len(x),), sigma, device=x.device), **cond).float()
                         - target) ** 2
        return loss if mask is None else loss * mask


def karras_sigmas(
    num_steps: int,
    sigma_min: float = EDMConfig.sigma_min,
    sigma_max: float = EDMConfig.sigma_max,
    rho: float = EDMConfig.rho,
    device=None,
) -> torch.Tensor:
    """Eq. (5): ``sigma_i = (s_max^(1/rho) + i/(N-1) (s_min^(1/rho) - s_max^(1/rho)))^rho``
    for ``i < N``, then ``sigma_N = 0``. Descending, length ``num_steps + 1``."""
    if num_steps < 1:
        raise UcapError(f"a sampler needs at least one step, got num_steps={num_steps}")
    step = torch.arange(num_steps, dtype=torch.float64)
    frac = step / (num_steps - 1) if num_steps > 1 else step  # one step: start at sigma_max
    sigmas = (sigma_max ** (1 / rho) + frac * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))) ** rho
    sigmas = torch.cat([sigmas, torch.zeros(1, dtype=torch.float64)])
    return sigmas.to(device=device, dtype=torch.float32)


def _schedule(num_steps, config, sigmas, latents) -> torch.Tensor:
    if sigmas is None:
        config = config or EDMConfig()
        sigmas = karras_sigmas(num_steps, config.sigma_min, config.sigma_max, config.rho)
    return torch.as_tensor(sigmas).to(device=latents.device, dtype=latents.dtype)


def _denoise(denoiser: Denoiser, x: torch.Tensor, sigma: torch.Tensor, cond: dict) -> torch.Tensor:
    return denoiser(x, sigma.expand(x.shape[0]), **cond).to(x.dtype)


@torch.no_grad()
def heun_sample(
    denoiser: Denoiser,
    latents: torch.Tensor,
    num_steps: int = 64,
    config: EDMConfig | None = None,
    sigmas: torch.Tensor | None = None,
    **cond,
) -> torch.Tensor:
    """Deterministic Heun sampler: Algorithm 2 of Karras et al. with S_churn = 0.

    ``latents`` ~ N(0, I); ``sigmas`` (descending, normally ending in 0)
    overrides the eq. (5) schedule. ``2 * num_steps - 1`` denoiser calls: the
    last step, to sigma = 0, takes no correction.
    """
    t = _schedule(num_steps, config, sigmas, latents)
    x_next = latents * t[0]  # Sample x_0 ~ N(0, t_0^2 I)
    for i in range(len(t) - 1):
        x_cur = x_next
        d_cur = (x_cur - _denoise(denoiser, x_cur, t[i], cond)) / t[i]  # Evaluate dx/dt at t_i
        x_next = x_cur + (t[i + 1] - t[i]) * d_cur  # Euler step from t_i to t_{i+1}
        if t[i + 1] != 0:
            d_prime = (x_next - _denoise(denoiser, x_next, t[i + 1], cond)) / t[i + 1]
            x_next = x_cur + (t[i + 1] - t[i]) * (d_cur / 2 + d_prime / 2)  # Apply 2nd order correction
    return x_next


@torch.no_grad()
def euler_sample(
    denoiser: Denoiser,
    latents: torch.Tensor,
    num_steps: int = 10,
    config: EDMConfig | None = None,
    sigmas: torch.Tensor | None = None,
    **cond,
) -> torch.Tensor:
    """First-order Euler on the probability-flow ODE: the baseline, ``num_steps`` calls."""
    t = _schedule(num_steps, config, sigmas, latents)
    x = latents * t[0]  # Sample x_0 ~ N(0, t_0^2 I)
    for i in range(len(t) - 1):
        d = (x - _denoise(denoiser, x, t[i], cond)) / t[i]  # Evaluate dx/dt at t_i
        x = x + (t[i + 1] - t[i]) * d  # Euler step
    return x


@torch.no_grad()
def dpmpp_2m_sample(
    denoiser: Denoiser,
    latents: torch.Tensor,
    num_steps: int = 10,
    config: EDMConfig | None = None,
    sigmas: torch.Tensor | None = None,
    **cond,
) -> torch.Tensor:
    """DPM-Solver++(2M) (Lu et al. 2022, Algorithm 2), ``num_steps`` calls.

    In the EDM parameterisation ``alpha_t = 1``, ``sigma_t = sigma`` and the
    half log-SNR is ``lambda = -ln(sigma)``. The exact solution of the ODE in
    data prediction form, with the data prediction held fixed over a step of
    ``h = lambda_{i+1} - lambda_i``, is
    ``x_{i+1} = (sigma_{i+1} / sigma_i) x_i - (e^{-h} - 1) D``; the multistep
    method replaces ``D`` by a linear extrapolation from the previous
    prediction, with ``r = h_last / h``. First and last steps are first order;
    the last one, to sigma = 0, returns the denoised prediction.
    """
    t = _schedule(num_steps, config, sigmas, latents)
    x = latents * t[0]  # Sample x_0 ~ N(0, t_0^2 I)
    denoised_last, h_last = None, None
    for i in range(len(t) - 1):
        denoised = _denoise(denoiser, x, t[i], cond)  # Data prediction x_theta(x_i, sigma_i)
        if t[i + 1] == 0:
            x = denoised  # Final step: sigma = 0 leaves only the data prediction
            break
        h = t[i].log() - t[i + 1].log()  # h = lambda_{i+1} - lambda_i
        if denoised_last is None:
            D = denoised  # First step: first order (DPM-Solver++(1), i.e. DDIM)
        else:
            r = h_last / h
            D = (1 + 1 / (2 * r)) * denoised - (1 / (2 * r)) * denoised_last  # 2nd-order multistep extrapolation
        x = (t[i + 1] / t[i]) * x - torch.expm1(-h) * D  # Exact step of the linear part
        denoised_last, h_last = denoised, h
    return x


SAMPLERS: dict[str, Callable[..., torch.Tensor]] = {
    "heun": heun_sample,
    "dpmpp_2m": dpmpp_2m_sample,
    "euler": euler_sample,
}
DEFAULT_STEPS = {"heun": 64, "dpmpp_2m": 10, "euler": 10}  # heun 64 = the reference 127 NFE
_NFE_PER_STEPS = {
    "heun": lambda n: 2 * n - 1,  # two calls per step, none for the correction into sigma = 0
    "dpmpp_2m": lambda n: n,
    "euler": lambda n: n,
}


def _check_sampler(name: str) -> None:
    if name not in SAMPLERS:
        raise UcapError(f"unknown sampler {name!r}; choose one of {', '.join(SAMPLERS)}")


def nfe(sampler: str, num_steps: int) -> int:
    """Network evaluations ``sampler`` spends on ``num_steps`` steps (eq. 5 schedule)."""
    _check_sampler(sampler)
    return _NFE_PER_STEPS[sampler](num_steps)


def steps_for_nfe(sampler: str, nfe_budget: int) -> int:
    """The most steps of ``sampler`` that fit in ``nfe_budget`` network evaluations."""
    _check_sampler(sampler)
    if nfe_budget < 1:
        raise UcapError(f"an NFE budget must be at least 1, got {nfe_budget}")
    num_steps = 1
    while nfe(sampler, num_steps + 1) <= nfe_budget:
        num_steps += 1
    return num_steps


def sample(
    denoiser: Denoiser,
    shape_or_latents: Sequence[int] | torch.Tensor,
    sampler: str,
    nfe: int | None = None,
    num_steps: int | None = None,
    generator: torch.Generator | None = None,
    config: EDMConfig | None = None,
    device=None,
    **cond,
) -> torch.Tensor:
    """Draw samples: ``latents`` ~ N(0, I) of ``shape`` (from ``generator``),
    then run ``sampler`` for ``num_steps``, or for as many steps as fit in
    ``nfe`` evaluations, or for its default (heun: 64 steps = 127 NFE)."""
    _check_sampler(sampler)
    if nfe is not None and num_steps is not None:
        raise UcapError("give either nfe or num_steps, not both")
    if num_steps is None:
        num_steps = DEFAULT_STEPS[sampler] if nfe is None else steps_for_nfe(sampler, nfe)
    if isinstance(shape_or_latents, torch.Tensor):
        latents = shape_or_latents
    else:
        latents = torch.randn(tuple(shape_or_latents), generator=generator, device=device)
    return SAMPLERS[sampler](denoiser, latents, num_steps=num_steps, config=config, **cond)
