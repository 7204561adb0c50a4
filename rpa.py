"""RPA: Reinforced Planning Ahead for vision-and-language navigation (Wang, Xiong, Wang and Wang, ECCV 2018).

One file, in the paper's order: Config and presets; the modules of Figure 2 (language encoder, recurrent
policy, environment model, look-ahead module with its trajectory encoder, the agent with its action
predictor); returns and the mixed loss; rollouts; the two training phases of Algorithm 1 (environment model
learning, policy learning). The plumbing (config checks, checkpoints, run directories, bench, CLI) follows.

    python rpa.py train --phase xe --feedback sample --preset cpu --out runs/cpu/xe_sample
    python rpa.py train --phase rl --preset cpu --init runs/cpu/xe_sample/last.pt --out runs/cpu/rl
    python rpa.py train --phase envmodel --preset cpu --out runs/cpu/envmodel
    python rpa.py train --phase rpa --preset cpu --envmodel runs/cpu/envmodel/last.pt --init runs/cpu/rl/last.pt \
        --out runs/cpu/rpa
    python rpa.py eval runs/cpu/rpa/best.pt --split val_unseen
    python rpa.py export runs/cpu/rpa/best.pt rpa.npz

Shape legend: B batch, L words, H hidden, F state features, J look-ahead rollouts, M look-ahead depth,
A actions (6), T steps, K rows per episode (1 on the model-free path, J in imagination).
"""
import argparse
import ast
import dataclasses
import fcntl
import inspect
import io
import json
import math
import os
import pickle
import sys
import textwrap
import time
import warnings

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import env_r2r as E

A = E.N_ACTIONS
START = A  # the <start> token of the previous-action embedding


# ----------------------------------------------------------------------------------------------------------
# Config: the defaults are the paper's appendix


@dataclasses.dataclass
class Config:
    features: str = "geometry"
    """state s_t: geometry (offline, from the graphs; the default here), none (zeros), resnet:PATH (the paper's)"""
    data_dir: str = ""
    """R2R data folder (empty: $R2R_DATA, else ./data/r2r)"""
    seed: int = 0
    """the one seed of a run: torch, the data order and the random-teacher actions derive from it"""
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda"""
    batch_size: int = 100
    """episodes per iteration (appendix: 100)"""
    max_steps: int = 20
    """actions per episode (appendix: 20)"""
    word_emb: int = 256
    """word embedding size of the language encoder (appendix: 256)"""
    enc_hidden: int = 512
    """language encoder LSTM size (appendix: 512)"""
    hidden: int = 512
    """recurrent policy LSTM size H, also the size of the word features w_i (appendix: 512)"""
    action_emb: int = 32
    """previous-action embedding of the recurrent policy (appendix: 32)"""
    dropout: float = 0.5
    """dropout on word embeddings and on the policy feature [h_t; c_t] (appendix: 0.5)"""
    lr: float = 1e-4
    """Adam learning rate of policy learning (appendix: 1e-4)"""
    weight_decay: float = 5e-4
    """Adam's L2 weight decay, coupled as in the original R2R code (appendix: 5e-4; the cpu preset uses 0)"""
    clip: float = 5.0
    """gradient clipping norm (appendix: 5)"""
    iters: int = 40000
    """iterations of a policy-learning phase: xe, rl or rpa (appendix: 40,000)"""
    feedback: str = "sample"
    """xe phase: teacher (feed the teacher's action) or sample (student forcing: sample, supervise with the teacher)"""
    reward: str = "discounted_success"
    """rl / rpa reward (Table 2): global, success, discounted, discounted_success (the paper's choice)"""
    gamma: float = 0.95
    """discount of the immediate rewards (appendix: 0.95)"""
    success_reward: float = 1.0
    """success bonus (NE < 3 m) of the success rewards; the paper gives no value (our choice)"""
    w_sl_floor: float = 0.15
    """lower bound of the supervised-loss weight w_SL (appendix: 0.15)"""
    w_sl_T: float = 10000.0
    """decay constant T of w_SL = 0.1 + 0.9 exp(-iteration / T) (the paper gives none; our choice per preset)"""
    env_iters: int = 5000
    """iterations of environment model learning (the paper's Figure 3 settles after about 500)"""
    env_lr: float = 1e-5
    """Adam learning rate of environment model learning (appendix: 1e-5)"""
    env_action_emb: int = 256
    """action embedding of the environment model (appendix: 256)"""
    env_proj: int = 512
    """size of the environment model's projection f_proj (appendix: 512)"""
    env_dropout: float = 0.5
    """dropout on f_proj's output while the environment model learns (appendix: 0.5)"""
    env_residual: bool = False
    """f_transition predicts the change s'_{t+1} - s_t (True) or s'_{t+1} through a sigmoid (False, the paper's)"""
    p_human: float = 0.95
    """randomized teacher: probability of the teacher's action, else a uniform random action (appendix: 0.95)"""
    reward_loss_weight: float = 0.001
    """weight of l_reward against l_transition (appendix: 1 and 0.001)"""
    J: int = 5
    """look-ahead rollouts, one per action other than stop (appendix: 5)"""
    depth: int = 2
    """look-ahead depth M (appendix: 2)"""
    traj_hidden: int = 256
    """trajectory encoder LSTM size (appendix: 256)"""
    predictor_residual: bool = False
    """the action predictor's logits add to the model-free head's, its last layer starting at zero so that RPA
    starts as its --init policy (True, our deviation), or they stand alone (False, the paper's)"""
    val_every: int = 1000
    """validate on val_seen and val_unseen every this many iterations (and at the end)"""
    val_max: int = 0
    """instructions per split in the periodic validations (0: all; the final evaluation always uses all)"""
    ckpt_every: int = 200
    """write the resumable last.pt every this many iterations"""


PRESETS = {
    "paper": {},
    # cpu: an hour on 2 cores (README gives the measured time per stage). No weight decay: at lr 1e-3 Adam's coupled L2 outweighs the data gradient of the
    # word embedding and wipes out the instruction within a few hundred iterations (README, deviations). The
    # environment model learns without dropout, at lr 1e-3, predicting the change of the state.
    "cpu": dict(hidden=256, enc_hidden=256, traj_hidden=128, lr=1e-3, weight_decay=0.0, iters=2000, w_sl_T=660.0,
                env_iters=3000, env_lr=1e-3, env_dropout=0.0, env_residual=True, predictor_residual=True,
                val_every=250, val_max=0, ckpt_every=100),
    "smoke": dict(batch_size=8, max_steps=8, word_emb=16, enc_hidden=16, hidden=16, action_emb=8, env_action_emb=16,
                  env_proj=32, traj_hidden=16, lr=1e-3, env_lr=1e-3, iters=4, env_iters=4, w_sl_T=2.0,
                  val_every=2, val_max=16, ckpt_every=2),
}


# ----------------------------------------------------------------------------------------------------------
# The model: one module per box of the paper's Figure 2


class LanguageEncoder(nn.Module):
    """Sec. 3.2: word features w_i = tanh(W_proj LSTM(embed(x))_i)."""

    def __init__(self, vocab_size, cfg):
        super().__init__()
        self.embedding = nn.Embedding(vocab_size, cfg.word_emb, padding_idx=E.PAD)
        self.lstm = nn.LSTM(cfg.word_emb, cfg.enc_hidden, batch_first=True)
        self.proj = nn.Linear(cfg.enc_hidden, cfg.hidden)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, instr, lengths):
        """instr (B, L), lengths (B,) -> text: the word features w (B, L, H), w^T (B, H, L) and their mask (B, L)."""
        x = self.drop(self.embedding(instr))  # (B, L, word_emb)
        out = x.new_zeros(*instr.shape, self.lstm.hidden_size)  # (B, L, enc_hidden)
        # Speed only: the LSTM reads length-sorted quarters of the batch, each cut to its longest instruction, so
        # that less time goes into padding (the same values up to float rounding; padding follows the words).
        for rows in torch.argsort(lengths, descending=True, stable=True).chunk(4):
            n = int(lengths[rows].max())
            out[rows, :n] = self.lstm(x[rows, :n])[0]
        words = torch.tanh(self.proj(out))  # (B, L, H)
        mask = torch.arange(instr.shape[1], device=instr.device)[None] < lengths[:, None]  # (B, L)
        return words, words.transpose(1, 2).contiguous(), mask  # w^T makes attention a faster bmm; its gradient goes to w


