import math

import pytest
import torch

import reward


def const_video(values, V=2, C=3, H=4, W=4):
    """A clip whose frame t is the constant values[t] in every pixel: [T, V, C, H, W]."""
    return torch.tensor(values, dtype=torch.float32)[:, None, None, None, None].expand(-1, V, C, H, W).clone()


def test_pixel_mse_by_hand_and_uint8():
    a = torch.zeros(2, 1, 1, 2)
    b = torch.tensor([[[[1.0, 3.0]]], [[[0.0, 2.0]]]])
    assert reward.pixel_mse(a, b).item() == pytest.approx((1 + 9 + 0 + 4) / 4)
    assert reward.pixel_mse(a.to(torch.uint8), b.to(torch.uint8)).item() == pytest.approx(3.5)
    x = torch.randint(0, 256, (3, 5, 2, 3, 4, 4), dtype=torch.uint8)
    assert reward.pixel_mse(x, x).shape == (3, 5) and torch.all(reward.pixel_mse(x, x) == 0)
    # uint8 must not wrap around: 0 - 255 is -255, not 1.
    assert reward.pixel_mse(torch.zeros(1, 1, 1, 1, dtype=torch.uint8),
                            torch.full((1, 1, 1, 1), 255, dtype=torch.uint8)).item() == 255.0**2


@pytest.mark.parametrize("T, n, idx", [(9, 5, [0, 2, 4, 6, 8]), (7, 4, [0, 2, 4, 6]), (4, 4, [0, 1, 2, 3]),
                                       (13, 4, [0, 4, 8, 12]), (8, 1, [0]), (5, 2, [0, 4]), (10, 4, [0, 3, 6, 9])])
def test_common_frames_indices(T, n, idx):
    video = const_video(list(range(T)))
    out = reward.common_frames(video, n)
    assert out.shape == (n, 2, 3, 4, 4)
    assert out[:, 0, 0, 0, 0].tolist() == idx


def test_trajectory_reward_different_rates_and_resolutions():
    vc = const_video([10.0, 20.0, 30.0], H=4, W=4)  # the WAM at 5 Hz
    vw = const_video([12.0, 0.0, 24.0, 0.0, 27.0], H=2, W=2)  # the world model at 10 Hz, lower resolution
    r = reward.trajectory_reward(vc, vw, num_frames=3)
    assert r.item() == pytest.approx(-((10 - 12) ** 2 + (20 - 24) ** 2 + (30 - 27) ** 2) / 3)
    # Batched leading dims give one reward per clip.
    batch_c = torch.stack([vc, vc + 1.0])
    batch_w = torch.stack([vw, vw])
    rb = reward.trajectory_reward(batch_c, batch_w, 3)
    assert rb.shape == (2,) and rb[0].item() == pytest.approx(r.item())


def test_resize_is_one_bilinear_resize_to_the_smaller_resolution():
    g = torch.Generator().manual_seed(3)
    vc = torch.rand(3, 2, 3, 8, 8, generator=g) * 255
    vw = torch.rand(3, 2, 3, 4, 4, generator=g) * 255
    small = torch.nn.functional.interpolate(vc.reshape(-1, 3, 8, 8), size=(4, 4), mode="bilinear",
                                            antialias=True, align_corners=False).reshape(3, 2, 3, 4, 4)
    expect = -((small - vw) ** 2).mean(dim=(1, 2, 3, 4)).mean()
    assert reward.trajectory_reward(vc, vw, 3).item() == pytest.approx(expect.item(), rel=1e-5)
    assert reward.trajectory_reward(vw, vc, 3).item() == pytest.approx(expect.item(), rel=1e-5)  # symmetric


def test_trajectory_reward_invariances():
    g = torch.Generator().manual_seed(0)
    v = torch.rand(4, 2, 3, 8, 8, generator=g) * 255
    assert reward.trajectory_reward(v, v, 4).item() == 0.0
    noise = torch.randn(v.shape, generator=g)
    rs = [reward.trajectory_reward(v, (v + s * noise), 4).item() for s in (0.0, 1.0, 5.0, 20.0)]
    assert all(b < a for a, b in zip(rs, rs[1:]))


def test_goal_reward_by_hand_and_broadcast():
    final = torch.full((2, 3, 2, 3, 4, 4), 50.0)  # [B, G, V, C, H, W]
    goal = torch.full((2, 3, 8, 8), 40.0)  # one goal, at a higher resolution
    r = reward.goal_reward(final, goal)
    assert r.shape == (2, 3) and torch.allclose(r, torch.full((2, 3), -100.0))
    per_member = torch.full((2, 3, 2, 3, 4, 4), 53.0)
    assert torch.allclose(reward.goal_reward(final, per_member), torch.full((2, 3), -9.0))


