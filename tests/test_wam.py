import numpy as np
import pytest
import torch

from wam import VOCAB, Condition, WAMConfig, WorldActionModel, tokenize

TINY = WAMConfig(image_size=32, latent_size=16, patch=8, width=32, depth=1, head_width=32, head_depth=1, heads=2)


def tiny(seed=0):
    torch.manual_seed(seed)
    model = WorldActionModel(TINY)
    for p in model.parameters():  # adaLN-Zero starts at zero: give every weight a value to test with
        p.data.normal_(0, 0.1, generator=torch.Generator().manual_seed(seed + p.numel()))
    return model


def images(B=3, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (B, 2, 32, 32, 3), dtype=np.uint8)


def inputs(model, B=3):
    cond = model.condition(images(B), ["close the laptop"] * B)
    z = torch.randn(B, model.dim, generator=torch.Generator().manual_seed(1))
    z[:, : model.n_cond] = cond.latent
    return z, torch.rand(B, generator=torch.Generator().manual_seed(2)), cond


def test_default_model_and_layout():
    model = WorldActionModel()
    cfg = model.config
    assert (cfg.image_size, cfg.cameras, cfg.chunk, cfg.future_frames) == (64, ("front", "wrist"), 8, 4)
    V, L = 2, cfg.latent_size
    assert model.dim == (1 + cfg.future_frames) * V * 3 * L * L + cfg.chunk * cfg.action_width
    assert model.video_times() == [2, 4, 6, 8]


def test_masks():
    model = tiny()
    M, Pa = model.mask, model.action_mask
    assert M.dtype == Pa.dtype == torch.bool and M.shape == Pa.shape == (model.dim,)
    assert not M[: model.n_cond].any()  # conditioning frames are never renoised
    assert M[model.n_cond: model.n_cond + model.n_fut].all() and not Pa[: model.n_cond + model.n_fut].any()
    act = Pa[model.n_cond + model.n_fut:].reshape(TINY.chunk, TINY.action_width)
    assert act[:, :7].all() and not act[:, 7:].any()  # padding is neither renoised nor scored
    assert torch.equal(M[model.n_cond + model.n_fut:], Pa[model.n_cond + model.n_fut:])
    assert int(Pa.sum()) == TINY.chunk * 7


def test_parameter_partition_and_freeze():
    model = tiny()
    video, action = model.video_parameters(), model.action_parameters()
    ids_v, ids_a = {id(p) for p in video}, {id(p) for p in action}
    assert not ids_v & ids_a and ids_v | ids_a == {id(p) for p in model.parameters()}
    model.freeze_video()
    assert not any(p.requires_grad for p in video) and all(p.requires_grad for p in action)


def test_video_velocity_independent_of_action_head_and_action_latents():
    model = tiny()
    z, tau, cond = inputs(model)
    v = model.velocity(z, tau, cond)
    vid = slice(0, model.n_cond + model.n_fut)
    with torch.no_grad():
        for p in model.action_parameters():
            p.add_(torch.randn_like(p))
    z2 = z.clone()
    z2[:, model.n_cond + model.n_fut:] += 3.0
    v2 = model.velocity(z2, tau, cond)
    assert torch.equal(v2[:, vid], v[:, vid])
    assert not torch.allclose(v2[:, model.action_mask], v[:, model.action_mask])
    assert torch.all(v[:, : model.n_cond] == 0) and torch.all(v[:, ~model.mask][:, model.n_cond:] == 0)


def test_cached_trunk_gives_the_same_velocity():
    model = tiny()
    z, tau, cond = inputs(model)
    assert torch.equal(model.velocity(z, tau, cond, trunk_out=model.trunk(z, tau, cond)), model.velocity(z, tau, cond))


