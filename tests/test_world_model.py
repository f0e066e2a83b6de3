from dataclasses import replace

import pytest
import torch

from world_model import ActionConditionedWorldModel, WMConfig, _rotvec_to_6d

TINY = WMConfig(image_size=16, arch="patch", patch=8, width=32, depth=1, heads=2)
UNET = WMConfig(image_size=16, arch="unet", width=8, depth=1)


def inputs(B=2, seed=0, size=16):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, 2, 2, 3, size, size, generator=g) * 255, torch.randn(B, 4, 7, generator=g),
            torch.randn(B, 16, 7, generator=g))


def trained_a_little(seed=0):
    torch.manual_seed(seed)
    model = ActionConditionedWorldModel(TINY)
    with torch.no_grad():
        model.out.weight.normal_(0, 0.05)  # leave the copy-the-last-frame start
    return model


def test_untrained_model_is_the_copy_last_frame_baseline():
    model = ActionConditionedWorldModel(TINY)
    frames, ph, pf = inputs()
    video = model.predict(frames, ph, pf)
    assert video.shape == (2, 8, 2, 3, 16, 16)
    assert torch.allclose(video, frames[:, -1:].expand_as(video), atol=1e-4)
    assert model.frame_times() == pytest.approx([0.1 * (j + 1) for j in range(8)])
    assert model.config.future_poses == 16


def test_history_frames_and_poses_are_used():
    model = trained_a_little().freeze()
    frames, ph, pf = inputs()
    base = model.predict(frames, ph, pf)
    old_frame = frames.clone()
    old_frame[:, 0] = 255 - old_frame[:, 0]  # the history frame, not the current one
    old_pose = ph.clone()
    old_pose[:, 0, :3] += 0.3  # the oldest history pose
    future = pf.clone()
    future[:, -1, 6] = 1 - future[:, -1, 6]  # the last gripper command
    for changed in (model.predict(old_frame, ph, pf), model.predict(frames, old_pose, pf), model.predict(frames, ph, future)):
        assert (changed - base).abs().max() > 1e-3
    # Inputs at another resolution are resized to the model's.
    big = frames.repeat_interleave(2, -1).repeat_interleave(2, -2)
    assert model.predict(big, ph, pf).shape == base.shape


def test_a_longer_history_sees_its_oldest_frame_and_next_frames_keeps_the_latest():
    torch.manual_seed(0)
    model = ActionConditionedWorldModel(replace(UNET, history_frames=3))
    with torch.no_grad():
        model.unet.out[-1].weight.normal_(0, 0.05)  # leave the copy-the-last-frame start
    g = torch.Generator().manual_seed(1)
    frames = torch.rand(2, 4, 2, 3, 16, 16, generator=g) * 255
    _, ph, pf = inputs()
    oldest = frames.clone()
    oldest[:, 0] = 255 - oldest[:, 0]
    assert (model.predict(oldest, ph, pf) - model.predict(frames, ph, pf)).abs().max() > 1e-3
    with pytest.raises(ValueError, match=r"images must be frames \[B, 4, 2, 3, H, W\]"):
        model.predict(frames[:, 1:], ph, pf)
    video = torch.rand(2, 8, 2, 3, 16, 16, generator=g) * 255
    assert torch.equal(model.next_frames(frames, video), video[:, -4:])
    assert torch.equal(model.next_frames(frames, video[:, :1]), torch.cat([frames[:, -3:], video[:, :1]], 1))


def test_coords_give_the_unet_each_pixels_row_and_column():
    model = ActionConditionedWorldModel(replace(UNET, coords=True))
    seen = []
    model.unet.stem.register_forward_hook(lambda module, args, out: seen.append(args[0]))
    frames, ph, pf = inputs()
    assert torch.allclose(model.predict(frames, ph, pf), frames[:, -1:].expand(-1, 8, -1, -1, -1, -1), atol=1e-4)
    x = seen[0]  # [B * V, 2 frames x 3 channels + 2, S, S]
    assert x.shape == (4, 8, 16, 16)
    line = torch.linspace(-1, 1, 16)
    assert torch.equal(x[:, 6], line[:, None].expand(4, 16, 16)) and torch.equal(x[:, 7], line.expand(4, 16, 16))
    with pytest.raises(ValueError, match="coords are input channels of a unet"):
        replace(TINY, coords=True)


