"""RPA: Reinforced Planning Ahead for vision-and-language navigation (Wang, Xiong, Wang and Wang, ECCV 2018).

One file, in the paper's order: Config and presets; the modules of Figure 2; returns and the mixed loss; rollouts;
the two phases of Algorithm 1; a thin command line. Its plumbing is support/runs.py, its benchmarks support/bench.py.

    python rpa.py train --phase xe --preset cpu --out runs/cpu/xe    # then rl --init, envmodel, rpa --envmodel --init
    python rpa.py eval runs/cpu/rpa/best.pt --split val_unseen        # train.sh runs the whole chain
    python rpa.py export runs/cpu/rpa/best.pt rpa.npz

Shape legend: B batch, L words, H hidden, F state features, J look-ahead rollouts, M look-ahead depth,
A actions (6), T steps, K rows per episode (1 on the model-free path, J in imagination)."""
import collections
import dataclasses
import json
import math
import sys

import support  # first: a Ctrl-C while torch imports is then main()'s one line and exit 130 (support/__init__.py)
import numpy as np
import torch
import torch.nn as nn

import env_r2r
from support import runs

A = env_r2r.N_ACTIONS
START = A  # the <start> token of the previous-action embedding


# ----------------------------------------------------------------------------------------------------------
# Config: the defaults are the paper's appendix


@dataclasses.dataclass
class Config:
    features: str = "geometry"
    """state s_t: geometry (offline, from the graphs; the default here), view (its blocks of what the camera sees),
    none (zeros), resnet:PATH (the paper's)"""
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
    env_language: bool = False
    """the environment model reads the instruction through a language encoder of its own (Sec. 3.5), so that s'
    and r' can depend on the goal (True, our reading of the text), or not (False, the appendix's f_proj)"""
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
    imagination: str = "learned"
    """the model-based path's input: learned (the environment model of phase 1, the paper's); the controls that
    remove one thing: untrained (an environment model at its initial weights) or zeros (tau' = 0: no imagination)"""
    progress: bool = False
    """beyond the paper (deviation 16): the imagined reward from a progress head over the look-ahead policy's [h; c]
    and the state, learnt online (rl, rpa) from the visited states with the true reward of every action as labels"""
    progress_weight: float = 1.0
    """weight of the progress head's loss l_progress, which reaches the language encoder and the recurrent policy"""
    val_every: int = 1000
    """validate on val_seen and val_unseen every this many iterations (and at the end)"""
    val_last_k: int = 0
    """also validate at iterations iters - j * val_last_every, j < K: the study's measure, a mean of the last K"""
    val_last_every: int = 50
    """the spacing of the last val_last_k validations"""
    val_max: int = 0
    """instructions per split in the periodic validations (0: all; the final evaluation always uses all)"""
    ckpt_every: int = 200
    """write the resumable last.pt every this many iterations"""


PRESETS = {
    "paper": {},
    # cpu: 1,000-2,000 iterations a phase. No weight decay: at lr 1e-3 Adam's coupled L2 wipes out the word embedding
    # in a few hundred iterations (deviation 3). The environment model: no dropout, lr 1e-3, the change of the state.
    "cpu": dict(hidden=256, enc_hidden=256, traj_hidden=128, lr=1e-3, weight_decay=0.0, iters=2000, w_sl_T=660.0,
                env_iters=3000, env_lr=1e-3, env_dropout=0.0, env_residual=True, predictor_residual=True,
                val_every=250, val_max=0, ckpt_every=100, val_last_k=4, val_last_every=50),
    "smoke": dict(batch_size=8, max_steps=8, word_emb=16, enc_hidden=16, hidden=16, action_emb=8, env_action_emb=16,
                  env_proj=32, traj_hidden=16, lr=1e-3, env_lr=1e-3, iters=4, env_iters=4, w_sl_T=2.0,
                  val_every=2, val_max=16, ckpt_every=2, val_last_k=2, val_last_every=1),
}


# ----------------------------------------------------------------------------------------------------------
# The model: one module per box of the paper's Figure 2


def mlp(*sizes, act=nn.ReLU, out=None):
    """Linear layers fc1, fc2, ... of the given sizes with `act` between them and `out` (a module class) after
    the last, so that the state_dict keys name the layers (transition.fc1.weight)."""
    layers = collections.OrderedDict()
    for k in range(1, len(sizes)):
        layers["fc%d" % k] = nn.Linear(sizes[k - 1], sizes[k])
        if k + 1 < len(sizes):
            layers["act%d" % k] = act()
    if out is not None:
        layers["out"] = out()
    return nn.Sequential(layers)


