"""Returns and losses (Sec. 3.5, Alg. 1 lines 20-22): the reward r_t = D(s_t) - D(s_{t+1}) (Eq. 10), the
discounted return R_t = sum_{t' >= t} gamma^{t'-t} r_{t'} (Eq. 11), Table 2's four rewards (Global Distance,
Success, Discounted, Discounted & Success), J_sl (Eq. 9), REINFORCE with its baseline b_t (Eqs. 12-13),
l_policy = - w_SL J_sl - (1 - w_SL) J_rl and w_SL's schedule. Each test names, in its docstring, the planted bug
it was seen to catch; the hand values are written out as the arithmetic they come from."""
import dataclasses
import math

import pytest
import torch

from conftest import agent, smoke
import env_r2r as E
import rpa

CPU = torch.device("cpu")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


G = 0.95  # gamma of every preset


L4, L2, L1 = math.log(0.4), math.log(0.2), math.log(0.1)  # log-probabilities of the tiny batch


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
# The RL term of RPA (Eq. 13) on the look-ahead's trainable parts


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


# ----------------------------------------------------------------------------------------------------------
# Returns, Table 2's rewards and w_SL on the smoke preset (Eq. 11)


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
    got = lambda reward: rpa.returns(dataclasses.replace(cfg, reward=reward), dist, active)[:, 0].tolist()  # noqa: E731
    assert got("global") == [6.0, 6.0, 6.0]
    assert got("success") == [1.0, 1.0, 1.0]
    g = cfg.gamma
    assert got("discounted") == pytest.approx([2 + g * 1 + g * g * 3, 1 + g * 3, 3.0])
    assert got("discounted_success") == pytest.approx([2 + g * 1 + g * g * 4, 1 + g * 4, 4.0])


def test_w_sl_decays_from_one_to_its_floor():
    cfg = rpa.make_config("paper", w_sl_T=100.0)
    w = [rpa.w_sl(cfg, i) for i in range(0, 2000, 10)]
    assert w[0] == 1.0 and min(w) >= cfg.w_sl_floor and w[-1] == cfg.w_sl_floor
    assert all(a >= b for a, b in zip(w, w[1:]))
