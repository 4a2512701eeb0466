"""The tiny pi0.5 behind savla's interface: LeRobot's own computations, SFT, chain, PPO, checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from pi05_required import require_pi05

require_pi05()

from conftest import VIEWS, fake_obs, make_policy  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

from savla.errors import SavlaError  # noqa: E402
from savla.models.noise import ExplorationNoise, NoiseConfig  # noqa: E402
from savla.models.checkpoint import load_policy, save_policy  # noqa: E402
from savla.models.pi05 import Pi05Config, Pi05FlowPolicy  # noqa: E402
from savla.models.value import ValueHead, ValueHeadConfig  # noqa: E402
from savla.rl.buffer import RolloutBuffer  # noqa: E402
from savla.rl.chain import chain_log_prob, sample_chain  # noqa: E402
from savla.rl.ppo import PPO, PPOConfig  # noqa: E402


def _lerobot_inputs(policy: Pi05FlowPolicy, batch: dict):
    images = policy.siglip_images(batch["images"])
    masks = [torch.ones(len(batch["instruction"]), dtype=torch.bool) for _ in images]
    tokens, lmask = policy.prompt_tokens(batch["instruction"], batch["proprio"])
    return images, masks, tokens, lmask


# ------------------------------------------------------------------ same computations as LeRobot's
def test_prefix_is_lerobots_embed_prefix(policy) -> None:
    batch = policy.preprocess(fake_obs(2))
    embs, mask = policy.prefix_embeddings(batch)
    ref_embs, ref_mask, ref_att = policy.lerobot.model.embed_prefix(*_lerobot_inputs(policy, batch))
    assert torch.equal(embs, ref_embs) and torch.equal(mask, ref_mask)
    assert not ref_att.any()  # pi0.5's prefix is one bidirectional block, as _vlm assumes
    n_img = len(VIEWS) * (32 // 8) ** 2
    assert embs.shape == (2, n_img + policy.cfg.max_lang_tokens, policy.width)
    assert mask[:, :n_img].all() and not mask[:, n_img:].all()  # the prompt is padded to max_lang_tokens


def test_prompt_carries_instruction_and_discretised_state(policy) -> None:
    batch = policy.preprocess(fake_obs(1))
    tokens, mask = policy.prompt_tokens(batch["instruction"], batch["proprio"])
    text = policy.tokenizer.decode(tokens[0][mask[0]], skip_special_tokens=True)
    assert text.startswith("Task: put the red cube on the plate, State: ")
    state = [int(s) for s in text.split("State: ")[1].split(";")[0].split()]
    assert len(state) == 7 and all(0 <= s <= 255 for s in state)


def test_sample_is_lerobots_sample_actions_when_nothing_is_padded() -> None:
    pol = make_policy(max_action_dim=7)  # no padded action dims: the two samplers see the same inputs
    batch = pol.preprocess(fake_obs(2))
    noise = torch.randn(2, pol.cfg.horizon, 7, generator=torch.Generator().manual_seed(3))
    ours = pol.sample(pol.encode_prefix(batch), noise=noise)
    ref = pol.lerobot.model.sample_actions(*_lerobot_inputs(pol, batch), noise=noise.clone(), num_steps=pol.cfg.num_steps)
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)


def test_act_shapes_and_range(policy) -> None:
    a = policy.act(fake_obs(3))
    assert a.shape == (3, policy.cfg.horizon, 7) and a.min() >= -1 and a.max() <= 1
    one = {k: (v if k == "instruction" else v[0]) for k, v in fake_obs(1).items()}
    one["instruction"] = one["instruction"][0]
    assert policy.act(one).shape == (1, policy.cfg.horizon, 7)


# ------------------------------------------------------------------ SFT
def test_one_sft_step_trains_vlm_and_expert_not_the_vision_tower() -> None:
    pol = make_policy()
    batch = pol.preprocess(fake_obs(4))
    batch["actions"] = torch.rand(4, pol.cfg.horizon, 7) * 2 - 1
    pwe = pol.lerobot.model.paligemma_with_expert
    before = {n: p.detach().clone() for n, p in pol.named_parameters()}
    opt = torch.optim.Adam(pol.sft_parameters(), lr=1e-3)

    def loss_at_seed() -> torch.Tensor:
        torch.manual_seed(11)  # the same noise and flow times for the before/after comparison
        return pol.loss(batch)[0]

    loss0 = loss_at_seed()
    for _ in range(5):
        opt.zero_grad()
        loss_at_seed().backward()
        opt.step()
    assert torch.isfinite(loss0) and loss_at_seed() < loss0
    moved = {n for n, p in pol.named_parameters() if not torch.equal(p, before[n])}
    assert any(".gemma_expert." in n for n in moved) and any(".language_model." in n for n in moved)
    assert not any(".vision_tower." in n for n in moved)  # frozen unless train_vision
    assert all(not p.requires_grad for p in pwe.paligemma.model.vision_tower.parameters())


# ------------------------------------------------------------------ chain + PPO
@pytest.mark.parametrize("steps", ["all", "one"])
def test_chain_log_probs_rescore_to_the_sampled_values(policy, steps: str) -> None:
    noise = ExplorationNoise(NoiseConfig(mode="scan"), policy.feature_width, 7)
    with torch.no_grad():
        prefix = policy.encode_prefix(policy.preprocess(fake_obs(3)))
    s = sample_chain(policy, noise, prefix, batch=3, n_exec=policy.cfg.n_exec, train_step=0, stochastic_steps=steps,
                     generator=torch.Generator().manual_seed(0))
    assert s.chain.shape == (3, policy.cfg.num_steps + 1, policy.cfg.horizon, 7)
    ev = chain_log_prob(policy, noise, prefix.detach(), s.chain, s.stochastic, n_exec=policy.cfg.n_exec, train_step=0)
    torch.testing.assert_close(ev.log_prob, s.log_prob, atol=1e-4, rtol=1e-5)  # rebuilt KV cache, batched steps
    ev.log_prob.sum().backward()
    assert noise.head is not None and noise.head.net[0].weight.grad is not None


def test_one_ppo_update_moves_only_expert_noise_and_value() -> None:
    pol = make_policy()
    pol.freeze_for_rl()
    noise = ExplorationNoise(NoiseConfig(mode="flow_noise"), pol.feature_width, 7)
    value = ValueHead(pol.pooled_width, ValueHeadConfig(hidden=16, layers=1))
    gen = torch.Generator().manual_seed(0)
    buf = RolloutBuffer(num_envs=2)
    for t in range(2):
        with torch.no_grad():
            prefix = pol.encode_prefix(pol.preprocess(fake_obs(2, seed=t)))
            s = sample_chain(pol, noise, prefix, batch=2, n_exec=pol.cfg.n_exec, train_step=0, stochastic_steps="all", generator=gen)
            v = value(prefix.pooled)
        buf.add(prefix, s.chain, s.stochastic, s.terms, v, torch.tensor([1.0, -1.0]), torch.zeros(2, dtype=torch.bool),
                torch.full((2,), t == 1), torch.zeros(2))
    data = buf.finish(0.99, 0.95)
    before = {n: p.detach().clone() for n, p in pol.named_parameters()}
    ppo = PPO(pol, noise, value, PPOConfig(update_epochs=1, num_minibatches=2, lr_policy=1e-3), n_exec=pol.cfg.n_exec)
    stats = ppo.update(data, train_step=0, generator=torch.Generator().manual_seed(1))
    assert stats["train/minibatches"] == 2 and all(torch.isfinite(torch.tensor(v)) for v in stats.values() if v == v)
    moved = {n for n, p in pol.named_parameters() if not torch.equal(p, before[n])}
    assert moved and all(".gemma_expert." in n or n.split(".")[2] in ("action_in_proj", "action_out_proj", "time_mlp_in",
                                                                   "time_mlp_out") for n in moved)


# ------------------------------------------------------------------ checkpoints and weights
def test_save_load_round_trip_is_exact(tmp_path: Path) -> None:
    pol = make_policy(seed=5).eval()
    save_policy(pol, tmp_path / "ckpt")
    back = load_policy(tmp_path / "ckpt")
    ours, theirs = pol.state_dict(), back.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    noise = torch.randn(2, pol.cfg.horizon, 7, generator=torch.Generator().manual_seed(0))
    obs = fake_obs(2)
    torch.testing.assert_close(torch.as_tensor(back.act(obs, noise=noise)), torch.as_tensor(pol.act(obs, noise=noise)), atol=0, rtol=0)


def test_checkpoint_of_another_configuration_fails_in_one_line(tmp_path: Path) -> None:
    save_policy(make_policy(), tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["pi05"]["tiny"]["width"] = 48
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(SavlaError, match="another pi0.5 configuration"):
        load_policy(tmp_path / "ckpt")


def test_lerobot_weights_load_strictly_from_a_local_folder(tmp_path: Path) -> None:
    source = make_policy(seed=1)
    source.lerobot.save_pretrained(tmp_path / "pi05")  # LeRobot's own checkpoint layout
    loaded = make_policy(seed=2, weights=str(tmp_path / "pi05"))
    a, b = source.lerobot.state_dict(), loaded.lerobot.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    fresh = make_policy(seed=2)
    assert not all(torch.equal(a[k], fresh.lerobot.state_dict()[k]) for k in a)  # the load did something

    state = load_file(str(tmp_path / "pi05" / "model.safetensors"))
    state.pop(next(k for k in state if "action_out_proj" in k))
    save_file(state, str(tmp_path / "pi05" / "model.safetensors"))
    with pytest.raises(SavlaError, match="missing"):
        make_policy(weights=str(tmp_path / "pi05"))
    with pytest.raises(SavlaError, match="not found"):
        make_policy(weights=str(tmp_path / "nowhere"))


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="n_exec"):
        Pi05Config(horizon=4, n_exec=5)
    with pytest.raises(ValueError, match="tokenizer"):
        Pi05Config(variant="pi05")
    with pytest.raises(ValueError, match="spatial_checkpoint"):
        Pi05Config(fusion="on")