def attend(h, text):
    """Sec. 3.2 attention (Eqs. 4-5): e_{t,i} = h_{t-1}^T w_i, alpha_t = softmax(e_t), c_t = sum_i alpha_{t,i} w_i.

    h (B, K, H) attends over the words of text = (w (B, L, H), w^T (B, H, L), mask (B, L)), shared by its
    K rows -> c (B, K, H).
    """
    return Attention.apply(h, *text)


class Attention(torch.autograd.Function):
    """Eqs. 4-5 with their backward written out (speed only; the same values and gradients to float rounding,
    tested against autograd's). Autograd's backward of the two bmm forms the gradient of w as two outer products,
    each a bmm of inner size 1 that MKL runs slowly, and accumulates it twice (into w and into w^T) per decision;
    here it is one bmm of inner size 2K, returned to w alone (w^T is w's transposed copy)."""

    @staticmethod
    def forward(ctx, h, words, words_t, mask):
        e = torch.bmm(h, words_t).masked_fill(~mask[:, None, :], float("-inf"))  # (B, K, L) Eq. 4
        alpha = torch.softmax(e, -1)  # (B, K, L)
        ctx.save_for_backward(h, words, words_t, alpha)
        return torch.bmm(alpha, words)  # (B, K, H) Eq. 5

    @staticmethod
    def backward(ctx, grad_c):
        h, words, words_t, alpha = ctx.saved_tensors
        grad_alpha = torch.bmm(grad_c, words_t)  # (B, K, L)
        grad_e = alpha * (grad_alpha - (grad_alpha * alpha).sum(-1, keepdim=True))  # (B, K, L) through the softmax
        # dw = alpha^T dc + de^T h, the two outer products as one bmm over the 2K stacked rows
        grad_words = torch.bmm(torch.cat([alpha, grad_e], 1).transpose(1, 2), torch.cat([grad_c, h], 1))  # (B, L, H)
        return torch.bmm(grad_e, words), grad_words, None, None


class RecurrentPolicy(nn.Module):
    """Sec. 3.2: h_t = LSTM(h_{t-1}, [c_t, s_t, a_{t-1}]) (Eq. 6), whose feature is [h_t; c_t], and its projection
    to action logits when it acts alone (the model-free agent and the look-ahead policy)."""

    def __init__(self, feature_dim, cfg):
        super().__init__()
        self.action_embedding = nn.Embedding(A + 1, cfg.action_emb)  # + <start>
        self.lstm = nn.LSTMCell(cfg.hidden + feature_dim + cfg.action_emb, cfg.hidden)
        self.head = nn.Sequential(nn.Linear(2 * cfg.hidden, cfg.hidden), nn.Tanh(), nn.Linear(cfg.hidden, A))

    def step(self, text, s, a_prev, h, m):
        """text: the encoder's output, s (B, K, F), a_prev (B, K), h and m (B, K or 1, H) -> [h_t; c_t] (B, K, 2H),
        h, m. Where the K rows share h (K = 1 here: the J rollouts' first step), c_t and W_hh h are computed once."""
        B, K, _ = s.shape
        c = attend(h, text)  # (B, K or 1, H)
        x = torch.cat([c.expand(B, K, -1), s, self.action_embedding(a_prev)], -1)  # (B, K, H + F + action_emb)
        cell = self.lstm  # nn.LSTMCell's weights and arithmetic, written out so that h may broadcast
        gates = F.linear(x, cell.weight_ih, cell.bias_ih) + F.linear(h, cell.weight_hh, cell.bias_hh)  # (B, K, 4H)
        i, f, g, o = gates.chunk(4, -1)
        m = torch.sigmoid(f) * m + torch.sigmoid(i) * torch.tanh(g)  # (B, K, H)
        h = torch.sigmoid(o) * torch.tanh(m)  # (B, K, H)
        return torch.cat([h, c.expand(B, K, -1)], -1), h, m  # (B, K, 2H)


class EnvironmentModel(nn.Module):
    """Sec. 3.3: from (s_t, a_t), predict the next state s'_{t+1} and the reward r'_t (Eqs. 2-3).

    The paper's text gives the environment model a language encoder of its own, but its appendix lists no
    language input for f_proj, f_transition or f_reward; we build what the appendix specifies (a model of
    the environment, which does not depend on the instruction). With env_residual (our deviation, off in
    the paper preset) f_transition's last layer is linear and predicts the change of the state, so that
    "nothing changes" (stop, up at the top) is the easy prediction rather than a sigmoid's to learn.
    """

    def __init__(self, feature_dim, cfg):
        super().__init__()
        self.residual = cfg.env_residual
        self.action_embedding = nn.Embedding(A, cfg.env_action_emb)
        self.proj = nn.Sequential(nn.Linear(feature_dim + cfg.env_action_emb, cfg.env_proj), nn.ReLU())  # f_proj
        self.transition = nn.Sequential(  # f_transition
            nn.Linear(cfg.env_proj, 256), nn.ReLU(), nn.Linear(256, 512), nn.ReLU(), nn.Linear(512, feature_dim),
            nn.Identity() if cfg.env_residual else nn.Sigmoid())
        self.reward = nn.Sequential(nn.Linear(cfg.env_proj, 256), nn.ReLU(), nn.Linear(256, 1))  # f_reward
        self.drop = nn.Dropout(cfg.env_dropout)

    def forward(self, s, a):
        """s (..., F), a (...) -> s'_{t+1} (..., F), r'_t (...); s broadcasts against a."""
        lin, n_s = self.proj[0], s.shape[-1]  # f_proj [s; embed(a)] = ReLU(W_s s + b + (W_a E)[a]): the action's share
        # is a row of a table of A rows, and the state's share is computed once for the J actions tried from one state
        z = self.drop(torch.relu(F.linear(s, lin.weight[:, :n_s], lin.bias)
                                 + F.linear(self.action_embedding.weight, lin.weight[:, n_s:])[a]))  # (..., env_proj)
        s_next = s + self.transition(z) if self.residual else self.transition(z)  # (..., F)
        return s_next, self.reward(z)[..., 0]


class LookAhead(nn.Module):
    """Sec. 3.3, Figure 2(b), Algorithm 1 lines 10-16: the look-ahead module. J imagined rollouts of depth M
    from the state s_t, encoded by the trajectory encoder into [tau'_1 .. tau'_J].

    The j-th rollout starts with action j; the look-ahead policy picks the following actions greedily (the
    model-free path's recurrent policy, as in all the paper's experiments, passed in); the frozen environment
    model imagines (s'_{t+1}, r'_t), (s'_{t+2}, r'_{t+1}), ... All B x J rollouts run as one batch, the J rows
    of an episode sharing its word features. Discrete actions and a frozen model carry no gradient, so the
    rollouts run without autograd; of this module only the trajectory encoder learns.
    """

    def __init__(self, feature_dim, cfg):
        super().__init__()
        self.J, self.M = cfg.J, cfg.depth
        self.env_model = EnvironmentModel(feature_dim, cfg).requires_grad_(False)  # trained in the first phase
        self.traj_encoder = nn.LSTMCell(feature_dim + 1, cfg.traj_hidden)  # an LSTM unrolled over the M steps

    def train(self, mode=True):
        super().train(mode)
        self.env_model.eval()  # frozen: it never drops out
        return self

    def forward(self, policy, text, s, h, m):
        """s (B, F), h and m (B, H) the recurrent policy's state after reading s_t -> tau' (B, J traj_hidden)."""
        B, J = s.shape[0], self.J
        with torch.no_grad():
            a = torch.arange(J, device=s.device).expand(B, J)  # (B, J) a'_t = the j-th action
            s_j, h, m = s[:, None], h[:, None], m[:, None]  # (B, 1, F), (B, 1, H): the J rollouts start alike
            states, rewards = [], []
            for d in range(self.M):
                s_j, r_j = self.env_model(s_j, a)  # (B, J, F), (B, J): s'_{t+d+1}, r'_{t+d}
                states.append(s_j)
                rewards.append(r_j)
                if d + 1 < self.M:
                    feat, h, m = policy.step(text, s_j, a, h, m)  # (B, J, 2H)
                    a = policy.head(feat).argmax(-1)  # (B, J) a'_{t+d+1}
            x = torch.cat([torch.stack(states, 2), torch.stack(rewards, 2)[..., None]], -1)  # (B, J, M, F + 1)
        tau = m = x.new_zeros(B * J, self.traj_encoder.hidden_size)  # (B J, traj_hidden)
        for d in range(self.M):  # the trajectory encoder reads the imagined steps in time order
            tau, m = self.traj_encoder(x[:, :, d].reshape(B * J, -1), (tau, m))
        return tau.reshape(B, -1)  # (B, J traj_hidden): [tau'_1 .. tau'_J], concatenated


