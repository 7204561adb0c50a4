"""The learning code of RPA checked by hand: the mixed loss, the returns, w_SL, the rollout, the look-ahead,
the environment model and its losses, an RPA training step, the geometric features; then the claims of the
README that need the data or train.sh (shortest paths on all 90 scans, the cpu preset's weight decay, a
killed train.sh stage that resumes, ABLATION=1).

Each test names, in its docstring, the planted bug it was seen to catch. The hand values are written out as the arithmetic they come from.
"""
import copy
import dataclasses
import json
import math
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
import torch

import conftest
import env_r2r as E
from support import r2r_tools
import infer_numpy as N
import rpa
from support import runs as R

ROOT = conftest.ROOT
CPU = torch.device("cpu")
G = 0.95  # gamma of every preset
L4, L2, L1 = math.log(0.4), math.log(0.2), math.log(0.1)  # log-probabilities of the tiny batch


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def smoke(d, **kw):
    return rpa.make_config("smoke", data_dir=d, **kw)


# ----------------------------------------------------------------------------------------------------------
# Returns, the mixed loss and w_SL, on a tiny batch of three episodes computed by hand
#
# T = 4 steps, B = 3 episodes. Episode 0 runs 4 actions and succeeds (1 m from the goal at the end);
# episode 1 stops at once, 2.5 m from the goal (a success after one action: it ends early);
# episode 2 runs 3 actions and fails (6 m). Distances before each action and after the last:
#   ep 0: 8, 6, 5, 2, 1      r = 2, 1, 3, 1 (+ 1 success bonus on its 4th action)
#   ep 1: 2.5 (stays)        r = 0 (+ 1 on its 1st and only action)
#   ep 2: 7, 7.5, 6.5, 6, 6  r = -0.5, 1, 0.5
# Every running step has the probabilities (0.4, 0.2, 0.1, 0.1, 0.1, 0.1) over the six actions; the
# rows of an ended episode hold other logits, which the masks must drop.


def tiny_batch():
    p = torch.tensor([0.4, 0.2, 0.1, 0.1, 0.1, 0.1])
    logits = p.log().repeat(4, 3, 1)  # (T, B, A); log_softmax(log p) = log p
    active = torch.tensor([[1, 1, 1], [1, 0, 1], [1, 0, 1], [1, 0, 0]], dtype=torch.float32)
    logits[active == 0] = torch.tensor([3.0, -2.0, 0.5, 1.0, -1.0, 4.0])  # after the end: not the policy's
    S = E.STOP
    actions = torch.tensor([[0, S, 1], [0, S, 1], [0, S, 1], [0, S, S]])  # ep 0 takes left, ep 2 right
    teacher = torch.tensor([[0, E.FORWARD, 2], [0, S, 2], [0, S, 2], [0, S, S]])
    dist = torch.tensor([[8.0, 2.5, 7.0], [6.0, 2.5, 7.5], [5.0, 2.5, 6.5], [2.0, 2.5, 6.0], [1.0, 2.5, 6.0]])
    return {"logits": logits.requires_grad_(), "actions": actions, "teacher": teacher, "active": active, "dist": dist}


# discounted_success returns R_t = r_t + gamma r_{t+1} + ..., success bonus 1 on the final action
R_DS = [[2 + G * (1 + G * (3 + G * 2)), 1.0, -0.5 + G * (1 + G * 0.5)],
        [1 + G * (3 + G * 2), 0.0, 1 + G * 0.5],
        [3 + G * 2, 0.0, 0.5],
        [2.0, 0.0, 0.0]]


def test_the_four_returns_of_an_episode_that_ends_early():
    """Planted bugs caught: the success bonus on the last step of the batch instead of each episode's last
    action; the global reward from the wrong end of the path; success at exactly 3 m; the mask divided by
    instead of multiplied (mutants)."""
    roll = tiny_batch()
    cfg = rpa.make_config("smoke")
    got = lambda reward: rpa.returns(dataclasses.replace(cfg, reward=reward), roll["dist"], roll["active"])  # noqa: E731
    torch.testing.assert_close(got("discounted_success"), torch.tensor(R_DS))
    R_D = [[2 + G * (1 + G * (3 + G * 1)), 0.0, -0.5 + G * (1 + G * 0.5)],
           [1 + G * (3 + G * 1), 0.0, 1 + G * 0.5],
           [3 + G * 1, 0.0, 0.5],
           [1.0, 0.0, 0.0]]
    torch.testing.assert_close(got("discounted"), torch.tensor(R_D))
    torch.testing.assert_close(got("global"), torch.tensor([[7.0, 0.0, 1.0]] * 3 + [[7.0, 0.0, 0.0]]))
    torch.testing.assert_close(got("success"), torch.tensor([[1.0, 1.0, 0.0]] + [[1.0, 0.0, 0.0]] * 3))
    roll["dist"][-1, 0] = 3.0  # exactly 3 m is no success (strict, as NE < 3 m)
    assert got("success")[:, 0].tolist() == [0.0] * 4
    assert got("discounted_success")[3, 0].item() == pytest.approx(-1.0)  # r_3 = 2 - 3, no bonus
    bonus = dataclasses.replace(cfg, reward="discounted_success", success_reward=2.5)
    assert rpa.returns(bonus, roll["dist"], roll["active"])[0, 1].item() == pytest.approx(2.5)


