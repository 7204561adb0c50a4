"""The two phases of Algorithm 1 (environment model learning, lines 3-6; policy learning, lines 7-24), in-process on
the smoke preset: the rollout (forward masked where it is not available, stop, a_{t-1}, the teacher, greedy and
sampled modes, max_steps), one step lowers the loss, what each phase trains and what stays frozen, the cpu
preset's weight decay, checkpoints that round-trip, and bench's per-phase float32 floors. The environment
model's own learning is in test_envmodel.py, the losses' arithmetic in test_returns.py."""
import copy
import dataclasses

import numpy as np
import pytest
import torch

from conftest import agent, forward_loving, recorded, smoke
import conftest
import env_r2r as E
import rpa
from support import bench
from support import runs as R

CPU = torch.device("cpu")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------------------------------------
# The rollout (Alg. 1 lines 9-19): forward masked where it is not available, stop handling, a_prev,
# the modes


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


# ----------------------------------------------------------------------------------------------------------
# README's claim that needs the data: the cpu preset's weight decay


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
# The phases on the real data: one step lowers the loss; a checkpoint round-trips


@conftest.needs_data
def test_one_step_lowers_the_loss_on_a_fixed_batch(smoke_real):
    cfg, world, eps, vocab = smoke_real
    cfg = dataclasses.replace(cfg, dropout=0.0, lr=1e-2)
    torch.manual_seed(0)
    agent = rpa.Agent(len(vocab), world.feature_dim, cfg)
    env = E.R2RBatch(world, eps["val_seen"], 8, seed=0, max_steps=cfg.max_steps)
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr)
    idx = np.arange(8)

    def loss():
        return rpa.losses(cfg, rpa.rollout(agent, env, env.reset(idx), "teacher", torch.device("cpu")), 0, False)[0]

    before = loss()
    opt.zero_grad()
    before.backward()
    opt.step()
    assert loss().item() < before.item()


@conftest.needs_data
def test_checkpoint_round_trip_gives_identical_greedy_actions(smoke_real, tmp_path):
    cfg, world, eps, vocab = smoke_real
    torch.manual_seed(1)
    agent = rpa.Agent(len(vocab), world.feature_dim, cfg, rpa=True)
    path = str(tmp_path / "ckpt.pt")
    R.save_checkpoint(path, phase="rpa", model=agent.state_dict(), config=rpa.dataclasses.asdict(cfg), iteration=0,
                        vocab=vocab, feature_dim=world.feature_dim, notes={})
    ckpt = R.load_checkpoint(path, rpa.Config)
    again = rpa.agent_from_checkpoint(ckpt, path)
    m1, r1 = rpa.evaluate(agent, world, eps["val_unseen"], 50, torch.device("cpu"), limit=100)
    m2, r2 = rpa.evaluate(again, world, eps["val_unseen"], 50, torch.device("cpu"), limit=100)
    assert r1 == r2 and m1 == m2


# ----------------------------------------------------------------------------------------------------------
# bench's FLOP counts and per-phase float32 floors


def test_iteration_flops_counts_the_matmuls_and_the_encoder_lstm():
    """bench's float32 floor: the FLOPs of an nn.LSTM (one fused kernel, which torch's counter does not see) and
    a Linear, forward and backward, against the formulas."""
    torch.manual_seed(0)
    E_, H, rows, steps, out = 3, 4, 2, 5, 6
    lstm, lin = torch.nn.LSTM(E_, H, batch_first=True), torch.nn.Linear(H, out)
    x = torch.rand(rows, steps, E_, requires_grad=True)
    lstm_flops = 3 * 2 * rows * steps * 4 * H * (E_ + H)  # forward, and twice that backward (data and weights)
    lin_flops = 3 * 2 * rows * steps * H * out
    assert bench.iteration_flops(lambda: lin(lstm(x)[0]).sum().backward(), lstm) == lstm_flops + lin_flops


@conftest.needs_data
def test_bench_gives_each_phase_its_float32_floor(real_few):
    """Each phase's float32 floor; with plain, each phase also beside its plain forms (LanguageEncoder.fast and
    RecurrentPolicy.fast off). On a few scans of the real data: the floors do not depend on how many."""
    cfg = rpa.make_config("smoke", data_dir=real_few)
    res = bench.bench(cfg, iters=1, plain=True)
    for phase in ("xe", "rl", "rpa"):
        assert res["floor_s_" + phase] == pytest.approx(res["gflop_" + phase] / res["matmul_gflop_per_s"])
        assert 0 < res["floor_s_" + phase] < res["s_per_iter_" + phase]  # a floor, not an estimate
        assert res["over_floor_" + phase] == pytest.approx(res["s_per_iter_" + phase] / res["floor_s_" + phase])
    assert res["gflop_rpa"] > 5 * res["gflop_rl"]  # the imagination: J rollouts of depth M through the env model
    assert res["rpa_over_rl_gflop"] == pytest.approx(res["gflop_rpa"] / res["gflop_rl"])
    for phase in ("xe", "rl", "rpa"):
        assert res["fast_over_plain_" + phase] == pytest.approx(res["s_per_iter_" + phase] /
                                                                 res["s_per_iter_%s_plain" % phase])
