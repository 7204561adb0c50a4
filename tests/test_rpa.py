"""rpa.py on the smoke preset, in-process: module sizes, losses, returns, schedules, look-ahead, phases."""
import dataclasses
import math
import os

import numpy as np
import pytest
import torch

import env_r2r as E
from support import bench
import rpa
from support import runs as R

DATA = os.environ.get("R2R_DATA", "")
needs_data = pytest.mark.skipif(not os.path.isfile(os.path.join(DATA, "connectivity", "scans.txt")),
                                reason="needs the R2R data ($R2R_DATA)")


@pytest.fixture(scope="module")
def data():
    """A world over val_seen and val_unseen (the smoke phases train on val_seen to stay fast)."""
    cfg = rpa.make_config("smoke")
    world, eps, vocab = R.load_splits(cfg, ["val_seen", "val_unseen"])
    return cfg, world, eps, vocab


def n_params(module):
    return sum(p.numel() for p in module.parameters())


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


def test_discounted_return_equals_a_direct_loop():
    r = torch.tensor([[1.0, 0.5], [-2.0, 0.0], [0.25, 3.0]])  # (T, B)
    R = rpa.discount(r, 0.95)
    for b in range(2):
        for t in range(3):
            want = sum(0.95 ** k * r[t + k, b].item() for k in range(3 - t))
            assert R[t, b].item() == pytest.approx(want, abs=1e-6)


def test_the_four_rewards_of_table_2():
    dist = torch.tensor([[8.0], [6.0], [5.0], [2.0]])  # D(s_0..s_3) of one episode of 3 actions, success at 2 m
    active = torch.ones(3, 1)
    cfg = rpa.make_config("smoke")
    got = lambda reward: rpa.returns(dataclass_replace(cfg, reward=reward), dist, active)[:, 0].tolist()  # noqa: E731
    assert got("global") == [6.0, 6.0, 6.0]
    assert got("success") == [1.0, 1.0, 1.0]
    g = cfg.gamma
    assert got("discounted") == pytest.approx([2 + g * 1 + g * g * 3, 1 + g * 3, 3.0])
    assert got("discounted_success") == pytest.approx([2 + g * 1 + g * g * 4, 1 + g * 4, 4.0])


def dataclass_replace(cfg, **kw):
    import dataclasses
    return dataclasses.replace(cfg, **kw)


def test_w_sl_decays_from_one_to_its_floor():
    cfg = rpa.make_config("paper", w_sl_T=100.0)
    w = [rpa.w_sl(cfg, i) for i in range(0, 2000, 10)]
    assert w[0] == 1.0 and min(w) >= cfg.w_sl_floor and w[-1] == cfg.w_sl_floor
    assert all(a >= b for a, b in zip(w, w[1:]))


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


@needs_data
def test_one_step_lowers_the_loss_on_a_fixed_batch(data):
    cfg, world, eps, vocab = data
    cfg = dataclass_replace(cfg, dropout=0.0, lr=1e-2)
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


@needs_data
def test_checkpoint_round_trip_gives_identical_greedy_actions(data, tmp_path):
    cfg, world, eps, vocab = data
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


@needs_data
def test_environment_model_losses_go_down(data, tmp_path):
    cfg, world, eps, vocab = data
    cfg = dataclass_replace(cfg, env_iters=30, env_lr=1e-3, val_every=30, ckpt_every=30)
    rpa.train_envmodel(cfg, world, eps["val_seen"], {"val_unseen": eps["val_unseen"]}, vocab, str(tmp_path / "em"),
                       quiet=True)
    rows = [rpa.json.loads(x) for x in open(tmp_path / "em" / "log.jsonl")]
    assert len(rows) == 30 and "val" in rows[-1]
    assert np.mean([r["l_transition"] for r in rows[-5:]]) < 0.5 * np.mean([r["l_transition"] for r in rows[:5]])
    assert all(math.isfinite(r["l_reward"]) for r in rows)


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


@needs_data
def test_bench_gives_each_phase_its_float32_floor():
    """Each phase's float32 floor; with plain, each phase also beside its plain forms (LanguageEncoder.fast and
    RecurrentPolicy.fast off)."""
    cfg = rpa.make_config("smoke")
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


def test_export_refuses_a_language_environment_model(tmp_path, capsys):
    """infer_numpy.py has no language environment model: rpa.py export says so in one line, exit 2, and writes
    nothing. Planted bug caught: the check removed (an .npz that infer_numpy.py cannot run is written)."""
    cfg, F = rpa.make_config("smoke", env_language=True), 16
    vocab = ["<pad>", "<unk>", "<eos>"] + ["w%d" % i for i in range(20)]
    agent = rpa.Agent(len(vocab), F, cfg, rpa=True)
    ckpt, out = str(tmp_path / "rpa.pt"), tmp_path / "rpa.npz"
    R.save_checkpoint(ckpt, phase="rpa", model=agent.state_dict(), config=dataclasses.asdict(cfg), iteration=0,
                      vocab=vocab, feature_dim=F, notes={})
    assert rpa.main(["export", ckpt, str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "env_language" in err[0] and err[0].startswith("error:")
    assert not out.exists() and not list(tmp_path.glob("*.tmp*"))