def test_reinforce_with_its_baseline_and_the_w_sl_mix_by_hand():
    """l = w xe + (1 - w) pg with xe = -sum_t mean_b log pi(a*), pg = -sum_t mean_b log pi(a_t) (R_t - b_t),
    the means over the episodes running at step t, b_t the mean return of those episodes.

    Planted bugs caught: the REINFORCE sign flipped; the baseline left out or taken over all B episodes;
    a mean over B (or over all steps) instead of over the running episodes; w_SL and 1 - w_SL swapped;
    the teacher's and the taken actions swapped; the active mask dropped."""
    roll, cfg = tiny_batch(), rpa.make_config("smoke")  # w_SL at iteration 1: 0.1 + 0.9 exp(-1 / 2)
    w = 0.1 + 0.9 * math.exp(-1 / cfg.w_sl_T)
    xe = -((L4 + L1 + L1) / 3 + (L4 + L1) / 2 + (L4 + L1) / 2 + L4 / 1)
    b = [(R_DS[0][0] + R_DS[0][1] + R_DS[0][2]) / 3, (R_DS[1][0] + R_DS[1][2]) / 2, (R_DS[2][0] + R_DS[2][2]) / 2,
         R_DS[3][0]]
    pg = -((L4 * (R_DS[0][0] - b[0]) + L1 * (R_DS[0][1] - b[0]) + L2 * (R_DS[0][2] - b[0])) / 3
           + (L4 * (R_DS[1][0] - b[1]) + L2 * (R_DS[1][2] - b[1])) / 2
           + (L4 * (R_DS[2][0] - b[2]) + L2 * (R_DS[2][2] - b[2])) / 2
           + L4 * (R_DS[3][0] - b[3]) / 1)
    assert pg < 0  # the positive advantages sit on the likelier actions here: a flipped sign shows
    loss, terms = rpa.losses(cfg, roll, 1, rl=True)
    assert terms["xe"] == pytest.approx(xe, rel=1e-6) and terms["rl"] == pytest.approx(pg, rel=1e-5)
    assert terms["w_sl"] == pytest.approx(w, rel=1e-12)
    assert loss.item() == pytest.approx(w * xe + (1 - w) * pg, rel=1e-5)
    assert terms["reward"] == pytest.approx(sum(R_DS[0]) / 3, rel=1e-6)  # the mean first return

    # the gradient: d l / d logit_k = -w (1[k = a*] - p_k) / n_t - (1 - w) (R_t - b_t) (1[k = a_t] - p_k) / n_t
    loss.backward()
    p = torch.tensor([0.4, 0.2, 0.1, 0.1, 0.1, 0.1])
    want = torch.zeros(4, 3, 6)
    for t in range(4):
        n_t = roll["active"][t].sum()
        for i in range(3):
            if roll["active"][t, i]:
                adv = R_DS[t][i] - b[t]
                want[t, i] = (-w * (torch.eye(6)[roll["teacher"][t, i]] - p)
                              - (1 - w) * adv * (torch.eye(6)[roll["actions"][t, i]] - p)) / n_t
    torch.testing.assert_close(roll["logits"].grad, want, rtol=1e-5, atol=1e-6)

    one = {k: v[:, :1] if k != "dist" else v[:, :1] for k, v in tiny_batch().items()}  # episode 0 alone
    assert rpa.losses(cfg, one, 1, rl=True)[1]["reward"] == pytest.approx(R_DS[0][0], rel=1e-6)
    xe_only, terms = rpa.losses(cfg, tiny_batch(), 1, rl=False)  # the xe phase: the supervised term alone
    assert xe_only.item() == pytest.approx(xe, rel=1e-6) and set(terms) == {"xe"}
    assert rpa.losses(cfg, tiny_batch(), 0, rl=True)[0].item() == pytest.approx(xe, rel=1e-6)  # w_SL(0) = 1


def test_w_sl_values_by_hand():
    """w_SL = max(floor, 0.1 + 0.9 exp(-iteration / T)). Planted bugs caught: exp(+i / T), i * T, other constants."""
    cfg = rpa.make_config("paper", w_sl_T=100.0)
    assert rpa.w_sl(cfg, 0) == 1.0
    assert rpa.w_sl(cfg, 50) == pytest.approx(0.1 + 0.9 * math.exp(-0.5), rel=1e-12)
    assert rpa.w_sl(cfg, 100) == pytest.approx(0.1 + 0.9 / math.e, rel=1e-12)
    assert rpa.w_sl(cfg, 250) == pytest.approx(0.1 + 0.9 * math.exp(-2.5), rel=1e-12)  # 0.1739: above the floor
    assert rpa.w_sl(cfg, 300) == 0.15  # 0.1448 would be under the floor of 0.15
    assert rpa.w_sl(dataclasses.replace(cfg, w_sl_floor=0.0), 300) == pytest.approx(0.1 + 0.9 * math.exp(-3))


def test_discount_by_hand():
    """Planted bugs caught: gamma applied forward in time; a rollout of one step (every episode stops at
    once) not handled."""
    R = rpa.discount(torch.tensor([[1.0, 2.0], [0.0, -1.0], [4.0, 0.5]]), 0.5)
    torch.testing.assert_close(R, torch.tensor([[1 + 0.5 * 0 + 0.25 * 4, 2 - 0.5 + 0.25 * 0.5], [2.0, -0.75],
                                                [4.0, 0.5]]))
    torch.testing.assert_close(rpa.discount(torch.tensor([[2.0, -3.0]]), 0.5), torch.tensor([[2.0, -3.0]]))


# ----------------------------------------------------------------------------------------------------------
# The rollout: forward masked where it is not available, stop handling, a_prev, the modes, dropout


def recorded(env, idx):
    """env.reset(idx), and the list that collects every observation the rollout then sees."""
    seen = [env.reset(idx)]
    step = env.step

    def rec(a):
        seen.append(step(a))
        return seen[-1]

    env.step = rec
    return seen[0], seen


def agent(vocab, cfg, rpa_=False, seed=0):
    torch.manual_seed(seed)
    return rpa.Agent(len(vocab), E.GEOMETRY_DIM, cfg, rpa=rpa_)


def forward_loving(model):
    """The agent's last layer gets +50 on forward: it takes forward wherever it is allowed to."""
    with torch.no_grad():
        last = model.predictor.fc3 if model.rpa and not model.cfg.predictor_residual else model.policy.head.fc2
        last.bias[E.FORWARD] += 50.0
    return model


@pytest.mark.parametrize("kind", ["model_free", "rpa", "rpa_residual"])
@pytest.mark.parametrize("mode", ["greedy", "sample"])
def test_forward_is_never_taken_where_it_is_not_available(kind, mode, synth):
    """Planted bugs caught: the forward mask removed in rpa.rollout (greedy and sampled actions alike); an
    ended episode's action not forced to stop."""
    d, world, eps, vocab = synth
    cfg = smoke(d, predictor_residual=kind == "rpa_residual", max_steps=12)
    model = forward_loving(agent(vocab, cfg, kind != "model_free")).eval()
    env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
    obs, seen = recorded(env, np.arange(len(eps["val_seen"])))
    torch.manual_seed(0)
    with torch.no_grad():
        roll = rpa.rollout(model, env, obs, mode, CPU)
    can = np.stack([o["can_forward"] for o in seen[: len(roll["actions"])]])  # (T, B)
    live = roll["active"].numpy() > 0
    fwd = roll["actions"].numpy() == E.FORWARD
    assert (live & ~can).sum() >= 3 and (live & can).sum() >= 3  # both cases occur
    assert not (fwd & ~can).any()  # never where it is not available
    assert (fwd == (live & can)).all()  # and always where it is (the +50): the mask decides
    assert (roll["actions"].numpy()[~live] == E.STOP).all()  # after its stop, stop
    assert (roll["logits"][..., E.FORWARD].numpy()[~can] < -1e8).all()


