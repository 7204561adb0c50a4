"""Beyond the paper: the look-ahead that can see progress (rpa.Config.progress). Its reward head reads the policy's
[h; c] and the state, never the goal; its labels are the simulator's reward of every action at the states the agent
visits; its controls (tau' = 0, model-free RL) still train it as an auxiliary loss."""
import copy

import numpy as np
import pytest
import torch

import env_r2r as E
import rpa
from conftest import smoke
from support import imagine, report, runs

CPU = torch.device("cpu")


def progress_agent(vocab, cfg, feature_dim, rpa_=True, seed=0):
    torch.manual_seed(seed)
    return rpa.Agent(len(vocab), feature_dim, cfg, rpa=rpa_)


def test_the_progress_labels_are_the_simulator_s_reward_of_every_action(synth):
    """The rollout's progress_label at each step, for every action k, is D(s_t) - D(s_{t+1}) of a copy of the
    batch stepped by k from that step's poses (0 once an episode has ended), and the progress head's prediction
    is progress_rewards of the step's feature and state. Planted bugs caught: the labels read after the step; the
    reward's sign flipped; an ended episode labelled."""
    d, world, eps, vocab = synth
    cfg = smoke(d, progress=True, max_steps=6)
    model = progress_agent(vocab, cfg, world.feature_dim, rpa_=False).eval()
    env = E.R2RBatch(world, eps["train"], 8, seed=0, max_steps=cfg.max_steps)
    poses = []
    step = env.step

    def recording_step(a):
        poses.append((env.vp.copy(), env.view.copy(), env.ended.copy()))
        return step(a)

    env.step = recording_step
    with torch.no_grad():
        roll = rpa.rollout(model, env, env.reset(), "sample", CPU)
    assert roll["progress_label"].shape == roll["progress"].shape == (len(poses), 8, E.N_ACTIONS)
    for t, (vp, view, ended) in enumerate(poses):
        for k in range(E.N_ACTIONS):
            hand = E.R2RBatch(world, eps["train"], 8, max_steps=100)
            hand.reset(env.idx)
            hand.vp, hand.view = vp.copy(), view.copy()
            before = hand.observe()["distance"]
            after = hand.step(np.full(8, k))["distance"]
            want = np.where(ended, 0.0, before - after)
            np.testing.assert_allclose(roll["progress_label"][t, :, k].numpy(), want, atol=1e-5)
    assert (roll["progress_label"][..., E.FORWARD] != 0).any()
    torch.testing.assert_close(roll["progress"][0], rpa.progress_rewards(
        model.progress, roll["feat"][0], torch.as_tensor(world.feats[env.history[0]], dtype=torch.float32)))


def test_the_progress_head_never_reads_the_goal(synth):
    """The same episodes (instructions, starts) with other goals give the same greedy rollout with the progress
    variant: the same progress predictions, logits and actions, while its labels differ; with the goal-distance
    oracle's look-ahead, which reads the goal, the logits differ, so the test sees a goal that is read. Planted
    bug caught: the head's prediction given the simulator's rewards (the labels) as an input."""
    d, world, eps, vocab = synth
    cfg = smoke(d, progress=True, depth=2)
    model = progress_agent(vocab, cfg, world.feature_dim).eval()
    with torch.no_grad():
        for p in model.progress.parameters():
            p.normal_(0, 0.5)
    moved = copy.copy(eps["train"])
    moved.goal = imagine.other_goals(eps["train"])  # the same instructions and starts, other goals
    rolls, oracle_rolls = [], []
    for episodes in (eps["train"], moved):
        env = E.R2RBatch(world, episodes, 6, max_steps=cfg.max_steps)
        with torch.no_grad():
            rolls.append(rpa.rollout(model, env, env.reset(np.arange(6)), "greedy", CPU))
            oracle = imagine.with_oracle(model, env, "goal_distance")
            oracle_rolls.append(rpa.rollout(oracle, env, env.reset(np.arange(6)), "greedy", CPU))
    assert not torch.allclose(rolls[0]["progress_label"], rolls[1]["progress_label"])  # the labels know the goal
    for k in ("progress", "logits", "actions"):
        torch.testing.assert_close(rolls[0][k], rolls[1][k])
    assert not torch.allclose(oracle_rolls[0]["logits"], oracle_rolls[1]["logits"], atol=1e-4)


def test_the_look_ahead_s_rewards_are_the_progress_head_s(synth):
    """With Config.progress the imagined reward at depth 0 of rollout j is the head's reward of action j at the
    decision (its feature and s_t), and at depth 1 the head's reward of the greedy action at the imagined state,
    read from the look-ahead policy's feature there: not the environment model's f_reward. Planted bugs caught:
    the environment model's reward kept; the head read at the next state instead of the one the action is taken
    in."""
    d, world, eps, vocab = synth
    cfg = smoke(d, progress=True, depth=2)
    model = progress_agent(vocab, cfg, world.feature_dim).eval()
    env = E.R2RBatch(world, eps["train"], 5, max_steps=cfg.max_steps)
    obs = env.reset(np.arange(5))
    tensor = lambda x, dt=torch.float32: torch.as_tensor(x, dtype=dt)  # noqa: E731
    words, mask = model.encoder(tensor(obs["instr"], torch.long), tensor(obs["instr_len"], torch.long))
    s, h = tensor(obs["feature"]), torch.randn(5, cfg.hidden)
    c, feat = torch.randn_like(h), torch.randn(5, 2 * cfg.hidden)
    with torch.no_grad():
        states, rewards, actions = model.lookahead.imagine(model.policy, words, mask, s, h, c, feat=feat,
                                                           progress=model.progress)
        want0 = rpa.progress_rewards(model.progress, feat, s)[:, :cfg.J]  # (B, J) the head's reward of action j
        torch.testing.assert_close(rewards[:, :, 0], want0)
        f1, _, _ = model.policy.step(words, mask, states[:, :, 0], actions[:, :, 0], h[:, None].expand(5, cfg.J, -1),
                                     c[:, None].expand(5, cfg.J, -1))
        want1 = rpa.progress_rewards(model.progress, f1, states[:, :, 0], actions[:, :, 1])
        torch.testing.assert_close(rewards[:, :, 1], want1)
        env_r = model.lookahead.env_model(s[:, None], actions[:, :, 0])[1]
        assert not torch.allclose(env_r, rewards[:, :, 0])


