import math

import pytest
import torch

import unipc

MU = torch.tensor([1.5, -0.7, 0.3], dtype=torch.float64)
S = torch.tensor([0.5, 1.2, 0.8], dtype=torch.float64)
gaussian_velocity, gaussian_endpoint = unipc.gaussian_reference(MU, S)


def test_gaussian_reference_solves_the_ode():
    # A fine RK4 integration of the velocity must land on the closed-form endpoint.
    z = torch.randn(32, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    z0, taus = z.clone(), torch.linspace(0.05, 1.0, 2001, dtype=torch.float64)
    for a, b in zip(taus[:-1], taus[1:]):
        h, ta, tm, tb = float(b - a), a.expand(32), ((a + b) / 2).expand(32), b.expand(32)
        k1 = gaussian_velocity(z, ta)
        k2 = gaussian_velocity(z + h / 2 * k1, tm)
        k3 = gaussian_velocity(z + h / 2 * k2, tm)
        k4 = gaussian_velocity(z + h * k3, tb)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert torch.allclose(z, gaussian_endpoint(z0, 0.05), atol=1e-9)


def rms_error(sampler, n, **kw):
    noise = torch.randn(2048, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    taus = unipc.time_grid(n)
    return (sampler(gaussian_velocity, noise, taus, **kw) - gaussian_endpoint(noise, float(taus[0]))).pow(2).mean().sqrt().item()


def test_time_grid_uniform_and_shifted():
    taus = unipc.time_grid(10)
    assert taus.dtype == torch.float64 and taus.shape == (11,)
    assert torch.allclose(taus, torch.linspace(1e-3, 1.0, 11, dtype=torch.float64), atol=1e-15)
    shifted = unipc.time_grid(10, shift=3.0, tau_min=0.01)
    assert shifted[0].item() == pytest.approx(0.01, abs=1e-15) and shifted[-1].item() == 1.0
    assert torch.all(shifted[1:] > shifted[:-1])
    # Warping the unwarped sigma grid by the Wan/Cosmos map gives the shifted grid.
    sig = 1 - shifted
    unwarped = sig / (3.0 - 2.0 * sig)
    assert torch.allclose(unwarped[:-1] - unwarped[1:], (unwarped[0] / 10).expand(10), atol=1e-12)
    assert torch.all(shifted[1:-1] < unipc.time_grid(10, tau_min=0.01)[1:-1])  # shift > 1 lingers near noise


@pytest.mark.parametrize("bad", [dict(num_steps=0), dict(num_steps=2.5), dict(num_steps=5, shift=0.0),
                                 dict(num_steps=5, tau_min=0.0), dict(num_steps=5, tau_min=1.0)])
def test_time_grid_bad_input(bad):
    name = [k for k in bad if k != "num_steps"] or ["num_steps"]
    with pytest.raises(ValueError, match=name[-1]):
        unipc.time_grid(**bad)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("variant", ["bh1", "bh2"])
@pytest.mark.parametrize("corrector", [True, False])
def test_single_point_target_is_exact(order, variant, corrector):
    mu = torch.tensor([[0.3, -2.0, 5.0]], dtype=torch.float64)
    noise = torch.randn(8, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    out = unipc.unipc_sample(lambda z, t: (mu - z) / (1 - t[:, None]), noise, unipc.time_grid(7, shift=2.0),
                             order=order, variant=variant, corrector=corrector)
    assert torch.allclose(out, mu.expand_as(out), atol=1e-12, rtol=0)


def test_gaussian_convergence():
    nfe = [5, 10, 20, 50]
    euler = [rms_error(unipc.euler_sample, n) for n in nfe]
    p2 = [rms_error(unipc.unipc_sample, n, order=2) for n in nfe]
    p3 = [rms_error(unipc.unipc_sample, n, order=3) for n in nfe]
    for errs in (euler, p2, p3):
        assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert rms_error(unipc.unipc_sample, 10, order=2) < rms_error(unipc.euler_sample, 30)

    def slope(errs):
        return -(math.log(errs[-1]) - math.log(errs[1])) / (math.log(nfe[-1]) - math.log(nfe[1]))

    assert 0.8 < slope(euler) < 1.2
    assert slope(p2) > 1.6 and slope(p3) > 1.6 and slope(p2) > slope(euler) + 0.6


def test_order_one_without_corrector_is_euler():
    noise = torch.randn(64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    taus = unipc.time_grid(12, shift=3.0)
    for variant in ("bh1", "bh2"):
        a = unipc.unipc_sample(gaussian_velocity, noise, taus, order=1, corrector=False, variant=variant)
        b = unipc.euler_sample(gaussian_velocity, noise, taus)
        assert torch.allclose(a, b, atol=1e-12, rtol=0)


def test_calls_and_frozen_coordinates():
    noise = torch.randn(4, 3, 5, generator=torch.Generator().manual_seed(3))
    mask = torch.zeros(1, 3, 5, dtype=torch.bool)
    mask[:, 0] = True
    value = torch.randn(4, 3, 5, generator=torch.Generator().manual_seed(4))
    seen = []

    def vel(z, tau):
        seen.append((z[:, 0].clone(), tau.clone()))
        return torch.sin(z) - z + tau[:, None, None]  # non-zero on frozen coordinates too

    for n, order in [(1, 3), (2, 3), (9, 3), (6, 2)]:
        seen.clear()
        taus = unipc.time_grid(n, shift=2.0)
        out = unipc.unipc_sample(vel, noise, taus, order=order, frozen_mask=mask, frozen_value=value)
        assert len(seen) == n
        assert torch.equal(out[:, 0], value[:, 0])
        assert all(torch.equal(z0, value[:, 0]) for z0, _ in seen)
        assert [t[0].item() for _, t in seen] == pytest.approx(taus[:-1].tolist())
        assert torch.isfinite(out).all() and out.shape == noise.shape
        assert out.dtype == torch.float32
    euler = unipc.euler_sample(vel, noise, unipc.time_grid(4), frozen_mask=mask, frozen_value=value)
    assert torch.equal(euler[:, 0], value[:, 0])


def test_one_step_is_the_first_data_prediction():
    noise = torch.randn(16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    taus = torch.tensor([0.2, 1.0], dtype=torch.float64)
    tau0 = torch.full((16,), 0.2, dtype=torch.float64)
    for variant in ("bh1", "bh2"):
        out = unipc.unipc_sample(gaussian_velocity, noise, taus, order=3, variant=variant)
        assert torch.allclose(out, noise + 0.8 * gaussian_velocity(noise, tau0), atol=1e-14)


@pytest.mark.parametrize("variant", ["bh1", "bh2"])
@pytest.mark.parametrize("lower_order_final", [True, False])
def test_no_nan_and_float32_matches_float64(variant, lower_order_final):
    noise = torch.randn(256, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    taus = unipc.time_grid(15, shift=5.0)
    for order in (1, 2, 3):
        hi = unipc.unipc_sample(gaussian_velocity, noise, taus, order=order, variant=variant,
                                lower_order_final=lower_order_final)
        lo = unipc.unipc_sample(lambda z, t: gaussian_velocity(z.double(), t.double()).float(), noise.float(), taus,
                                order=order, variant=variant, lower_order_final=lower_order_final)
        assert torch.isfinite(hi).all() and lo.dtype == torch.float32
        assert torch.allclose(lo.double(), hi, atol=1e-4)


def test_bad_input_names_the_argument():
    noise = torch.zeros(2, 3)
    v = lambda z, t: z  # noqa: E731
    good = unipc.time_grid(4)
    cases = [
        (dict(taus=torch.tensor([0.1, 0.5, 0.4, 1.0])), "increasing"),
        (dict(taus=torch.tensor([0.1, 0.5, 0.9])), r"taus\[-1\]"),
        (dict(taus=torch.tensor([0.0, 0.5, 1.0])), r"taus\[0\]"),
        (dict(taus=torch.tensor([0.1, float("nan"), 1.0])), "taus"),
        (dict(taus=good, order=4), "order"),
        (dict(taus=good, order=0), "order"),
        (dict(taus=good, variant="bh3"), "variant"),
        (dict(taus=good, frozen_mask=torch.zeros(3, 3, dtype=torch.bool), frozen_value=torch.zeros(2, 3)), "frozen_mask"),
        (dict(taus=good, frozen_mask=torch.zeros(2, 3), frozen_value=torch.zeros(2, 3)), "frozen_mask"),
        (dict(taus=good, frozen_mask=torch.ones(2, 3, dtype=torch.bool)), "frozen"),
    ]
    for kw, match in cases:
        with pytest.raises(ValueError, match=match):
            unipc.unipc_sample(v, noise, **kw)
    with pytest.raises(ValueError, match="increasing"):
        unipc.euler_sample(v, noise, torch.tensor([0.5, 0.2, 1.0]))
    with pytest.raises(ValueError, match="velocity_fn"):
        unipc.unipc_sample(lambda z, t: z[:, :2], noise, good)



@pytest.mark.parametrize("sampler", [unipc.euler_sample, unipc.unipc_sample])
def test_both_samplers_check_the_same_inputs(sampler):
    noise = torch.zeros(2, 3)
    v = lambda z, t: z  # noqa: E731
    good = unipc.time_grid(4)
    cases = [
        (dict(noise=noise.numpy(), taus=good), "noise"),
        (dict(noise=torch.tensor(0.0), taus=good), "noise"),
        (dict(noise=noise, taus=torch.tensor([0.1, 0.5, 0.9])), r"taus\[-1\]"),
        (dict(noise=noise, taus=torch.tensor([0.1, float("inf"), 1.0])), "taus"),
        (dict(noise=noise, taus=good, frozen_mask=torch.zeros(3, 3, dtype=torch.bool), frozen_value=noise), "frozen_mask"),
        (dict(noise=noise, taus=good, frozen_mask=torch.ones(2, 3, dtype=torch.bool),
              frozen_value=torch.full((2, 3), float("nan"))), "frozen_value"),
        (dict(noise=noise, taus=good, frozen_value=noise), "frozen"),
    ]
    for kw, match in cases:
        with pytest.raises(ValueError, match=match):
            sampler(v, **kw)
    with pytest.raises(ValueError, match="velocity_fn"):
        sampler(lambda z, t: z[:, :2], noise, good)

def diffusers_scheduler(order, variant):
    diffusers = pytest.importorskip("diffusers")  # not a dependency: checked where installed
    return diffusers.UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True,
                                             final_sigmas_type="zero", solver_order=order, solver_type=variant)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("variant", ["bh1", "bh2"])
@pytest.mark.parametrize("dtype, atol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_agrees_with_diffusers(order, variant, dtype, atol):
    sched = diffusers_scheduler(order, variant)
    taus = unipc.time_grid(12, shift=3.0)
    sched.set_timesteps(12)
    sched.sigmas = (1 - taus).to(dtype)  # drive diffusers on our grid
    noise = torch.randn(64, 3, generator=torch.Generator().manual_seed(7)).to(dtype)
    vel = lambda z, t: gaussian_velocity(z.double(), t.double()).to(dtype)  # noqa: E731
    z = noise.clone()
    for i, t in enumerate(sched.timesteps):
        tau = torch.full((64,), float(taus[i]), dtype=dtype)
        model_out = -vel(z, tau)  # diffusers' flow prediction is eps - x
        if i == len(taus) - 2 and variant == "bh1":
            z = z + (1 - tau[:, None]) * -model_out  # diffusers' last bh1 step is inf * 0: take its limit
            break
        z = sched.step(model_out, t, z).prev_sample
    ours = unipc.unipc_sample(vel, noise, taus, order=order, variant=variant)
    assert torch.isfinite(ours).all()
    assert torch.allclose(ours, z, atol=atol, rtol=0), (ours - z).abs().max()
