"""The environment model (Sec. 3.4, Eqs. 2-3, App. B: f_proj, f_transition, f_reward) and its learning (Sec. 3.5,
Alg. 1 lines 3-6, Eqs. 7-8: the mean squared errors of s'_{t+1} and r'_t on transitions of the randomized
teacher, p_human = 0.95): the forward pass and the losses by hand, the randomized teacher, fitting fixed
transitions and real ones, the frozen model of the policy phases, and the language environment model."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from conftest import smoke
import conftest
import env_r2r as E
import rpa

CPU = torch.device("cpu")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------------------------------------
# The environment model and its losses by hand (Eqs. 2-3, 7-8)


@pytest.mark.parametrize("residual", [False, True])
def test_environment_model_forward_and_losses_by_hand(residual):
    """s'_{t+1} = s_t + f_transition(z) (residual) or f_transition(z) through a sigmoid; r'_t = f_reward(z);
    the losses are the mean squared errors. With the last layers set to zero and the reward bias to 0.25:
    s' = s (residual) or 0.5, r' = 0.25. Planted bugs caught: the residual dropped or added twice; a sum
    instead of a mean; the state and reward targets swapped."""
    cfg = rpa.make_config("smoke", env_residual=residual)
    torch.manual_seed(0)
    em = rpa.EnvironmentModel(4, cfg, 30).eval()
    with torch.no_grad():
        em.transition.fc3.weight.zero_()
        em.transition.fc3.bias.zero_()
        em.reward.fc2.weight.zero_()
        em.reward.fc2.bias.fill_(0.25)
    s = np.array([[0.0, 0.2, 0.4, 1.0], [1.0, 1.0, 0.0, 0.5]], dtype=np.float32)
    a = np.array([E.FORWARD, E.STOP])
    s_pred, r_pred = em(torch.as_tensor(s), torch.as_tensor(a))
    torch.testing.assert_close(s_pred, torch.as_tensor(s) if residual else torch.full((2, 4), 0.5))
    torch.testing.assert_close(r_pred, torch.tensor([0.25, 0.25]))
    s1 = np.array([[0.5, 0.5, 0.5, 0.5], [0.0, 1.0, 0.0, 1.0]], dtype=np.float32)
    r = np.array([1.25, -0.75])  # float64, as transitions() gives distances
    l_t, l_r = rpa.envmodel_losses(em, None, (s, a, s1, r, np.arange(2)), CPU)
    want_t = ((s - s1) ** 2).mean() if residual else ((0.5 - s1) ** 2).mean()
    assert l_t.item() == pytest.approx(want_t, rel=1e-6)
    assert l_r.item() == pytest.approx(((1.25 - 0.25) ** 2 + (-0.75 - 0.25) ** 2) / 2, rel=1e-6)


# ----------------------------------------------------------------------------------------------------------
# The randomized teacher's transitions (Alg. 1 line 4: p_human)


def test_randomized_teacher_transitions(synth):
    """(s_t, a_t, s_{t+1}, r_t) of the running episodes, r_t = D(s_t) - D(s_{t+1}); p_human = 1 is the
    teacher, p_human = 0 uniform random actions. Planted bugs caught: ended episodes' steps kept; the
    reward's sign; s_{t+1} taken before the step; random actions that leave out one of the six; one coin
    for the whole batch instead of one per episode."""
    d, world, eps, vocab = synth
    cfg = smoke(d, p_human=1.0, max_steps=20)
    env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
    S, A, S1, R, Rows = rpa.teacher_transitions(cfg, env, env.reset(np.arange(9)), np.random.default_rng(0))
    ref = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
    obs, rows = ref.reset(np.arange(9)), []
    while not obs["ended"].all():
        nxt = ref.step(obs["teacher"])
        for b in np.flatnonzero(~obs["ended"]):
            rows.append((obs["feature"][b], obs["teacher"][b], nxt["feature"][b], obs["distance"][b] - nxt["distance"][b], b))
        obs = nxt
    assert len(A) == len(rows) and len(rows) > 9
    np.testing.assert_array_equal(S, np.stack([r[0] for r in rows]))  # step by step, in batch order
    np.testing.assert_array_equal(A, np.array([r[1] for r in rows]))
    np.testing.assert_array_equal(S1, np.stack([r[2] for r in rows]))
    np.testing.assert_allclose(R, np.array([r[3] for r in rows]))
    np.testing.assert_array_equal(Rows, np.array([r[4] for r in rows]))  # the episode of each transition
    assert R.sum() == pytest.approx(env.world.distance(env.episodes.start[:9], env.episodes.goal[:9]).sum())
    big = E.R2RBatch(world, eps["train"], 64, max_steps=cfg.max_steps)
    _, A0, _, _, _ = rpa.teacher_transitions(dataclasses.replace(cfg, p_human=0.0, max_steps=5), big, big.reset(),
                                  np.random.default_rng(1))
    assert set(A0.tolist()) == set(range(E.N_ACTIONS))  # uniform over the six (A0 holds ~150 actions)
    # p_human = 0.5: a coin per episode, not one per step (then a whole step follows the teacher, or none of it)
    obs = big.reset()
    first = obs["teacher"].copy()
    _, A5, _, _, _ = rpa.teacher_transitions(dataclasses.replace(cfg, p_human=0.5, max_steps=3), big, obs, np.random.default_rng(2))
    assert 0.35 < (A5[:64] == first).mean() < 0.9  # about 0.5 + 0.5 / 6 of the 64 first actions


# ----------------------------------------------------------------------------------------------------------
# Frozen in the policy phases


def test_frozen_environment_model_stays_in_eval_mode_and_deterministic():
    """LookAhead.train() keeps the environment model in eval mode: the look-ahead gives the same tau twice in
    training. Planted bug caught: LookAhead.train not overridden."""
    torch.manual_seed(0)
    cfg = rpa.make_config("smoke")
    model = rpa.Agent(30, 128, cfg, rpa=True).train()
    assert model.training and model.policy.training and model.predictor.training and model.lookahead.training
    assert not model.lookahead.env_model.training
    text = tuple(x.detach() for x in model.encoder(torch.randint(3, 30, (2, 5)), torch.tensor([5, 3])))
    args = (model.policy, *text, torch.rand(2, 128), torch.randn(2, cfg.hidden), torch.randn(2, cfg.hidden))
    torch.testing.assert_close(model.lookahead(*args), model.lookahead(*args), rtol=0, atol=0)
    model.lookahead.env_model.train()  # what dropout would do: the two differ
    assert not torch.equal(model.lookahead(*args), model.lookahead(*args))
    model.eval()
    assert not model.lookahead.env_model.training and not model.training


# ----------------------------------------------------------------------------------------------------------
# Environment model learning (Alg. 1 lines 3-6)


def test_environment_model_fits_fixed_transitions():
    """A few hundred steps on fixed synthetic transitions drive the transition loss well below its start."""
    torch.manual_seed(0)
    cfg = rpa.make_config("smoke", env_lr=1e-3, env_dropout=0.0)
    F, N = 128, 256
    g = np.random.default_rng(0)
    s = g.random((N, F)).astype(np.float32)
    a = g.integers(0, 6, N)
    s1 = np.clip(np.roll(s, 1, axis=1) * 0.5 + 0.2 * (a[:, None] / 5), 0, 1).astype(np.float32)  # a learnable rule
    r = (a == 4).astype(np.float32) - 0.5
    model = rpa.EnvironmentModel(F, cfg, 30)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.env_lr)
    first = None
    for _ in range(300):
        l_t, l_r = rpa.envmodel_losses(model, None, (s, a, s1, r, np.arange(N)), torch.device("cpu"))
        first = first or l_t.item()
        opt.zero_grad()
        (l_t + cfg.reward_loss_weight * l_r).backward()
        opt.step()
    assert l_t.item() < 0.2 * first


@conftest.needs_data
def test_environment_model_losses_go_down(smoke_real, tmp_path):
    cfg, world, eps, vocab = smoke_real
    cfg = dataclasses.replace(cfg, env_iters=30, env_lr=1e-3, val_every=30, ckpt_every=30)
    rpa.train_envmodel(cfg, world, eps["val_seen"], {"val_unseen": eps["val_unseen"]}, vocab, str(tmp_path / "em"),
                       quiet=True)
    rows = [rpa.json.loads(x) for x in open(tmp_path / "em" / "log.jsonl")]
    assert len(rows) == 30 and "val" in rows[-1]
    assert np.mean([r["l_transition"] for r in rows[-5:]]) < 0.5 * np.mean([r["l_transition"] for r in rows[:5]])
    assert all(math.isfinite(r["l_reward"]) for r in rows)


# ----------------------------------------------------------------------------------------------------------
# The language environment model (Sec. 3.5), and the appendix's, which reads no instruction


def test_language_environment_model_reads_the_instruction_and_the_appendix_one_does_not():
    """env_language (Sec. 3.5): the same (s, a) with two instructions gives two rewards, and the look-ahead of
    an RPA agent built with it changes tau' with the instruction; the appendix's language-free model gives
    the same reward for both and has no encoder. Planted bugs caught: g left out of f_proj's input (the
    rewards equal); the goal not passed from act to the look-ahead (tau' equal)."""
    V, F, B, L = 50, 16, 2, 6
    s, a = torch.rand(1, F).expand(B, F), torch.tensor([E.FORWARD, E.FORWARD])
    instr = torch.tensor([[5, 6, 7, 8, 9, 10], [11, 12, 13, 3, 4, 4]])  # two instructions, one (s, a)
    lengths = torch.tensor([6, 4])
    torch.manual_seed(0)
    for language in (True, False):
        cfg = rpa.make_config("smoke", env_language=language)
        agent = rpa.Agent(V, F, cfg, rpa=True).eval()
        em = agent.lookahead.env_model
        assert hasattr(em, "encoder") == language
        with torch.no_grad():
            g = em.goal(instr, lengths) if language else None
            r = em(s, a, g)[1]
            words, mask = agent.encoder(instr[:1].expand(B, L), lengths[:1].expand(B))  # the policy reads one
            h = torch.zeros(B, cfg.hidden)
            tau = agent.lookahead(agent.policy, words, mask, s, h, h, g)
            if language:
                assert g.shape == (B, cfg.hidden)
                assert abs(r[0] - r[1]) > 1e-3
                assert not torch.allclose(tau[0], tau[1])
                logits = agent.act(words, mask, s, torch.full((B,), rpa.START), h, h, g)[0]
                assert not torch.allclose(logits[0], logits[1])
            else:
                torch.testing.assert_close(r[0], r[1])  # equal up to the rounding of a row's place in a batch
                torch.testing.assert_close(tau[0], tau[1])