class LanguageEncoder(nn.Module):
    """Sec. 3.2 and Appendix B: word features w_i = tanh(W_proj LSTM(embed(x))_i)."""

    def __init__(self, vocab_size, cfg):
        super().__init__()
        self.embedding = nn.Embedding(vocab_size, cfg.word_emb, padding_idx=env_r2r.PAD)
        self.lstm = nn.LSTM(cfg.word_emb, cfg.enc_hidden, batch_first=True)
        self.proj = nn.Linear(cfg.enc_hidden, cfg.hidden)
        self.drop = nn.Dropout(cfg.dropout)
        self.fast = True  # the LSTM over length-sorted quarters of the batch: 0.77x of an xe iteration, same values

    def forward(self, instr, lengths):
        """instr (B, L), lengths (B,) -> the word features w (B, L, H) and their mask (B, L). Padding follows
        the words, so the LSTM's steps over it change no word's feature; attention masks it out."""
        x = self.drop(self.embedding(instr))  # (B, L, word_emb)
        if self.fast:  # speed only: the quarters of the batch by length, each cut to its longest instruction
            out = x.new_zeros(*instr.shape, self.lstm.hidden_size)  # (B, L, enc_hidden)
            for rows in torch.argsort(lengths, descending=True, stable=True).chunk(4):
                n = int(lengths[rows].max())
                out[rows, :n] = self.lstm(x[rows, :n])[0]
        else:
            out = self.lstm(x)[0]  # (B, L, enc_hidden)
        words = torch.tanh(self.proj(out))  # (B, L, H)
        mask = torch.arange(instr.shape[1], device=instr.device)[None] < lengths[:, None]  # (B, L)
        return words, mask


def attend(h, words, mask):
    """Sec. 3.4, Eqs. 4-5: e_{t,i} = h_{t-1}^T w_i, alpha_t = softmax(e_t), c_t = sum_i alpha_{t,i} w_i.
    h (B, K, H), the K rows of an episode attending over its words (B, L, H) -> c (B, K, H)."""
    e = torch.bmm(h, words.transpose(1, 2)).masked_fill(~mask[:, None, :], float("-inf"))  # (B, K, L) Eq. 5
    return torch.bmm(torch.softmax(e, -1), words)  # (B, K, H) Eq. 4


class FastAttend(torch.autograd.Function):
    """Speed only, beside attend (RecurrentPolicy.fast): its backward written out, the word features' gradient one
    bmm of inner size 2K instead of autograd's two of size K = 1 (slow on the CPU). Equal to attend to float
    rounding; 0.88x of an rl iteration of the cpu preset at one thread (docs/speed.md)."""

    @staticmethod
    def forward(ctx, h, words, mask):
        e = torch.bmm(h, words.transpose(1, 2)).masked_fill(~mask[:, None, :], float("-inf"))  # (B, K, L) Eq. 5
        alpha = torch.softmax(e, -1)  # (B, K, L)
        ctx.save_for_backward(h, words, alpha)
        return torch.bmm(alpha, words)  # (B, K, H) Eq. 4

    @staticmethod
    def backward(ctx, dc):
        h, words, alpha = ctx.saved_tensors
        d_alpha = torch.bmm(dc, words.transpose(1, 2))  # (B, K, L)
        de = alpha * (d_alpha - (d_alpha * alpha).sum(-1, keepdim=True))  # (B, K, L) the softmax's; 0 where masked
        dw = torch.bmm(torch.cat([alpha, de], 1).transpose(1, 2), torch.cat([dc, h], 1))  # (B, L, H)
        return torch.bmm(de, words), dw, None  # dh (B, K, H), dw


class RecurrentPolicy(nn.Module):
    """Sec. 3.4 and Appendix B: h_t = LSTM(h_{t-1}, [c_t, s_t, a_{t-1}]) (Eq. 6), whose feature is [h_t; c_t],
    and its projection to action logits when it acts alone (the model-free agent and the look-ahead policy)."""

    def __init__(self, feature_dim, cfg):
        super().__init__()
        self.action_embedding = nn.Embedding(A + 1, cfg.action_emb)  # + <start>
        self.lstm = nn.LSTMCell(cfg.hidden + feature_dim + cfg.action_emb, cfg.hidden)
        self.head = mlp(2 * cfg.hidden, cfg.hidden, A, act=nn.Tanh)
        self.fast = True  # attention by FastAttend: its backward written out, same values

    def step(self, words, mask, s, a_prev, h, cell):
        """s (B, K, F), a_prev (B, K), h and cell (B, K, H) -> [h_t; c_t] (B, K, 2H), h, cell (B, K, H)."""
        B, K, H = h.shape
        c = (FastAttend.apply if self.fast else attend)(h, words, mask)  # (B, K, H) Eqs. 4-5 on h_{t-1}
        x = torch.cat([c, s, self.action_embedding(a_prev)], -1)  # (B, K, H + F + action_emb)
        h, cell = self.lstm(x.reshape(B * K, -1), (h.reshape(B * K, H), cell.reshape(B * K, H)))  # Eq. 6
        h, cell = h.reshape(B, K, H), cell.reshape(B, K, H)
        return torch.cat([h, c], -1), h, cell  # (B, K, 2H)