class Agent(nn.Module):
    """The model-free agent (language encoder + recurrent policy), and with rpa=True the full RPA agent of
    Figure 2(a): the look-ahead module (model-based path) and the action predictor over [tau'_1 .. tau'_J, h_t, c_t].

    act(text, s, a_prev, h, m) is one decision: the action logits (B, A) and the policy's new state.
    """

    def __init__(self, vocab_size, feature_dim, cfg, rpa=False):
        super().__init__()
        self.cfg, self.rpa = cfg, rpa
        self.encoder = LanguageEncoder(vocab_size, cfg)
        self.policy = RecurrentPolicy(feature_dim, cfg)
        self.drop = nn.Dropout(cfg.dropout)
        if rpa:
            self.lookahead = LookAhead(feature_dim, cfg)
            self.predictor = nn.Sequential(  # the action predictor (Sec. 3.2): an MLP over both paths
                nn.Linear(cfg.J * cfg.traj_hidden + 2 * cfg.hidden, 512), nn.ReLU(), nn.Linear(512, 256), nn.ReLU(),
                nn.Linear(256, A))
            if cfg.predictor_residual:  # RPA starts as the model-free policy; the look-ahead learns what to add
                nn.init.zeros_(self.predictor[4].weight)
                nn.init.zeros_(self.predictor[4].bias)

    def act(self, text, s, a_prev, h, m):
        """s (B, F), a_prev (B,), h and m (B, H) -> logits (B, A), h, m."""
        feat, h, m = self.policy.step(text, s[:, None], a_prev[:, None], h[:, None], m[:, None])  # (B, 1, 2H)
        feat, h, m = self.drop(feat[:, 0]), h[:, 0], m[:, 0]  # (B, 2H), (B, H), (B, H)
        if not self.rpa:
            return self.policy.head(feat), h, m  # the model-free agent
        tau = self.lookahead(self.policy, text, s, h, m)  # (B, J traj_hidden)
        logits = self.predictor(torch.cat([tau, feat], -1))  # (B, A) the action predictor; its softmax is in the loss
        if self.cfg.predictor_residual:
            logits = logits + self.policy.head(feat)
        return logits, h, m


# ----------------------------------------------------------------------------------------------------------
# Returns and the mixed loss


def w_sl(cfg, iteration):
    """Algorithm 1: the supervised-loss weight. The paper writes 0.1 + 0.9 exp(iteration / T), which grows;
    it must decay from 1.0, so we use 0.1 + 0.9 exp(-iteration / T), with the appendix's floor 0.15."""
    return max(cfg.w_sl_floor, 0.1 + 0.9 * math.exp(-iteration / cfg.w_sl_T))


def discount(r, gamma):
    """R_t = sum_k gamma^k r_{t+k} over (T, B)."""
    R, acc = torch.zeros_like(r), torch.zeros_like(r[0])
    for t in reversed(range(len(r))):
        acc = r[t] + gamma * acc
        R[t] = acc
    return R


def returns(cfg, dist, active):
    """The four rewards of Table 2 as per-action returns (T, B).

    dist (T + 1, B) distance to the goal before each action and after the last, active (T, B) float.
      global:  the same per-path reward on every action, D(s_0) - D(s_T) (the distance travelled toward the goal)
      success: 1 on every action when the episode succeeds (NE < 3 m), else 0
      discounted: r_t = D(s_t) - D(s_{t+1}) (Eq. 10), then R_t = sum_{t' >= t} gamma^{t'-t} r_{t'} (Eq. 11)
      discounted_success: as discounted, with the success bonus added to the final action's r_t
    """
    r = (dist[:-1] - dist[1:]) * active  # (T, B)
    success = (dist[-1] < E.SUCCESS_M).float()  # (B,)
    if cfg.reward == "global":
        return (dist[0] - dist[-1])[None] * active
    if cfg.reward == "success":
        return success[None] * active
    if cfg.reward == "discounted_success":
        last = (active.sum(0).long() - 1).clamp(min=0)  # (B,) index of each episode's final action
        r = r.clone()
        r[last, torch.arange(r.shape[1])] += cfg.success_reward * success
    return discount(r, cfg.gamma) * active


def losses(cfg, roll, iteration, rl):
    """Algorithm 1: l_policy = - w_SL J_sl - (1 - w_SL) J_rl.

    J_sl = sum_t mean_b log pi(a_h | s_t) (Eq. 9), over the running episodes of each step, and J_rl (Eq. 12) by
    its REINFORCE surrogate sum_t mean_b log pi(a_t | s_t) (R_t - b_t) (Eq. 13). Summing the per-step means
    over the steps is the original R2R code's normalisation; it sets how strongly Adam's coupled L2 decay
    pulls against the data (a mean over all steps would make the decay ten to twenty times stronger).
    The baseline b_t (our deviation, for variance) is the mean return of the batch's running episodes at
    step t.
    """
    active = roll["active"]  # (T, B)
    n_t = active.sum(1).clamp(min=1)  # (T,) running episodes per step
    logp = torch.log_softmax(roll["logits"], -1)  # (T, B, A)
    log_pi_h = logp.gather(-1, roll["teacher"][..., None])[..., 0]  # (T, B) log pi(a_h)
    xe = -((log_pi_h * active).sum(1) / n_t).sum()  # -J_sl
    if not rl:
        return xe, {"xe": xe.item()}
    R = returns(cfg, roll["dist"], active)  # (T, B) R(s_t, a_t) of Eq. 11, or another reward of Table 2
    b = (R * active).sum(1, keepdim=True) / n_t[:, None]  # (T, 1) the baseline b_t
    log_pi_a = logp.gather(-1, roll["actions"][..., None])[..., 0]  # (T, B) log pi(a_t)
    pg = -((log_pi_a * (R - b) * active).sum(1) / n_t).sum()  # -J_rl
    w = w_sl(cfg, iteration)
    return w * xe + (1 - w) * pg, {"xe": xe.item(), "rl": pg.item(), "w_sl": w,
                                   "reward": (R[0] * active[0]).sum().item() / max(active[0].sum().item(), 1)}


# ----------------------------------------------------------------------------------------------------------
# Rollouts on R2RBatch


def rollout(model, env, obs, mode, device):
    """One batch of episodes, at most max_steps actions. mode: teacher (feed the teacher's action),
    sample (sample from the policy), greedy (argmax; evaluation). The forward logit is masked where
    forward is not available, as in the original agent. Returns per-step tensors (T, B, ...)."""
    def tensor(x, dtype=torch.float32):
        return torch.as_tensor(x, dtype=dtype, device=device)

    text = model.encoder(tensor(obs["instr"], torch.long), tensor(obs["instr_len"], torch.long))  # w, w^T, mask
    B = len(obs["ended"])
    h = m = torch.zeros(B, model.cfg.hidden, device=device)  # (B, H)
    a_prev = torch.full((B,), START, dtype=torch.long, device=device)  # (B,)
    out = {k: [] for k in ("logits", "actions", "teacher", "active", "dist")}
    for t in range(model.cfg.max_steps):
        if obs["ended"].all():
            break
        logits, h, m = model.act(text, tensor(obs["feature"]), a_prev, h, m)  # (B, A)
        no_fwd = tensor(~obs["can_forward"], torch.bool)[:, None] & (torch.arange(A, device=device) == E.FORWARD)
        logits = logits.masked_fill(no_fwd, -1e9)  # (B, A) forward is masked where it is not available
        teacher, ended = tensor(obs["teacher"], torch.long), tensor(obs["ended"], torch.bool)  # (B,), (B,)
        if mode == "teacher":
            a = teacher
        elif mode == "sample":
            a = torch.multinomial(torch.softmax(logits.detach(), -1), 1)[:, 0]
        else:
            a = logits.argmax(-1)
        a = a.masked_fill(ended, E.STOP)  # (B,)
        for k, v in (("logits", logits), ("actions", a), ("teacher", teacher), ("active", (~ended).float()),
                     ("dist", tensor(obs["distance"]))):
            out[k].append(v)
        obs = env.step(a.cpu().numpy())
        a_prev = a
    out["dist"].append(tensor(obs["distance"]))
    return {k: torch.stack(v) for k, v in out.items()}


