"""The look-ahead module (Sec. 3.3, Fig. 2b, Alg. 1 lines 12-13): J rollouts of depth M in imagination, each
starting with action j and going on with the policy's greedy actions, encoded by the trajectory encoder into
tau'_j, which the action predictor reads beside [h_t; c_t] (Sec. 3.4, App. B); the control tau' = 0
(--imagination zeros; the untrained control is a train.sh stage, test_train_sh.py); and support/imagine.py:
the oracle look-ahead against the simulator stepped by hand, a perfect environment model against the oracle,
the per-depth figures by hand, and the command line. Each test names, in its docstring, the planted bugs it
was seen to catch."""
import copy
import dataclasses
import json
import os
import warnings

import numpy as np
import pytest
import torch

from conftest import smoke
import conftest
import env_r2r as E
import rpa
from support import imagine
from support import runs as R

CPU = torch.device("cpu")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------------------------------------
# support/imagine.py: the oracle look-ahead against the simulator, a perfect environment model against the
# oracle, the per-depth figures, the command line


class Reading(torch.nn.Module):
    """A trajectory encoder's LSTMCell that records each input it reads, the imagined steps, in `reads`."""

    def __init__(self, cell, reads):
        super().__init__()
        self.cell, self.hidden_size, self.reads = cell, cell.hidden_size, reads

    def forward(self, x, hc):
        self.reads.append(x.detach().clone())
        return self.cell(x, hc)


def spread_agent(vocab, cfg, feature_dim, seed=0, tau_scale=1.0):
    """An RPA agent whose greedy actions vary with the state (its policy reads s_t with 20 times its initial
    weights, its head has 4 times its own) and, with tau_scale, with tau' (the action predictor's weights on it)."""
    torch.manual_seed(seed)
    model = rpa.Agent(len(vocab), feature_dim, cfg, rpa=True).eval()
    with torch.no_grad():
        model.policy.lstm.weight_ih[:, cfg.hidden:cfg.hidden + feature_dim] *= 20.0
        model.policy.head.fc1.weight.mul_(4.0)
        model.policy.head.fc2.weight.mul_(4.0)
        model.predictor.fc1.weight[:, :cfg.J * cfg.traj_hidden] *= tau_scale
    return model


def moved(env, n):
    """env.reset on the first n episodes, then forward and a turn, so that the batch starts from varied poses."""
    env.reset(np.arange(n))
    env.step(np.full(n, E.FORWARD))
    return env.step(np.arange(n) % 2)  # left or right


def decision_inputs(model, obs):
    """The look-ahead's inputs at a decision: word features, mask, s_t, and the policy's state after reading s_t."""
    words, mask = model.encoder(torch.as_tensor(obs["instr"]), torch.as_tensor(obs["instr_len"]))
    s = torch.as_tensor(obs["feature"])
    h = torch.randn(len(s), model.cfg.hidden)
    return words, mask, s, h, torch.randn_like(h)


def test_oracle_imagines_what_the_simulator_gives_for_the_actions_it_takes(synth):
    """The oracle's imagined steps, read where its trajectory encoder reads them, are the features and rewards
    D(s) - D(s') of an R2RBatch stepped by hand from the same poses along the same actions (action j, then the
    look-ahead policy's argmax), depth 3. Planted bugs caught: the reward's sign flipped; the rollout's pose not
    carried to the next step (depth 2 from the old pose); the feature read at the pose before the action; every
    rollout starting with the same action; the trajectory encoder reading the steps in reverse."""
    d, world, eps, vocab = synth
    cfg = rpa.make_config("smoke", data_dir=d, depth=3)
    B, J, M, F = 6, cfg.J, cfg.depth, world.feature_dim
    model = spread_agent(vocab, cfg, F)
    env = E.R2RBatch(world, eps["train"], B, max_steps=cfg.max_steps)
    obs = moved(env, B)
    oracle = imagine.with_oracle(model, env, "goal_distance").lookahead
    reads, taken = [], [torch.arange(J).expand(B, J)]

    oracle.traj_encoder = Reading(oracle.traj_encoder, reads)
    model.policy.head.register_forward_hook(lambda mod, inp, out: taken.append(out.argmax(-1)))
    with torch.no_grad():
        oracle(model.policy, *decision_inputs(model, obs))
    assert len(reads) == M and len(taken) == M
    hand = E.R2RBatch(world, eps["train"], B * J, max_steps=100)
    hand.reset(np.repeat(env.idx, J))
    hand.vp, hand.view = np.repeat(env.vp, J), np.repeat(env.view, J)
    before, vps = hand.observe(), [hand.vp]
    for k in range(M):
        after = hand.step(taken[k].reshape(-1).numpy())
        hand.ended[:] = False  # an imagined stop ends nothing: the next action moves on from there
        x = reads[k].view(B * J, F + 1)
        np.testing.assert_array_equal(x[:, :F].numpy(), after["feature"])
        np.testing.assert_allclose(x[:, F].numpy(), before["distance"] - after["distance"], atol=1e-5)
        before = after
        vps.append(hand.vp)
    assert (vps[1] != vps[0]).any() and (vps[3] != vps[1]).any()  # some rollouts move, at depth 1 and later
    assert (reads[0][:, F] != 0).any() and not torch.equal(taken[1], taken[2])
    words, mask, s, h, c = decision_inputs(model, obs)
    with pytest.raises(RuntimeError, match="not the environment"):  # a state that is not env's: refused
        oracle(model.policy, words, mask, s + 1, h, c)