def test_forward_is_never_taken_where_it_is_not_available_in_numpy(synth, tmp_path):
    """Planted bug caught: the forward mask removed in infer_numpy.rollout (parity alone would not, when
    rpa.py loses it too)."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=12)
    for kind in ("rl", "rpa"):
        model = forward_loving(agent(vocab, cfg, kind == "rpa"))
        ckpt = dict(phase=kind, model=model.state_dict(), config=dataclasses.asdict(cfg), vocab=vocab,
                    feature_dim=E.GEOMETRY_DIM, iteration=0)
        R.export(ckpt, str(tmp_path / (kind + ".npz")))
        params, meta = N.load_export(str(tmp_path / (kind + ".npz")))
        env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
        obs, seen = recorded(env, np.arange(len(eps["val_seen"])))
        logits, actions = N.rollout(params, meta["config"], env, obs)
        can = np.stack([o["can_forward"] for o in seen[: len(actions)]])
        live = ~np.stack([o["ended"] for o in seen[: len(actions)]])
        assert (live & ~can).sum() >= 3
        assert not ((actions == E.FORWARD) & ~can).any()
        assert ((actions == E.FORWARD) == (live & can)).all()
        assert (logits[..., E.FORWARD][~can] < -1e8).all()


def test_rollout_stop_handling_a_prev_and_the_teacher_mode(synth):
    """Teacher forcing on the synthetic val_seen episodes (each reaches its goal and stops).

    Planted bugs caught: a_prev not the previous action (or not <start> first); ended episodes not forced
    to stop or still counted active; the loop not ending when every episode has ended; dist off by a step;
    the teacher mode not feeding the teacher's action."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=20)
    model = agent(vocab, cfg).eval()
    fed = []
    step = model.policy.step
    model.policy.step = lambda words, mask, s, a_prev, h, m: fed.append(a_prev[:, 0].clone()) or step(words, mask, s, a_prev, h, m)
    env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
    obs, seen = recorded(env, np.arange(9))
    with torch.no_grad():
        roll = rpa.rollout(model, env, obs, "teacher", CPU)
    a, act, T = roll["actions"].numpy(), roll["active"].numpy(), len(roll["actions"])
    stop_at = [int(np.flatnonzero(a[:, b] == E.STOP)[0]) for b in range(9)]
    assert len(set(stop_at)) > 1 and T == max(stop_at) + 1  # episodes end at different steps; no extra step
    for b, s in enumerate(stop_at):
        assert (act[: s + 1, b] == 1).all() and (act[s + 1:, b] == 0).all()
        assert (a[s:, b] == E.STOP).all()
    np.testing.assert_array_equal(a[act > 0], roll["teacher"].numpy()[act > 0])  # the teacher's action fed
    np.testing.assert_array_equal(roll["teacher"].numpy(), np.stack([o["teacher"] for o in seen[:T]]))
    np.testing.assert_allclose(roll["dist"].numpy(), np.stack([o["distance"] for o in seen[: T + 1]]))
    assert (roll["dist"][-1] == 0).all()  # every episode at its goal
    assert len(fed) == T and (fed[0] == rpa.START).all()
    for t in range(1, T):
        np.testing.assert_array_equal(fed[t].numpy(), a[t - 1])


def test_rollout_ends_at_max_steps_and_greedy_takes_the_argmax(synth):
    """Planted bugs caught: greedy not the argmax; more or fewer than max_steps actions."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=3)
    model = agent(vocab, cfg, seed=3).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():  # spread out: default init acts nearly the same everywhere
            if name.endswith("weight"):
                p.mul_(3.0)
        model.policy.head.fc2.bias[E.STOP] -= 50.0  # never stops by itself
        env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
        roll = rpa.rollout(model, env, env.reset(np.arange(9)), "greedy", CPU)
    assert roll["actions"].shape == (3, 9) and (roll["active"] == 1).all() and env.ended.all()
    torch.testing.assert_close(roll["actions"], roll["logits"].argmax(-1))
    assert len(roll["dist"]) == 4 and len(set(roll["actions"].flatten().tolist())) > 1


def test_sample_mode_samples_and_greedy_does_not(synth):
    """With the last layer at zero every allowed action is equally likely: sampling (the rl and rpa phases)
    takes several different actions, greedy always the first. Planted bug caught: the sample mode falling
    through to the argmax."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=8)
    model = agent(vocab, cfg).eval()
    with torch.no_grad():
        model.policy.head.fc2.weight.zero_()
        model.policy.head.fc2.bias.zero_()
    acts = {}
    for mode in ("sample", "greedy"):
        env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
        torch.manual_seed(0)
        with torch.no_grad():
            roll = rpa.rollout(model, env, env.reset(np.arange(9)), mode, CPU)
        acts[mode] = roll["actions"][roll["active"] > 0]
    assert len(set(acts["sample"].tolist())) >= 4
    assert set(acts["greedy"].tolist()) == {E.LEFT}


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


# ----------------------------------------------------------------------------------------------------------
# The look-ahead and the environment model


def test_look_ahead_carries_gradient_only_into_the_trajectory_encoder():
    """Only the trajectory encoder gets a gradient from tau: the imagined steps reach the policy through an
    argmax only, and the environment model is frozen. Planted bug caught: the environment model not frozen
    (requires_grad left on). (Running the imagination without torch.no_grad is no bug: it only costs time.)"""
    torch.manual_seed(0)
    cfg = rpa.make_config("smoke")
    model = rpa.Agent(30, 128, cfg, rpa=True).train()
    text = model.encoder(torch.randint(3, 30, (2, 5)), torch.tensor([5, 3]))
    text = tuple(x.detach() for x in text)
    tau = model.lookahead(model.policy, *text, torch.rand(2, 128), torch.randn(2, cfg.hidden), torch.randn(2, cfg.hidden))
    tau.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.lookahead.traj_encoder.parameters())
    assert all(p.grad is None for p in model.policy.parameters())
    assert all(p.grad is None and not p.requires_grad for p in model.lookahead.env_model.parameters())


