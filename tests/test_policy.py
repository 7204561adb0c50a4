"""The model-free path (Sec. 3.2, 3.4, App. B): the language encoder w_i = tanh(W LSTM(embed(x))_i), the
attention e_{t,i} = h_{t-1}^T w_i, c_t = sum_i alpha_{t,i} w_i (Eqs. 4-5), the recurrent policy
h_t = LSTM(h_{t-1}, [c_t, s_t, a_{t-1}]) (Eq. 6) and its head on [h_t; c_t]: the appendix's sizes, the shapes,
dropout on [h_t; c_t], and the speed forms (the length-sorted encoder, the written-out attention) against their
plain forms. Each test names, in its docstring, the planted bugs it was seen to catch."""
import copy

import numpy as np
import pytest
import torch

from conftest import agent, smoke
import env_r2r as E
import rpa

CPU = torch.device("cpu")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def n_params(module):
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------------------------
# Sizes and shapes (App. B)


def test_paper_sizes_match_the_appendix():
    """Parameter counts of every module on the paper preset, from the appendix's layer sizes."""
    cfg, V, F = rpa.make_config("paper"), 1000, 128
    agent = rpa.Agent(V, F, cfg, rpa=True)
    lstm = lambda i, h: 4 * h * (i + h) + 8 * h  # noqa: E731  (two bias vectors, as torch)
    lin = lambda i, o: i * o + o  # noqa: E731
    assert n_params(agent.encoder) == V * 256 + lstm(256, 512) + lin(512, 512)
    assert n_params(agent.policy) == 7 * 32 + lstm(512 + F + 32, 512) + lin(1024, 512) + lin(512, 6)
    assert n_params(agent.lookahead.env_model) == 6 * 256 + lin(F + 256, 512) + lin(512, 256) + lin(256, 512) + lin(512, F) \
        + lin(512, 256) + lin(256, 1)
    assert n_params(agent.lookahead.traj_encoder) == lstm(F + 1, 256)
    assert n_params(agent.predictor) == lin(256 * 5 + 1024, 512) + lin(512, 256) + lin(256, 6)
    assert cfg.batch_size == 100 and cfg.max_steps == 20 and cfg.lr == 1e-4 and cfg.iters == 40000
    assert (cfg.env_lr, cfg.p_human, cfg.reward_loss_weight, cfg.J, cfg.depth) == (1e-5, 0.95, 0.001, 5, 2)


def test_module_shapes():
    cfg, V, F, B, L = rpa.make_config("smoke"), 50, 128, 3, 7
    agent = rpa.Agent(V, F, cfg, rpa=True).eval()
    text = agent.encoder(torch.randint(3, V, (B, L)), torch.tensor([7, 4, 1]))
    assert text[0].shape == (B, L, cfg.hidden) and text[1].shape == (B, L)
    h = torch.zeros(B, 1, cfg.hidden)
    feat, h1, m1 = agent.policy.step(*text, torch.rand(B, 1, F), torch.full((B, 1), rpa.START), h, h)
    assert feat.shape == (B, 1, 2 * cfg.hidden) and h1.shape == (B, 1, cfg.hidden)
    s1, r = agent.lookahead.env_model(torch.rand(B, F), torch.tensor([0, 3, 5]))
    assert s1.shape == (B, F) and r.shape == (B,)
    assert ((s1 > 0) & (s1 < 1)).all()  # the sigmoid keeps predicted states in (0, 1), like the features
    tau = agent.lookahead(agent.policy, *text, torch.rand(B, F), h1[:, 0], m1[:, 0])
    assert tau.shape == (B, cfg.J * cfg.traj_hidden)


# ----------------------------------------------------------------------------------------------------------
# Dropout on the policy's feature [h_t; c_t]