def evaluate(model, world, episodes, batch_size, device, limit=0):
    """Greedy decoding over the episodes (the first `limit` when > 0): (metrics, results)."""
    model.eval()
    episodes = episodes.first(limit)
    env = E.R2RBatch(world, episodes, batch_size, max_steps=model.cfg.max_steps)
    results = []
    with torch.no_grad():
        for s in range(0, len(episodes), batch_size):
            obs = env.reset(np.arange(s, min(s + batch_size, len(episodes))))
            rollout(model, env, obs, "greedy", device)
            results += env.trajectories()
    metrics, _ = E.score(world, episodes, results)
    return metrics, results


# ----------------------------------------------------------------------------------------------------------
# Environment model learning (Algorithm 1, lines 3-6)


def transitions(cfg, env, obs, gen):
    """(s_t, a_t, s_{t+1}, r_t) of one batch of episodes under the randomized teacher (Algorithm 1 line 4):
    the teacher's action with probability p_human, else a uniform random action. (N, F), (N,), (N, F), (N,)."""
    S, Act, S1, R = [], [], [], []
    while not obs["ended"].all():
        live = ~obs["ended"]
        n = len(live)
        a = np.where(gen.random(n) < cfg.p_human, obs["teacher"], gen.integers(0, A, n))
        nxt = env.step(a)
        S.append(obs["feature"][live])
        Act.append(a[live])
        S1.append(nxt["feature"][live])
        R.append((obs["distance"] - nxt["distance"])[live])  # Eq. 10: r_t = D(s_t) - D(s_{t+1})
        obs = nxt
    return [np.concatenate(x) for x in (S, Act, S1, R)]


def envmodel_losses(model, batch, device):
    """l_transition and l_reward (Eqs. 7-8): mean squared errors of the predicted s'_{t+1} and r'_t."""
    s, a, s1, r = (torch.as_tensor(x, device=device) for x in batch)
    s_pred, r_pred = model(s.float(), a.long())  # (N, F), (N,)
    return F.mse_loss(s_pred, s1.float()), F.mse_loss(r_pred, r.float())


def val_transition_losses(cfg, model, world, val_sets, device):
    """Both losses on the randomized teacher's transitions of each val split (a fixed seed, so every
    validation sees the same transitions), beside two predictors that imagine nothing: the average next
    state of those transitions (mean_state) and a copy of the current state (copy_state); overall and per
    action."""
    model.eval()
    res = {}
    with torch.no_grad():
        for name, ep in val_sets.items():
            env, gen = E.R2RBatch(world, ep, cfg.batch_size, max_steps=cfg.max_steps), np.random.default_rng(12345)
            n = len(ep) if cfg.val_max <= 0 else min(cfg.val_max, len(ep))
            batches = [transitions(cfg, env, env.reset(np.arange(s, min(s + cfg.batch_size, n))), gen)
                       for s in range(0, n, cfg.batch_size)]
            s, a, s1, r = (np.concatenate(x) for x in zip(*batches))  # (N, F), (N,), (N, F), (N,)
            s_pred, r_pred = model(torch.as_tensor(s, device=device).float(), torch.as_tensor(a, device=device).long())
            err = {"model": ((s_pred.cpu().numpy() - s1) ** 2).mean(1),  # (N,) squared error per transition
                   "mean_state": ((s1.mean(0) - s1) ** 2).mean(1), "copy_state": ((s - s1) ** 2).mean(1)}
            res[name] = {"l_transition": float(err["model"].mean()),
                         "l_reward": float(((r_pred.cpu().numpy() - r) ** 2).mean()),
                         "mean_state": float(err["mean_state"].mean()), "copy_state": float(err["copy_state"].mean()),
                         "per_action": {E.ACTIONS[k]: {**{p: float(e[a == k].mean()) for p, e in err.items()},
                                                       "n": int((a == k).sum())}
                                        for k in range(A) if (a == k).any()}}
    model.train()
    return res


def train_envmodel(cfg, world, train_ep, val_sets, vocab, out, resume=False, quiet=False):
    """Environment model learning, the first phase (Algorithm 1, lines 3-6):
    l = 1 * l_transition + 0.001 * l_reward on the randomized teacher's transitions. Returns the last log row."""
    device = pick_device(cfg)
    env = E.R2RBatch(world, train_ep, cfg.batch_size, seed=cfg.seed, max_steps=cfg.max_steps)

    def make():
        model = EnvironmentModel(world.feature_dim, cfg).to(device)
        return model, torch.optim.Adam(model.parameters(), lr=cfg.env_lr, weight_decay=cfg.weight_decay)

    model, opt, gen, state, run = setup_run(cfg, "envmodel", out, resume, make, env, cfg.env_iters, quiet)
    model.train()
    row = state.get("row", {})
    for it in range(run.start, cfg.env_iters):
        l_t, l_r = envmodel_losses(model, transitions(cfg, env, env.reset(), gen), device)
        loss = l_t + cfg.reward_loss_weight * l_r  # Algorithm 1 line 6, with the appendix's weights
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
        opt.step()
        check_finite(it + 1, {"l_transition": l_t.item(), "l_reward": l_r.item(), "loss": loss.item()}, model)
        row = {"iteration": it + 1, "l_transition": l_t.item(), "l_reward": l_r.item()}
        if (it + 1) % cfg.val_every == 0 or it + 1 == cfg.env_iters:
            row["val"] = val_transition_losses(cfg, model, world, val_sets, device)
        run.log(row)
        run.progress(it + 1, "l_transition %.4f  l_reward %.3f" % (l_t.item(), l_r.item()))
        if (it + 1) % cfg.ckpt_every == 0 or it + 1 == cfg.env_iters:
            state["row"] = row
            save_run(out, "last.pt", "envmodel", model, opt, cfg, it + 1, env, gen, state, vocab, world)
    run.done()
    return row


# ----------------------------------------------------------------------------------------------------------
# Policy learning (Algorithm 1, lines 7-23)


def make_agent(cfg, vocab, feature_dim, phase, init=None, envmodel=None):
    """The agent of a policy phase; rpa starts from the model-free checkpoint init and the frozen envmodel."""
    if phase == "rpa" and not envmodel:
        raise E.DataError("--phase rpa needs --envmodel CKPT (a trained environment model)")
    model = Agent(len(vocab), feature_dim, cfg, rpa=phase == "rpa")
    for path, want in ((init, ("xe", "rl")), (envmodel, ("envmodel",))):
        if not path:
            continue
        ckpt = load_checkpoint(path, want, vocab, feature_dim)
        if want == ("envmodel",):
            load_weights(model.lookahead.env_model, ckpt["model"], path)
        else:  # the model-free path: its language encoder and recurrent policy
            load_weights(model, ckpt["model"], path, strict=False)
    return model