def test_look_ahead_imagines_action_j_then_the_policy_s_greedy_actions():
    """A stand-in environment model whose imagined state spells out the action it was given, and a
    recording trajectory encoder: rollout j starts with action j, its next action is the look-ahead
    policy's argmax at the imagined state, and the encoder reads [s'_{t+1}, r'_t] then [s'_{t+2}, r'_{t+1}].
    Planted bugs caught: every rollout starting with the same action; the encoder reading the steps in
    reverse; the reward left out; a depth off by one."""
    torch.manual_seed(0)
    cfg, F, B = rpa.make_config("smoke", depth=3), 128, 2
    model = rpa.Agent(30, F, cfg, rpa=True).eval()
    with torch.no_grad():
        for name, p in model.policy.named_parameters():  # spread out, so that the greedy actions vary
            if name.endswith("weight"):
                p.mul_(4.0)

    class Imagined(torch.nn.Module):
        def forward(self, s, a, g=None):  # s' = s + a / 10 in every dimension, r' = 100 + a
            return s + a[..., None].float() / 10, 100 + a.float()

    model.lookahead.env_model = Imagined()
    reads = []

    class Reading(torch.nn.Module):
        def __init__(self, cell):
            super().__init__()
            self.cell, self.hidden_size = cell, cell.hidden_size

        def forward(self, x, hc):
            reads.append(x.detach().clone())
            return self.cell(x, hc)

    model.lookahead.traj_encoder = Reading(model.lookahead.traj_encoder)
    text = tuple(x.detach() for x in model.encoder(torch.randint(3, 30, (B, 5)), torch.tensor([5, 2])))
    s, h, m = torch.rand(B, F), torch.randn(B, cfg.hidden), torch.randn(B, cfg.hidden)
    with torch.no_grad():
        tau = model.lookahead(model.policy, *text, s, h, m)
    assert tau.shape == (B, cfg.J * cfg.traj_hidden) and len(reads) == cfg.depth
    x = [r.view(B, cfg.J, F + 1) for r in reads]  # (B, J, F + 1) per imagined step
    a = torch.arange(cfg.J).expand(B, cfg.J)  # the first actions: 0 .. J-1
    s_j, hj, mj = s[:, None].expand(B, cfg.J, F), h[:, None].expand(B, cfg.J, -1), m[:, None].expand(B, cfg.J, -1)
    taken = []
    for d in range(cfg.depth):
        s_j = s_j + a[..., None] / 10
        torch.testing.assert_close(x[d][..., :F], s_j)
        torch.testing.assert_close(x[d][..., F], 100 + a.float())
        taken.append(a)
        with torch.no_grad():
            feat, hj, mj = model.policy.step(*text, s_j, a, hj, mj)
            a = model.policy.head(feat).argmax(-1)
    assert not torch.equal(taken[1], taken[2])  # the policy acts again at each imagined step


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
# An RPA training step: what learns and what stays frozen


@pytest.mark.parametrize("residual", [False, True])
def test_rpa_training_trains_predictor_and_trajectory_encoder_not_the_environment_model(residual, synth, tmp_path,
                                                                                         monkeypatch):
    """rpa.train_policy, phase rpa, on the synthetic data in-process (3 iterations): the action predictor,
    the trajectory encoder and the model-free path change; the environment model's weights do not, and it
    runs in eval mode (no dropout) at every call although the smoke preset gives it dropout 0.5.
    Planted bugs caught: the predictor (or the trajectory encoder) left out of the optimizer; the
    environment model in the optimizer or learning; its dropout left on during RPA (Agent.train not
    keeping it in eval mode); without residual, the head's own term left out of the loss (the head, which the
    look-ahead policy acts by, stays as --init gave it)."""
    d, world, eps, vocab = synth
    cfg = smoke(d, iters=3, batch_size=4, val_every=100, val_max=4, ckpt_every=100, predictor_residual=residual)
    assert cfg.env_dropout > 0
    em = rpa.EnvironmentModel(world.feature_dim, cfg, len(vocab))
    R.save_checkpoint(str(tmp_path / "em.pt"), phase="envmodel", model=em.state_dict(), config=dataclasses.asdict(cfg),
                        iteration=0, vocab=vocab, feature_dim=world.feature_dim, notes={})
    made, modes, opts = {}, [], []
    make_agent, adam = rpa.make_agent, torch.optim.Adam

    def spy_make_agent(*a, **kw):
        model = make_agent(*a, **kw)
        made["model"], made["init"] = model, copy.deepcopy(model.state_dict())
        model.lookahead.env_model.register_forward_pre_hook(lambda mod, args: modes.append((mod.training, mod.drop.training)))
        return model

    def spy_adam(params, *a, **kw):
        opts.append(adam(params, *a, **kw))
        return opts[-1]

    monkeypatch.setattr(rpa, "make_agent", spy_make_agent)
    monkeypatch.setattr(torch.optim, "Adam", spy_adam)
    rpa.train_policy(cfg, "rpa", world, eps["train"], {"val_unseen": eps["val_unseen"]}, vocab, str(tmp_path / "rpa"),
                     envmodel=str(tmp_path / "em.pt"), quiet=True)
    model, init = made["model"], made["init"]
    after = R.load_checkpoint(str(tmp_path / "rpa" / "last.pt"), rpa.Config)["model"]
    assert modes and not any(m or dm for m, dm in modes)  # every call of the environment model: eval, no dropout
    trained = {id(p) for g in opts[0].param_groups for p in g["params"]}
    names = {id(p): n for n, p in model.named_parameters()}
    assert {names[i].split(".")[0] for i in trained} == {"encoder", "policy", "lookahead", "predictor"}
    assert trained == {id(p) for n, p in model.named_parameters() if not n.startswith("lookahead.env_model.")}
    for k, v in init.items():
        if k.startswith("lookahead.env_model."):
            assert torch.equal(after[k], v), k
        elif k.startswith(("predictor.", "lookahead.traj_encoder.", "policy.lstm.")) or k == "policy.head.fc2.weight":
            assert not torch.equal(after[k], v), k  # every tensor of them learned; the head by its own term without residual
    np.testing.assert_array_equal(after["lookahead.env_model.proj.weight"].numpy(), em.proj.weight.detach().numpy())