class EnvironmentModel(nn.Module):
    """Sec. 3.4 (Eqs. 2-3) and Appendix B: from (s_t, a_t), the next state s'_{t+1} = f_transition(f_proj(s_t, a_t))
    and the reward r'_t = f_reward(f_proj(s_t, a_t)). Sec. 3.5 gives it a language encoder of its own, but Appendix B
    lists no language input: by default we build the appendix's; with env_language f_proj also reads g, the mean of
    its own encoder's word features (our reading of Sec. 3.5). With env_residual (deviation 8) f_transition's last
    layer is linear and predicts the change of the state: "nothing changes" (stop, up at the top) is then easy."""

    def __init__(self, feature_dim, cfg, vocab_size):
        super().__init__()
        self.residual, self.language = cfg.env_residual, cfg.env_language
        self.action_embedding = nn.Embedding(A, cfg.env_action_emb)
        if self.language:  # Sec. 3.5: its own language encoder, trained with it, its dropout the model's
            self.encoder = LanguageEncoder(vocab_size, dataclasses.replace(cfg, dropout=cfg.env_dropout))
        goal = cfg.hidden if self.language else 0
        self.proj = nn.Linear(feature_dim + cfg.env_action_emb + goal, cfg.env_proj)  # f_proj, then a ReLU
        self.transition = mlp(cfg.env_proj, 256, 512, feature_dim, out=None if cfg.env_residual else nn.Sigmoid)
        self.reward = mlp(cfg.env_proj, 256, 1)  # f_reward
        self.drop = nn.Dropout(cfg.env_dropout)

    def goal(self, instr, lengths):
        """instr (B, L), lengths (B,) -> g (B, H): the mean of the environment model's own word features."""
        words, mask = self.encoder(instr, lengths)  # (B, L, H), (B, L)
        return (words * mask[..., None]).sum(1) / lengths[:, None]  # (B, H)

    def forward(self, s, a, g=None):
        """s (..., F), a (...), with env_language g (..., H) -> s'_{t+1} (..., F), r'_t (...); s and g broadcast
        against a."""
        s = s.expand(*a.shape, s.shape[-1])  # (..., F)
        x = [s, self.action_embedding(a)] + ([g.expand(*a.shape, g.shape[-1])] if self.language else [])
        z = self.drop(torch.relu(self.proj(torch.cat(x, -1))))  # (..., env_proj)
        s_next = s + self.transition(z) if self.residual else self.transition(z)  # (..., F) Eq. 2
        return s_next, self.reward(z)[..., 0]  # Eq. 3


class LookAhead(nn.Module):
    """Sec. 3.3, Figure 2(b), Algorithm 1 lines 12-13: J imagined rollouts of depth M from s_t, encoded by the
    trajectory encoder into [tau'_1 .. tau'_J]. Rollout j starts with action j (Sec. 4.1); the look-ahead policy (the
    model-free path's recurrent policy, passed in) then acts greedily; the frozen environment model imagines (s'_{t+1},
    r'_t), (s'_{t+2}, r'_{t+1}), ... The B x J rollouts run as one batch, without autograd (discrete actions, a frozen
    model): of this module only the trajectory encoder learns."""

    def __init__(self, feature_dim, cfg, vocab_size):
        super().__init__()
        self.J, self.M = cfg.J, cfg.depth
        self.env_model = EnvironmentModel(feature_dim, cfg, vocab_size).requires_grad_(False)  # trained in phase 1
        self.traj_encoder = nn.LSTMCell(feature_dim + 1, cfg.traj_hidden)  # Appendix B: an LSTM over the M steps

    def train(self, mode=True):
        super().train(mode)
        self.env_model.eval()  # frozen: it never drops out
        return self

    def forward(self, policy, words, mask, s, h, cell, g=None, feat=None, progress=None):
        """s (B, F), h and cell (B, H) the recurrent policy's state after reading s_t, with env_language the
        environment model's goal encoding g (B, H), with Config.progress its feature feat [h_t; c_t] (B, 2H) and
        the progress head -> tau' (B, J traj_hidden)."""
        states, rewards, _ = self.imagine(policy, words, mask, s, h, cell, g, feat=feat, progress=progress)
        return self.encode(states, rewards)

    @torch.no_grad()
    def imagine(self, policy, words, mask, s, h, cell, g=None, step=None, feat=None, progress=None):
        """Algorithm 1 line 12: the J rollouts of depth M from s_t. step(s, a) -> (s', r'): the frozen environment
        model unless given (support/imagine.py's oracles). Given the progress head (deviation 16), r'_{t+d} is its
        reward of a'_{t+d} from the look-ahead policy's [h; c] and s'_{t+d} (at d = 0 the agent's feat (B, 2H), s_t).
        -> states s' (B, J, M, F), rewards r' (B, J, M), actions a' (B, J, M)."""
        B, J = s.shape[0], self.J
        g = None if g is None else g[:, None]  # (B, 1, H)
        step = step or (lambda s_j, a: self.env_model(s_j, a, g))
        a = torch.arange(J, device=s.device).expand(B, J)  # (B, J) a'_t = the j-th action
        s_j = s[:, None]  # (B, 1, F): the J rollouts start alike
        h, cell = (x[:, None].expand(B, J, -1) for x in (h, cell))  # (B, J, H)
        feat = None if feat is None else feat[:, None].expand(B, J, -1)  # (B, J, 2H)
        states, rewards, actions = [], [], []
        for d in range(self.M):
            actions.append(a)
            s_next, r_j = step(s_j, a)  # (B, J, F), (B, J): s'_{t+d+1}, r'_{t+d}
            if progress is not None:
                r_j = progress_rewards(progress, feat, s_j, a)  # (B, J) the progress head's r'_{t+d}
            s_j = s_next
            states.append(s_j)
            rewards.append(r_j)
            if d + 1 < self.M:
                feat, h, cell = policy.step(words, mask, s_j, a, h, cell)  # (B, J, 2H)
                a = policy.head(feat).argmax(-1)  # (B, J) a'_{t+d+1}
        return torch.stack(states, 2), torch.stack(rewards, 2), torch.stack(actions, 2)

    def encode(self, states, rewards):
        """Algorithm 1 line 13: the trajectory encoder reads the imagined steps in time order. states (B, J, M, F),
        rewards (B, J, M) -> tau' (B, J traj_hidden): [tau'_1 .. tau'_J], concatenated."""
        B, J, M = rewards.shape
        x = torch.cat([states, rewards[..., None]], -1)  # (B, J, M, F + 1)
        tau = c = x.new_zeros(B * J, self.traj_encoder.hidden_size)  # (B J, traj_hidden)
        for d in range(M):
            tau, c = self.traj_encoder(x[:, :, d].reshape(B * J, -1), (tau, c))
        return tau.reshape(B, -1)  # (B, J traj_hidden)


