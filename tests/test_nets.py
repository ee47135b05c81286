"""nets.py: the conditional 1-D UNet of Diffusion Policy with one or two time inputs (Sec. III-C)."""
import math

import pytest
import torch

from nets import (ConditionalResidualBlock1D, ConditionalUnet1D, PolicyNet, ResNet18, SinusoidalTimeEmbedding,
                  StateEncoder, VisionEncoder)


def small_net(n_times=2):
    torch.manual_seed(0)
    return PolicyNet(3, StateEncoder(4, 2), n_times, down_dims=(16, 32, 64), time_embed_dim=16)


def test_sinusoidal_time_embedding():
    emb = SinusoidalTimeEmbedding(8, scale=100.0)
    t = torch.tensor([0.0, 0.013, 0.5])
    out = emb(t)
    freqs = 100.0 * torch.tensor([1.0, 10 ** (-4 / 3), 10 ** (-8 / 3), 1e-4])  # 1 down to 1e-4, geometric
    torch.testing.assert_close(out, torch.cat([torch.sin(t[:, None] * freqs), torch.cos(t[:, None] * freqs)], -1))
    torch.testing.assert_close(out[0], torch.tensor([0.0] * 4 + [1.0] * 4))


def test_film_is_per_channel_scale_and_bias():
    torch.manual_seed(1)
    block = ConditionalResidualBlock1D(3, 6, cond_dim=5, kernel_size=3, n_groups=2)
    gamma, beta = torch.arange(1.0, 7.0), -torch.arange(6.0)
    with torch.no_grad():
        block.film[1].weight.zero_()
        block.film[1].bias.copy_(torch.cat([gamma, beta]))
    x = torch.randn(4, 3, 8)
    expected = block.block2(gamma[:, None] * block.block1(x) + beta[:, None]) + block.residual(x)
    torch.testing.assert_close(block(x, torch.randn(4, 5)), expected)


def test_output_depends_on_each_time_and_the_observation_separately():
    net = small_net()
    a, obs = torch.randn(4, 16, 3), torch.randn(4, 2, 4)
    s, t = torch.full((4,), 0.2), torch.full((4,), 0.7)
    base = net(a, (s, t), net.encode(obs))
    for changed in (net(a, (s + 0.1, t), net.encode(obs)), net(a, (s, t + 0.1), net.encode(obs)),
                    net(a, (t, s), net.encode(obs)), net(a, (s, t), net.encode(obs + 0.1))):
        assert (changed - base).abs().max() > 1e-4


def test_samples_do_not_interact_within_a_batch():
    net = small_net()
    a, obs, s, t = torch.randn(6, 16, 3), torch.randn(6, 2, 4), torch.rand(6), torch.rand(6)
    full = net(a, (s, t), net.encode(obs))
    a2, obs2 = a.clone(), obs.clone()
    a2[1:], obs2[1:] = torch.randn(5, 16, 3), torch.randn(5, 2, 4)
    torch.testing.assert_close(net(a2, (s, t), net.encode(obs2))[0], full[0])
    torch.testing.assert_close(net(a[:1], (s[:1], t[:1]), net.encode(obs[:1]))[0], full[0], atol=1e-5, rtol=1e-5)