def test_the_rl_term_of_rpa_reaches_the_action_predictor_and_the_trajectory_encoder(synth, monkeypatch):
    """With w_SL = 0 the loss is the RL term alone: it equals the REINFORCE surrogate (Eq. 13, baseline b_t)
    computed here from the rollout's final logits, those of the action predictor over both paths, and it
    gives the predictor and the trajectory encoder non-zero gradients. Planted bug caught: Agent.act returning
    the model-free head's logits in RPA (the predictor and the trajectory encoder get no gradient)."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=10)  # predictor_residual false: the predictor's logits stand alone
    model = agent(vocab, cfg, rpa_=True).train()
    env = E.R2RBatch(world, eps["train"], 8, seed=0, max_steps=cfg.max_steps)
    torch.manual_seed(3)
    roll = rpa.rollout(model, env, env.reset(), "sample", CPU)
    monkeypatch.setattr(rpa, "w_sl", lambda cfg, it: 0.0)
    loss, terms = rpa.losses(cfg, roll, 0, rl=True, model=model)
    active, logp = roll["active"], torch.log_softmax(roll["logits"].detach(), -1)  # (T, B), (T, B, A)
    R = rpa.returns(cfg, roll["dist"], active)  # (T, B)
    n = active.sum(1).clamp(min=1)  # (T,)
    b = (R * active).sum(1, keepdim=True) / n[:, None]  # (T, 1)
    hand = -sum(((logp[t].gather(-1, roll["actions"][t][:, None])[:, 0] * (R[t] - b[t]) * active[t]).sum() / n[t])
                for t in range(len(active)))
    assert terms["rl"] == pytest.approx(hand.item(), rel=1e-5)
    assert loss.item() == pytest.approx(hand.item() + terms["xe_head"], rel=1e-5)  # and the head's own term
    loss.backward()
    for part in (model.predictor, model.lookahead.traj_encoder):
        assert sum(p.grad.abs().sum() for p in part.parameters()) > 0


@pytest.mark.parametrize("residual", [False, True])
def test_the_look_ahead_policy_s_head_learns_by_its_own_term_and_it_alone(residual, synth):
    """With the stand-alone predictor the model-free head is the look-ahead policy's only: its term, -J_sl of
    its logits over the detached feature (deviation 10), gives the head the gradient of that term alone, and
    every other parameter the gradient it gets without the term. With the residual predictor the head is in
    the decision's logits already, and there is no such term. Planted bugs caught: the feature not detached
    (the LSTM's gradient changes); the term's logits taken from the decision (the head's gradient differs)."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=10, predictor_residual=residual)
    model = agent(vocab, cfg, rpa_=True).train()
    env = E.R2RBatch(world, eps["train"], 8, seed=0, max_steps=cfg.max_steps)
    torch.manual_seed(3)
    roll = rpa.rollout(model, env, env.reset(), "sample", CPU)
    assert ("xe_head" in rpa.losses(cfg, roll, 5, rl=True, model=model)[1]) == (not residual)
    if residual:
        return

    def grads(loss):
        model.zero_grad()
        loss.backward(retain_graph=True)
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    with_term = grads(rpa.losses(cfg, roll, 5, rl=True, model=model)[0])
    without = grads(rpa.losses(cfg, roll, 5, rl=True)[0])  # no model: no head term
    head = torch.stack([model.policy.head(f) for f in roll["feat"]]).masked_fill(roll["no_fwd"], -1e9)  # (T, B, A)
    alone = grads(rpa.losses(cfg, {**roll, "logits": head}, 0, rl=False)[0])  # -J_sl of the head's logits
    assert not any(n.startswith("policy.head.") for n in without)  # nothing else reaches the head
    assert set(alone) == {n for n in with_term if n.startswith("policy.head.")}
    for n, g in with_term.items():
        torch.testing.assert_close(g, alone[n] if n.startswith("policy.head.") else without[n], rtol=1e-5, atol=1e-7)


def test_the_control_without_imagination_feeds_zeros_as_tau_and_trains_what_rpa_trains(synth):
    """--imagination zeros: the look-ahead never runs, the predictor reads tau' = 0 beside [h_t; c_t], and the
    parameters that learn are RPA's (the trajectory encoder, which reads nothing, gets no gradient). Planted
    bugs caught: the look-ahead still run; tau' left out of the predictor's input instead of zeroed."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=10, imagination="zeros")
    model, full = agent(vocab, cfg, rpa_=True).train(), agent(vocab, smoke(d, max_steps=10), rpa_=True)
    assert [n for n, p in model.named_parameters() if p.requires_grad] == \
        [n for n, p in full.named_parameters() if p.requires_grad]  # the same parameters learn as in RPA
    seen = []
    model.lookahead.register_forward_hook(lambda *a: seen.append("look-ahead ran"))
    model.predictor.fc1.register_forward_pre_hook(lambda mod, x: seen.append(x[0].detach().clone()))
    env = E.R2RBatch(world, eps["train"], 8, seed=0, max_steps=cfg.max_steps)
    roll = rpa.rollout(model, env, env.reset(), "sample", CPU)
    rpa.losses(cfg, roll, 0, rl=True)[0].backward()
    assert seen and all(torch.is_tensor(x) for x in seen)  # the look-ahead never ran
    tau_width = cfg.J * cfg.traj_hidden
    assert all(x.shape[1] == tau_width + 2 * cfg.hidden and not x[:, :tau_width].any() and x[:, tau_width:].any()
               for x in seen)
    assert all(p.grad is None for p in model.lookahead.parameters())
    assert all(p.grad is not None for p in model.predictor.parameters())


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
# Geometric features checked by hand on a graph of eight viewpoints (heading clockwise from +y, z up)
#
#   v0 at the origin; navigable from it: v1 (heading 10, 2.2 m, level), v2 (heading 100, 1 m, 0.3 m up,
#   a dead end), v3 (heading 200, 4 m, 0.8 m down); visible only: v4 (heading 35, 9 m, 1 m up), v5
#   (heading 300, 5 m, 0.3 m down); v6 beyond v1 and v7 beyond v3 (neither visible from v0).


def polar(h, dxy, z, origin=(0.0, 0.0)):
    r = math.radians(h)
    return [origin[0] + dxy * math.sin(r), origin[1] + dxy * math.cos(r), z]


def feature_graph():
    pos = np.array([[0, 0, 0], polar(10, 2.2, 0), polar(100, 1, 0.3), polar(200, 4, -0.8), polar(35, 9, 1.0),
                    polar(300, 5, -0.3), polar(10, 5.2, 0), polar(200, 7, -0.8)])
    adj = np.zeros((8, 8), bool)
    for i, j in ((0, 1), (0, 2), (0, 3), (1, 6), (3, 7)):
        adj[i, j] = adj[j, i] = True
    vis = adj.copy()
    vis[0, [4, 5]] = vis[[4, 5], 0] = True
    vis[1, 6] = vis[6, 1] = True
    return pos, adj, vis


def test_geometric_feature_blocks_by_hand():
    """Planted bugs caught: headings not relative to the view; sectors or distance bins shifted; counts
    or caps wrong; the forward target's block of another neighbour; elevation one-hot reversed."""
    pos, adj, vis = feature_graph()
    f = E.geometry_features(pos, adj, vis)
    assert f.shape == (8, 36, 128) and f.dtype == np.float32
    d = {j: float(np.linalg.norm(pos[j])) for j in range(1, 6)}  # 2.2, 1.044, 4.079, 9.055, 5.009 m from v0

    def want(view, blocks):
        got = f[0, view]
        for (lo, hi), values in blocks.items():
            w = np.zeros(hi - lo)
            for k, v in values.items():
                w[k - lo] = v
            np.testing.assert_allclose(got[lo:hi], w, rtol=0, atol=1e-6, err_msg="view %d, dims %d-%d" % (view, lo, hi - 1))

    # view 12: heading 0, level. Sectors of 45 degrees: v1 (10) 0, v4 (35) 1, v2 (100) 2, v3 (-160) 4, v5 (-60) 7
    want(12, {
        (0, 24): {0 * 3 + 1: 1 / 2, 2 * 3 + 0: 1 / 2, 4 * 3 + 2: 1 / 2},  # v1 < 3 m, v2 < 1.5 m, v3 >= 3 m
        (24, 32): {24: 1, 25: 2.2 / 5, 26: (10 / 40 + 1) / 2, 27: 0.5, 28: 0.5, 29: 1 / 4, 30: 2 / 8, 31: 2 / 40},
        (32, 64): {32 + 0 * 4 + 1: 1 / 4, 32 + 2 * 4 + 0: 1 / 4, 32 + 4 * 4 + 2: 1 / 4, 32 + 1 * 4 + 3: 1 / 4,
                   32 + 7 * 4 + 2: 1 / 4},  # v1 < 4, v2 < 2, v3 < 8, v4 >= 8, v5 < 8 m
        (64, 72): {64: d[1] / 15, 65: d[4] / 15, 66: d[2] / 15, 68: d[3] / 15, 71: d[5] / 15},
        # ahead (|heading| < 90): navigable v1 (height step 0: bin [0, 0.5)); visible v1, v4 (+1), v5 (-0.3)
        (72, 80): {72 + 2: 1 / 3, 76 + 2: 1 / 3, 76 + 3: 1 / 3, 76 + 1: 1 / 3},
        (80, 84): {81: 1, 83: 0.8 / 10},  # level; v0 is 0.8 m above the lowest viewpoint
        # frustum (40 degrees either side): v1 in column 2 (< 3 m, navigable), v4 in column 3 (>= 6 m, visible)
        (84, 108): {84 + 2 * 3 + 0: 1 / 2, 96 + 3 * 3 + 2: 1 / 2},
        (108, 116): {108: 1 - 2.2 / 5, 110: 1 - d[2] / 5, 112: 1 - d[3] / 5},
        (116, 124): {116: 2 / 8, 118: 1 / 8, 120: 2 / 8},
        (124, 128): {124: 3 / 8, 125: 5 / 40, 126: 5 / 7, 127: 0},
    })
    # view 15: heading 90. v2 10 off (sector 0), v1 -80 (sector 6), v3 110 (sector 2); forward: v2, a dead end
    want(15, {
        (0, 24): {0 * 3 + 0: 1 / 2, 6 * 3 + 1: 1 / 2, 2 * 3 + 2: 1 / 2},
        (24, 32): {24: 1, 25: d[2] / 5, 26: (10 / 40 + 1) / 2, 27: math.atan2(0.3, 1) / math.pi + 0.5,
                   28: 0.3 / 2 + 0.5, 29: 1 / 4, 30: 1 / 8, 31: 1 / 40},
        (80, 84): {81: 1, 83: 0.08},
        (124, 128): {124: 3 / 8, 125: 5 / 40, 126: 5 / 7, 127: 1},
    })
    # view 24: heading 0, camera up: the same forward target, 30 degrees below the camera's centre
    want(24, {(24, 32): {24: 1, 25: 2.2 / 5, 26: 0.625, 27: -1 / 6 + 0.5, 28: 0.5, 29: 1 / 4, 30: 2 / 8, 31: 2 / 40},
              (80, 84): {82: 1, 83: 0.08}})
    want(0, {(80, 84): {80: 1, 83: 0.08}})  # heading 0, camera down
    # view 18: heading 180: nothing within 40 degrees but v3 (20 off, navigable): forward to v3
    assert f[0, 18, 24] == 1 and f[0, 18, 25] == pytest.approx(min(d[3] / 5, 1))
    assert f[0, 18, 26] == pytest.approx((20 / 40 + 1) / 2)
    assert f[4].sum() > 0 and (f[4, :, 0:32] == 0).all()  # v4 has no neighbour: no navigable, no forward target


# ----------------------------------------------------------------------------------------------------------
# The teacher's thresholds and the metrics, by hand


class OneHop:
    """A stand-in World for teacher_action: viewpoint 0 at the origin, each goal adjacent to it."""

    def __init__(self, *targets):
        self.pos = np.array([[0.0, 0.0, 0.0]] + [list(t) for t in targets])

    def next_hop(self, vp, goal):
        return goal


def test_teacher_thresholds_by_hand():
    """Turn while the next hop is more than 30 degrees off, tilt while it is more than 30 degrees up or down
    (unless the camera is already at the top or the bottom), elevations from the horizontal distance.
    Planted bugs caught: thresholds of 25.7 degrees (pi / 7); tilting up at the top or down at the bottom;
    the elevation from the wrong coordinates; actions not int64."""
    def at(h, dxy, elev):
        r = math.radians(h)
        return (dxy * math.sin(r), dxy * math.cos(r), dxy * math.tan(math.radians(elev)))
    w = OneHop(at(28, 2, 0), at(-28, 2, 0), at(0, 2, 28), at(0, 2, -28), at(0, 2, 65), at(0, 2, -65), at(0, 2, 35),
               (1.97, 0.35, 0.9), (0.35, 1.97, 1.0))
    level, up, down = 12, 24, 0  # heading 0 at the three camera elevations; view 15 looks at heading 90
    cases = [(1, level, E.FORWARD), (2, level, E.FORWARD), (3, level, E.FORWARD), (4, level, E.FORWARD),
             (5, up, E.FORWARD), (6, down, E.FORWARD), (7, level, E.UP), (7, up, E.FORWARD), (6, level, E.DOWN),
             (8, 15, E.FORWARD),  # 10 degrees right of heading 90, 24 degrees up (0.9 m over 2 m)
             (9, level, E.FORWARD)]  # 10 degrees right of heading 0, 26.6 degrees up (1 m over 2 m)
    got = E.teacher_action(w, np.zeros(len(cases), np.int64), np.array([v for _, v, _ in cases]),
                           np.array([g for g, _, _ in cases]))
    assert got.dtype == np.int64 and got.tolist() == [a for _, _, a in cases]


def test_dtw_by_hand():
    """Planted bugs caught: the horizontal move left out or taken from two columns back; the recursion
    starting at row or column 0; the start cell moved."""
    assert E.dtw(np.array([[1.0, 2.0, 3.0]])) == 6.0  # one predicted point against three: every cell
    assert E.dtw(np.array([[1.0, 2.0, 3.0], [4.0, 1.0, 1.0]])) == 3.0  # (0,0) (1,1) (1,2): 1 + 1 + 1
    assert E.dtw(np.array([[9.0, 0.0], [0.0, 9.0]])) == 18.0  # both corners are forced


def test_score_and_path_metrics_by_hand(synth):
    """Planted bugs caught: the oracle error measured to another viewpoint than the goal; turns in place
    not removed for nDTW; SPL and CLS wrong on paths of at most 1 m; the per-episode list without
    instr_id; a two-viewpoint path refused."""
    d, world, eps, vocab = synth
    g = {v: world.vp(conftest.SCAN_A, v) for v in ("a0", "a1", "a2", "a3", "a7")}
    m = E.path_metrics([g["a7"], g["a3"], g["a7"]], [g["a7"], g["a3"], g["a0"], g["a1"]], world.distance)
    assert m["OSR"] == 0.0 and m["NE"] == pytest.approx(7.0)  # a3 is on the path, but 5 m from the goal a1
    turned = E.path_metrics([g["a0"], g["a1"], g["a1"], g["a2"]], [g["a0"], g["a2"]], world.distance)
    assert turned == E.path_metrics([g["a0"], g["a1"], g["a2"]], [g["a0"], g["a2"]], world.distance)
    line = lambda a, b: np.abs(np.asarray(a) - np.asarray(b)) * 0.5  # noqa: E731  (points 0.5 m apart)
    m = E.path_metrics([0, 1, 2], [0, 1], line)  # TL 1 m, shortest 0.5 m, success
    assert m["SR"] == 1.0 and m["SPL"] == pytest.approx(0.5) and m["CLS"] == pytest.approx(0.5 * 1.0)
    env = E.R2RBatch(world, eps["train"], len(eps["train"]))
    results = r2r_tools.run_agent(env, "stop", np.arange(len(eps["train"])))
    assert min(len(p) for p in eps["train"].paths) == 2  # train holds a path of two viewpoints
    means, per = E.score(world, eps["train"], results)
    assert [x["instr_id"] for x in per] == [r["instr_id"] for r in results]
    assert means["SR"] == pytest.approx(3 / 12)  # stopping at once succeeds on a0 -> a2 (2 m) only


# ----------------------------------------------------------------------------------------------------------
# No silent skips: conftest.py's real-data fixture and the tests marked as needing $R2R_DATA


PROBE = '''
import os
import pytest

def test_uses_the_fixture(real_dir):
    assert os.path.isdir(real_dir)

@pytest.mark.skipif(not os.path.isfile(os.path.join(os.environ.get("R2R_DATA", ""), "connectivity", "scans.txt")),
                    reason="needs the R2R data ($R2R_DATA)")
def test_marked():
    pass

def test_plain():
    pass
'''


@pytest.mark.parametrize("env, why, fail", [
    ({}, "R2R_DATA is not set", False),  # a developer without the data: skips, as before
    ({"CI": "false"}, "R2R_DATA is not set", False),
    ({"CI": "true"}, "CI is set and R2R_DATA is not", True),
    ({"R2R_DATA": "/nonexistent/r2r"}, "R2R_DATA=/nonexistent/r2r is not an R2R data folder", True),
    ({"R2R_DATA": "SYNTH", "CI": "1"}, None, False),  # a folder with connectivity/scans.txt
])
def test_when_the_real_data_tests_skip_fail_or_run(env, why, fail, synth, monkeypatch):
    """Planted bug caught: conftest.py's real_dir skipping (as it did) when CI is set or R2R_DATA is wrong."""
    monkeypatch.delenv("R2R_DATA", raising=False)
    monkeypatch.delenv("CI", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, synth[0] if v == "SYNTH" else v)
    got_why, got_fail = conftest.real_data_problem()
    assert (got_why is None) == (why is None) and got_fail == fail
    assert why is None or why in got_why


def test_real_data_tests_fail_with_one_line_in_ci(tmp_path):
    """A test using real_dir and one marked skipif(... reason="needs the R2R data ($R2R_DATA)"), in a pytest
    run of their own with CI set and R2R_DATA wrong: both fail, each with one line saying why."""
    (tmp_path / "test_probe.py").write_text(PROBE)
    e = {k: v for k, v in os.environ.items() if k not in ("R2R_DATA", "CI")}
    e.update(CI="true", R2R_DATA="/nonexistent/r2r", PYTHONPATH=os.path.join(ROOT, "tests"), COLUMNS="400")
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:cacheprovider", "-rfEs",
                        str(tmp_path / "test_probe.py")], cwd=str(tmp_path), env=e, capture_output=True, text=True,
                       timeout=600)
    out, says = p.stdout + p.stderr, "R2R_DATA=/nonexistent/r2r is not an R2R data folder (no connectivity/scans.txt)"
    assert p.returncode == 1, out
    assert "1 passed, 2 errors" in out and "skipped" not in out, out
    for test in ("test_uses_the_fixture", "test_marked"):  # the summary line, and a report of one line
        assert "ERROR test_probe.py::%s - Failed: %s" % (test, says) in out, out
        body = out.split("ERROR at setup of %s _" % test)[1].splitlines()[1:]
        body = body[: next(i for i, x in enumerate(body) if x.startswith(("_", "=")))]
        assert len(body) == 1 and says in body[0], out
    assert "Traceback" not in out and "def test_" not in out, out