def train_policy(cfg, phase, world, train_ep, val_sets, vocab, out, init=None, envmodel=None, resume=False,
                 quiet=False):
    """Policy learning (Algorithm 1, lines 7-23). xe: cross-entropy with teacher or student forcing;
    rl: the mixed loss with REINFORCE on the model-free policy; rpa: the same mixed loss on the action
    predictor over the model-free and model-based paths, the environment model frozen.
    Keeps best.pt (by val_unseen SR) and last.pt; returns the last validation."""
    device = pick_device(cfg)
    env = E.R2RBatch(world, train_ep, cfg.batch_size, seed=cfg.seed, max_steps=cfg.max_steps)

    def make():
        model = make_agent(cfg, vocab, world.feature_dim, phase, init, envmodel).to(device)
        params = [p for p in model.parameters() if p.requires_grad]
        return model, torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    model, opt, gen, state, run = setup_run(cfg, phase, out, resume, make, env, cfg.iters, quiet)
    mode = cfg.feedback if phase == "xe" else "sample"
    for it in range(run.start, cfg.iters):
        model.train()
        roll = rollout(model, env, env.reset(), mode, device)
        loss, terms = losses(cfg, roll, it, rl=phase != "xe")
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], cfg.clip)
        opt.step()
        check_finite(it + 1, {**terms, "loss": loss.item()}, model)
        row = {"iteration": it + 1, **terms}
        if (it + 1) % cfg.val_every == 0 or it + 1 == cfg.iters:
            row["val"] = {name: evaluate(model, world, ep, cfg.batch_size, device, cfg.val_max)[0]
                          for name, ep in val_sets.items()}
            sr = row["val"].get("val_unseen", next(iter(row["val"].values())))["SR"]
            if sr > state.get("best_sr", -1.0):
                state.update(best_sr=sr, best_iteration=it + 1)
                save_run(out, "best.pt", phase, model, opt, cfg, it + 1, env, gen, state, vocab, world)
            state["val"] = row["val"]
        run.log(row)
        run.progress(it + 1, "loss %.3f%s" % (loss.item(), "  w_SL %.2f" % terms["w_sl"] if "w_sl" in terms else ""))
        if (it + 1) % cfg.ckpt_every == 0 or it + 1 == cfg.iters:
            save_run(out, "last.pt", phase, model, opt, cfg, it + 1, env, gen, state, vocab, world)
    run.done()
    return state.get("val", {})


# ----------------------------------------------------------------------------------------------------------
# Plumbing: config checks, checkpoints, run directories, data, export, bench


CHOICES = {"feedback": ("teacher", "sample"), "reward": ("global", "success", "discounted", "discounted_success"),
           "device": ("auto", "cpu", "cuda")}


def field_types():
    """{Config field: its type (bool, int, float or str)}."""
    return {f.name: f.type for f in dataclasses.fields(Config)}


def validate(cfg):
    """A config value out of range is a user's mistake: one line, before anything is written."""
    for k, allowed in CHOICES.items():
        if getattr(cfg, k) not in allowed:
            raise E.DataError("--%s %s: choose from %s" % (k.replace("_", "-"), getattr(cfg, k), ", ".join(allowed)))
    for name, kind in field_types().items():  # finite in float32, which the models compute in
        if kind is float and not abs(getattr(cfg, name)) <= float(np.finfo(np.float32).max):
            raise E.DataError("--%s %s: not a finite number" % (name.replace("_", "-"), getattr(cfg, name)))
    checks = [("seed", 0 <= cfg.seed < 2 ** 32), ("J", 1 <= cfg.J <= A - 1), ("depth", cfg.depth >= 1),
              ("lr", 0 < cfg.lr <= 1), ("env_lr", 0 < cfg.env_lr <= 1),  # Adam moves a weight by about lr a step
              ("batch_size", cfg.batch_size >= 1), ("max_steps", cfg.max_steps >= 1), ("iters", cfg.iters >= 0),
              ("env_iters", cfg.env_iters >= 0), ("gamma", 0 <= cfg.gamma <= 1), ("dropout", 0 <= cfg.dropout < 1),
              ("p_human", 0 <= cfg.p_human <= 1), ("w_sl_floor", 0 <= cfg.w_sl_floor <= 1), ("w_sl_T", cfg.w_sl_T > 0),
              ("weight_decay", cfg.weight_decay >= 0), ("clip", cfg.clip > 0), ("val_every", cfg.val_every >= 1),
              ("ckpt_every", cfg.ckpt_every >= 1), ("val_max", cfg.val_max >= 0),
              ("env_dropout", 0 <= cfg.env_dropout < 1), ("reward_loss_weight", cfg.reward_loss_weight >= 0)]
    for name in ("word_emb", "enc_hidden", "hidden", "action_emb", "env_action_emb", "env_proj", "traj_hidden"):
        checks.append((name, getattr(cfg, name) >= 1))
    for name, ok in checks:
        if not ok:
            raise E.DataError("--%s %s is out of range" % (name.replace("_", "-"), getattr(cfg, name)))
    return cfg


def make_config(preset="paper", **overrides):
    if preset not in PRESETS:
        raise E.DataError("unknown preset %r; choose from %s" % (preset, ", ".join(PRESETS)))
    fields = {f.name for f in dataclasses.fields(Config)}
    bad = set(overrides) - fields
    if bad:
        raise E.DataError("unknown config field %s" % ", ".join(sorted(bad)))
    return validate(Config(**{**PRESETS[preset], **overrides}))


def save_checkpoint(path, **ckpt):
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    E.atomic_save(path, lambda f: f.write(buf.getvalue()))


PHASES = ("xe", "rl", "envmodel", "rpa")


def load_checkpoint(path, phases=None, vocab=None, feature_dim=None):
    """A checkpoint of rpa.py, loaded as plain data and tensors (weights_only: no pickled code runs) and checked
    whole before use: phase, config, vocabulary, feature dimension and finite float weights, and where given
    that it was trained with this vocab and feature_dim. Anything else is a DataError naming the file."""
    if not os.path.isfile(path):
        raise E.DataError("no checkpoint at %s" % path)
    E.check_size(path, E.MAX_MODEL_BYTES)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a warning of torch's would come before our one line
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise E.DataError("checkpoint %s cannot be loaded safely: it is damaged or holds pickled Python objects "
                          "(refused, none of it run)" % path) from None
    except Exception:  # empty, truncated or not a torch file: whatever torch raises, the file is bad
        raise E.DataError("checkpoint %s cannot be loaded: it is empty, truncated or not a torch file" % path) from None
    problem = checkpoint_problem(ckpt)
    if problem:
        raise E.DataError("%s is not a checkpoint of rpa.py: %s" % (path, problem))
    if phases and ckpt["phase"] not in phases:
        raise E.DataError("%s is a %s checkpoint; expected %s" % (path, ckpt["phase"], " or ".join(phases)))
    config_from(ckpt, path)
    if vocab is not None and (ckpt["vocab"] != vocab or ckpt["feature_dim"] != feature_dim):
        raise E.DataError("%s was trained with another vocabulary or feature dimension (%d, here %d)"
                          % (path, ckpt["feature_dim"], feature_dim))
    return ckpt


def checkpoint_problem(ckpt):
    """What keeps a loaded object from being a checkpoint of rpa.py, in words; None when nothing does."""
    if not isinstance(ckpt, dict) or ckpt.get("phase") not in PHASES:
        return "no phase (%s)" % ", ".join(PHASES)
    model = ckpt.get("model")
    if not (isinstance(model, dict) and all(isinstance(v, torch.Tensor) and v.is_floating_point() for v in model.values())):
        return "its model is not a dict of float tensors"
    for key, ok in (("config", isinstance(ckpt.get("config"), dict)),
                    ("vocab", E.is_list_of(ckpt.get("vocab"), str) and len(ckpt["vocab"]) > 0),
                    ("feature_dim", isinstance(ckpt.get("feature_dim"), int) and ckpt["feature_dim"] >= 1),
                    ("iteration", isinstance(ckpt.get("iteration"), int) and ckpt["iteration"] >= 0)):
        if not ok:
            return "its %s is missing or of the wrong kind" % key
    bad = [k for k, v in model.items() if not torch.isfinite(v).all()]
    if bad:
        return "%d weight tensor(s) hold NaN or infinite values, e.g. %s" % (len(bad), bad[0])
    return None


def load_weights(module, weights, path, strict=True):
    """module.load_state_dict(weights), weights that do not fit being a DataError naming the checkpoint."""
    try:
        module.load_state_dict(weights, strict=strict)
    except RuntimeError as err:
        lines = str(err).strip().splitlines()  # "Error(s) in loading state_dict for Agent:", then one line each
        detail = textwrap.shorten(lines[1] if len(lines) > 1 else lines[0], 200, placeholder=" ...")
        raise E.DataError("%s does not fit this config: %s" % (path, detail)) from None


