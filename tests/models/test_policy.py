"""Flow-matching policy: API shapes, batched-vs-loop expert equivalence, deterministic sampler, overfitting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from savla.errors import SavlaError
from savla.models.policy import PolicyConfig, Prefix
from policy_helpers import fake_obs, tiny_policy


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        PolicyConfig(fusion="on")  # needs a spatial checkpoint
    with pytest.raises(ValueError):
        PolicyConfig(n_exec=9, horizon=8)
    assert PolicyConfig(fusion=False).fusion == "off"  # YAML `off` arrives as a bool


def test_act_shapes_and_bounds() -> None:
    policy = tiny_policy().eval()
    actions = policy.act(fake_obs(3))
    assert actions.shape == (3, 8, 7) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    single = {k: (v[0] if not isinstance(v, tuple) else v[0]) for k, v in fake_obs(1).items()}
    assert policy.act(single).shape == (1, 8, 7)


def test_missing_observation_key_is_a_savla_error() -> None:
    policy = tiny_policy()
    obs = fake_obs(2)
    del obs["wrist"]
    with pytest.raises(SavlaError):
        policy.preprocess(obs)


def test_expert_velocity_with_s_chunks_equals_s_separate_calls() -> None:
    policy = tiny_policy().eval()
    b, s = 3, 4
    with torch.no_grad():
        prefix = policy.encode_prefix(policy.preprocess(fake_obs(b)))
        x = torch.randn(b, s, 8, 7)
        t = torch.rand(b, s)
        v, feats = policy.expert_velocity(prefix, x, t)
        assert v.shape == (b, s, 8, 7) and feats.shape == (b, s, 8, policy.cfg.width)
        for j in range(s):
            vj, fj = policy.expert_velocity(prefix, x[:, j : j + 1], t[:, j : j + 1])
            torch.testing.assert_close(v[:, j], vj[:, 0], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(feats[:, j], fj[:, 0], atol=1e-5, rtol=1e-5)
        # and one observation at a time: rows never interact
        v0, _ = policy.expert_velocity(prefix.index(0), x[:1], t[:1])
        torch.testing.assert_close(v[:1], v0, atol=1e-5, rtol=1e-5)
        # chunks do not attend to each other: changing chunk 1 leaves chunk 0 unchanged
        x2 = x.clone()
        x2[:, 1] += 1.0
        v2, _ = policy.expert_velocity(prefix, x2, t)
        torch.testing.assert_close(v2[:, 0], v[:, 0], atol=1e-5, rtol=1e-5)
        assert not torch.allclose(v2[:, 1], v[:, 1])


def test_sampler_is_deterministic_given_noise_and_matches_manual_euler() -> None:
    policy = tiny_policy().eval()
    with torch.no_grad():
        prefix = policy.encode_prefix(policy.preprocess(fake_obs(2)))
        noise = torch.randn(2, 8, 7)
        a1 = policy.sample(prefix, noise=noise)
        a2 = policy.sample(prefix, noise=noise.clone())
        assert torch.equal(a1, a2)
        x = noise.clone()
        for i in range(4):
            v, _ = policy.expert_velocity(prefix, x[:, None], torch.full((2, 1), 1.0 - i / 4))
            x = x - 0.25 * v[:, 0]
        torch.testing.assert_close(a1, x, atol=1e-6, rtol=1e-6)
        assert not torch.equal(policy.sample(prefix, noise=noise, num_steps=2), a1)


def test_prefix_index_cat_detach_roundtrip() -> None:
    policy = tiny_policy()
    prefix = policy.encode_prefix(policy.preprocess(fake_obs(4)))
    joined = Prefix.cat([prefix.index(slice(0, 2)), prefix.index(torch.tensor([2, 3]))])
    assert torch.equal(joined.tokens, prefix.tokens) and torch.equal(joined.mask, prefix.mask)
    det = prefix.detach()
    assert not det.tokens.requires_grad and len(det) == 4
    assert det.to("cpu").pooled.shape == (4, policy.cfg.width)


def test_freeze_for_rl_leaves_only_the_expert_trainable() -> None:
    policy = tiny_policy()
    params = policy.freeze_for_rl()
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("expert.") for n in trainable)
    assert len(params) == len(trainable)


def test_flow_matching_loss_falls_when_overfitting_synthetic_demos() -> None:
    torch.manual_seed(0)
    policy = tiny_policy()
    batch = policy.preprocess(fake_obs(4))
    batch["actions"] = torch.linspace(-0.8, 0.8, 4 * 8 * 7).reshape(4, 8, 7)
    batch["action_mask"] = torch.ones(4, 8, dtype=torch.bool)
    opt = torch.optim.AdamW(policy.sft_parameters(), lr=5e-3)
    losses = []
    for _ in range(60):
        loss, _ = policy.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < 0.35 * np.mean(losses[:10])
    # the sampled chunks approach the demonstrated ones
    policy.eval()
    with torch.no_grad():
        a = policy.sample(policy.encode_prefix(batch), noise=torch.zeros(4, 8, 7))
    assert (a - batch["actions"]).abs().mean() < 0.25


def test_loss_is_the_masked_mean_over_valid_actions() -> None:
    torch.manual_seed(0)
    policy = tiny_policy()
    batch = policy.preprocess(fake_obs(2))
    batch["actions"] = torch.rand(2, 8, 7) * 2 - 1
    batch["action_mask"] = torch.zeros(2, 8, dtype=torch.bool)
    batch["action_mask"][:, :3] = True
    torch.manual_seed(1)
    loss, _ = policy.loss(batch)
    # the same draws by hand: noise first, then t
    torch.manual_seed(1)
    a = batch["actions"]
    noise = torch.randn(2, policy.cfg.flow_samples, 8, 7)
    t = policy.sample_time((2, policy.cfg.flow_samples))
    tt = t[:, :, None, None]
    v, _ = policy.expert_velocity(policy.encode_prefix(batch), tt * noise + (1 - tt) * a[:, None], t)
    err = ((v - (noise - a[:, None])) ** 2).mean(-1)[:, :, :3]  # only the 3 valid steps
    torch.testing.assert_close(loss, err.mean(), atol=1e-6, rtol=1e-6)
    assert (t > policy.cfg.time_min).all() and (t < 1).all()


def test_bf16_prefix_is_float32_close_and_its_chain_log_probs_rescore_exactly() -> None:
    """``encode_prefix(bf16=True)``: the frozen transformer parts under bfloat16 autocast, a float32
    prefix close to the fp32 one; the expert scores chains on it in float32, so a chain sampled on
    the cached bf16 prefix re-scores to its stored log-prob (what PPO's first ratio relies on)."""
    from savla.models.noise import ExplorationNoise, NoiseConfig
    from savla.rl.chain import chain_log_prob, sample_chain

    policy = tiny_policy(fusion="on", spatial_checkpoint="unused-in-tests").eval()
    policy.freeze_for_rl()
    with torch.no_grad():
        torch.nn.init.normal_(policy.fusion.gate, std=1.0)  # open the fusion gate: spatial tokens reach the prefix
        batch = policy.preprocess(fake_obs(4))
        fp32 = policy.encode_prefix(batch)
        low = policy.encode_prefix(batch, bf16=True)
    assert low.tokens.dtype == low.pooled.dtype == torch.float32
    assert not torch.equal(low.tokens, fp32.tokens)  # autocast did run
    assert float((low.tokens - fp32.tokens).norm() / fp32.tokens.norm()) < 0.02
    torch.testing.assert_close(low.mask, fp32.mask)
    noise = ExplorationNoise(NoiseConfig(mode="scan"), policy.cfg.width, policy.cfg.action_dim)
    g = torch.Generator().manual_seed(0)
    for steps in ("all", "last"):
        s = sample_chain(policy, noise, low, batch=4, n_exec=5, train_step=1, stochastic_steps=steps, generator=g)
        ev = chain_log_prob(policy, noise, low, s.chain, s.stochastic, n_exec=5, train_step=1)
        torch.testing.assert_close(ev.terms, s.terms, rtol=1e-5, atol=1e-5)


def test_bf16_switch_leaves_an_outer_autocast_on() -> None:
    """SFT's bf16 step wraps the whole loss in autocast; encode_prefix must not switch it off inside."""
    policy = tiny_policy().eval()
    batch = policy.preprocess(fake_obs(3))
    with torch.no_grad():
        batch["vision_feats"] = policy.backbone_features(batch["images"])  # bf16=True keeps the backbone in fp32
        fp32 = policy.encode_prefix(batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            outer = policy.encode_prefix(batch)
        inner = policy.encode_prefix(batch, bf16=True)
    assert not torch.equal(outer.tokens, fp32.tokens)
    torch.testing.assert_close(outer.tokens, inner.tokens)


def test_frozen_encoders_in_passes_give_the_one_pass_values(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a CPU the frozen encoders take a large batch in passes of a few observations (for the
    cache); the features and spatial tokens are those of one pass over the whole batch."""
    import savla.models.policy as policy_module

    policy = tiny_policy(fusion="on", spatial_checkpoint="unused-in-tests", vision="efficientnet").eval()
    images = policy.preprocess(fake_obs(7))["images"]
    monkeypatch.setattr(policy_module, "PASS_PIXELS", 10**9)
    assert len(policy._passes(7)) == 1
    whole = (policy.backbone_features(images), *policy.spatial_tokens(images))
    monkeypatch.setattr(policy_module, "PASS_PIXELS", 3 * 2 * policy.cfg.image_size**2)  # 3 observations of 2 views
    assert [(r.start, r.stop) for r in policy._passes(7)] == [(0, 3), (3, 6), (6, 9)]
    passes = (policy.backbone_features(images), *policy.spatial_tokens(images))
    for a, b in zip(whole, passes, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_seeded_flow_draws_follow_the_generator_and_leave_the_global_rng() -> None:
    policy = tiny_policy()
    torch.manual_seed(5)
    state = torch.get_rng_state()
    a = policy.seeded_flow_draws(3, 8, 7, torch.Generator().manual_seed(2))
    assert torch.equal(torch.get_rng_state(), state)  # the global stream did not move
    b = policy.seeded_flow_draws(3, 8, 7, torch.Generator().manual_seed(2))
    c = policy.seeded_flow_draws(3, 8, 7, torch.Generator().manual_seed(3))
    assert torch.equal(a.noise, b.noise) and torch.equal(a.t, b.t) and not torch.equal(a.noise, c.noise)
    seed = int(torch.randint(2**62, (1,), generator=torch.Generator().manual_seed(2)))
    torch.manual_seed(seed)
    own = policy.flow_draws(3, 8, 7)  # the policy's own draw, only seeded
    assert torch.equal(a.noise, own.noise) and torch.equal(a.t, own.t)