# ----------------------------------------------------------------------------------------------------------
# README claims that need the data: shortest paths on all 90 scans, the cpu preset's weight decay


def test_scipy_and_numpy_shortest_paths_agree_on_all_90_scans(real_dir):
    """README: SciPy's Dijkstra and the NumPy Floyd-Warshall fallback agree on next hops and distances for
    all 90 scans (about 2 s)."""
    pytest.importorskip("scipy")
    scans = E.all_scans(real_dir)
    assert len(scans) == 90
    for scan in scans:
        _, pos, adj, _ = E.read_connectivity(real_dir, scan)
        w = np.where(adj, np.linalg.norm(pos[:, None] - pos[None], axis=-1), np.inf)
        (d1, x1), (d2, x2) = E.shortest_paths(w), E.shortest_paths(w, use_scipy=False)
        assert np.array_equal(np.isfinite(d1), np.isfinite(d2)), scan
        np.testing.assert_allclose(d1[np.isfinite(d1)], d2[np.isfinite(d2)], rtol=0, atol=1e-9, err_msg=scan)
        assert np.array_equal(x1, x2), scan


def test_cpu_preset_weight_decay_does_not_swamp_the_word_embedding(real_dir):
    """One xe step at the cpu preset's settings (its sizes, batch 100, lr, weight decay, dropout) on the
    first 100 train instructions: the data gradient of the embedding rows the batch uses outweighs Adam's
    coupled L2 term weight_decay * row on them. With the cpu preset's weight decay 0 the ratio is infinite;
    the paper's 5e-4 gives about 0.3 (measured), which is why the cpu preset has none.
    Planted bug caught: weight_decay 5e-4 back in PRESETS["cpu"] (ratio 0.29)."""
    cfg = rpa.make_config("cpu", data_dir=real_dir, features="none")
    world, eps, vocab = R.load_splits(cfg, ["train"])
    torch.manual_seed(0)
    model = rpa.Agent(len(vocab), world.feature_dim, cfg).train()
    env = E.R2RBatch(world, eps["train"], cfg.batch_size, max_steps=cfg.max_steps)
    obs = env.reset(np.arange(cfg.batch_size))
    rows = np.unique(obs["instr"][obs["instr"] != E.PAD])
    assert len(rows) > 200  # real instructions: many words, most of them in few episodes
    loss, _ = rpa.losses(cfg, rpa.rollout(model, env, obs, cfg.feedback, CPU), 0, rl=False)
    loss.backward()
    emb = model.encoder.embedding.weight
    data = emb.grad[rows].norm().item()
    decay = (cfg.weight_decay * emb.detach()[rows]).norm().item()
    assert data > 0
    assert decay == 0 or data / decay > 1, "weight decay %g outweighs the embedding's data gradient: %.3f / %.3f" % (
        cfg.weight_decay, data, decay)