def progress_rewards(head, feat, s, a=None):
    """Beyond the paper (Config.progress): the progress head's reward of every action (..., A) from the policy's
    feature [h; c] (..., 2H) and the state s (..., F), which broadcasts against it; given actions a (...), theirs."""
    r = head(torch.cat([feat, s.expand(*feat.shape[:-1], s.shape[-1])], -1))  # (..., A)
    return r if a is None else r.gather(-1, a[..., None])[..., 0]


class Agent(nn.Module):
    """The model-free agent (language encoder + recurrent policy); with rpa=True the full RPA agent of Figure 2(a),
    adding the look-ahead module (model-based path) and the action predictor over [tau'_1 .. tau'_J, h_t, c_t]
    (Sec. 3.4, Appendix B); with cfg.progress its progress head (deviation 16). g, in act: the environment model's goal
    encoding (env_language) or None."""

    def __init__(self, vocab_size, feature_dim, cfg, rpa=False):
        super().__init__()
        self.cfg, self.rpa = cfg, rpa
        self.encoder = LanguageEncoder(vocab_size, cfg)
        self.policy = RecurrentPolicy(feature_dim, cfg)
        self.drop = nn.Dropout(cfg.dropout)
        if rpa:
            self.lookahead = LookAhead(feature_dim, cfg, vocab_size)
            self.predictor = mlp(cfg.J * cfg.traj_hidden + 2 * cfg.hidden, 512, 256, A)  # its softmax is in the loss
            if cfg.predictor_residual:  # RPA starts as the model-free policy; the look-ahead learns what to add
                nn.init.zeros_(self.predictor.fc3.weight)
                nn.init.zeros_(self.predictor.fc3.bias)
        self.progress = mlp(2 * cfg.hidden + feature_dim, 256, A) if cfg.progress else None  # no goal input

    def act(self, words, mask, s, a_prev, h, cell, g=None):
        """s (B, F), a_prev (B,), h and cell (B, H), g (B, H) or None -> logits (B, A), h, cell, feat (B, 2H)."""
        feat, h, cell = self.policy.step(words, mask, s[:, None], a_prev[:, None], h[:, None], cell[:, None])
        feat, h, cell = self.drop(feat[:, 0]), h[:, 0], cell[:, 0]  # (B, 2H), (B, H), (B, H)
        if not self.rpa:
            return self.policy.head(feat), h, cell, feat  # the model-free agent
        if self.cfg.imagination == "zeros":  # the control without imagination: tau' = 0, all else as RPA
            tau = feat.new_zeros(len(s), self.cfg.J * self.cfg.traj_hidden)  # (B, J traj_hidden)
        else:
            tau = self.lookahead(self.policy, words, mask, s, h, cell, g, feat, self.progress)  # (B, J traj_hidden)
        logits = self.predictor(torch.cat([tau, feat], -1))  # (B, A) the action predictor
        if self.cfg.predictor_residual:
            logits = logits + self.policy.head(feat)
        return logits, h, cell, feat