def test_freeze():
    model = trained_a_little().freeze()
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    frames, ph, pf = inputs()
    assert not model.predict(frames, ph, pf).requires_grad


@pytest.mark.parametrize("arch", ["patch", "unet"])
def test_one_training_step_lowers_the_loss(arch):
    model = trained_a_little() if arch == "patch" else ActionConditionedWorldModel(UNET)
    frames, ph, pf = inputs(B=4)
    target = torch.rand(4, 8, 2, 3, 16, 16, generator=torch.Generator().manual_seed(9)) * 255
    batch = dict(images=frames, poses_history=ph, poses_future=pf, target=target)
    loss = model.loss(batch)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss.backward()
    opt.step()
    assert model.loss(batch).item() < loss.item()


def test_rollout_loss_feeds_each_call_the_models_own_detached_prediction():
    frames, ph, pf = inputs(B=3)
    g = torch.Generator().manual_seed(4)
    batches = [dict(images=frames, poses_history=ph, poses_future=pf[:, :16], target=torch.rand(3, 8, 2, 3, 16, 16, generator=g) * 255),
               dict(images=torch.rand(3, 2, 2, 3, 16, 16, generator=g) * 255, poses_history=torch.randn(3, 4, 7, generator=g),
                    poses_future=torch.randn(3, 16, 7, generator=g), target=torch.rand(3, 8, 2, 3, 16, 16, generator=g) * 255)]

    def grads(loss_fn):
        model = trained_a_little()
        loss = loss_fn(model)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None]

    def by_hand(model):
        with torch.no_grad():
            own = model.predict(frames, ph, pf)[:, -2:]  # the last prediction is the next current frame
        assert (own - batches[1]["images"]).abs().max() > 1.0
        return (model.loss(batches[0]) + model.loss({**batches[1], "images": own})) / 2

    (loss, g_unrolled), (want, g_want) = grads(lambda m: m.rollout_loss(batches)), grads(by_hand)
    assert torch.allclose(loss, want, atol=1e-6) and all(torch.allclose(a, b, atol=1e-6) for a, b in zip(g_unrolled, g_want))
    teacher_forced = (trained_a_little().loss(batches[0]) + trained_a_little().loss(batches[1])) / 2
    assert (loss - teacher_forced).abs() > 1e-4
    assert torch.equal(trained_a_little().rollout_loss(batches[:1]), trained_a_little().loss(batches[0]))
    with pytest.raises(ValueError, match="regression"):
        ActionConditionedWorldModel(WMConfig(image_size=16, arch="patch", patch=8, width=32, depth=1, heads=2, generative=True)).rollout_loss(batches)


def test_the_loss_weights_each_pixel_by_its_change_from_the_current_frame():
    frames, ph, pf = inputs()
    target = torch.rand(2, 8, 2, 3, 16, 16, generator=torch.Generator().manual_seed(1)) * 255
    batch = dict(images=frames, poses_history=ph, poses_future=pf, target=target)
    norm = lambda v: v / 127.5 - 1.0  # noqa: E731
    for weight in (0.0, 10.0, 30.0):
        torch.manual_seed(0)
        model = ActionConditionedWorldModel(replace(TINY, change_weight=weight))
        pred = norm(model.predict(frames, ph, pf))  # an untrained model: the copy of the current frame
        w = 1.0 + weight * (norm(target) - norm(frames[:, -1:])).abs().mean(-3, keepdim=True)
        want = (w * (pred - norm(target)).pow(2)).mean() / w.mean()
        assert torch.allclose(model.loss(batch), want, atol=1e-5), weight
    with pytest.raises(ValueError, match="change_weight"):
        WMConfig(change_weight=-1.0)