# ----------------------------------------------------------------------------------------------------------
# train.sh on the synthetic data (slow, about a minute): a killed stage resumes; ABLATION=1 adds Table 2

WRAPPER = '''#!{python}
"""PYTHON for train.sh: runs everything with {python}; logs each `rpa.py train`; SIGKILLs the stage
{kill!r} once, right after its checkpoint of iteration 2 is written."""
import os, signal, sys
args = sys.argv[1:]
if args[:2] == ["rpa.py", "train"]:
    with open({log!r}, "a") as f:
        f.write(" ".join(args) + "\\n")
    out = args[args.index("--out") + 1]
    if os.path.basename(out) == {kill!r} and not os.path.exists({mark!r}):
        open({mark!r}, "w").close()
        sys.path.insert(0, os.getcwd())
        sys.argv = args
        import rpa
        from support import runs
        save = runs.save_checkpoint
        def save_then_die(path, **ckpt):
            save(path, **ckpt)
            if path.endswith("last.pt") and ckpt["iteration"] >= 2:
                os.kill(os.getpid(), signal.SIGKILL)
        runs.save_checkpoint = save_then_die
        sys.exit(rpa.main(args[1:]))
os.execv({python!r}, [{python!r}] + args)
'''


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory, synth):
    """ABLATION=1 PRESET=smoke bash train.sh on the synthetic data, its rl stage killed by SIGKILL after
    iteration 2 of 4; then the same command again, which must resume that stage and finish."""
    tmp = tmp_path_factory.mktemp("train_sh")
    log, mark = str(tmp / "train_calls.txt"), str(tmp / "killed")
    wrapper = tmp / "python"
    wrapper.write_text(WRAPPER.format(python=sys.executable, kill="rl", log=log, mark=mark))
    wrapper.chmod(wrapper.stat().st_mode | stat.S_IEXEC)
    env = dict(os.environ, RUNS=str(tmp / "runs"), PRESET="smoke", R2R_DATA=synth[0], PYTHON=str(wrapper),
               ABLATION="1", SEEDS="0")
    env.pop("SEED", None)
    run = lambda: subprocess.run(["bash", os.path.join(ROOT, "train.sh")], cwd=ROOT, env=env, capture_output=True,  # noqa: E731
                                 text=True, timeout=900)
    first = run()
    rl = tmp / "runs" / "smoke-geometry-s0" / "rl"
    state = {"rc": first.returncode, "iteration": R.load_checkpoint(str(rl / "last.pt"), rpa.Config)["iteration"]
             if (rl / "last.pt").exists() else None, "done": (rl / "done.json").exists()}
    second = run()
    return {"env": env, "first": first, "first_state": state, "second": second, "run": rl.parent,
            "calls": open(log).read().splitlines()}