def test_encode_decode_round_trip():
    model = tiny()
    model.set_action_stats(torch.randn(100, 7) * torch.tensor([1, 2, 3, 0.5, 0.1, 1, 0]) + 1.0)
    g = torch.Generator().manual_seed(3)
    video = torch.randint(0, 256, (2, 5, 2, 3, 16, 16), generator=g).float()
    actions = torch.randn(2, 8, 7, generator=g)
    actions[..., 6] = torch.rand(2, 8, generator=g)
    z = model.encode(video, actions)
    assert z.shape == (2, model.dim) and torch.all(z[:, ~model.mask][:, model.n_cond:] == 0)
    v2, a2 = model.decode(z)
    assert torch.allclose(v2, video, atol=1e-3) and torch.allclose(a2, actions, atol=1e-5)
    # Camera-resolution video is resized to the latent resolution (a flat colour stays that colour).
    flat = torch.full((2, 5, 2, 3, 64, 64), 77.0)
    assert torch.allclose(model.decode(model.encode(flat, actions))[0], torch.full((2, 5, 2, 3, 16, 16), 77.0), atol=1e-3)


def test_sample_shapes_determinism_and_frozen_condition():
    model = tiny()
    imgs = images(2)
    z, video, actions = model.sample(imgs, "close the laptop", generator=torch.Generator().manual_seed(0), num_steps=3)
    assert z.shape == (2, model.dim) and video.shape == (2, 5, 2, 3, 16, 16) and actions.shape == (2, 8, 7)
    z2, _, _ = model.sample(imgs, "close the laptop", generator=torch.Generator().manual_seed(0), num_steps=3)
    z3, _, _ = model.sample(imgs, "close the laptop", generator=torch.Generator().manual_seed(1), num_steps=3)
    assert torch.equal(z, z2) and not torch.equal(z, z3)
    cond = model.condition(imgs, ["close the laptop"] * 2)
    assert torch.equal(z[:, : model.n_cond], cond.latent)
    assert torch.all(z[:, ~model.mask][:, model.n_cond:] == 0)
    assert torch.all((actions[..., 6] >= 0) & (actions[..., 6] <= 1)) and torch.isfinite(video).all()


def test_tokenize_unknown_words_and_padding():
    ids = tokenize(["Close the LAPTOP!", "fold the towel please now"], max_words=4)
    assert ids.tolist() == [[VOCAB.index("close"), VOCAB.index("the"), VOCAB.index("laptop"), 0],
                            [1, VOCAB.index("the"), 1, 1]]
    with pytest.raises(ValueError, match="instructions"):
        tokenize("close the laptop")


def test_condition_helpers():
    c = Condition(torch.arange(6.0).reshape(3, 2), torch.arange(3)[:, None])
    assert c.repeat(2).latent[:, 0].tolist() == [0, 0, 2, 2, 4, 4]
    assert len(Condition.cat([c, c[1:]])) == 5


def test_one_sft_step_lowers_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    model = WorldActionModel(TINY)
    g = torch.Generator().manual_seed(4)
    batch = {"video": torch.rand(8, 5, 2, 3, 32, 32, generator=g) * 255, "actions": torch.randn(8, 8, 7, generator=g),
             "instructions": ["close the laptop"] * 8}
    loss = model.sft_loss(batch, generator=torch.Generator().manual_seed(5))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss.backward()
    opt.step()
    after = model.sft_loss(batch, generator=torch.Generator().manual_seed(5))
    assert after.item() < loss.item()


def test_bad_input():
    model = tiny()
    with pytest.raises(ValueError, match="images"):
        model.condition(images(2).astype(np.float32), ["a", "b"])
    with pytest.raises(ValueError, match="images"):
        model.condition(images(2)[:, :1], ["a", "b"])
    with pytest.raises(ValueError, match="instructions"):
        model.condition(images(2), ["a"])
    z, tau, cond = inputs(model)
    with pytest.raises(ValueError, match="z must"):
        model.velocity(z[:, :-1], tau, cond)
    with pytest.raises(ValueError, match="tau"):
        model.velocity(z, tau[:2], cond)
    with pytest.raises(ValueError, match="actions"):
        model.encode(torch.zeros(2, 5, 2, 3, 16, 16), torch.zeros(2, 7, 7))
    with pytest.raises(ValueError, match="video"):
        model.encode(torch.zeros(2, 4, 2, 3, 16, 16), torch.zeros(2, 8, 7))
    with pytest.raises(ValueError, match="latent_size"):
        WAMConfig(latent_size=20, patch=8)