class Perfect(torch.nn.Module):
    """A perfect environment model: it finds each state's pose by its feature (unique in the test's world) and
    returns the true next feature and reward D(s) - D(s'), the goals those of env's episodes."""

    def __init__(self, env):
        super().__init__()
        self.env, self.table = env, torch.as_tensor(env.world.feats.reshape(-1, env.world.feature_dim))

    def forward(self, s, a, g=None):
        w, goal = self.env.world, self.env.goal[:, None]
        s = s.expand(*a.shape, s.shape[-1])
        z = torch.cdist(s.reshape(-1, s.shape[-1]), self.table).argmin(-1).reshape(a.shape).numpy()
        assert torch.equal(self.table[z], s)  # the pose is found exactly
        z1 = w.transition[z, a.numpy()]
        r = w.distance(z // E.N_VIEWS, goal) - w.distance(z1 // E.N_VIEWS, goal)
        return self.table[z1], torch.as_tensor(r, dtype=torch.float32)


@pytest.fixture
def unique_world(synth):
    """The synthetic world with a random feature per state, so that a feature names its pose."""
    d, world, eps, vocab = synth
    w = copy.copy(world)
    w.feats = np.random.default_rng(0).random(world.feats.shape, dtype=np.float32)
    return d, w, eps, vocab


def test_a_perfect_environment_model_gives_the_oracle_s_tau(unique_world):
    """rpa.LookAhead with a perfect environment model gives the oracle's tau' once the oracle holds the agent's
    look-ahead weights (and not without them). Planted bugs caught: the trajectory encoder's weights not copied into
    the oracle; the look-ahead policy fed the first imagined state at every later step; the reward's sign
    flipped; the pose not carried."""
    d, world, eps, vocab = unique_world
    cfg = rpa.make_config("smoke", data_dir=d, depth=3)
    B, J, M = 6, cfg.J, cfg.depth
    model = spread_agent(vocab, cfg, world.feature_dim)
    env = E.R2RBatch(world, eps["train"], B, max_steps=cfg.max_steps)
    obs = moved(env, B)
    words, mask, s, h, c = decision_inputs(model, obs)
    with torch.no_grad():
        own = model.lookahead(model.policy, words, mask, s, h, c)
        oracle = imagine.with_oracle(model, env, "goal_distance")
        states = imagine.with_oracle(model, env, "true_states")  # the perfect model's own rewards are the true ones
        fresh = imagine.OracleLookAhead(world.feature_dim, cfg, len(vocab))  # its own initial weights
        fresh.env = env
        model.lookahead.env_model = Perfect(env)
        perfect = model.lookahead(model.policy, words, mask, s, h, c)
        torch.testing.assert_close(oracle.lookahead(oracle.policy, words, mask, s, h, c), perfect)
        states.lookahead.env_model = Perfect(env)
        torch.testing.assert_close(states.lookahead(states.policy, words, mask, s, h, c), perfect)
        assert not torch.allclose(fresh(model.policy, words, mask, s, h, c), perfect, atol=1e-3)
        assert not torch.allclose(perfect, own, atol=1e-3)  # the perfect model imagines otherwise than the agent's


def test_recorded_imagination_of_a_perfect_model_is_the_truth(unique_world):
    """imagine.imagination over the val_seen episodes with a perfect environment model: every imagined reward is
    the true one and every next-state error 0 (the copy of s_t is not), one record per action taken, and the
    first decision's probabilities are the rollout's softmax with tau' and Agent.act's with cfg.imagination
    zeros. Planted bugs caught: the true rollout replayed along other actions than the look-ahead's, or from
    another pose than the agent's; the true reward's sign flipped; the tau' = 0 probabilities taken from the
    agent itself; the decisions of ended episodes recorded."""
    d, world, eps, vocab = unique_world
    cfg = rpa.make_config("smoke", data_dir=d, max_steps=6)
    model = spread_agent(vocab, cfg, world.feature_dim, seed=1, tau_scale=30.0)  # some episodes stop early
    blind = rpa.Agent(len(vocab), world.feature_dim, dataclasses.replace(cfg, imagination="zeros"), rpa=True).eval()
    blind.load_state_dict(model.state_dict())
    env = E.R2RBatch(world, eps["val_seen"], 4, max_steps=cfg.max_steps)
    model.lookahead.env_model = Perfect(env)
    rec, results = imagine.imagination(model, env, 4, CPU)
    assert len({len(r["trajectory"]) for r in results[:4]}) > 1  # episodes of a batch that end at different steps
    assert len(rec["step"]) == sum(len(r["trajectory"]) - 1 for r in results) == len(rec["episode"])
    assert rec["step"][0] == 0 and rec["episode"][0] == 0 and (np.diff(rec["episode"]) >= 0).all()
    np.testing.assert_allclose(rec["r_imagined"], rec["r_true"], atol=1e-5)
    np.testing.assert_allclose(rec["state_error"], 0, atol=1e-10)
    assert (rec["copy_error"] > 0).any() and (rec["r_true"] != 0).any()
    rows = imagine.per_depth(rec)
    assert rows[0]["reward_pearson"] == pytest.approx(1.0)  # (a depth where every true reward is 0 has none)
    assert all(r["reward_pearson"] in (None, pytest.approx(1.0)) and r["state_error"] < 1e-10 for r in rows)
    obs = env.reset(np.arange(4))  # the first decision of episode 0, by hand
    words, mask = model.encoder(torch.as_tensor(obs["instr"]), torch.as_tensor(obs["instr_len"]))
    h = torch.zeros(4, cfg.hidden)
    args = (words, mask, torch.as_tensor(obs["feature"]), torch.full((4,), rpa.START), h, h)
    with torch.no_grad():
        for key, agent in (("p_tau", model), ("p_zeros", blind)):
            p = imagine.probabilities(agent.act(*args)[0], obs["can_forward"])[0]
            np.testing.assert_allclose(rec[key][0], p, atol=1e-6)
    assert not np.allclose(rec["p_tau"], rec["p_zeros"], atol=1e-3)


def test_per_depth_figures_by_hand():
    """Two decisions, J = 2 rollouts, M = 2, F = 2. s_t = (1, 3); the true next states are (0, 0) at depth 1 and
    (1, 1) at depth 2, the imagined ones (0, 2) and (1, 1): state errors (0 + 4) / 2 = 2 and 0, copy errors
    (1 + 9) / 2 = 5 and (0 + 4) / 2 = 2. True rewards 1, 2, 3, 4 at both depths; imagined 2, 4, 6, 8 at depth 1
    (Pearson 1, MSE (1 + 4 + 9 + 16) / 4 = 7.5) and 1, 3, 2, 4 at depth 2 (centred x = -1.5, -0.5, 0.5, 1.5,
    y = -1.5, 0.5, -0.5, 1.5: r = 4 / 5 = 0.8, MSE (0 + 1 + 1 + 0) / 4 = 0.5); a constant reward has no r.
    Planted bugs caught: the correlation pooled over the depths; the copy error against the imagined state;
    the errors summed rather than averaged over the features."""
    s = np.array([[1.0, 3.0], [1.0, 3.0]])  # (N, F)
    s_tr = np.zeros((2, 2, 2, 2))
    s_tr[:, :, 1] = 1.0
    s_im = s_tr.copy()
    s_im[:, :, 0, 1] = 2.0
    r_tr = np.array([[1.0, 2.0], [3.0, 4.0]])[..., None].repeat(2, -1)  # (N, J, M)
    r_im = np.stack([2 * r_tr[..., 0], np.array([[1.0, 3.0], [2.0, 4.0]])], -1)
    rec = imagine.compare(s, s_im, r_im, s_tr, r_tr)
    np.testing.assert_allclose(rec["state_error"][..., 0], 2.0)
    np.testing.assert_allclose(rec["state_error"][..., 1], 0.0)
    np.testing.assert_allclose(rec["copy_error"][..., 0], 5.0)
    np.testing.assert_allclose(rec["copy_error"][..., 1], 2.0)
    rows = imagine.per_depth(rec)
    assert [r["depth"] for r in rows] == [1, 2] and [r["n"] for r in rows] == [4, 4]
    assert rows[0]["reward_pearson"] == pytest.approx(1.0) and rows[1]["reward_pearson"] == pytest.approx(0.8)
    assert [r["reward_mse"] for r in rows] == pytest.approx([7.5, 0.5])
    assert [r["state_error"] for r in rows] == pytest.approx([2.0, 0.0])
    assert [r["copy_state_error"] for r in rows] == pytest.approx([5.0, 2.0])
    flat = dict(rec, r_true=np.ones_like(r_tr))
    assert [r["reward_pearson"] for r in imagine.per_depth(flat)] == [None, None]


def test_forward_first_step_by_hand():
    """The rollout that starts with forward (j = 4), depth 1, split by forward's availability: three decisions
    with forward available (imagined 2, 2, 2 against true 1, -1, 3: means 2 and 1, no correlation, r' being
    constant) and one without (imagined 0.5, true 0). Planted bugs caught: another rollout than forward's; the
    split inverted; depth 2 read; the correlation of an empty row computed (numpy warns)."""
    N, J, M = 4, 5, 2
    r_im, r_tr = np.full((N, J, M), 9.0), np.full((N, J, M), -9.0)  # other rollouts and depth 2: never read
    r_im[:, 4, 0], r_tr[:, 4, 0] = [2.0, 2.0, 2.0, 0.5], [1.0, -1.0, 3.0, 0.0]
    rec = {"r_imagined": r_im, "r_true": r_tr, "can_forward": np.array([True, True, True, False])}
    out = imagine.forward_first_step(rec)
    assert out["forward available"] == {"n": 3, "r_imagined_mean": 2.0, "r_true_mean": 1.0, "reward_pearson": None}
    assert out["forward not available"] == {"n": 1, "r_imagined_mean": 0.5, "r_true_mean": 0.0,
                                            "reward_pearson": None}
    r_im[:, 4, 0] = [1.0, 0.0, 2.0, 0.5]  # now r' = r / 2 + 0.5 where forward is available
    assert imagine.forward_first_step(rec)["forward available"]["reward_pearson"] == pytest.approx(1.0)
    rec["can_forward"][:] = True  # no decision without forward: its row is empty, with no numpy warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert imagine.forward_first_step(rec)["forward not available"] == {
            "n": 0, "r_imagined_mean": None, "r_true_mean": None, "reward_pearson": None}


