"""UniPC for flow matching: the WAM's native sampler (Alg. 1 line 5, "NativeUniPC").

Paper section: Preliminaries A (`eq:flow-ode`) and Closed-Loop Cross-Model Rollout (the native
sampler). A pure module: torch only, no project imports, the velocity model a black box.

Convention shared by every module: tau = 0 is noise, tau = 1 is data,
z_tau = tau * x + (1 - tau) * eps and v = x - eps. UniPC (Zhao et al., 2023) is written for a noise
schedule (alpha, sigma); flow matching is alpha = tau, sigma = 1 - tau, so the log-SNR is lambda =
log(tau / (1 - tau)). The solver works in data-prediction (x0) form, x0 = z + (1 - tau) * v: a
multistep predictor (UniP) of order p and a corrector (UniC) that reuses the model evaluation at the
predicted point, so a run costs exactly one model call per step. This matches diffusers'
``UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True,
final_sigmas_type="zero")`` on the grid sigma = 1 - tau.
"""
from __future__ import annotations

import math

import torch

VARIANTS = ("bh1", "bh2")


def time_grid(num_steps: int, shift: float = 1.0, tau_min: float = 1e-3) -> torch.Tensor:
    """Flow times ``[num_steps + 1]`` (float64, increasing, from ``tau_min`` to exactly 1).

    The grid is uniform in sigma = 1 - tau, then warped by the Wan/Cosmos flow shift
    sigma' = shift * sigma / (1 + (shift - 1) * sigma); shift > 1 spends more steps near the noise.
    The unwarped start is chosen so that the warped grid starts exactly at ``tau_min``.
    (`eq:flow-ode` integrated from tau_min, where lambda is finite, to tau = 1.)
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
    if not (math.isfinite(shift) and shift > 0):
        raise ValueError(f"shift must be a finite number > 0, got {shift!r}")
    if not (0.0 < tau_min < 1.0):
        raise ValueError(f"tau_min must lie in (0, 1), got {tau_min!r}")
    sigma_max = 1.0 - tau_min
    start = sigma_max / (shift - (shift - 1.0) * sigma_max)  # inverse of the shift map
    sigma = torch.linspace(start, 0.0, num_steps + 1, dtype=torch.float64)
    sigma = shift * sigma / (1.0 + (shift - 1.0) * sigma)
    taus = 1.0 - sigma
    taus[0] = max(float(taus[0]), tau_min)
    taus[-1] = 1.0
    return taus


def _check_taus(taus) -> torch.Tensor:
    taus = torch.as_tensor(taus, dtype=torch.float64).detach().cpu()
    if taus.ndim != 1 or len(taus) < 2:
        raise ValueError(f"taus must be a 1-D grid of at least 2 flow times, got shape {tuple(taus.shape)}")
    if not torch.all(torch.isfinite(taus)):
        raise ValueError("taus contains NaN or Inf")
    if not torch.all(taus[1:] > taus[:-1]):
        raise ValueError("taus must be strictly increasing (tau = 0 is noise, tau = 1 is data)")
    if taus[0] <= 0:
        raise ValueError(f"taus[0] must be > 0 (the log-SNR is -inf at tau = 0), got {float(taus[0])}")
    if taus[-1] != 1.0:
        raise ValueError(f"taus[-1] must be exactly 1.0 (the data end), got {float(taus[-1])!r}")
    return taus


def _check_inputs(noise, taus, frozen_mask, frozen_value):
    """(taus, mask, value) validated, the checks both samplers share."""
    if not isinstance(noise, torch.Tensor) or noise.ndim < 1:
        got = f"shape {tuple(noise.shape)}" if isinstance(noise, torch.Tensor) else type(noise).__name__
        raise ValueError(f"noise must be a tensor [B, ...], got {got}")
    return (_check_taus(taus), *_frozen(noise, frozen_mask, frozen_value))


def _frozen(noise, frozen_mask, frozen_value):
    """Validated (mask, value) broadcast to noise's shape, or (None, None)."""
    if frozen_mask is None and frozen_value is None:
        return None, None
    if frozen_mask is None or frozen_value is None:
        raise ValueError("frozen_mask and frozen_value must be given together")
    mask = torch.as_tensor(frozen_mask, device=noise.device)
    if mask.dtype != torch.bool:
        raise ValueError(f"frozen_mask must be a bool tensor, got {mask.dtype}")
    value = torch.as_tensor(frozen_value, device=noise.device, dtype=noise.dtype)
    for name, t in (("frozen_mask", mask), ("frozen_value", value)):
        try:
            if torch.broadcast_shapes(t.shape, noise.shape) != noise.shape:
                raise RuntimeError
        except RuntimeError:
            raise ValueError(
                f"{name} of shape {tuple(t.shape)} does not broadcast to noise's shape {tuple(noise.shape)}"
            ) from None
    mask, value = mask.expand_as(noise), value.expand_as(noise)
    if not torch.all(torch.isfinite(value[mask])):
        raise ValueError("frozen_value contains NaN or Inf where frozen_mask is set")
    return mask, value