# ----------------------------------------------------------------------------------------------------------
# Returns and the mixed loss


def w_sl(cfg, iteration):
    """Algorithm 1: the supervised-loss weight. The paper writes 0.1 + 0.9 exp(iteration / T), which grows;
    it must decay from 1.0, so we use 0.1 + 0.9 exp(-iteration / T), with the appendix's floor 0.15."""
    return max(cfg.w_sl_floor, 0.1 + 0.9 * math.exp(-iteration / cfg.w_sl_T))


def discount(r, gamma):
    """R_t = sum_k gamma^k r_{t+k} over (T, B)."""
    ret, acc = torch.zeros_like(r), torch.zeros_like(r[0])  # (T, B), (B,)
    for t in reversed(range(len(r))):
        acc = r[t] + gamma * acc
        ret[t] = acc
    return ret


def returns(cfg, dist, active):
    """The four rewards of Table 2 as per-action returns (T, B).

    dist (T + 1, B) distance to the goal before each action and after the last, active (T, B) float.
      global:  the same per-path reward on every action, D(s_0) - D(s_T) (the distance travelled toward the goal)
      success: 1 on every action when the episode succeeds (NE < 3 m), else 0
      discounted: r_t = D(s_t) - D(s_{t+1}) (Eq. 10), then R_t = sum_{t' >= t} gamma^{t'-t} r_{t'} (Eq. 11)
      discounted_success: as discounted, with the success bonus added to the final action's r_t"""
    r = (dist[:-1] - dist[1:]) * active  # (T, B)
    success = (dist[-1] < env_r2r.SUCCESS_M).float()  # (B,)
    if cfg.reward == "global":
        return (dist[0] - dist[-1])[None] * active
    if cfg.reward == "success":
        return success[None] * active
    if cfg.reward == "discounted_success":
        last = (active.sum(0).long() - 1).clamp(min=0)  # (B,) index of each episode's final action
        r = r.clone()
        r[last, torch.arange(r.shape[1], device=r.device)] += cfg.success_reward * success
    return discount(r, cfg.gamma) * active


def losses(cfg, roll, iteration, rl, model=None):
    """Algorithm 1: l_policy = - w_SL J_sl - (1 - w_SL) J_rl.

    J_sl = sum_t mean_b log pi(a_h | s_t) (Eq. 9), over the running episodes of each step, and J_rl (Eq. 12) by its
    REINFORCE surrogate sum_t mean_b log pi(a_t | s_t) (R_t - b_t) (Eq. 13), summed over steps as the R2R code does
    (deviation 3: a mean over all steps would make Adam's coupled L2 ten to twenty times stronger). The baseline b_t
    (deviation 6) is the mean return of the batch's running episodes at step t. model: the agent that made roll, for
    its model-free head's own term (deviation 10, below; a roll made by hand has none)."""
    active = roll["active"]  # (T, B)
    n_t = active.sum(1).clamp(min=1)  # (T,) running episodes per step

    def neg_j_sl(logp):  # (T, B, A) log-probabilities -> -J_sl
        log_pi_h = logp.gather(-1, roll["teacher"][..., None])[..., 0]  # (T, B) log pi(a_h)
        return -((log_pi_h * active).sum(1) / n_t).sum()

    logp = torch.log_softmax(roll["logits"], -1)  # (T, B, A)
    xe = neg_j_sl(logp)
    if not rl:
        return xe, {"xe": xe.item()}
    ret = returns(cfg, roll["dist"], active)  # (T, B) R(s_t, a_t) of Eq. 11, or another reward of Table 2
    b = (ret * active).sum(1, keepdim=True) / n_t[:, None]  # (T, 1) the baseline b_t
    log_pi_a = logp.gather(-1, roll["actions"][..., None])[..., 0]  # (T, B) log pi(a_t)
    pg = -((log_pi_a * (ret - b) * active).sum(1) / n_t).sum()  # -J_rl
    w = w_sl(cfg, iteration)
    loss, terms = w * xe + (1 - w) * pg, {"xe": xe.item(), "rl": pg.item(), "w_sl": w,
                                          "reward": (ret[0] * active[0]).sum().item() / max(active[0].sum().item(), 1)}
    if cfg.progress:  # beyond the paper: l_progress, the squared error of every action's reward, normalised as J_sl
        err = ((roll["progress"] - roll["progress_label"]) ** 2).mean(-1)  # (T, B)
        l_progress = ((err * active).sum(1) / n_t).sum()
        loss, terms["progress"] = loss + cfg.progress_weight * l_progress, l_progress.item()
    # Deviation 10: with the stand-alone predictor no term reaches the model-free head, which the look-ahead policy
    # acts by; it learns by -J_sl of its own logits over the detached [h_t; c_t], to follow the LSTM beneath it.
    if model is not None and model.rpa and not cfg.predictor_residual:
        head = torch.stack([model.policy.head(feat) for feat in roll["feat"]])  # (T, B, A), step by step as it acted
        xe_head = neg_j_sl(torch.log_softmax(head.masked_fill(roll["no_fwd"], -1e9), -1))  # forward masked as in roll
        loss, terms["xe_head"] = loss + xe_head, xe_head.item()
    return loss, terms