RETIRED = {"share_lookahead": True}  # the look-ahead policy is the model-free path's recurrent policy (Sec. 4.2)


def config_from(ckpt, path="checkpoint"):
    """The Config a checkpoint carries, each field checked for its name and type, then validated as the flags."""
    types, config = field_types(), dict(ckpt["config"])
    for k, v in RETIRED.items():  # a field of older checkpoints: accepted with the value now built in
        if config.get(k, v) != v:
            raise E.DataError("%s: its config has %s=%r, which this version no longer offers" % (path, k, config[k]))
        config.pop(k, None)
    for k, v in config.items():
        kind = types.get(k)
        if kind is None:
            raise E.DataError("%s: its config has an unknown field %r" % (path, k))
        ok = isinstance(v, (int, float)) if kind is float else isinstance(v, kind)
        if not ok or (kind is not bool and isinstance(v, bool)):
            raise E.DataError("%s: its config field %s is %r, not a%s %s" % (
                path, k, v, "n" if kind is int else "", kind.__name__))
    try:
        return validate(Config(**config))
    except E.DataError as err:
        raise E.DataError("%s: its config is invalid: %s" % (path, err)) from None


def rng_state(env, gen):
    """The random states a run draws from: torch's (dropout, sampling), the data order's and the randomized teacher's."""
    return {"torch": torch.get_rng_state(), "env": env.state_dict(), "numpy": gen.bit_generator.state}


def set_rng_state(state, env, gen):
    torch.set_rng_state(state["torch"])
    env.load_state_dict(state["env"])
    gen.bit_generator.state = state["numpy"]