def _call(velocity_fn, z, tau: float):
    tau_b = torch.full((z.shape[0],), tau, dtype=z.dtype, device=z.device)
    v = velocity_fn(z, tau_b)
    if not isinstance(v, torch.Tensor) or v.shape != z.shape:
        raise ValueError(f"velocity_fn must return a tensor of shape {tuple(z.shape)}, got "
                         f"{getattr(v, 'shape', type(v))}")
    return v


def euler_sample(velocity_fn, noise: torch.Tensor, taus, *, frozen_mask=None, frozen_value=None) -> torch.Tensor:
    """Explicit Euler on `eq:flow-ode`: z <- z + (tau' - tau) v(z, tau), the baseline sampler."""
    taus, mask, value = _check_inputs(noise, taus, frozen_mask, frozen_value)
    z = noise if mask is None else torch.where(mask, value, noise)
    for i in range(len(taus) - 1):
        z = z + float(taus[i + 1] - taus[i]) * _call(velocity_fn, z, float(taus[i]))
        if mask is not None:
            z = torch.where(mask, value, z)
    return z


def _coefficients(lam_t: float, lams_prev: list, order: int, variant: str, corrector: bool):
    """Float64 coefficients of one UniP (``corrector=False``) or UniC step of ``order`` from
    lambda_s0 = ``lams_prev[0]`` to ``lam_t``; ``lams_prev[1:]`` are the older points.

    Returns (expm1(-h), B(-h), r_k, rho): r_k = (lambda_sk - lambda_s0) / h for the older points
    and rho solves the order conditions R rho = b (UniP: order - 1 unknowns, UniC: order).
    """
    h = lam_t - lams_prev[0]
    hh = -h  # the data-prediction form integrates exp(-lambda)
    h_phi_1 = math.expm1(hh)
    B_h = hh if variant == "bh1" else h_phi_1
    rks = [(lams_prev[k] - lams_prev[0]) / h for k in range(1, order)]
    n_rho = order if corrector else order - 1
    if n_rho <= 1:  # the closed forms for one unknown (UniC-1, UniP-2)
        return h_phi_1, B_h, rks, [0.5] * n_rho
    r = torch.tensor(rks + [1.0], dtype=torch.float64)
    b, h_phi_k, fact = [], h_phi_1 / hh - 1.0, 1
    for i in range(1, n_rho + 1):
        b.append(h_phi_k * fact / B_h)
        fact *= i + 1
        h_phi_k = h_phi_k / hh - 1.0 / fact
    R = torch.stack([r[:n_rho] ** i for i in range(n_rho)])
    return h_phi_1, B_h, rks, torch.linalg.solve(R, torch.tensor(b, dtype=torch.float64)).tolist()