# ----------------------------------------------------------------------------------------------------------
# Rollouts on R2RBatch


def rollout(model, env, obs, mode, device):
    """One batch of episodes, at most max_steps actions. mode: teacher (feed the teacher's action), sample (sample
    from the policy), greedy (argmax; evaluation). The forward logit is masked where forward is not available, as in
    the original agent. Returns per-step tensors (T, B, ...), among them the features [h_t; c_t], detached."""
    def tensor(x, dtype=torch.float32):
        return torch.as_tensor(x, dtype=dtype, device=device)

    instr, lengths = tensor(obs["instr"], torch.long), tensor(obs["instr_len"], torch.long)  # (B, L), (B,)
    words, mask = model.encoder(instr, lengths)  # (B, L, H)
    g = None
    if model.rpa and model.cfg.env_language and model.cfg.imagination != "zeros":
        with torch.no_grad():  # the frozen environment model's reading of the instruction, once per episode
            g = model.lookahead.env_model.goal(instr, lengths)  # (B, H)
    B = len(obs["ended"])
    h = cell = torch.zeros(B, model.cfg.hidden, device=device)  # (B, H)
    a_prev = torch.full((B,), START, dtype=torch.long, device=device)  # (B,)
    out = {k: [] for k in ("logits", "actions", "teacher", "active", "dist", "feat", "no_fwd", "progress",
                           "progress_label")}  # the last two with cfg.progress: the head's rewards and their labels
    for t in range(model.cfg.max_steps):
        if obs["ended"].all():
            break
        s = tensor(obs["feature"])  # (B, F)
        logits, h, cell, feat = model.act(words, mask, s, a_prev, h, cell, g)  # (B, A)
        if model.cfg.progress:
            out["progress"].append(progress_rewards(model.progress, feat, s))  # (B, A), its gradient kept
            out["progress_label"].append(tensor(env.action_rewards()))  # (B, A) r_t of each action, Eq. 10
        no_fwd = tensor(~obs["can_forward"], torch.bool)[:, None] & (torch.arange(A, device=device) == env_r2r.FORWARD)
        logits = logits.masked_fill(no_fwd, -1e9)  # (B, A) forward is masked where it is not available
        teacher, ended = tensor(obs["teacher"], torch.long), tensor(obs["ended"], torch.bool)  # (B,), (B,)
        if mode == "teacher":
            a = teacher
        elif mode == "sample":
            a = torch.multinomial(torch.softmax(logits.detach(), -1), 1)[:, 0]
        else:
            a = logits.argmax(-1)
        a = a.masked_fill(ended, env_r2r.STOP)  # (B,)
        for k, v in (("logits", logits), ("actions", a), ("teacher", teacher), ("active", (~ended).float()),
                     ("dist", tensor(obs["distance"])), ("feat", feat.detach()), ("no_fwd", no_fwd)):
            out[k].append(v)
        obs = env.step(a.cpu().numpy())
        a_prev = a
    out["dist"].append(tensor(obs["distance"]))
    return {k: torch.stack(v) for k, v in out.items() if v}


@torch.no_grad()
def evaluate(model, world, episodes, batch_size, device, limit=0):
    """Greedy decoding over the episodes (the first `limit` when > 0): (metrics, results)."""
    model.eval()
    episodes = episodes.first(limit)
    env = env_r2r.R2RBatch(world, episodes, batch_size, max_steps=model.cfg.max_steps)
    results = []
    for s in range(0, len(episodes), batch_size):
        obs = env.reset(np.arange(s, min(s + batch_size, len(episodes))))
        rollout(model, env, obs, "greedy", device)
        results += env.trajectories()
    metrics, _ = env_r2r.score(world, episodes, results)
    return metrics, results


# ----------------------------------------------------------------------------------------------------------
# Environment model learning (Algorithm 1, lines 3-6), beginning with the checkpoint of both phases