def test_gradients_reach_every_parameter_and_the_network_learns():
    net = small_net(n_times=1)
    a, obs, s = torch.randn(8, 16, 3), torch.randn(8, 2, 4), torch.rand(8)
    target = torch.sin(3 * a) + obs.mean((1, 2))[:, None, None]
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        loss = ((net(a, (s,), net.encode(obs)) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        if not losses:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]


def test_unet_without_conditioning_and_dp_default_size():
    net = ConditionalUnet1D(2, cond_dim=0, n_times=1, down_dims=(8, 16), time_embed_dim=8, n_groups=4)
    out = net(torch.randn(3, 4, 2), (torch.rand(3),))
    assert out.shape == (3, 4, 2) and torch.isfinite(out).all()
    dp = ConditionalUnet1D(2, cond_dim=20, n_times=1)  # Diffusion Policy's widths (256, 512, 1024)
    assert 60e6 < sum(p.numel() for p in dp.parameters()) < 70e6


def test_clear_errors():
    net = small_net()
    a, obs, s = torch.randn(2, 16, 3), torch.randn(2, 2, 4), torch.rand(2)
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(2, 10, 3), (s, s), net.encode(obs))
    with pytest.raises(ValueError, match="takes 2 time"):
        net(a, (s,), net.encode(obs))
    with pytest.raises(ValueError, match=r"\(B, 2, 4\)"):
        net.encode(torch.randn(2, 3, 4))
    with pytest.raises(ValueError, match="even"):
        SinusoidalTimeEmbedding(7)
    assert math.isfinite(net(a, (s, s), net.encode(obs)).sum().item())


def test_resnet18_has_torchvisions_architecture_and_groupnorm():
    net = ResNet18()
    # torchvision's resnet18 has 11,689,512 parameters, of which its 1000-way classifier holds 512 * 1000 + 1000;
    # GroupNorm has the same affine parameters as the BatchNorm it replaces.
    assert sum(p.numel() for p in net.parameters()) == 11_689_512 - 513_000
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in net.modules())
    x = torch.rand(2, 3, 96, 96)
    assert net.stages(net.stem(x)).shape == (2, 512, 3, 3)  # 96 / 32
    assert net(x).shape == (2, 512)


def test_resnet18_images_do_not_interact_within_a_batch_in_training_mode():
    # the reason for GroupNorm: with BatchNorm an image's feature would depend on the rest of the batch
    torch.manual_seed(0)
    net = ResNet18().train()
    x = torch.rand(3, 3, 64, 64)
    y = x.clone()
    y[1:] = torch.rand(2, 3, 64, 64)
    torch.testing.assert_close(net(y)[0], net(x)[0])
    assert (net(x)[1] - net(y)[1]).abs().max() > 1e-4


def test_vision_encoder_lays_out_state_and_camera_features_per_frame():
    torch.manual_seed(0)
    enc = VisionEncoder(state_dim=2, obs_horizon=2, cameras={"front": (32, 32), "wrist": (16, 24)})
    obs = {"state": torch.randn(3, 2, 2), "front": torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8),
           "wrist": torch.randint(0, 256, (3, 2, 16, 24, 3), dtype=torch.uint8)}
    out = enc(obs)
    assert out.shape == (3, enc.out_dim) and enc.out_dim == 2 * (2 + 512 * 2)
    for k in range(2):  # frame k: state, front features, wrist features
        frame = out[:, k * 1026:(k + 1) * 1026]
        torch.testing.assert_close(frame[:, :2], obs["state"][:, k])
        for name, part in (("front", frame[:, 2:514]), ("wrist", frame[:, 514:])):
            image = obs[name][:, k].permute(0, 3, 1, 2).float() / 255
            torch.testing.assert_close(part, enc.nets[name](image), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="no wrist"):
        enc({"state": obs["state"], "front": obs["front"]})
    with pytest.raises(ValueError, match=r"obs\['front'\] must be"):
        enc({**obs, "front": obs["front"][:, :, :16]})


def test_gradients_reach_the_camera_encoder_through_the_policy_net():
    torch.manual_seed(0)
    net = PolicyNet(3, VisionEncoder(2, 2, {"cam": (32, 32)}), 2, down_dims=(16, 32), time_embed_dim=16)
    obs = {"state": torch.randn(4, 2, 2), "cam": torch.randint(0, 256, (4, 2, 32, 32, 3), dtype=torch.uint8)}
    a, s, t = torch.randn(4, 16, 3), torch.rand(4), torch.rand(4)
    net(a, (s, t), net.encode(obs)).square().mean().backward()
    resnet = net.encoder.nets["cam"]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in resnet.parameters())