@pytest.mark.slow
def test_train_sh_resumes_a_killed_stage(killed_and_resumed, tmp_path):
    """Planted bug caught: train.sh not passing --resume to a stage whose last.pt exists (the rerun then
    stops with 'exists; pass --resume'), or marking a killed stage done."""
    k = killed_and_resumed
    assert k["first"].returncode != 0 and k["first_state"] == {"rc": k["first"].returncode, "iteration": 2,
                                                               "done": False}, k["first"].stderr[-2000:]
    assert k["second"].returncode == 0, k["second"].stderr[-3000:]
    err = k["second"].stderr
    assert "xe_sample: done, skipped" in err and "rl: training" in err
    rl_calls = [c for c in k["calls"] if c.split("--out ")[1].split()[0].endswith("/rl")]
    assert len(rl_calls) == 2 and "--resume" not in rl_calls[0].split() and "--resume" in rl_calls[1].split()
    rows = [json.loads(x) for x in open(k["run"] / "rl" / "log.jsonl")]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    # the resumed stage ends as the same stage run without a kill
    args = rl_calls[0].split()[1:]
    args[args.index("--out") + 1] = str(tmp_path / "rl_whole")
    threads = k["env"].get("OMP_NUM_THREADS", "1")  # train.sh's one seed trains in lanes, one thread each
    p = subprocess.run([sys.executable, "rpa.py"] + args, cwd=ROOT, env=dict(k["env"], OMP_NUM_THREADS=threads),
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    a = R.load_checkpoint(str(k["run"] / "rl" / "last.pt"), rpa.Config)
    b = R.load_checkpoint(str(tmp_path / "rl_whole" / "last.pt"), rpa.Config)
    assert a["iteration"] == b["iteration"] == 4 and a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), (key, float((a["model"][key] - b["model"][key]).abs().max()))
    assert open(k["run"] / "rl" / "log.jsonl").read() == open(tmp_path / "rl_whole" / "log.jsonl").read()
    assert json.load(open(k["run"] / "rl" / "done.json"))["final"] == json.loads(p.stdout.splitlines()[-1])


@pytest.mark.slow
def test_train_sh_ablation_on_the_smoke_preset_adds_table_2(killed_and_resumed):
    """ABLATION=1: the three other rewards from the same XE model and RPA with the paper's predictor, each
    evaluated; the report's Table 2 has every cell from a measurement file."""
    k = killed_and_resumed
    assert k["second"].returncode == 0, k["second"].stderr[-3000:]
    run = k["run"]
    for name in ("rl_global", "rl_success", "rl_discounted", "rpa_plain"):
        assert (run / name / "done.json").exists(), name
        for which in ("best", "last"):
            for split in ("val_seen", "val_unseen"):
                assert (run / "eval" / ("%s_%s_%s.metrics.json" % (name, which, split))).exists()
    calls = {c.split("--out ")[1].split()[0].rsplit("/", 1)[1]: c for c in k["calls"]}
    for r in ("global", "success", "discounted"):
        assert "--reward %s " % r in calls["rl_" + r] and "xe_sample/last.pt" in calls["rl_" + r]
    assert "--predictor-residual false" in calls["rpa_plain"]
    res = json.load(open(run / "results.json"))
    assert res["missing"] == [], res["missing"]
    assert [r["row"] for r in res["table2"]] == ["Global Distance", "Success", "Discounted", "Discounted & Success"]
    for row in res["table2"]:
        for variant, splits in row["ours"].items():
            for split, cell in splits.items():
                assert cell["metrics"] == json.load(open(run / cell["source"])), (row["row"], variant, split)
    assert "Table 2" in open(run / "results.md").read()