def checkpoint(phase, cfg, model, vocab, feature_dim, iteration, notes, opt=None, env=None, rng=None):
    """One dict that carries its own config, as nanoGPT's. best.pt: the weights and what they are, with the run's
    notes (best SR so far, the last validation); last.pt, given the optimizer opt: also its state and the random states
    of torch, the data order and (rng) the randomized teacher, to resume from. support/runs.py writes it."""
    ckpt = {"phase": phase, "model": model.state_dict(), "config": dataclasses.asdict(cfg), "iteration": iteration,
            "vocab": vocab, "feature_dim": feature_dim, "notes": json.loads(json.dumps(notes))}  # plain data
    if opt is not None:
        rng_states = {"torch": torch.get_rng_state(), "env": env.state_dict()}
        ckpt.update(optimizer=opt.state_dict(),
                    rng=rng_states if rng is None else {**rng_states, "numpy": rng.bit_generator.state})
    return ckpt


def teacher_transitions(cfg, env, obs, rng):
    """(s_t, a_t, s_{t+1}, r_t) of one batch of episodes under the randomized teacher (Algorithm 1 line 4):
    the teacher's action with probability p_human, else a uniform random action; and the episode (the row of
    obs) of each. (N, F), (N,), (N, F), (N,), (N,)."""
    states, actions, next_states, rewards, rows = [], [], [], [], []
    while not obs["ended"].all():
        live = ~obs["ended"]
        n = len(live)
        a = np.where(rng.random(n) < cfg.p_human, obs["teacher"], rng.integers(0, A, n))
        nxt = env.step(a)
        states.append(obs["feature"][live])
        actions.append(a[live])
        next_states.append(nxt["feature"][live])
        rewards.append((obs["distance"] - nxt["distance"])[live])  # Eq. 10: r_t = D(s_t) - D(s_{t+1})
        rows.append(np.flatnonzero(live))
        obs = nxt
    return [np.concatenate(x) for x in (states, actions, next_states, rewards, rows)]


def predict_transitions(model, obs, batch, device):
    """The environment model's (s'_{t+1}, r'_t) for the transitions of one batch of episodes (obs at their
    start, for the instructions of env_language). (N, F), (N,)."""
    s, a, _, _, rows = (torch.as_tensor(x, device=device) for x in batch)
    g = None
    if model.language:
        instr, lengths = (torch.as_tensor(obs[k], device=device).long() for k in ("instr", "instr_len"))
        g = model.goal(instr, lengths)[rows]  # (N, H)
    return model(s.float(), a.long(), g)


def envmodel_losses(model, obs, batch, device):
    """l_transition and l_reward (Eqs. 7-8): mean squared errors of the predicted s'_{t+1} and r'_t."""
    s_pred, r_pred = predict_transitions(model, obs, batch, device)  # (N, F), (N,)
    s1, r = (torch.as_tensor(x, device=device).float() for x in batch[2:4])
    return torch.nn.functional.mse_loss(s_pred, s1), torch.nn.functional.mse_loss(r_pred, r)


def train_envmodel(cfg, world, train_ep, val_sets, vocab, out, resume=False, quiet=False):
    """Environment model learning, the first phase (Algorithm 1, lines 3-6): l = 1 * l_transition + 0.001 *
    l_reward on the randomized teacher's transitions. Returns the last log row."""
    device = runs.pick_device(cfg)
    env = env_r2r.R2RBatch(world, train_ep, cfg.batch_size, seed=cfg.seed, max_steps=cfg.max_steps)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)  # the randomized teacher's draws
    model = EnvironmentModel(world.feature_dim, cfg, len(vocab)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.env_lr, weight_decay=cfg.weight_decay)
    run = runs.Run(out=out, phase="envmodel", cfg=cfg, model=model, opt=opt, env=env, rng=rng, total=cfg.env_iters,
                   resume=resume, quiet=quiet)
    row = run.notes.get("row", {})
    for it in range(run.start, cfg.env_iters):
        obs = env.reset()
        l_t, l_r = envmodel_losses(model, obs, teacher_transitions(cfg, env, obs, rng), device)
        loss = l_t + cfg.reward_loss_weight * l_r  # Algorithm 1 line 5, with the appendix's weights 1 and 0.001
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
        opt.step()
        runs.check_finite(it + 1, {"l_transition": l_t.item(), "l_reward": l_r.item(), "loss": loss.item()}, model)
        row = {"iteration": it + 1, "l_transition": l_t.item(), "l_reward": l_r.item()}
        if (it + 1) % cfg.val_every == 0 or it + 1 == cfg.env_iters:
            row["val"] = runs.val_transitions(cfg, model, world, val_sets, device, teacher_transitions,
                                              predict_transitions)
        run.log(row, "l_transition %.4f  l_reward %.3f" % (l_t.item(), l_r.item()))
        if (it + 1) % cfg.ckpt_every == 0 or it + 1 == cfg.env_iters:
            run.notes["row"] = row
            run.save("last.pt", checkpoint("envmodel", cfg, model, vocab, world.feature_dim, it + 1, run.notes, opt,
                                           env, rng))
    run.done()
    return row


# ----------------------------------------------------------------------------------------------------------
# Policy learning (Algorithm 1, lines 7-24)