def test_rotation_6d_is_the_matrix_columns():
    rv = torch.tensor([[0.0, 0.0, torch.pi / 2], [0.0, 0.0, 0.0]])
    six = _rotvec_to_6d(rv)
    assert torch.allclose(six[0], torch.tensor([0.0, 1.0, 0.0, -1.0, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(six[1], torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))


def test_bad_input():
    model = ActionConditionedWorldModel(TINY)
    frames, ph, pf = inputs()
    with pytest.raises(ValueError, match="images"):
        model.predict(frames[:, :1], ph, pf)
    with pytest.raises(ValueError, match="poses_history"):
        model.predict(frames, ph[:, :3], pf)
    with pytest.raises(ValueError, match="poses_future"):
        model.predict(frames, ph, pf[..., :6])
    nan = pf.clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model.predict(frames, ph, nan)
    with pytest.raises(ValueError, match="target"):
        model.loss(dict(images=frames, poses_history=ph, poses_future=pf, target=torch.zeros(2, 7, 2, 3, 16, 16)))
    with pytest.raises(ValueError, match="pose_hz"):
        WMConfig(frames=3, pose_hz=15.0)


GEN = WMConfig(image_size=16, arch="patch", patch=4, width=32, depth=1, heads=2, generative=True, sample_steps=3)


def generative(seed=0):
    torch.manual_seed(seed)
    model = ActionConditionedWorldModel(GEN)
    with torch.no_grad():
        model.out.weight.normal_(0, 0.05)
    return model.freeze()


def test_untrained_generative_model_is_the_copy_last_frame_baseline_whatever_the_noise():
    model = ActionConditionedWorldModel(GEN)
    frames, ph, pf = inputs()
    for seed in (0, 1):
        video = model.predict(frames, ph, pf, torch.Generator().manual_seed(seed))
        assert torch.allclose(video, frames[:, -1:].expand_as(video), atol=1e-3)


def test_generative_samples_follow_the_generator_and_one_step_is_the_mean_prediction():
    model = generative()
    frames, ph, pf = inputs()
    a, b, c = (model.predict(frames, ph, pf, torch.Generator().manual_seed(s)) for s in (0, 0, 1))
    assert torch.equal(a, b) and (a - c).abs().max() > 1e-2
    assert a.min() >= 0 and a.max() <= 255
    # One step from noise is the clean-frame prediction at tau = tau_min: the regression's mean.
    model.config.sample_steps = 1
    noise = torch.randn(2, 8 * 2 * 3 * 16 * 16, generator=torch.Generator().manual_seed(5))
    x0 = model._forward(frames, ph, pf, noise.reshape(2, 8, 2, 3, 16, 16), torch.full((2,), 1e-3))
    assert torch.allclose(model.predict(frames, ph, pf, torch.Generator().manual_seed(5)), (x0 + 1) * 127.5, atol=1e-3)


def test_a_regression_model_ignores_the_generator_and_a_generative_one_trains():
    model = trained_a_little().freeze()
    frames, ph, pf = inputs()
    assert torch.equal(model.predict(frames, ph, pf, torch.Generator().manual_seed(0)), model.predict(frames, ph, pf))
    gen = ActionConditionedWorldModel(GEN)
    target = torch.rand(4, 8, 2, 3, 16, 16, generator=torch.Generator().manual_seed(9)) * 255
    frames, ph, pf = inputs(B=4)
    batch = dict(images=frames, poses_history=ph, poses_future=pf, target=target)
    loss = gen.loss(batch, torch.Generator().manual_seed(3))
    assert torch.equal(loss, gen.loss(batch, torch.Generator().manual_seed(3)))  # the same noise, the same loss
    opt = torch.optim.Adam(gen.parameters(), lr=1e-3)
    loss.backward()
    opt.step()
    assert gen.loss(batch, torch.Generator().manual_seed(3)).item() < loss.item()


@pytest.mark.parametrize("arch", ["patch", "unet"])
def test_a_flow_over_the_change_returns_its_input_at_tau_1_and_starts_from_a_gaussian_change(arch):
    cfg = WMConfig(image_size=16, arch=arch, patch=4, width=8 if arch == "unet" else 32, depth=1, heads=2,
                   generative=True, sample_steps=8, change_std=0.1)
    frames, ph, pf = inputs(B=4)
    frames = 64 + frames / 2  # away from 0 and 255, so that clamping leaves the samples' change alone
    current = frames[:, -1:] / 127.5 - 1
    torch.manual_seed(0)
    model = ActionConditionedWorldModel(cfg)
    with torch.no_grad():
        (model.unet.out[-1] if arch == "unet" else model.out).weight.normal_(0, 0.05)
    model.freeze()
    u = torch.randn(4, 8, 2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    x0 = model._forward(frames, ph, pf, u, torch.ones(4))  # c_skip 1, c_out 0: the input, in frames
    assert torch.allclose(x0, (current + 0.1 * u).clamp(-1, 1), atol=1e-6)
    # Untrained, the network's output is zero and the samples are the current frame plus the prior
    # of the best linear guess, a change ~ N(0, change_std^2); one step is the copy baseline.
    untrained = ActionConditionedWorldModel(cfg).freeze()
    change = (untrained.predict(frames, ph, pf, torch.Generator().manual_seed(2)) - frames[:, -1:]) / 127.5
    assert change.mean().abs().item() < 0.01 and change.std().item() == pytest.approx(0.1, rel=0.05)
    untrained.config.sample_steps = 1
    video = untrained.predict(frames, ph, pf, torch.Generator().manual_seed(2))
    assert torch.allclose(video, frames[:, -1:].expand_as(video), atol=0.1)  # 1e-3 of the noise is left
    with pytest.raises(ValueError, match="change_std"):
        WMConfig(change_std=0.1)  # a regression model has no flow


@pytest.mark.parametrize("generative", [False, True])
def test_the_unet_starts_as_the_copy_baseline_and_uses_every_input(generative):
    cfg = WMConfig(image_size=16, arch="unet", width=8, depth=1, generative=generative, sample_steps=2)
    frames, ph, pf = inputs()
    g = torch.Generator().manual_seed(0)
    untrained = ActionConditionedWorldModel(cfg)
    video = untrained.predict(frames, ph, pf, g)
    assert video.shape == (2, 8, 2, 3, 16, 16) and torch.allclose(video, frames[:, -1:].expand_as(video), atol=1e-3)
    torch.manual_seed(0)
    model = ActionConditionedWorldModel(cfg)
    with torch.no_grad():
        model.unet.out[-1].weight.normal_(0, 0.05)
    model.freeze()
    base = model.predict(frames, ph, pf, torch.Generator().manual_seed(0))
    old_frame, future, view = frames.clone(), pf.clone(), frames.clone()
    old_frame[:, 0] = 255 - old_frame[:, 0]
    future[:, -1, :3] += 0.3
    view[:, :, 1] = 255 - view[:, :, 1]  # only the second view changes
    for changed in (model.predict(old_frame, ph, pf, torch.Generator().manual_seed(0)),
                    model.predict(frames, ph, future, torch.Generator().manual_seed(0))):
        assert (changed - base).abs().max() > 1e-3
    other = model.predict(view, ph, pf, torch.Generator().manual_seed(0))
    assert torch.allclose(other[:, :, 0], base[:, :, 0], atol=1e-4)  # views are predicted one by one


def test_the_unet_checks_its_sizes():
    with pytest.raises(ValueError, match="multiple of 4"):
        WMConfig(image_size=18, arch="unet", width=8)
    with pytest.raises(ValueError, match="width a multiple of 8"):
        WMConfig(image_size=16, arch="unet", width=12)
    with pytest.raises(ValueError, match="arch must be"):
        WMConfig(arch="resnet")