def unipc_sample(
    velocity_fn,
    noise: torch.Tensor,
    taus,
    *,
    order: int = 2,
    variant: str = "bh2",
    corrector: bool = True,
    lower_order_final: bool = True,
    frozen_mask=None,
    frozen_value=None,
) -> torch.Tensor:
    """Integrate `eq:flow-ode` from ``noise`` at ``taus[0]`` to the data end ``taus[-1] = 1`` with UniPC.

    ``velocity_fn(z, tau) -> v`` with ``tau: [B]``; it is called exactly ``len(taus) - 1`` times.
    ``order`` 1..3 (multistep, warmed up from order 1), ``variant`` "bh1" (B(h) = h) or "bh2"
    (B(h) = e^h - 1), ``corrector`` adds UniC at no extra model call, ``lower_order_final`` lowers
    the order of the last steps so the step count bounds it. A step that ends at tau = 1 (lambda =
    inf) is exact first order, x = x0(z_s): every higher-order term of UniP diverges there
    (r_k -> 0), and the bh1 update is inf * 0 in floating point (diffusers returns NaN).
    ``frozen_mask`` (bool, broadcastable to ``noise``) marks conditioning coordinates: the model
    sees ``frozen_value`` there at every call and the result equals it there exactly.
    Coefficients are computed in float64 whatever the sample dtype.
    """
    if isinstance(order, bool) or order not in (1, 2, 3):
        raise ValueError(f"order must be 1, 2 or 3, got {order!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    taus, mask, value = _check_inputs(noise, taus, frozen_mask, frozen_value)
    keep = (lambda t: t) if mask is None else (lambda t: torch.where(mask, value, t))

    n = len(taus) - 1
    tau = taus.tolist()
    lam = [math.log(t) - math.log1p(-t) if t < 1.0 else math.inf for t in tau]
    z = keep(noise)
    x0s, lams = [], []  # newest first: data predictions at the last (up to 3) points, their lambdas
    z_prev, order_prev = None, 0
    for i in range(n):
        x0 = keep(z + (1.0 - tau[i]) * _call(velocity_fn, z, tau[i]))
        if corrector and z_prev is not None:
            # UniC: redo the last step with the evaluation just made at its end point.
            z = keep(_uni_step(z_prev, tau[i - 1], tau[i], lam[i], x0s, lams, order_prev, variant, x0))
        x0s, lams = [x0] + x0s[:2], [lam[i]] + lams[:2]
        p = min(order, n - i) if lower_order_final else order
        z_prev, order_prev = z, min(p, len(x0s))
        if tau[i + 1] == 1.0:
            z = x0  # the exact limit of the UniP update at sigma = 0 (see docstring)
            break
        z = keep(_uni_step(z, tau[i], tau[i + 1], lam[i + 1], x0s, lams, order_prev, variant))
    return z


def _uni_step(z_s, tau_s, tau_t, lam_t, x0s, lams, order, variant, x0_t=None):
    """One UniP step (``x0_t`` None) or UniC step from tau_s to tau_t in data-prediction form:
    z_t = (sigma_t / sigma_s) z_s - alpha_t (e^{-h} - 1) x0_s - alpha_t B(h) sum_k rho_k D_k,
    D_k = (x0_sk - x0_s) / r_k for the older points, and D = x0_t - x0_s for UniC's new point."""
    h_phi_1, B_h, rks, rhos = _coefficients(lam_t, lams, order, variant, x0_t is not None)
    z_t = ((1.0 - tau_t) / (1.0 - tau_s)) * z_s - tau_t * h_phi_1 * x0s[0]
    terms = [rho * (x_old - x0s[0]) / rk for rk, rho, x_old in zip(rks, rhos, x0s[1:])]
    if x0_t is not None:
        terms.append(rhos[-1] * (x0_t - x0s[0]))
    return z_t - tau_t * B_h * sum(terms) if terms else z_t


def gaussian_reference(mu: torch.Tensor, std: torch.Tensor):
    """A target with a closed-form flow, for checking samplers: data ~ N(mu, diag std^2).

    Returns ``(velocity_fn, endpoint_fn)``: the exact marginal velocity of `eq:flow-ode` from
    N(0, I), and ``endpoint_fn(z, tau0)``, where the exact ODE takes ``z`` at ``tau0`` (the flow maps
    the standardised coordinate (z - tau mu) / sqrt(tau^2 std^2 + (1 - tau)^2) to itself).
    """

    def variance(t):
        return t**2 * std**2 + (1 - t) ** 2

    def velocity_fn(z, tau):
        t = tau.reshape(-1, *([1] * (z.ndim - 1)))
        return mu + (t * std**2 - (1 - t)) / variance(t) * (z - t * mu)

    def endpoint_fn(z, tau0: float):
        return mu + std * (z - tau0 * mu) / variance(torch.as_tensor(tau0, dtype=z.dtype)).sqrt()

    return velocity_fn, endpoint_fn


if __name__ == "__main__":
    # The error table of the README: RMS endpoint error on a 3-d Gaussian, uniform grid, float64.
    vel, end = gaussian_reference(torch.tensor([1.5, -0.7, 0.3], dtype=torch.float64),
                                  torch.tensor([0.5, 1.2, 0.8], dtype=torch.float64))
    noise = torch.randn(4096, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    print("NFE  euler     unipc-2   unipc-3   (RMS endpoint error, Gaussian target, uniform grid)")
    for n in (5, 10, 20, 50):
        taus = time_grid(n)
        exact = end(noise, float(taus[0]))
        errs = [euler_sample(vel, noise, taus)] + [unipc_sample(vel, noise, taus, order=p) for p in (2, 3)]
        print(f"{n:<4d} " + "  ".join(f"{(e - exact).pow(2).mean().sqrt().item():.2e}" for e in errs))