class Run:
    """A run directory while one run owns it: its lock, log.jsonl (rows past a resumed checkpoint are dropped)
    and a progress line."""

    def __init__(self, out, lock, total, name, start, quiet=False):
        self.path, self.lock, self.total, self.name, self.start, self.quiet = (
            os.path.join(out, "log.jsonl"), lock, total, name, start, quiet)
        rows = read_log(self.path, start) if start else []
        E.atomic_save(self.path, lambda f: f.write("".join(rows).encode()))
        self.t0 = time.time()

    def log(self, row):
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")

    def progress(self, it, msg):
        if self.quiet:
            return
        rate = (it - self.start) / max(time.time() - self.t0, 1e-9)
        eta = (self.total - it) / rate if rate > 0 else 0
        E.progress("\r[%s] %d/%d  %.2f it/s  ETA %dm%02ds  %s   "
                   % (self.name, it, self.total, rate, eta // 60, eta % 60, msg))

    def done(self):
        if not self.quiet:
            E.progress("\n")
        self.lock.close()  # the directory is free for the next run


def read_log(path, start):
    """The lines of log.jsonl up to iteration start. A torn last line (a run killed while writing it, so past
    its last checkpoint) is dropped; any other line that is not a row is a DataError."""
    if not os.path.isfile(path):
        return []
    E.check_size(path, E.MAX_JSON_BYTES)
    with open(path, errors="replace") as f:
        lines = [x for x in f.read().splitlines() if x.strip()]
    rows = []
    for k, line in enumerate(lines):
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not (isinstance(row, dict) and isinstance(row.get("iteration"), int)):
            if k == len(lines) - 1:
                break
            raise E.DataError("%s, line %d, is not a row of the log; repair or remove it to resume" % (path, k + 1))
        if row["iteration"] <= start:
            rows.append(line + "\n")
    return rows


def lock_run_dir(out):
    """Create the run directory and lock it for this run: fcntl.flock on out/.lock, which the OS releases when
    the process ends, killed or not. A second run into the same directory is refused. Returns the held lock."""
    try:
        os.makedirs(out, exist_ok=True)
        lock = open(os.path.join(out, ".lock"), "a+")
    except OSError as err:
        raise E.DataError("cannot write the run directory %s: %s" % (out, err.strerror or err)) from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        owner = lock.read().strip() or "?"
        lock.close()
        raise E.DataError("%s is in use by another run (process %s); wait for it to end, or choose a new --out"
                          % (out, owner)) from None
    lock.truncate(0)
    lock.write("%d\n" % os.getpid())
    lock.flush()
    return lock


def check_finite(it, terms, model):
    """After the optimizer step, before anything is saved: a non-finite loss or weight stops the run, so that no
    checkpoint ever holds one (those on disk are of earlier iterations, all finite)."""
    if not all(math.isfinite(v) for v in terms.values()):
        raise E.DataError("iteration %d: non-finite loss (%s); stopped before saving anything of it"
                          % (it, ", ".join("%s=%s" % kv for kv in terms.items())))
    if not torch.stack([torch.isfinite(p).all() for p in model.parameters()]).all():
        bad = [n for n, p in model.named_parameters() if not torch.isfinite(p).all()]
        raise E.DataError("iteration %d: the optimizer step left %d weight tensor(s) non-finite, e.g. %s (a learning "
                          "rate or loss weight too large?); stopped before saving anything of it"
                          % (it, len(bad), bad[0]))


def setup_run(cfg, phase, out, resume, make, env, total, quiet):
    """Seed, build, take the run directory (refused while another run owns it) and resume where asked:
    (model, optimizer, gen, state, run)."""
    torch.manual_seed(cfg.seed)
    gen = np.random.default_rng(cfg.seed + 1)
    model, opt = make()
    last = os.path.join(out, "last.pt")
    if resume and not os.path.isfile(last):
        raise E.DataError("--resume: there is no %s to continue; start without --resume" % last)
    lock = lock_run_dir(out)
    try:
        start, state = resume_run(cfg, phase, last, model, opt, env, gen) if resume else (0, {})
        if not resume and os.path.exists(last):
            raise E.DataError("%s exists; pass --resume to continue it, or choose a new --out" % last)
        run = Run(out, lock, total, phase, start, quiet)
    except BaseException:
        lock.close()
        raise
    return model, opt, gen, state, run


def resume_run(cfg, phase, last, model, opt, env, gen):
    """Load last.pt into the model, optimizer and random states, if it is a run of this phase and config:
    (start iteration, state)."""
    ckpt = load_checkpoint(last)
    if ckpt["phase"] != phase:
        raise E.DataError("%s is of a --phase %s run; resume it with --phase %s, or choose a new --out"
                          % (last, ckpt["phase"], ckpt["phase"]))
    if ckpt["config"] != dataclasses.asdict(cfg):
        raise E.DataError("%s was written with another config; resume with the same flags or a new --out" % last)
    load_weights(model, ckpt["model"], last)
    try:
        opt.load_state_dict(ckpt["optimizer"])
        set_rng_state(ckpt["rng"], env, gen)
        return ckpt["iteration"], dict(ckpt["state"])
    except (KeyError, TypeError, ValueError, RuntimeError):
        raise E.DataError("%s holds no resumable state (optimizer, random states): not a last.pt" % last) from None


def pick_device(cfg):
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise E.DataError("--device cuda: no CUDA device here; use --device auto or cpu")
    return torch.device("cuda" if cfg.device in ("auto", "cuda") and torch.cuda.is_available() else "cpu")


def save_run(out, name, phase, model, opt, cfg, it, env, gen, state, vocab, world):
    """last.pt (resumable: optimizer, RNG states, data order) or best.pt (weights only)."""
    ckpt = dict(phase=phase, model=model.state_dict(), config=dataclasses.asdict(cfg), iteration=it, vocab=vocab,
                feature_dim=world.feature_dim, state=json.loads(json.dumps(state)))  # plain data only
    if name == "last.pt":
        ckpt.update(optimizer=opt.state_dict(), rng=rng_state(env, gen))
    save_checkpoint(os.path.join(out, name), **ckpt)


def load_splits(cfg, splits, vocab=None, log=None):
    """One world over the scans of all splits: (world, {split: Episodes}, vocab)."""
    data_dir = E.resolve_data_dir(cfg.data_dir or None)
    tasks = {s: E.load_tasks(data_dir, s) for s in splits}
    vocab = vocab or E.build_vocab(E.load_tasks(data_dir, "train"))
    world = E.World(data_dir, {t["scan"] for ts in tasks.values() for t in ts}, cfg.features, log=log)
    return world, {s: E.Episodes(world, ts, vocab) for s, ts in tasks.items()}, vocab


def agent_from_checkpoint(ckpt, path="checkpoint"):
    model = Agent(len(ckpt["vocab"]), ckpt["feature_dim"], config_from(ckpt, path), rpa=ckpt["phase"] == "rpa")
    load_weights(model, ckpt["model"], path)
    return model


EXPORT_FORMAT = 2  # 2: the look-ahead module's weights under lookahead.*, no share_lookahead


def export(ckpt, path):
    """An .npz of every parameter under its state_dict key, plus __meta__: format, phase, config, vocabulary."""
    meta = {"format": EXPORT_FORMAT, "phase": ckpt["phase"], "config": ckpt["config"], "vocab": ckpt["vocab"],
            "feature_dim": ckpt["feature_dim"], "iteration": ckpt["iteration"]}
    arrays = {k: v.detach().cpu().numpy() for k, v in ckpt["model"].items()}
    arrays["__meta__"] = np.array(json.dumps(meta))
    E.atomic_save(path, lambda f: np.savez(f, **arrays))
    return len(arrays) - 1


def bench(cfg, iters=5, log=None):
    """Seconds per training iteration of xe, rl and rpa on one preset, measured side by side (interleaved,
    median of `iters` after a warm-up), on train episodes and random weights, with where the time goes (the
    language encoder, the simulator, the rest of the forward pass: the decoder steps, the backward pass, the
    optimizer step); the iteration's matmul work in GFLOP and its float32 floor, the seconds that work takes
    at this machine's matmul rate; and greedy evaluation of val_unseen per phase. The environment model is
    untrained: speed does not depend on its weights."""
    device = pick_device(cfg)
    world, eps, vocab = load_splits(cfg, ["train", "val_unseen"], log=log)
    env = E.R2RBatch(world, eps["train"], cfg.batch_size, seed=cfg.seed, max_steps=cfg.max_steps)
    torch.manual_seed(cfg.seed)
    models = {p: Agent(len(vocab), world.feature_dim, cfg, rpa=p == "rpa").to(device) for p in ("xe", "rl", "rpa")}
    opts = {p: torch.optim.Adam([q for q in m.parameters() if q.requires_grad], lr=cfg.lr) for p, m in models.items()}
    spent = {}

    def timed(name, f):
        def call(*a):
            t0 = time.perf_counter()
            out = f(*a)
            spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
            return out
        return call

    def iteration(phase, it):
        model = models[phase]
        model.train()
        spent.clear()
        t0 = time.perf_counter()
        roll = rollout(model, env, env.reset(), cfg.feedback if phase == "xe" else "sample", device)
        loss, _ = losses(cfg, roll, it, rl=phase != "xe")
        t1 = time.perf_counter()
        opts[phase].zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        opts[phase].step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        t3 = time.perf_counter()
        return [t3 - t0, spent["encoder"], spent["simulator"],
                t1 - t0 - spent["encoder"] - spent["simulator"], t2 - t1, t3 - t2]

    env.reset, env.step = timed("simulator", env.reset), timed("simulator", env.step)
    for model in models.values():
        model.encoder.forward = timed("encoder", model.encoder.forward)
    times = {p: [] for p in models}
    for it in range(iters + 1):
        for phase in models:
            t = iteration(phase, it)
            if it > 0:  # the first round warms up
                times[phase].append(t)
    out = {}
    for phase, t in times.items():
        med = np.median(t, 0)
        out["s_per_iter_%s" % phase] = float(med[0])
        out.update({"%s_%s" % (phase, k): float(v) for k, v in zip(BENCH_PARTS, med[1:])})
    out["rpa_over_rl"] = out["s_per_iter_rpa"] / out["s_per_iter_rl"]
    # The float32 floor: one more iteration per phase with its matmuls counted, at this machine's best float32
    # matmul rate (of the look-ahead's largest shape, (B J, 2H) x (2H, H), and a square 1024 one): an iteration
    # cannot run faster than its floor.
    out["matmul_gflop_per_s"] = max(matmul_rate(cfg.batch_size * cfg.J, 2 * cfg.hidden, cfg.hidden, device),
                                    matmul_rate(1024, 1024, 1024, device))
    for phase, model in models.items():
        out["gflop_%s" % phase] = iteration_flops(lambda: iteration(phase, iters + 1), model.encoder.lstm) / 1e9
        out["floor_s_%s" % phase] = out["gflop_%s" % phase] / out["matmul_gflop_per_s"]
    out["rpa_over_rl_gflop"] = out["gflop_rpa"] / out["gflop_rl"]
    for phase in ("rl", "rpa"):
        t0 = time.perf_counter()
        evaluate(models[phase], world, eps["val_unseen"], 100, device)
        out["eval_val_unseen_s_%s" % phase] = time.perf_counter() - t0
    return out


def iteration_flops(step, lstm):
    """Floating-point operations of the matmuls in step(): torch's FlopCounterMode counts mm, addmm and bmm
    (nn.LSTMCell runs as those); the language encoder's nn.LSTM runs as one oneDNN / cuDNN kernel that it does
    not see, so that is added here: 2 x 4 H (E + H) per row and time step forward, twice that backward."""
    from torch.utils.flop_counter import FlopCounterMode
    lstm_flops = []

    def count(module, inputs, _):
        rows, steps, e = inputs[0].shape
        lstm_flops.append(3 * 2 * rows * steps * 4 * module.hidden_size * (e + module.hidden_size))

    hook = lstm.register_forward_hook(count)
    with FlopCounterMode(display=False) as counter:
        step()
    hook.remove()
    return counter.get_total_flops() + sum(lstm_flops)


def matmul_rate(m, k, n, device, seconds=0.5):
    """GFLOP/s of float32 (m, k) x (k, n) matmuls on device, run for about `seconds` after a warm-up."""
    a, b = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
    for _ in range(3):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(10):
            a @ b
        if device.type == "cuda":
            torch.cuda.synchronize()
        reps += 10
    return 2 * m * k * n * reps / (time.perf_counter() - t0) / 1e9


BENCH_PARTS = ("encoder", "simulator", "decoder_steps", "backward", "optimizer")


# ----------------------------------------------------------------------------------------------------------
# CLI: every Config field is a flag


def field_docs():
    """The one-line docstring under each Config field, for --help."""
    tree = ast.parse(inspect.getsource(Config))
    body, docs = tree.body[0].body, {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = b.value.value
    return docs


def parse_bool(s):
    if s.lower() in ("1", "true", "yes", "0", "false", "no"):
        return s.lower() in ("1", "true", "yes")
    raise argparse.ArgumentTypeError("%r is not a boolean (true or false)" % s)


def add_config_flags(p):
    docs, types = field_docs(), field_types()
    for f in dataclasses.fields(Config):
        kind = parse_bool if types[f.name] is bool else types[f.name]
        p.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=kind, default=None,
                       help="%s (paper: %s)" % (docs.get(f.name, ""), f.default))


def eval_outputs(args, path, split):
    """The (results, metrics) files that `rpa.py eval` writes for one checkpoint and split (None: not written)."""
    if args.out:
        return args.out, None
    if not args.out_dir:
        return None, None
    run, name = os.path.basename(os.path.dirname(os.path.abspath(path))), os.path.splitext(os.path.basename(path))[0]
    stem = os.path.join(args.out_dir, "%s_%s_%s%s" % (run, name, split, ".shuffled" if args.shuffle_instructions else ""))
    return stem + ".results.json", stem + ".metrics.json"


def main(argv=None):
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=E.ArgParser)
    t = sub.add_parser("train", help="train one phase", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--phase", required=True, choices=["xe", "rl", "envmodel", "rpa"])
    t.add_argument("--preset", default="cpu", help="paper | cpu | smoke: sizes and budget (flags override); "
                   "cpu, as train.sh, unless you name another")
    t.add_argument("--out", required=True, help="run directory: log.jsonl, last.pt, best.pt")
    t.add_argument("--init", help="rl / rpa: start the model-free path from this xe or rl checkpoint")
    t.add_argument("--envmodel", help="rpa: the trained environment model checkpoint (kept frozen)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    t.add_argument("--quiet", action="store_true", help="no progress line")
    add_config_flags(t)
    e = sub.add_parser("eval", help="greedy evaluation of checkpoints; last line: the metrics JSON")
    e.add_argument("ckpt", nargs="+", help="one or more xe / rl / rpa checkpoints")
    e.add_argument("--split", default="val_unseen", help="one split, or several: val_seen,val_unseen")
    where = e.add_mutually_exclusive_group()
    where.add_argument("--out", help="one checkpoint and split: write the results JSON (official format) here")
    where.add_argument("--out-dir", help="write <run>_<ckpt>_<split>.results.json and .metrics.json here")
    e.add_argument("--batch", type=E.bounded(int, 1), default=100)
    e.add_argument("--limit", type=E.bounded(int, 0), default=0,
                   help="only the first N instructions of each split (0: all)")
    e.add_argument("--shuffle-instructions", action="store_true",
                   help="permute the instructions across episodes (seed 0): SR falls to random if the agent reads them;"
                        " --out-dir files end in .shuffled.metrics.json")
    e.add_argument("--data-dir", default="")
    e.add_argument("--features", help="override the checkpoints' feature source (e.g. resnet:PATH elsewhere)")
    e.add_argument("--device", default="auto")
    b = sub.add_parser("bench", help="seconds per xe / rl / rpa iteration side by side, and val_unseen eval time")
    b.add_argument("--preset", default="cpu")
    b.add_argument("--iters", type=E.bounded(int, 1), default=5, help="timed iterations per phase (after one warm-up)")
    b.add_argument("--traj-hidden", type=E.bounded(int, 1), help="trajectory encoder size (default: the preset's)")
    b.add_argument("--device", default="auto")
    b.add_argument("--data-dir", default="")
    b.add_argument("--against", metavar="TREE", help="also time TREE's rpa.py bench (e.g. a git worktree of an older "
                   "commit), alternating with this one in subprocesses, and print this / TREE per figure")
    b.add_argument("--rounds", type=E.bounded(int, 1), default=2, help="--against: runs of each tree (medians)")
    x = sub.add_parser("export", help="write a checkpoint's weights as .npz for infer_numpy.py")
    x.add_argument("ckpt")
    x.add_argument("out")
    args = p.parse_args(argv)
    try:
        if args.cmd == "train":
            over = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if getattr(args, f.name) is not None}
            cfg = make_config(args.preset, **over)
            for name in ("log.jsonl", "last.pt", "best.pt"):
                E.check_output(os.path.join(args.out, name), [args.init, args.envmodel])
            world, eps, vocab = load_splits(cfg, ["train", "val_seen", "val_unseen"], log=E.progress)
            val = {k: eps[k] for k in ("val_seen", "val_unseen")}
            if args.phase == "envmodel":
                res = train_envmodel(cfg, world, eps["train"], val, vocab, args.out, args.resume, args.quiet)
            else:
                res = train_policy(cfg, args.phase, world, eps["train"], val, vocab, args.out, args.init,
                                   args.envmodel, args.resume, args.quiet)
            print(json.dumps(res))
        elif args.cmd == "eval":
            splits = args.split.split(",")
            if args.out and (len(args.ckpt) > 1 or len(splits) > 1):
                raise E.DataError("--out takes one checkpoint and one split; use --out-dir for several")
            seen = set()
            for out in (o for c in args.ckpt for s in splits for o in eval_outputs(args, c, s) if o):
                if os.path.abspath(out) in seen:
                    raise E.DataError("two of the checkpoints would write %s (same run folder and name); evaluate them "
                                      "into separate --out-dir" % out)
                seen.add(os.path.abspath(out))
                E.check_output(out, args.ckpt)
            ckpts = [load_checkpoint(c, ("xe", "rl", "rpa")) for c in args.ckpt]
            worlds, table, last = {}, {}, {}
            for path, ckpt in zip(args.ckpt, ckpts):
                model = agent_from_checkpoint(ckpt, path)
                cfg = model.cfg
                cfg.data_dir, cfg.device, cfg.features = args.data_dir, args.device, args.features or cfg.features
                key = (cfg.features, tuple(ckpt["vocab"]))
                if key not in worlds:  # one world per feature source and vocabulary
                    worlds[key] = load_splits(cfg, splits, ckpt["vocab"], log=E.progress)
                world, eps, _ = worlds[key]
                if world.feature_dim != ckpt["feature_dim"]:
                    raise E.DataError("%s has feature dimension %d; %s gives %d"
                                      % (path, ckpt["feature_dim"], cfg.features, world.feature_dim))
                device = pick_device(validate(cfg))
                for split in splits:
                    t0 = time.time()
                    ep = eps[split].shuffled() if args.shuffle_instructions else eps[split]
                    m, results = evaluate(model.to(device), world, ep, args.batch, device, args.limit)
                    name = "%s %s" % (path, split)
                    print("%s: %d episodes in %.1f s (%.0f episodes/s)" % (name, len(results), time.time() - t0,
                                                                          len(results) / (time.time() - t0)))
                    results_path, metrics_path = eval_outputs(args, path, split)
                    if results_path:
                        E.write_json(results_path, results)
                    if metrics_path:
                        E.write_json(metrics_path, m)
                    table[name], last.setdefault(path, {})[split] = m, m
            print(E.metrics_table(table))
            only = len(args.ckpt) == 1 and len(splits) == 1
            print(json.dumps(table[name] if only else last))
        elif args.cmd == "bench" and args.against:
            flags = ["bench", "--preset", args.preset, "--iters", str(args.iters), "--device", args.device]
            flags += ["--data-dir", args.data_dir] * bool(args.data_dir)
            flags += ["--traj-hidden", str(args.traj_hidden)] * (args.traj_hidden is not None)
            print(json.dumps(E.bench_against("rpa.py", flags, args.against, args.rounds)))
        elif args.cmd == "bench":
            over = {} if args.traj_hidden is None else {"traj_hidden": args.traj_hidden}
            cfg = make_config(args.preset, device=args.device, data_dir=args.data_dir, **over)
            res = bench(cfg, args.iters, log=E.progress)
            print("%s preset on %s (%d torch threads): s/iteration xe %.3f, rl %.3f, rpa %.3f; rpa / rl = %.2fx; "
                  "val_unseen eval %.1f s (rl), %.1f s (rpa)" % (
                      args.preset, pick_device(cfg), torch.get_num_threads(), res["s_per_iter_xe"],
                      res["s_per_iter_rl"], res["s_per_iter_rpa"], res["rpa_over_rl"], res["eval_val_unseen_s_rl"],
                      res["eval_val_unseen_s_rpa"]))
            print("| phase | s/iteration | %s | GFLOP | float32 floor (s) |\n|---|%s" % (
                " | ".join(BENCH_PARTS), "---:|" * (len(BENCH_PARTS) + 3)))
            for phase in ("xe", "rl", "rpa"):
                print("| %s | %.3f | %s | %.2f | %.3f |" % (phase, res["s_per_iter_" + phase], " | ".join(
                    "%.3f" % res["%s_%s" % (phase, k)] for k in BENCH_PARTS), res["gflop_" + phase],
                    res["floor_s_" + phase]))
            print("float32 floor: the iteration's matmul work at this machine's best float32 matmul rate, %.0f GFLOP/s; "
                  "rpa / rl in GFLOP = %.2fx" % (res["matmul_gflop_per_s"], res["rpa_over_rl_gflop"]))
            print(json.dumps(res))
        elif args.cmd == "export":
            E.check_output(args.out, [args.ckpt])
            ckpt = load_checkpoint(args.ckpt, ("xe", "rl", "rpa"))
            agent_from_checkpoint(ckpt, args.ckpt)  # its weights fit today's model: keys and shapes
            n = export(ckpt, args.out)
            print(json.dumps({"out": args.out, "arrays": n, "phase": ckpt["phase"]}))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