def test_l_progress_by_hand():
    """losses' l_progress: per step the mean over actions of the squared error, summed over the running episodes,
    divided by their number, summed over steps (J_sl's normalisation), weighted by progress_weight. By hand: two
    steps, two episodes, the second ended at step 1; mean squared errors (1, 0) at step 0 and (2, ended) at step 1.
    Planted bugs caught: ended episodes counted; the mean over all steps."""
    cfg = rpa.make_config("smoke", progress=True, progress_weight=0.5)
    T, B = 2, 2
    roll = {"logits": torch.zeros(T, B, rpa.A), "actions": torch.zeros(T, B, dtype=torch.long),
            "teacher": torch.zeros(T, B, dtype=torch.long), "active": torch.tensor([[1.0, 1.0], [1.0, 0.0]]),
            "dist": torch.tensor([[5.0, 5.0], [4.0, 5.0], [4.0, 5.0]]),
            "progress": torch.zeros(T, B, rpa.A), "progress_label": torch.zeros(T, B, rpa.A)}
    roll["progress_label"][0, 0, 0] = np.sqrt(6.0)  # mean over A of the squared error: 6 / 6 = 1
    roll["progress_label"][1, 0, 4] = np.sqrt(12.0)  # 12 / 6 = 2
    roll["progress_label"][1, 1, 4] = 100.0  # ended: not counted
    _, terms = rpa.losses(cfg, roll, 0, rl=True)
    # step 0: (1 + 0) / 2 running = 0.5; step 1: 2 / 1 running = 2; sum 2.5
    assert terms["progress"] == pytest.approx(2.5)
    loss_with, _ = rpa.losses(cfg, roll, 0, rl=True)
    loss_without, _ = rpa.losses(rpa.make_config("smoke"), {k: v for k, v in roll.items()
                                                            if not k.startswith("progress")}, 0, rl=True)
    assert (loss_with - loss_without).item() == pytest.approx(0.5 * 2.5, rel=1e-5)


@pytest.mark.parametrize("phase,imagination", [("rpa", "zeros"), ("rl", "learned")])
def test_the_controls_train_the_progress_head_as_an_auxiliary_loss(phase, imagination, synth, tmp_path):
    """The variant's controls: tau' = 0 (phase rpa, imagination zeros) and model-free RL (phase rl) with
    Config.progress train the progress head by l_progress (its weights change, the log has the term), and
    l_progress reaches the language encoder and the recurrent policy (the auxiliary loss shapes the shared
    features) but, with tau' = 0, not the look-ahead. Planted bugs caught: the head's term left out of the loss with
    tau' = 0; its feature detached."""
    d, world, eps, vocab = synth
    cfg = smoke(d, progress=True, imagination=imagination, iters=2, batch_size=4, val_every=100, val_max=4,
                val_last_k=0)
    model = progress_agent(vocab, cfg, world.feature_dim, rpa_=phase == "rpa").train()
    init = copy.deepcopy(model.state_dict())
    env = E.R2RBatch(world, eps["train"], 4, seed=0, max_steps=cfg.max_steps)
    roll = rpa.rollout(model, env, env.reset(), "sample", CPU)
    loss, terms = rpa.losses(cfg, roll, 0, rl=True, model=model)
    assert terms["progress"] > 0
    err = ((roll["progress"] - roll["progress_label"]) ** 2).mean(-1)
    l_progress = ((err * roll["active"]).sum(1) / roll["active"].sum(1).clamp(min=1)).sum()
    model.zero_grad()
    l_progress.backward(retain_graph=True)
    grads = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert {"progress.fc1.weight", "encoder.embedding.weight", "policy.lstm.weight_ih"} <= grads
    assert not any(n.startswith(("lookahead.", "predictor.")) for n in grads)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert not torch.equal(model.state_dict()["progress.fc1.weight"], init["progress.fc1.weight"])


def test_the_study_s_measure_validates_the_last_k_iterations():
    """runs.validates: every val_every, at the end, and the last val_last_k at iters - j * val_last_every; the cpu
    preset's measure is four validations 50 apart over the last 150 iterations of a stage (README, "The
    measure"). Planted bug caught: K + 1 validations at the end (<= instead of <)."""
    cfg = rpa.make_config("cpu", iters=1000)
    assert [i for i in range(1, 1001) if runs.validates(cfg, i)] == [250, 500, 750, 850, 900, 950, 1000]
    assert [i for i in range(1, 2001) if runs.validates(rpa.make_config("cpu"), i)][-4:] == [1850, 1900, 1950, 2000]
    assert rpa.make_config("cpu").val_last_k == report.LAST_K  # the report averages what the preset validates
    off = rpa.make_config("cpu", val_last_k=0)
    assert [i for i in range(1, 2001) if runs.validates(off, i)] == [250 * k for k in range(1, 9)]