def save_agent(path, agent, vocab, world, phase="rpa"):
    R.save_checkpoint(path, phase=phase, model=agent.state_dict(), config=dataclasses.asdict(agent.cfg), iteration=0,
                      vocab=vocab, feature_dim=world.feature_dim, notes={})


def test_command_line_writes_the_picture_and_the_figures_and_refuses_what_it_cannot_analyse(synth, tmp_path,
                                                                                           capsys):
    """imagine.py on a smoke RPA checkpoint over the synthetic val_unseen: a PNG and a JSON whose learned row is
    rpa.evaluate's metrics, with one decision per action taken, M depth rows, the oracle row labelled an
    analysis, and the decision asked for. Refused with one line and exit 2: an xe checkpoint, one of
    --imagination zeros, an --out-dir inside the data folder, a --decision past the last. Planted bugs caught:
    the learned row taken from the oracle's results; --decision ignored; the zeros check left out."""
    d, world, eps, vocab = synth
    cfg = rpa.make_config("smoke", data_dir=d)
    ckpt, out = str(tmp_path / "rpa.pt"), str(tmp_path / "out")
    agent = spread_agent(vocab, cfg, world.feature_dim, seed=2, tau_scale=10.0)  # its oracle acts otherwise
    save_agent(ckpt, agent, vocab, world)
    metrics, results = rpa.evaluate(agent, world, eps["val_unseen"], 100, CPU)
    assert imagine.main([ckpt, "--data-dir", d, "--out-dir", out, "--decision", "3"]) == 0
    assert "(reads the goal)" in capsys.readouterr().out
    with open(os.path.join(out, "imagination.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with open(os.path.join(out, "imagination.json")) as f:
        res = json.load(f)
    assert res["split"] == "val_unseen" and res["episodes"] == len(eps["val_unseen"]) == 4
    assert res["decisions"] == sum(len(r["trajectory"]) - 1 for r in results)
    oracle = res["oracles"]["goal_distance"]
    assert res["learned"] == pytest.approx(metrics) and oracle["NE"] != metrics["NE"]  # the oracle acts otherwise
    assert {k: v["label"] for k, v in res["oracles"].items()} == imagine.ORACLES
    assert all({"SR", "SPL", "NE"} <= set(m) for m in res["oracles"].values())
    assert [r["depth"] for r in res["per_depth"]] == [1, 2]
    assert all(r["n"] == res["decisions"] * cfg.J for r in res["per_depth"])
    dec = res["decision"]
    assert dec["index"] == 3 and len(dec["actions"]) == cfg.J and len(dec["r_true"][0]) == cfg.depth
    assert [row[0] for row in dec["actions"]] == list(E.ACTIONS[:cfg.J])
    assert sum(dec["p_tau"]) == pytest.approx(1.0) and sum(dec["p_zeros"]) == pytest.approx(1.0)
    save_agent(str(tmp_path / "xe.pt"), rpa.Agent(len(vocab), world.feature_dim, cfg), vocab, world, phase="xe")
    zeros = rpa.Agent(len(vocab), world.feature_dim, dataclasses.replace(cfg, imagination="zeros"), rpa=True)
    save_agent(str(tmp_path / "zeros.pt"), zeros, vocab, world)
    for argv, why in (([str(tmp_path / "xe.pt"), "--out-dir", out], "is a xe checkpoint; expected rpa"),
                      ([str(tmp_path / "zeros.pt"), "--out-dir", out], "--imagination zeros"),
                      ([ckpt, "--out-dir", os.path.join(d, "x")], "which this command reads"),
                      ([ckpt, "--out-dir", out, "--decision", "999"], "--decision 999: there are")):
        assert imagine.main(argv + ["--data-dir", d]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: ") and why in err[-1], err
    with pytest.raises(SystemExit) as ex:
        imagine.main(["--help"])
    assert ex.value.code == 0 and "negative control" in capsys.readouterr().out


def test_envmodel_swaps_in_another_environment_model_and_keeps_the_rest(synth, tmp_path, capsys):
    """imagine.py --envmodel: the agent analysed holds the given environment model's weights (a language one in a
    language-free RPA, its config fields with it) and every other weight of the RPA checkpoint; the JSON names
    it; an xe checkpoint as --envmodel is refused in one line, exit 2. Planted bugs caught: the config fields
    not copied (the language model's weights do not load); the old environment model's weights kept."""
    d, world, eps, vocab = synth
    cfg = rpa.make_config("smoke", data_dir=d)
    agent = spread_agent(vocab, cfg, world.feature_dim, seed=2)
    ckpt_path, em_path, out = str(tmp_path / "rpa.pt"), str(tmp_path / "em.pt"), str(tmp_path / "out")
    save_agent(ckpt_path, agent, vocab, world)
    torch.manual_seed(5)
    lang = dataclasses.replace(cfg, env_language=True, p_human=0.5)
    em = rpa.EnvironmentModel(world.feature_dim, lang, len(vocab))
    R.save_checkpoint(em_path, phase="envmodel", model=em.state_dict(), config=dataclasses.asdict(lang),
                      iteration=0, vocab=vocab, feature_dim=world.feature_dim, notes={})
    ckpt = R.load_checkpoint(ckpt_path, rpa.Config, ("rpa",))
    swapped = rpa.agent_from_checkpoint(imagine.with_envmodel(ckpt, R.load_checkpoint(em_path, rpa.Config)))
    assert swapped.cfg.env_language and swapped.cfg.p_human == 0.5 and swapped.cfg.hidden == cfg.hidden
    for k, v in swapped.state_dict().items():
        want = em.state_dict()[k[len("lookahead.env_model."):]] if k.startswith("lookahead.env_model.") \
            else agent.state_dict()[k]
        assert torch.equal(v, want), k
    assert imagine.main([ckpt_path, "--envmodel", em_path, "--data-dir", d, "--out-dir", out]) == 0
    assert "with --envmodel (not a result)" in capsys.readouterr().out
    with open(os.path.join(out, "imagination.json")) as f:
        assert json.load(f)["envmodel"] == em_path
    assert imagine.main([ckpt_path, "--envmodel", ckpt_path, "--data-dir", d, "--out-dir", out]) == 2
    assert "expected envmodel" in capsys.readouterr().err.strip().splitlines()[-1]


# ----------------------------------------------------------------------------------------------------------
# rpa.LookAhead (Sec. 3.3, Alg. 1 lines 12-13): J rollouts of depth M in imagination, the trajectory
# encoder, and the control tau' = 0


def test_batched_look_ahead_equals_one_rollout_at_a_time():
    """All B x J imagined rollouts in one pass give the same tau as each rollout computed alone."""
    torch.manual_seed(0)
    cfg, V, F, B, L = rpa.make_config("smoke"), 50, 128, 4, 6
    agent = rpa.Agent(V, F, cfg, rpa=True).eval()
    with torch.no_grad():
        text = agent.encoder(torch.randint(3, V, (B, L)), torch.tensor([6, 5, 3, 1]))
        s, h, m = torch.rand(B, F), torch.randn(B, cfg.hidden), torch.randn(B, cfg.hidden)
        tau = agent.lookahead(agent.policy, *text, s, h, m).view(B, cfg.J, -1)
        for b in range(B):
            tb = tuple(x[b: b + 1] for x in text)
            for j in range(cfg.J):
                a, s_j, hj, mj, xs = torch.tensor([[j]]), s[b: b + 1, None], h[b: b + 1, None], m[b: b + 1, None], []
                for d in range(cfg.depth):
                    s_j, r_j = agent.lookahead.env_model(s_j, a)
                    xs.append(torch.cat([s_j, r_j[..., None]], -1)[:, 0])
                    if d + 1 < cfg.depth:
                        feat, hj, mj = agent.policy.step(*tb, s_j, a, hj, mj)
                        a = agent.policy.head(feat).argmax(-1)
                hh = cc = torch.zeros(1, cfg.traj_hidden)
                for x in xs:
                    hh, cc = agent.lookahead.traj_encoder(x, (hh, cc))
                torch.testing.assert_close(tau[b, j], hh[0], atol=1e-5, rtol=1e-5)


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

    model.lookahead.traj_encoder = Reading(model.lookahead.traj_encoder, reads)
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


def test_the_control_without_imagination_feeds_zeros_as_tau_and_trains_what_rpa_trains(synth):
    """--imagination zeros: the look-ahead never runs, the predictor reads tau' = 0 beside [h_t; c_t], and the
    parameters that learn are RPA's (the trajectory encoder, which reads nothing, gets no gradient). Planted
    bugs caught: the look-ahead still run; tau' left out of the predictor's input instead of zeroed."""
    d, world, eps, vocab = synth
    cfg = smoke(d, max_steps=10, imagination="zeros")
    model, full = conftest.agent(vocab, cfg, rpa_=True).train(), conftest.agent(vocab, smoke(d, max_steps=10), rpa_=True)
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


def test_the_negative_control_reads_another_goal_of_the_same_building(unique_world):
    """imagine.other_goals gives each episode the goal of another episode in its building, another viewpoint where
    the building has one; the other_goal oracle is the goal_distance oracle toward those goals: given the episodes'
    own goals it gives the same tau', given the others another. Planted bugs caught: a goal from another building;
    the other_goal oracle reading the episode's own goal."""
    d, world, eps, vocab = unique_world
    cfg = rpa.make_config("smoke", data_dir=d, depth=3)
    episodes, B = eps["train"], 6
    other = imagine.other_goals(episodes)
    scan_of = np.array(episodes.scans)
    for i in range(len(episodes)):
        same = np.flatnonzero(scan_of == scan_of[i])
        assert other[i] in episodes.goal[same]
        assert other[i] != episodes.goal[i] or (episodes.goal[same] == episodes.goal[i]).all()
    assert (other != episodes.goal).any()
    model = spread_agent(vocab, cfg, world.feature_dim)
    env = E.R2RBatch(world, episodes, B, max_steps=cfg.max_steps)
    obs = moved(env, B)
    inputs = decision_inputs(model, obs)
    with torch.no_grad():
        goal = imagine.with_oracle(model, env, "goal_distance")
        control = imagine.with_oracle(model, env, "other_goal")
        tau_goal, tau_other = (m.lookahead(model.policy, *inputs) for m in (goal, control))
        control.lookahead.goals = episodes.goal
        torch.testing.assert_close(control.lookahead(model.policy, *inputs), tau_goal)
    assert (other[env.idx] != env.goal).any() and not torch.allclose(tau_other, tau_goal, atol=1e-4)