def make_agent(cfg, vocab, feature_dim, phase, init=None, envmodel=None):
    """The agent of a policy phase: rl and rpa start their model-free path (language encoder and recurrent policy)
    from the checkpoint init; rpa's look-ahead takes the frozen environment model envmodel."""
    model = Agent(len(vocab), feature_dim, cfg, rpa=phase == "rpa")
    if init:
        runs.load_into(model, init, Config, ("xe", "rl"), vocab, feature_dim, strict=False)
    if envmodel:
        runs.load_into(model.lookahead.env_model, envmodel, Config, ("envmodel",), vocab, feature_dim)
    return model


def agent_from_checkpoint(ckpt, path="checkpoint"):
    """The agent of a policy checkpoint (runs.load_checkpoint), its weights checked against today's (keys, shapes)."""
    model = Agent(len(ckpt["vocab"]), ckpt["feature_dim"], runs.config_from(ckpt, Config, path),
                  rpa=ckpt["phase"] == "rpa")
    runs.load_weights(model, ckpt["model"], path)
    return model


def train_policy(cfg, phase, world, train_ep, val_sets, vocab, out, init=None, envmodel=None, resume=False,
                 quiet=False):
    """Policy learning. xe: cross-entropy with teacher or student forcing; rl: the mixed loss with REINFORCE on the
    model-free policy; rpa: the same mixed loss on the action predictor over the model-free and model-based paths,
    the environment model frozen. Keeps best.pt (by val_unseen SR) and last.pt; returns the last validation."""
    device = runs.pick_device(cfg)
    env = env_r2r.R2RBatch(world, train_ep, cfg.batch_size, seed=cfg.seed, max_steps=cfg.max_steps)
    torch.manual_seed(cfg.seed)
    model = make_agent(cfg, vocab, world.feature_dim, phase, init, envmodel).to(device)
    params = [p for p in model.parameters() if p.requires_grad]  # not the frozen environment model
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    run = runs.Run(out=out, phase=phase, cfg=cfg, model=model, opt=opt, env=env, total=cfg.iters, resume=resume,
                   quiet=quiet)
    mode = cfg.feedback if phase == "xe" else "sample"
    for it in range(run.start, cfg.iters):
        model.train()
        roll = rollout(model, env, env.reset(), mode, device)
        loss, terms = losses(cfg, roll, it, rl=phase != "xe", model=model)
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, cfg.clip)
        opt.step()
        runs.check_finite(it + 1, {**terms, "loss": loss.item()}, model)
        row = {"iteration": it + 1, **terms}
        if runs.validates(cfg, it + 1):
            row["val"] = {name: evaluate(model, world, ep, cfg.batch_size, device, cfg.val_max)[0]
                          for name, ep in val_sets.items()}
            sr = row["val"].get("val_unseen", next(iter(row["val"].values())))["SR"]
            if sr > run.notes.get("best_sr", -1.0):
                run.notes.update(best_sr=sr, best_iteration=it + 1)
                run.save("best.pt", checkpoint(phase, cfg, model, vocab, world.feature_dim, it + 1, run.notes))
            run.notes["val"] = row["val"]
        run.log(row, "loss %.3f%s" % (loss.item(), "  w_SL %.2f" % terms["w_sl"] if "w_sl" in terms else ""))
        if (it + 1) % cfg.ckpt_every == 0 or it + 1 == cfg.iters:
            run.save("last.pt", checkpoint(phase, cfg, model, vocab, world.feature_dim, it + 1, run.notes, opt, env))
    run.done()
    return run.notes.get("val", {})


# ----------------------------------------------------------------------------------------------------------
# Command line: every Config field is a flag of `train`; the checks of what a user gives are in support/runs.py


def make_config(preset="paper", **overrides):
    """The preset's Config with the given fields changed, checked as the flags are."""
    return runs.checked_config(Config, PRESETS, preset, overrides)


def main(argv=None):
    args = runs.command_line(Config, __doc__).parse_args(argv)
    try:
        if args.cmd == "train":
            cfg = make_config(args.preset, **runs.config_overrides(args, Config))
            runs.check_train_args(args, cfg)
            world, eps, vocab = runs.load_splits(cfg, ["train", "val_seen", "val_unseen"], log=env_r2r.progress)
            train, val = eps.pop("train"), eps  # val: val_seen and val_unseen
            if args.phase == "envmodel":
                res = train_envmodel(cfg, world, train, val, vocab, args.out, args.resume, args.quiet)
            else:
                res = train_policy(cfg, args.phase, world, train, val, vocab, args.out, args.init, args.envmodel,
                                   args.resume, args.quiet)
            print(json.dumps(res))
        elif args.cmd == "eval":
            runs.eval_command(args, Config, agent_from_checkpoint, evaluate)
        elif args.cmd == "export":
            print(json.dumps(runs.export_command(args.ckpt, args.out, Config, agent_from_checkpoint)))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (env_r2r.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return env_r2r.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