@pytest.mark.parametrize("kind", ["model_free", "rpa"])
def test_the_policy_feature_drops_out_in_training_only(kind, synth):
    """Dropout on [h_t; c_t] (cfg.dropout) before the head or the action predictor, on in train(), off in
    eval(); the word embedding's dropout is switched off here so that only this one can vary the logits.
    Planted bug caught: model.drop left out of the RPA path of rpa.rollout."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=2)
    model = agent(vocab, cfg, kind == "rpa")
    if kind == "rpa":
        with torch.no_grad():
            torch.nn.init.normal_(model.predictor.fc3.weight, std=0.5)
    model.encoder.drop.p = 0.0
    env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
    logits = {}
    for mode in ("train", "eval"):
        getattr(model, mode)()
        with torch.no_grad():
            logits[mode] = [rpa.rollout(model, env, env.reset(np.arange(9)), "teacher", CPU)["logits"] for _ in "ab"]
    assert not torch.equal(*logits["train"]) and torch.equal(*logits["eval"])


# ----------------------------------------------------------------------------------------------------------
# The speed-only forms against their plain forms: the length-sorted encoder (LanguageEncoder.fast) and
# the written-out attention (FastAttend, RecurrentPolicy.fast)


def test_length_sorted_encoder_equals_one_lstm_over_the_padded_batch():
    """The encoder's speed-only form against its plain form (LanguageEncoder.fast off: one LSTM over the
    padded batch): the same word features and weight gradients, to float rounding. Planted bugs caught: a
    quarter cut one word short; the rows of a quarter put back in the wrong order."""
    torch.manual_seed(0)
    enc = rpa.LanguageEncoder(40, rpa.make_config("smoke")).eval()
    lengths = torch.tensor([7, 3, 9, 1, 9, 4, 6, 2, 8])
    instr = torch.randint(3, 40, (9, 9)) * (torch.arange(9)[None] < lengths[:, None])  # PAD (0) after the words
    weight = torch.randn(9, 9, enc.proj.out_features)
    outs = []
    for fast in (True, False):
        enc.fast = fast
        outs.append(enc(instr, lengths))
    (w_fast, m_fast), (w_plain, mask) = outs
    assert torch.equal(m_fast, mask)
    torch.testing.assert_close(w_fast[mask], w_plain[mask], rtol=1e-6, atol=1e-6)
    grads = [torch.autograd.grad((w * weight)[mask].sum(), list(enc.parameters())) for w in (w_fast, w_plain)]
    for g_fast, g_plain in zip(*grads):
        torch.testing.assert_close(g_fast, g_plain, rtol=1e-5, atol=1e-6)


def test_length_sorted_encoder_keeps_every_greedy_action(synth):
    """Greedy rollouts of an RPA agent take the same actions with the length-sorted encoder and the plain one."""
    d, world, eps, vocab = synth
    torch.manual_seed(1)
    model = rpa.Agent(len(vocab), world.feature_dim, smoke(d), rpa=True).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():  # spread out, so that the greedy actions vary
            if name.endswith("weight") and not name.startswith("lookahead.env_model"):
                p.mul_(4.0)
    ep = copy.deepcopy(eps["train"])
    n = len(ep)
    ep.instr_len = np.minimum(ep.instr_len, np.arange(n) % 7 * 3 + 1)  # instructions of 1 to 19 words
    ep.instr = ep.instr * (np.arange(ep.instr.shape[1])[None] < ep.instr_len[:, None])
    env = E.R2RBatch(world, ep, n)
    rolls = []
    with torch.no_grad():
        for fast in (True, False):
            model.encoder.fast = fast
            rolls.append(rpa.rollout(model, env, env.reset(np.arange(n)), "greedy", CPU))
    assert torch.equal(rolls[0]["actions"], rolls[1]["actions"]) and len(set(rolls[0]["actions"].flatten().tolist())) > 2
    torch.testing.assert_close(rolls[0]["logits"], rolls[1]["logits"], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("K", [1, 3])
def test_written_out_attention_equals_autograd_s(K):
    """The attention's speed-only form (FastAttend, RecurrentPolicy.fast) against attend under autograd, with K
    rows per episode and masked words: the same c_t bit for bit, the same gradients of h and of the word
    features to float rounding, and none on a masked word. Planted bugs caught: the softmax's backward without
    its sum term; the word features' gradient without its d_e h part; d_alpha taken from h instead of dc."""
    torch.manual_seed(0)
    lengths = torch.tensor([5, 1, 7, 3])
    mask = torch.arange(7)[None] < lengths[:, None]  # (B, L)
    weight = torch.randn(4, K, 6)  # the gradient of c_t
    outs = []
    for f in (rpa.FastAttend.apply, rpa.attend):
        torch.manual_seed(1)
        h, words = torch.randn(4, K, 6, requires_grad=True), torch.randn(4, 7, 6, requires_grad=True)
        c = f(h, words, mask)
        outs.append((c,) + torch.autograd.grad((c * weight).sum(), (h, words)))
    (c_fast, dh_fast, dw_fast), (c_plain, dh_plain, dw_plain) = outs
    assert torch.equal(c_fast, c_plain)
    torch.testing.assert_close(dh_fast, dh_plain, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(dw_fast, dw_plain, rtol=1e-5, atol=1e-6)
    assert not dw_fast[~mask].any() and dw_fast[mask].abs().min() > 0


def test_written_out_attention_trains_and_acts_as_the_plain_one(synth):
    """Three rl iterations of the same agent from the same seed and batches, the attention's speed-only form on
    and off: the weights stay equal to float rounding, and greedy rollouts of the two take the same actions.
    Planted bug caught: FastAttend's word gradient left out (returned as None)."""
    d, world, eps, vocab = synth
    cfg = smoke(d)
    torch.manual_seed(0)
    start = rpa.Agent(len(vocab), world.feature_dim, cfg)
    trained = []
    for fast in (True, False):
        model = copy.deepcopy(start).train()
        model.policy.fast = fast
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        env = E.R2RBatch(world, eps["train"], cfg.batch_size, seed=0, max_steps=cfg.max_steps)
        torch.manual_seed(1)
        for it in range(3):
            loss, _ = rpa.losses(cfg, rpa.rollout(model, env, env.reset(), "sample", CPU), it, rl=True)
            opt.zero_grad()
            loss.backward()
            opt.step()
        trained.append(model.eval())
    weights = [m.state_dict() for m in trained]
    for k, v in weights[0].items():
        assert not torch.equal(v, start.state_dict()[k]), k  # every tensor learned
        torch.testing.assert_close(v, weights[1][k], rtol=1e-4, atol=1e-6)
    n = len(eps["train"])
    env = E.R2RBatch(world, eps["train"], n)
    with torch.no_grad():
        rolls = [rpa.rollout(m, env, env.reset(np.arange(n)), "greedy", CPU) for m in trained]
    assert torch.equal(rolls[0]["actions"], rolls[1]["actions"]) and len(set(rolls[0]["actions"].flatten().tolist())) > 2
    torch.testing.assert_close(rolls[0]["logits"], rolls[1]["logits"], rtol=1e-4, atol=1e-5)