def test_combined_reward_goal_at_final_chunk_only():
    r_traj = torch.tensor([[[-1.0, -2.0, -3.0]]])
    r_goal = torch.tensor([[-10.0]])
    r = reward.combined_reward(r_traj, r_goal, 0.5, 2.0)
    assert r.tolist() == [[[-0.5, -1.0, -1.5 - 20.0]]]
    per_chunk = torch.tensor([[[-7.0, -8.0, -10.0]]])  # only the last chunk counts
    assert torch.equal(reward.combined_reward(r_traj, per_chunk, 0.5, 2.0), r)
    assert torch.equal(reward.combined_reward(r_traj, r_goal, 1.0, 0.0), r_traj)
    assert r_traj.tolist() == [[[-1.0, -2.0, -3.0]]]  # input untouched


def test_disagreement_by_hand():
    w = torch.zeros(2, 3, 1, 3, 2, 2)
    other = torch.full_like(w, 2.0)
    other[1, 0] = 0.0  # member 1 agrees on its first frame: (0 + 4 + 4) / 3
    assert torch.allclose(reward.disagreement(w, [other]), torch.tensor([4.0, 8.0 / 3]))
    assert torch.allclose(reward.disagreement(w, [torch.full_like(w, 2.0), torch.full_like(w, 4.0)]),
                          torch.tensor([10.0, 10.0]))  # the mean over the other models
    assert torch.equal(reward.disagreement(w.to(torch.uint8), [w.to(torch.uint8)]), torch.zeros(2))
    with pytest.raises(ValueError, match="at least one"):
        reward.disagreement(w, [])
    with pytest.raises(ValueError, match="same shape"):
        reward.disagreement(w, [w[:, :2]])


def test_suffix_returns_by_hand():
    r = torch.tensor([[[1.0, 2.0, 3.0]], [[0.0, 0.0, -4.0]]])
    R = reward.suffix_returns(r, 0.5)
    assert R.tolist() == [[[1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0]], [[-1.0, -2.0, -4.0]]]
    assert torch.equal(reward.suffix_returns(r, 0.0), r)


def test_group_advantages_by_hand_and_invariances():
    R = torch.tensor([[[1.0], [2.0], [3.0]]], dtype=torch.float64)  # B=1, G=3, N=1
    A = reward.group_advantages(R)
    s = math.sqrt(2 / 3)
    assert A[0, :, 0].tolist() == pytest.approx([-1 / (s + 1e-6), 0.0, 1 / (s + 1e-6)], rel=1e-12)
    g = torch.Generator().manual_seed(1)
    R = torch.randn(4, 16, 5, generator=g)
    A = reward.group_advantages(R)
    assert torch.allclose(A.mean(1), torch.zeros(4, 5), atol=1e-6)
    assert torch.allclose(A.std(1, unbiased=False), torch.ones(4, 5), atol=1e-4)
    R[2, :, 3] = 0.1  # a flat group at one chunk: zeros, never NaN
    A = reward.group_advantages(R)
    assert torch.equal(A[2, :, 3], torch.zeros(16)) and torch.isfinite(A).all()
    # Advantages are invariant to a shift and a positive scale of the returns (up to delta).
    assert torch.allclose(reward.group_advantages(3 * R + 7), A, atol=1e-4)


def test_batch_scaled_advantages_by_hand():
    # Two groups at one chunk: deviations (-1, 1) and (-3, 3); one std over both, sqrt(5).
    R = torch.tensor([[[1.0], [3.0]], [[0.0], [6.0]]], dtype=torch.float64)
    A = reward.group_advantages(R, scale="batch")
    s = math.sqrt(5) + 1e-6
    assert A[..., 0].flatten().tolist() == pytest.approx([-1 / s, 1 / s, -3 / s, 3 / s], rel=1e-12)
    assert reward.group_advantages(R)[..., 0].flatten().tolist() == pytest.approx([-1, 1, -1, 1], rel=1e-5)
    R = torch.randn(4, 16, 5, generator=torch.Generator().manual_seed(2))
    R[1, :, 2] = 0.3  # a flat group stays exactly zero
    A = reward.group_advantages(R, scale="batch")
    assert torch.equal(A[1, :, 2], torch.zeros(16)) and torch.allclose(A.mean(1), torch.zeros(4, 5), atol=1e-6)
    assert torch.allclose(A.pow(2).mean((0, 1)), torch.ones(5), atol=1e-4)  # unit scale per chunk, not per group
    assert not torch.allclose(A.pow(2).mean(1), torch.ones(4, 5), atol=1e-2)
    with pytest.raises(ValueError, match="scale"):
        reward.group_advantages(R, scale="chunk")


def test_bad_input():
    v = torch.zeros(3, 2, 3, 4, 4)
    with pytest.raises(ValueError, match="same shape"):
        reward.pixel_mse(torch.zeros(2, 3, 4, 4), torch.zeros(2, 3, 4, 5))
    with pytest.raises(ValueError, match="video_c"):
        reward.trajectory_reward(v, torch.zeros(3, 1, 3, 4, 4), 2)
    with pytest.raises(ValueError, match="video_c"):
        reward.trajectory_reward(torch.zeros(2, 3, 2, 3, 4, 4), v, 2)
    with pytest.raises(ValueError, match="num_frames"):
        reward.common_frames(v, 0)
    with pytest.raises(ValueError, match="NaN"):
        reward.trajectory_reward(v, v * float("nan"), 2)
    with pytest.raises(TypeError, match="video"):
        reward.common_frames(v.numpy(), 2)
    with pytest.raises(ValueError, match="goal"):
        reward.goal_reward(torch.zeros(2, 2, 3, 4, 4), torch.zeros(3, 2, 3, 4, 4))
    with pytest.raises(ValueError, match="r_goal"):
        reward.combined_reward(torch.zeros(1, 2, 3), torch.zeros(2, 1), 1.0, 1.0)
    with pytest.raises(ValueError, match="lam_traj"):
        reward.combined_reward(torch.zeros(1, 2, 3), torch.zeros(1, 2), -1.0, 1.0)
    with pytest.raises(ValueError, match="gamma"):
        reward.suffix_returns(torch.zeros(1, 2, 3), 1.5)
    with pytest.raises(ValueError, match="returns"):
        reward.group_advantages(torch.zeros(2, 3))


def test_integer_rewards_are_converted_not_truncated():
    R = reward.suffix_returns(torch.tensor([[[1, 2, 3]]]), 0.5)
    assert R.dtype == torch.float32 and R.tolist() == [[[2.75, 3.5, 3.0]]]
    assert reward.suffix_returns(torch.ones(1, 1, 2, dtype=torch.float64), 0.5).dtype == torch.float64
    ints = torch.tensor([[[1, 4], [2, 4], [6, 4]]])
    A = reward.group_advantages(ints)
    assert A.dtype == torch.float32 and torch.equal(A, reward.group_advantages(ints.float()))
    assert torch.equal(A[..., 1], torch.zeros(1, 3))
    r = reward.combined_reward(torch.tensor([[[-1, -2]]]), torch.tensor([[-3]]), 0.5, 2.0)
    assert r.dtype == torch.float32 and r.tolist() == [[[-0.5, -7.0]]]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_rewards_raise_naming_the_argument(bad):
    good = torch.zeros(2, 3, 4)
    broken = good.clone()
    broken[1, 2, 0] = bad  # one member of one group, at an early chunk
    with pytest.raises(ValueError, match="r_traj contains NaN or Inf"):
        reward.combined_reward(broken, torch.zeros(2, 3), 1.0, 1.0)
    with pytest.raises(ValueError, match="r_goal contains NaN or Inf"):
        reward.combined_reward(good, broken, 1.0, 1.0)
    with pytest.raises(ValueError, match="r_goal contains NaN or Inf"):
        reward.combined_reward(good, broken[..., 0], 1.0, 1.0)
    with pytest.raises(ValueError, match="rewards contains NaN or Inf"):
        reward.suffix_returns(broken, 0.9)
    with pytest.raises(ValueError, match="returns contains NaN or Inf"):
        reward.group_advantages(broken)


def test_bad_scalars_and_non_tensors():
    r = torch.zeros(1, 2, 3)
    for name, call in [("lam_traj", lambda x: reward.combined_reward(r, r[..., 0], x, 1.0)),
                       ("lam_goal", lambda x: reward.combined_reward(r, r[..., 0], 1.0, x)),
                       ("gamma", lambda x: reward.suffix_returns(r, x)),
                       ("delta", lambda x: reward.group_advantages(r, x))]:
        for bad in (float("nan"), float("inf")):
            with pytest.raises(ValueError, match=name):
                call(bad)
        with pytest.raises(TypeError, match=name):
            call("0.5")
    with pytest.raises(TypeError, match="r_traj"):
        reward.combined_reward(r.numpy(), r[..., 0], 1.0, 1.0)
    with pytest.raises(TypeError, match="r_goal"):
        reward.combined_reward(r, r[..., 0].tolist(), 1.0, 1.0)
    with pytest.raises(TypeError, match="rewards"):
        reward.suffix_returns(r.numpy(), 0.5)
    with pytest.raises(TypeError, match="returns"):
        reward.group_advantages(r.numpy())
    with pytest.raises(ValueError, match="rewards"):
        reward.suffix_returns(torch.zeros(1, 2, 3, 4), 0.5)
