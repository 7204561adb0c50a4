"""A compact Room-to-Room graph simulator on the Matterport3D connectivity graphs (NumPy only; SciPy optional).

It reproduces the Matterport3D simulator's discretized-view mode, the one the RPA paper and the original
R2R baseline use: 12 headings x 3 elevations per viewpoint, six low-level actions, and "forward" moving to
navigable location 1 (the adjacent viewpoint nearest the centre of the view).

The simulator comes first: the graph and the World that holds every loaded scan, the state (a viewpoint and
one of its views), navigable locations, actions, the teacher, episodes, the batched environment R2RBatch
and the metrics. Everything that does not change is tabulated once per World, so that a step of the whole
batch is a few gathers. The tooling follows: files, the feature cache, the ResNet TSV reader, baseline
agents and teacher statistics, download, bench and the command line.

Legend for shape comments (shared with rpa.py and infer_numpy.py):
  B batch, L instruction tokens, F state features, A = 6 actions, G viewpoints of all loaded scans, N
  viewpoints of one scan, V = 36 discrete views of a viewpoint, K directed edges of all loaded scans,
  E episodes, T steps.

    python env_r2r.py eval --agent shortest --split val_unseen
    python env_r2r.py score results.json --split val_unseen
    python env_r2r.py teacher --split train
    python env_r2r.py bench [--against TREE]
    python env_r2r.py features
    python env_r2r.py download --dest data/r2r
"""
import argparse
import base64
import collections
import copy
import hashlib
import json
import math
import os
import re
import stat
import string
import sys
import time

import numpy as np

from util import (DataError, ArgParser, atomic_save, bench_against, bounded, check_output, cli_exit, is_list_of,
                  is_number, progress, read_json, write_json)

ACTIONS = ("left", "right", "up", "down", "forward", "stop")  # the paper's six actions, in its order
LEFT, RIGHT, UP, DOWN, FORWARD, STOP = range(6)
N_ACTIONS = 6
N_VIEWS = 36  # 12 headings x 3 elevations; view_index = heading_step + 12 * elevation_level
HEADING_STEP = math.radians(30)
HALF_HFOV = math.radians(40)  # vfov 60 deg at 640x480: hfov = 60 * 640 / 480 = 80 deg
HALF_VFOV = math.radians(30)
SUCCESS_M = 3.0  # NE < 3 m counts as success (strict, as the official evaluator)
SPLITS = ("train", "val_seen", "val_unseen", "test")
MAX_INSTR_LEN = 80
GEOMETRY_DIM = 128
# features=view: the geometric blocks of what the camera sees (the forward target, the elevation, the frustum)
VIEW_DIMS = np.r_[24:32, 80:83, 84:108]
GEOMETRY_VERSION = 1  # bump when the geometric features change, so stale caches are not read
METRIC_KEYS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")

R2R_BASE = "https://storage.googleapis.com/bringmeaspoon/R2Rdata"
CONNECTIVITY_BASE = "https://raw.githubusercontent.com/peteanderson80/Matterport3DSimulator/master/connectivity"
SHA256 = {
    "R2R_train.json": "e7333a78386e12a72219a5b55a1d8dfb87e45b63408c060b2d44c66a5e12c523",
    "R2R_val_seen.json": "b9fa5a68e28e289de5e078a770660aa166d88c73fca9e0ee4a19f5168aac1343",
    "R2R_val_unseen.json": "e12fb134dd14a4617d27cdaab560d9029b4bee5b3c740645de49dfb9e2ff585a",
    "R2R_test.json": "f7e28b527ab7fd209010439b327269c18d315888c68ecc81486ef20d58046f10",
    "connectivity/scans.txt": "a09a1f19b6facc68dfb240110b4ff2183bd2b5a5af61badbdcd234319ccd3c39",
}


# ==========================================================================================================
# The simulator
# ==========================================================================================================


# ----------------------------------------------------------------------------------------------------------
# Graph: the included viewpoints of a scan, undirected edges, shortest paths


def all_scans(data_dir):
    """The scan ids that connectivity/scans.txt lists (90 for the full data): World(d, all_scans(d))."""
    with open(os.path.join(data_dir, "connectivity", "scans.txt")) as f:
        return f.read().split()


def read_connectivity(data_dir, scan):
    path = os.path.join(data_dir, "connectivity", "%s_connectivity.json" % scan)
    if not os.path.isfile(path):
        raise DataError("unknown scan %r: no %s" % (scan, path))
    data = read_json(path)
    check_connectivity(data, path)
    inc = np.array([x["included"] for x in data], dtype=bool)
    ids = [x["image_id"] for x, i in zip(data, inc) if i]
    pos = np.array([[x["pose"][3], x["pose"][7], x["pose"][11]] for x, i in zip(data, inc) if i], dtype=np.float64)
    adj = np.array([x["unobstructed"] for x in data], dtype=bool)[np.ix_(inc, inc)]
    vis = np.array([x["visible"] for x in data], dtype=bool)[np.ix_(inc, inc)]
    adj = adj | adj.T  # undirected, as the R2R code builds its networkx graph
    np.fill_diagonal(adj, False)
    return ids, pos, adj, vis


def shortest_paths(weights, use_scipy=True):
    """All-pairs shortest distances and next hops of one scan's graph.

    weights: (N, N) edge lengths, inf where no edge. Returns dist (N, N) and nxt (N, N), nxt[i, j] the
    viewpoint after i on a shortest path from i to j (nxt[i, i] = i; -1 where j is unreachable).
    """
    n = len(weights)
    try:
        if not use_scipy:
            raise ImportError
        from scipy.sparse import csgraph

        w = np.where(np.isfinite(weights), weights, 0.0)
        dist, pred = csgraph.shortest_path(w, method="D", directed=False, return_predecessors=True)
        nxt = pred.T.copy()  # undirected: the hop after i toward j is i's predecessor on the path j -> i
    except ImportError:  # Floyd-Warshall with next hops, vectorised over the (N, N) matrix
        dist = np.where(np.isfinite(weights), weights, np.inf)
        np.fill_diagonal(dist, 0.0)
        nxt = np.where(np.isfinite(dist), np.arange(n)[None, :], -1)
        for k in range(n):
            alt = dist[:, k, None] + dist[None, k, :]  # (N, N)
            better = alt < dist
            dist = np.where(better, alt, dist)
            nxt = np.where(better, nxt[:, k, None], nxt)
    nxt = np.where(np.isfinite(dist), nxt, -1)
    np.fill_diagonal(nxt, np.arange(n))
    return dist, nxt.astype(np.int64)


# ----------------------------------------------------------------------------------------------------------
# World: every loaded scan in one global index space, so that step() is a lookup over the batch


class World:
    """The graphs, shortest paths, forward targets, state features and step tables of a set of scans.

    Viewpoints of all scans share one global index g, and a state (viewpoint, view) one index
    s = g * V + view. Per-scan (N, N) matrices are stored flat, so that a distance or next hop of a batch
    is one gather: flat[pair_off[scan] + i * n + j]. The teacher's action depends only on the edge to the
    next hop and the view, so it is tabulated once per directed edge and view.
    """

    def __init__(self, data_dir, scans, features="geometry", use_scipy=True, cache_dir=None, log=None):
        self.data_dir, self.features = data_dir, features
        self.scans = sorted(set(scans))
        self.scan_index = {s: k for k, s in enumerate(self.scans)}
        ids, pos, scan_of, local, dist, nxt, hop, fwd, adj_flat, src, dst = [], [], [], [], [], [], [], [], [], [], []
        n_of, off, poff = [], [], []
        self.graph = {}  # scan -> (pos (N, 3), adj (N, N), vis (N, N)) for features and plots
        g = p = e = 0
        for k, scan in enumerate(self.scans):
            vids, xyz, adj, vis = read_connectivity(data_dir, scan)
            n = len(vids)
            w = np.where(adj, np.linalg.norm(xyz[:, None] - xyz[None], axis=-1), np.inf)
            d, x = shortest_paths(w, use_scipy)
            f, _ = forward_targets(xyz, adj)
            self.graph[scan] = (xyz, adj, vis)
            ids += vids
            pos.append(xyz)
            scan_of.append(np.full(n, k))
            local.append(np.arange(n))
            dist.append(d.ravel())
            nxt.append(np.where(x >= 0, x + g, -1).ravel())
            i, j = np.nonzero(adj)  # the directed edges, numbered from 1: hop 0 is "no move"
            edge_id = np.zeros((n, n), np.int64)
            edge_id[i, j] = e + 1 + np.arange(len(i))
            hop.append(np.where(x >= 0, edge_id[np.arange(n)[:, None], x], 0).ravel())
            src.append(i + g)
            dst.append(j + g)
            fwd.append(np.where(f >= 0, f + g, -1))
            adj_flat.append(adj.ravel())
            n_of.append(n)
            off.append(g)
            poff.append(p)
            g += n
            p += n * n
            e += len(i)
        self.vp_ids = ids
        self.index = {(self.scans[s], v): i for i, (s, v) in enumerate(zip(np.concatenate(scan_of), ids))}
        self.pos = np.concatenate(pos)  # (G, 3)
        self.scan_of = np.concatenate(scan_of)  # (G,)
        self.local = np.concatenate(local)  # (G,)
        self.n_of, self.off, self.pair_off = np.array(n_of), np.array(off), np.array(poff)
        self.row_start = self.pair_off[self.scan_of] + self.local * self.n_of[self.scan_of]  # (G,) flat row of g
        self.dist_flat = np.concatenate(dist)  # each scan's (N, N), flat, one after the other
        self.next_flat = np.concatenate(nxt)  # the same layout
        self.adj_flat = np.concatenate(adj_flat)
        self.fwd = np.concatenate(fwd)  # (G, V) global index of navigable location 1, or -1
        # The tables that make a step and the teacher one gather each:
        self.transition = transitions(self.fwd)  # (G * V, A) the state after each action
        self.hop_flat = np.concatenate(hop)  # the same layout: the edge of the first move, 0 at the goal or no path
        src, dst = np.concatenate(src), np.concatenate(dst)  # (K,), (K,)
        toward = teacher_toward(self.pos[dst] - self.pos[src], np.arange(N_VIEWS)[:, None])  # (V, K)
        self.teacher_by_hop = np.concatenate([np.full((1, N_VIEWS), STOP), toward.T])  # (1 + K, V)
        self.feats = load_features(self, features, cache_dir, log)  # (G, V, F)
        self.feature_dim = self.feats.shape[-1]

    def pair(self, a, b):
        """Flat index of the (a, b) pair of global viewpoints of one scan."""
        return self.row_start[a] + self.local[b]

    def distance(self, a, b):
        return self.dist_flat[self.pair(a, b)]

    def next_hop(self, a, b):
        return self.next_flat[self.pair(a, b)]

    def is_edge(self, a, b):
        return self.adj_flat[self.pair(a, b)]

    def teacher(self, vp, view, goal):
        """teacher_action of a batch, looked up by the edge to the next hop and the view: (B,)."""
        return self.teacher_by_hop[self.hop_flat[self.pair(vp, goal)], view]

    def vp(self, scan, viewpoint, where="results"):
        try:
            return self.index[(scan, viewpoint)]
        except (KeyError, TypeError):
            raise DataError("%s: viewpoint %r is not in scan %r" % (where, viewpoint, scan)) from None


# ----------------------------------------------------------------------------------------------------------
# State: a viewpoint and one of its V = 36 views; the geometric state features of a view


def wrap(a):
    """Angle to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def view_angles():
    """Heading and elevation of the 36 discrete views: (V,), (V,)."""
    k = np.arange(N_VIEWS)
    return (k % 12) * HEADING_STEP, (k // 12 - 1) * HEADING_STEP


def geometry_features(pos, adj, vis):
    """The offline state s_t of every view of one scan: (N, V, F) in [0, 1], F = 128.

    pos (N, 3) viewpoint positions, adj (N, N) navigable edges, vis (N, N) visible viewpoints. Headings
    are relative to the view's heading, binned in 8 sectors of 45 degrees (sector 0 straight ahead).
    The dimension blocks, in order (README lists them too):
      0-23    navigable neighbours: 8 heading sectors x 3 distances (<1.5, <3, >=3 m), count / 2
      24-31   the forward target: available, distance, rel. heading, rel. elevation, height step,
              locations in view, its degree, its visible count
      32-63   visible viewpoints: 8 sectors x 4 distances (<2, <4, <8, >=8 m), count / 4
      64-71   furthest visible viewpoint per sector / 15 m
      72-79   height steps of navigable, then visible viewpoints ahead (|rel. heading| < 90):
              4 bins (< -0.5, < 0, < 0.5, >= 0.5 m), count / 3
      80-82   the view's elevation, one-hot (down, level, up)
      83      the viewpoint's height above the scan's lowest viewpoint / 10 m
      84-107  inside the view's frustum: 4 columns of 20 deg x 3 distances (<3, <6, >=6 m)
              x (navigable, only visible), count / 2
      108-115 nearest navigable neighbour per sector: 1 - distance / 5 m (0 if none)
      116-123 the largest degree of a navigable neighbour per sector / 8
      124-127 degree / 8, visible count / 40, fraction of the scan visible, forward target is a dead end
    """
    n = len(pos)
    hk, ek = view_angles()
    d = pos[None, :, :] - pos[:, None, :]  # (N, N, 3) from i to j
    dxy = np.hypot(d[..., 0], d[..., 1])  # (N, N)
    dist = np.linalg.norm(d, axis=-1)  # (N, N)
    rh = wrap(np.arctan2(d[..., 0], d[..., 1])[:, None, :] - hk[None, :, None])  # (N, V, N)
    re_ = np.arctan2(d[..., 2], dxy)[:, None, :] - ek[None, :, None]  # (N, V, N)
    sector = np.round(rh / (np.pi / 4)).astype(np.int64) % 8  # (N, V, N)
    adj3 = np.broadcast_to(adj[:, None, :], rh.shape)
    vis3 = np.broadcast_to((vis & ~np.eye(n, dtype=bool))[:, None, :], rh.shape)
    dist3 = np.broadcast_to(dist[:, None, :], rh.shape)
    dz3 = np.broadcast_to(d[None, ..., 2].transpose(1, 0, 2)[:, :, :].reshape(n, 1, n), rh.shape)

    def hist(mask, bins, nbins, cap):  # count of j with mask per bin -> (N, V, nbins) / cap
        onehot = (bins[..., None] == np.arange(nbins)) & mask[..., None]  # (N, V, N, nbins)
        return np.minimum(onehot.sum(2), cap) / cap

    feats = []
    feats.append(hist(adj3, sector * 3 + np.digitize(dist3, [1.5, 3.0]), 24, 2))  # 0-23
    fwd_j, in_view = forward_targets(pos, adj)  # (N, V), (N, V, N)
    has = fwd_j >= 0
    jj = np.where(has, fwd_j, 0)
    ii = np.arange(n)[:, None]
    vv = np.arange(N_VIEWS)[None, :]
    deg = adj.sum(1)
    fwd = np.stack([
        has,
        np.minimum(dist[ii, jj] / 5, 1),
        (rh[ii, vv, jj] / HALF_HFOV + 1) / 2,
        np.clip(re_[ii, vv, jj] / np.pi + 0.5, 0, 1),
        np.clip(d[ii, jj, 2] / 2 + 0.5, 0, 1),
        np.minimum(in_view.sum(2) / 4, 1),
        np.minimum(deg[jj] / 8, 1),
        np.minimum(vis.sum(1)[jj] / 40, 1),
    ], -1) * has[..., None]  # (N, V, 8)
    feats.append(fwd)  # 24-31
    feats.append(hist(vis3, sector * 4 + np.digitize(dist3, [2.0, 4.0, 8.0]), 32, 4))  # 32-63
    far = np.where(vis3[..., None] & (sector[..., None] == np.arange(8)), dist3[..., None], 0).max(2)
    feats.append(np.minimum(far / 15, 1))  # 64-71
    ahead = np.abs(rh) < np.pi / 2
    zbin = np.digitize(dz3, [-0.5, 0.0, 0.5])
    feats.append(hist(adj3 & ahead, zbin, 4, 3))  # 72-75
    feats.append(hist(vis3 & ahead, zbin, 4, 3))  # 76-79
    feats.append(np.broadcast_to(np.eye(3)[np.arange(N_VIEWS) // 12][None], (n, N_VIEWS, 3)))  # 80-82
    feats.append(np.broadcast_to(np.minimum((pos[:, 2] - pos[:, 2].min()) / 10, 1)[:, None, None],
                                 (n, N_VIEWS, 1)))  # 83
    frustum = (np.abs(rh) <= HALF_HFOV) & (np.abs(re_) <= HALF_VFOV)
    col = np.clip(((rh + HALF_HFOV) / (2 * HALF_HFOV) * 4).astype(np.int64), 0, 3)
    fbin = col * 3 + np.digitize(dist3, [3.0, 6.0])
    feats.append(hist(frustum & adj3, fbin, 12, 2))  # 84-95
    feats.append(hist(frustum & vis3 & ~adj3, fbin, 12, 2))  # 96-107
    near = np.where(adj3[..., None] & (sector[..., None] == np.arange(8)),
                    1 - np.minimum(dist3[..., None], 5) / 5, 0).max(2)
    feats.append(near)  # 108-115
    branch = np.where(adj3[..., None] & (sector[..., None] == np.arange(8)),
                      np.minimum(deg[None, None, :, None] / 8, 1), 0).max(2)
    feats.append(branch)  # 116-123
    misc = np.stack([np.minimum(deg / 8, 1), np.minimum(vis.sum(1) / 40, 1), vis.sum(1) / max(n - 1, 1)], -1)
    feats.append(np.broadcast_to(misc[:, None, :], (n, N_VIEWS, 3)))  # 124-126
    feats.append((has & (deg[jj] == 1))[..., None])  # 127
    out = np.concatenate([np.asarray(f, dtype=np.float32) for f in feats], -1)  # (N, V, F)
    assert out.shape[-1] == GEOMETRY_DIM
    return np.clip(out, 0, 1)


# ----------------------------------------------------------------------------------------------------------
# Navigable locations: what forward moves to


def forward_targets(pos, adj):
    """Navigable location 1 of every view, as the simulator sorts them, and which neighbours are in view.

    A neighbour is navigable from a view when its horizontal direction lies within the camera's half
    horizontal field of view; the simulator sorts them by sqrt(rel_heading^2 + rel_elevation^2) after the
    current viewpoint. Returns fwd (N, V) (-1 where no neighbour is in view) and in_view (N, V, N).
    """
    n = len(pos)
    hk, ek = view_angles()
    deg = adj.sum(1)
    nbr = np.argsort(~adj, axis=1, kind="stable")[:, : max(deg.max(), 1)]  # (N, D) neighbours first
    real = np.arange(nbr.shape[1])[None] < deg[:, None]  # (N, D) padding past each degree
    d = pos[nbr] - pos[:, None, :]  # (N, D, 3): only the edges, so loading stays fast
    rh = wrap(np.arctan2(d[..., 0], d[..., 1])[:, None, :] - hk[None, :, None])  # (N, V, D)
    re_ = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))[:, None, :] - ek[None, :, None]  # (N, V, D)
    near = real[:, None, :] & (np.abs(rh) <= HALF_HFOV)  # (N, V, D)
    key = np.where(near, np.hypot(rh, re_), np.inf)
    fwd = np.where(near.any(2), np.take_along_axis(nbr[:, None, :], key.argmin(2)[..., None], 2)[..., 0], -1)  # (N, V)
    in_view = np.zeros((n, N_VIEWS, n), dtype=bool)  # (N, V, N)
    ii, vv, kk = np.nonzero(near)
    in_view[ii, vv, nbr[ii, kk]] = True
    return fwd, in_view


# ----------------------------------------------------------------------------------------------------------
# Actions: the state after each action, as one table


def transitions(fwd):
    """The state after each action from every state s = g * V + view: (G * V, A).

    Left and right turn by 30 degrees, up and down tilt by 30 within [-30, +30] (a no-op at the limit),
    forward moves to navigable location 1 keeping the view (a no-op without one), stop stays.
    """
    s = np.arange(fwd.size)  # (G * V,)
    g, view = np.divmod(s, N_VIEWS)
    heading, level = view % 12, view // 12
    out = np.empty((fwd.size, N_ACTIONS), np.int64)
    out[:, LEFT] = g * N_VIEWS + (heading - 1) % 12 + 12 * level
    out[:, RIGHT] = g * N_VIEWS + (heading + 1) % 12 + 12 * level
    out[:, UP] = g * N_VIEWS + heading + 12 * np.minimum(level + 1, 2)
    out[:, DOWN] = g * N_VIEWS + heading + 12 * np.maximum(level - 1, 0)
    f = fwd.ravel()
    out[:, FORWARD] = np.where(f >= 0, f * N_VIEWS + view, s)
    out[:, STOP] = s
    return out


# ----------------------------------------------------------------------------------------------------------
# Teacher: the original baseline's shortest-path teacher


def teacher_toward(d, view):
    """The shortest-path teacher of the original R2R baseline: the action toward a next hop that lies at d
    (..., 3) from the agent, seen from view (...). World tabulates it for every edge and view."""
    heading = (view % 12) * HEADING_STEP
    level = view // 12  # 0 looks down, 1 level, 2 up
    target = np.arctan2(d[..., 0], d[..., 1])  # heading of the next hop, clockwise from +y
    rh = wrap(target - heading)
    re_ = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1])) - (level - 1) * HEADING_STEP
    in_view = np.abs(rh) <= HALF_HFOV
    seen = np.select(
        [rh > np.pi / 6, rh < -np.pi / 6, (re_ > np.pi / 6) & (level < 2), (re_ < -np.pi / 6) & (level > 0)],
        [RIGHT, LEFT, UP, DOWN], FORWARD)
    # Not in view: level the camera first, then turn by the shorter side (the original's two tests).
    dh = target % (2 * np.pi) - heading
    turn = np.where(((dh < 0) & (dh > -np.pi)) | (dh > np.pi), LEFT, RIGHT)
    unseen = np.select([level == 0, level == 2], [UP, DOWN], turn)
    return np.where(in_view, seen, unseen).astype(np.int64)


def teacher_action(world, vp, view, goal):
    """The teacher's action of a batch: (B,). Stop at the goal, and where no path leads to it. Any world with
    pos and next_hop will do; World.teacher looks the same actions up in a table built with teacher_toward."""
    hop = world.next_hop(vp, goal)  # (B,)
    toward = teacher_toward(world.pos[hop] - world.pos[vp], view)  # (B,)
    return np.where((vp == goal) | (hop < 0), STOP, toward)


# ----------------------------------------------------------------------------------------------------------
# Instructions and episodes


_SPLIT_RE = re.compile(r"(\W+)")


def tokenize(sentence):
    """The original R2R tokenizer: split on non-alphanumerics, lowercase, punctuation as tokens.

    As the original: a run of punctuation is split into characters ("!?" -> "!", "?") unless it is only
    full stops ("..." stays one token) or holds other characters, such as the space in ". ,".
    """
    toks = []
    for word in [s.strip().lower() for s in _SPLIT_RE.split(sentence.strip()) if len(s.strip()) > 0]:
        if all(c in string.punctuation for c in word) and not all(c == "." for c in word):
            toks += list(word)
        else:
            toks.append(word)
    return toks


BASE_VOCAB = ("<PAD>", "<UNK>", "<EOS>")
PAD, UNK, EOS = range(3)


def build_vocab(tasks, min_count=5):
    """Vocabulary of the train instructions: words seen at least min_count times, most frequent first."""
    count = collections.Counter(w for t in tasks for s in t["instructions"] for w in tokenize(s))
    return list(BASE_VOCAB) + [w for w, n in count.most_common() if n >= min_count]


def encode(sentence, word_to_index, max_len=MAX_INSTR_LEN):
    """Token ids of the reversed sentence, cut to max_len - 1, then <EOS>: at most max_len ids.

    The sentence is reversed as in the original R2R baseline (the seq2seq trick of feeding the source
    backwards, so the encoder's last state is near the instruction's first words). Our attention decoder
    does not need it, but the paper builds on that code, so we keep it; the cut keeps the instruction's end.
    The original appends <EOS> before cutting, so its longest instructions (80 or more tokens, 0.6 % of
    train) lose the <EOS>; here every instruction ends with one.
    """
    ids = [word_to_index.get(w, UNK) for w in tokenize(sentence)[::-1]][: max_len - 1]
    return ids + [EOS]


class Episodes:
    """One entry per instruction of a set of task items: ids, scan, start, goal, heading, tokens."""

    def __init__(self, world, tasks, vocab):
        w2i = {w: i for i, w in enumerate(vocab)}
        self.instr_ids, self.paths, self.scans, self.instructions = [], [], [], []
        start, goal, heading, tokens = [], [], [], []
        for t in tasks:
            for k, instr in enumerate(t["instructions"]):
                self.instr_ids.append("%s_%d" % (t["path_id"], k))
                self.scans.append(t["scan"])
                self.instructions.append(instr)
                path = [world.vp(t["scan"], v, "task %s" % t["path_id"]) for v in t["path"]]
                self.paths.append(path)
                start.append(path[0])
                goal.append(path[-1])
                heading.append(t["heading"])
                tokens.append(encode(instr, w2i))
        if not self.instr_ids:
            raise DataError("the split has no instructions")
        self.start, self.goal = np.array(start), np.array(goal)
        self.heading = np.array(heading)
        self.instr_len = np.array([len(x) for x in tokens])  # (E,)
        self.instr = np.zeros((len(tokens), self.instr_len.max()), dtype=np.int64)  # (E, L)
        for i, x in enumerate(tokens):
            self.instr[i, : len(x)] = x
        self.by_id = {iid: i for i, iid in enumerate(self.instr_ids)}

    def __len__(self):
        return len(self.instr_ids)

    def first(self, n):
        """The first n episodes (all when n <= 0), for quick evaluations."""
        if n <= 0 or n >= len(self):
            return self
        sub = copy.copy(self)
        for k in ("instr_ids", "paths", "scans", "instructions", "start", "goal", "heading", "instr_len", "instr"):
            setattr(sub, k, getattr(self, k)[:n])
        sub.by_id = {iid: i for i, iid in enumerate(sub.instr_ids)}
        return sub

    def shuffled(self, seed=0):
        """The same episodes, their instructions permuted across episodes: does an agent use language?"""
        sub, p = copy.copy(self), np.random.default_rng(seed).permutation(len(self))
        sub.instr, sub.instr_len, sub.instructions = self.instr[p], self.instr_len[p], [self.instructions[i] for i in p]
        return sub


# ----------------------------------------------------------------------------------------------------------
# R2RBatch: the batched environment


class R2RBatch:
    """A batch of R2R episodes: reset() and step(actions) return a dict of (B, ...) arrays.

    obs keys: feature (B, F) the current view's state s_t, teacher (B,), can_forward (B,), ended (B,),
    distance (B,) metres to the goal, instr (B, L) token ids, instr_len (B,), view (B,), vp (B,).
    A step is one gather in World.transition; an episode that has ended stays where it is.
    Training batches come from a seeded permutation of the episodes (state_dict() records the position);
    reset(idx) runs given episodes, as evaluation does.
    """

    def __init__(self, world, episodes, batch_size=100, seed=0, max_steps=20):
        self.world, self.episodes = world, episodes
        self.batch_size, self.max_steps = batch_size, max_steps
        self.rng = np.random.default_rng(seed)
        self.perm, self.pos = self.rng.permutation(len(episodes)), 0

    def next_indices(self):
        idx = []
        while len(idx) < self.batch_size:
            if self.pos >= len(self.perm):
                self.perm, self.pos = self.rng.permutation(len(self.episodes)), 0
            take = self.perm[self.pos: self.pos + self.batch_size - len(idx)]
            idx += list(take)
            self.pos += len(take)
        return np.array(idx)

    def state_dict(self):
        return {"perm": self.perm.tolist(), "pos": int(self.pos), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, s):
        self.perm, self.pos = np.array(s["perm"]), s["pos"]
        self.rng.bit_generator.state = s["rng"]

    def reset(self, idx=None):
        self.idx = self.next_indices() if idx is None else np.asarray(idx)
        ep = self.episodes
        self.vp = ep.start[self.idx].copy()
        self.view = np.round(ep.heading[self.idx] / HEADING_STEP).astype(np.int64) % 12 + 12  # elevation 0
        self.goal = ep.goal[self.idx]
        self.instr_len = ep.instr_len[self.idx]  # (B,)
        self.instr = ep.instr[self.idx][:, : self.instr_len.max()]  # (B, L)
        self.ended = np.zeros(len(self.idx), dtype=bool)
        self.t = 0
        self.history = [(self.vp, self.view)]  # trajectories, as arrays: one (vp, view) pair per step
        self.active = []
        return self.observe()

    def observe(self):
        w = self.world
        pair = w.pair(self.vp, self.goal)  # (B,)
        return {
            "feature": w.feats[self.vp, self.view],  # (B, F)
            "teacher": np.where(self.ended, STOP, w.teacher(self.vp, self.view, self.goal)),  # (B,)
            "can_forward": w.fwd[self.vp, self.view] >= 0,  # (B,)
            "ended": self.ended.copy(),  # (B,)
            "distance": w.dist_flat[pair],  # (B,)
            "instr": self.instr.copy(),  # (B, L)
            "instr_len": self.instr_len.copy(),  # (B,)
            "view": self.view.copy(), "vp": self.vp.copy(),
        }

    def step(self, actions):
        a = np.asarray(actions)
        live = ~self.ended
        s = self.vp * N_VIEWS + self.view  # (B,) state index
        s = np.where(live, self.world.transition[s, a], s)
        self.vp, self.view = np.divmod(s, N_VIEWS)
        self.t += 1
        self.ended = self.ended | (a == STOP) | (self.t >= self.max_steps)
        self.history.append((self.vp, self.view))
        self.active.append(live)
        return self.observe()

    def trajectories(self):
        """The batch's episodes in the official results format, start position included."""
        out = []
        for b, e in enumerate(self.idx):
            traj = [self._pose(*self.history[0], b)]
            for t, live in enumerate(self.active):
                if live[b]:
                    traj.append(self._pose(*self.history[t + 1], b))
            out.append({"instr_id": self.episodes.instr_ids[e], "trajectory": traj})
        return out

    def _pose(self, vp, view, b):
        return [self.world.vp_ids[vp[b]], float((view[b] % 12) * HEADING_STEP), float((view[b] // 12 - 1) * HEADING_STEP)]


# ----------------------------------------------------------------------------------------------------------
# Metrics: one pure function over trajectories


def dtw(dist_matrix):
    """Dynamic time warping cost over a (P, R) matrix of distances."""
    P, R = dist_matrix.shape
    cost = np.full((P + 1, R + 1), np.inf)
    cost[0, 0] = 0.0
    for i in range(1, P + 1):
        for j in range(1, R + 1):
            cost[i, j] = dist_matrix[i - 1, j - 1] + min(cost[i - 1, j], cost[i, j - 1], cost[i - 1, j - 1])
    return cost[P, R]


def path_metrics(pred, ref, dist, threshold=SUCCESS_M):
    """Metrics of one episode. pred, ref: viewpoint sequences; dist(a, b): shortest distance of arrays.

    TL, NE, SR, OSR, SPL as the official R2R evaluator; nDTW and SDTW (Ilharco et al. 2019) and CLS
    (Jain et al. 2019) on the predicted path with consecutive repeats (turns in place) removed.
    """
    pred, ref = np.asarray(pred), np.asarray(ref)
    tl = float(dist(pred[:-1], pred[1:]).sum())
    ne = float(dist(pred[-1:], ref[-1:])[0])
    oracle = float(dist(pred, np.full_like(pred, ref[-1])).min())
    sr = float(ne < threshold)
    shortest = float(dist(ref[:1], ref[-1:])[0])
    spl = sr * shortest / max(tl, shortest) if max(tl, shortest) > 0 else sr
    p = pred[np.r_[True, pred[1:] != pred[:-1]]]
    d = dist(np.repeat(p, len(ref)), np.tile(ref, len(p))).reshape(len(p), len(ref))  # (P, R)
    ndtw = float(np.exp(-dtw(d) / (len(ref) * threshold)))
    ref_len = float(dist(ref[:-1], ref[1:]).sum())
    pc = float(np.exp(-d.min(0) / threshold).mean())
    epl = pc * ref_len
    ls = epl / (epl + abs(epl - tl)) if epl + abs(epl - tl) > 0 else 1.0
    return {"TL": tl, "NE": ne, "SR": sr, "OSR": float(oracle < threshold), "SPL": spl,
            "nDTW": ndtw, "SDTW": sr * ndtw, "CLS": pc * ls}


def score(world, episodes, results):
    """Mean metrics of a results list [{"instr_id", "trajectory": [[vp, heading, elevation], ...]}].

    Checks what the official evaluator checks: every instruction of the split once, the start position
    first, and moves only along graph edges. Returns (means, per-episode list).
    """
    if any(len(p) < 2 for p in episodes.paths):
        raise DataError("results: the split has no goals to score against (test is scored by the leaderboard server)")
    seen = set()
    per = []
    for r in results:
        iid = r.get("instr_id") if isinstance(r, dict) else None
        if not isinstance(iid, str) or iid not in episodes.by_id:
            raise DataError("results: unknown instruction id %r" % (iid,))
        if iid in seen:
            raise DataError("results: instruction id %r appears twice" % iid)
        seen.add(iid)
        e = episodes.by_id[iid]
        scan = episodes.scans[e]
        try:
            pred = np.array([world.vp(scan, p[0], "results %s" % iid) for p in r["trajectory"]])
        except (KeyError, TypeError, IndexError):
            raise DataError("results %s: trajectory is not a list of [viewpoint, heading, elevation]" % iid) from None
        if len(pred) == 0 or pred[0] != episodes.start[e]:
            raise DataError("results %s: the trajectory must start at the episode's start position" % iid)
        moved = pred[1:] != pred[:-1]
        bad = moved & ~world.is_edge(pred[:-1], pred[1:])
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            raise DataError("results %s: step %d jumps from %s to %s, which is no edge of the graph"
                            % (iid, t + 1, world.vp_ids[pred[t]], world.vp_ids[pred[t + 1]]))
        per.append(dict(path_metrics(pred, episodes.paths[e], world.distance), instr_id=iid))
    missing = len(episodes) - len(seen)
    if missing:
        first = next(i for i in episodes.instr_ids if i not in seen)
        raise DataError("results: %d instruction ids of the split are missing, e.g. %s" % (missing, first))
    return {k: float(np.mean([m[k] for m in per])) for k in METRIC_KEYS}, per


# ----------------------------------------------------------------------------------------------------------
# Loading in one call


def load(data_dir=None, splits="val_unseen", features="geometry", vocab=None, log=None, **world_kw):
    """(world, episodes, vocab) of the given splits; the vocabulary is built from train unless given."""
    data_dir = resolve_data_dir(data_dir)
    tasks = load_tasks(data_dir, splits)
    if vocab is None:
        vocab = build_vocab(load_tasks(data_dir, "train"))
    world = World(data_dir, {t["scan"] for t in tasks}, features, log=log, **world_kw)
    return world, Episodes(world, tasks, vocab), vocab


# ==========================================================================================================
# Tooling: files, feature cache, ResNet features, baselines and teacher statistics, download, bench, CLI
# ==========================================================================================================


# ----------------------------------------------------------------------------------------------------------
# Files: the data directory, task and graph files, safe writes


def resolve_data_dir(data_dir=None):
    """--data-dir, else $R2R_DATA, else ./data/r2r; the first that holds the connectivity graphs."""
    tried = [d for d in (data_dir, os.environ.get("R2R_DATA"), os.path.join("data", "r2r")) if d]
    for d in tried:
        if os.path.isfile(os.path.join(d, "connectivity", "scans.txt")):
            return d
        if d == data_dir:
            break  # an explicit --data-dir that is wrong is an error, not a hint to look elsewhere
    raise DataError("no R2R data in %s; fetch it with: python env_r2r.py download --dest data/r2r"
                    % " or ".join(tried))


def load_tasks(data_dir, splits):
    """The task items of one or more splits ("train" or "train,val_seen"), one per path."""
    items, splits = [], splits.split(",") if isinstance(splits, str) else list(splits)
    for k, split in enumerate(splits):
        if split in splits[:k]:
            raise DataError("split %s is named twice" % split)
        if split not in SPLITS:
            raise DataError("unknown split %r; choose from %s" % (split, ", ".join(SPLITS)))
        path = os.path.join(data_dir, "R2R_%s.json" % split)
        if not os.path.isfile(path):
            raise DataError("missing %s; fetch it with: python env_r2r.py download" % path)
        split_items = read_task_file(path)
        if not split_items:
            raise DataError("%s holds no tasks: the split %s is empty" % (path, split))
        items += split_items
    return items


TASK_KEYS = ("scan", "path_id", "path", "heading", "instructions")


def read_task_file(path):
    items = read_json(path)
    check_tasks(items, path)
    return items


def is_task(t):
    return (isinstance(t, dict) and all(key in t for key in TASK_KEYS) and isinstance(t["scan"], str)
            and isinstance(t["path_id"], (int, str)) and not isinstance(t["path_id"], bool)
            and is_list_of(t["path"], str) and len(t["path"]) > 0 and is_number(t["heading"])
            and is_list_of(t["instructions"], str))


def check_tasks(items, where):
    """Raise DataError unless items is a list of R2R task items: scan (string), path_id, path (viewpoint ids),
    heading (a number), instructions (strings)."""
    bad = next((k for k, t in enumerate(items) if not is_task(t)), None) if isinstance(items, list) else 0
    if bad is not None:
        raise DataError("%s: item %d is not an R2R task (needs scan, path_id, path: a list of viewpoint ids, "
                        "heading: a number, instructions: a list of strings)" % (where, bad))


def check_connectivity(data, where):
    """Raise DataError unless data is a connectivity graph: a list of viewpoints with a 4x4 pose (16 numbers)
    and included / visible / unobstructed flags (booleans) over all viewpoints of the scan."""
    ok = isinstance(data, list) and len(data) > 0 and all(
        isinstance(x, dict) and isinstance(x.get("image_id"), str) and isinstance(x.get("included"), bool)
        and isinstance(x.get("pose"), list) and len(x["pose"]) == 16 and all(map(is_number, x["pose"]))
        and all(is_list_of(x.get(k), bool) and len(x[k]) == len(data) for k in ("visible", "unobstructed"))
        for x in data)
    if not ok:
        raise DataError("%s is not a connectivity graph (a list of viewpoints with image_id, pose: 16 numbers, "
                        "included, visible, unobstructed: booleans)" % where)


# ----------------------------------------------------------------------------------------------------------
# Feature cache


def _cache_dir(data_dir):
    """$R2R_CACHE, else <data_dir>/features when writable, else $XDG_CACHE_HOME (~/.cache)/rpa_r2r/features."""
    if os.environ.get("R2R_CACHE"):
        return os.environ["R2R_CACHE"]
    # The permission bits, not os.access: root may write anywhere, but a data folder laid read-only
    # (such as a shared copy of the dataset) must stay untouched.
    if os.stat(data_dir).st_mode & stat.S_IWUSR:
        return os.path.join(data_dir, "features")
    return os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "rpa_r2r", "features")


def inputs_of(data_dir, features=(), cache_dir=None):
    """What a command reads beside its checkpoints, for util.check_output: the data folder (task files, graphs,
    scans.txt), the feature cache (cache_dir, else its default) and the file of each `resnet:PATH` in features."""
    resnet = [f[len("resnet:"):] for f in features if f and f.startswith("resnet:")]
    return [data_dir, cache_dir or _cache_dir(data_dir)] + resnet


def geometry_cache_path(cache_dir, scan, graph):
    """The cache file of a scan's geometric features, named by a digest of its graph (positions, navigable and
    visible viewpoints), so that an edited graph never reuses the features of the old one."""
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in graph)).hexdigest()[:16]
    return os.path.join(cache_dir, "geometry-v%d" % GEOMETRY_VERSION, "%s-%s.npy" % (scan, digest))


def load_features(world, features, cache_dir=None, log=None):
    """State features of every view: (G, V, F). features: geometry | view | none | resnet:PATH. view keeps the
    geometric blocks of what the camera sees (VIEW_DIMS: the forward target, the elevation, the frustum; F = 35),
    nothing from beside or behind the agent: the paper's state is the current view's image."""
    G = len(world.vp_ids)
    if features == "none":
        return np.broadcast_to(np.zeros(GEOMETRY_DIM, np.float32), (G, N_VIEWS, GEOMETRY_DIM))
    if features.startswith("resnet:"):
        return read_resnet_tsv(features[len("resnet:"):], world)
    if features not in ("geometry", "view"):
        raise DataError("unknown features %r; use geometry, view, none or resnet:PATH" % features)
    cache_dir = cache_dir or _cache_dir(world.data_dir)
    out, computed = [], 0
    t0 = time.time()
    for k, scan in enumerate(world.scans):
        path = geometry_cache_path(cache_dir, scan, world.graph[scan])
        f = None
        if os.path.isfile(path):
            try:
                f = np.load(path, allow_pickle=False)
            except (ValueError, OSError, EOFError, MemoryError):
                f = None  # a damaged cache file is recomputed, never trusted
        if f is None or f.shape != (world.n_of[k], N_VIEWS, GEOMETRY_DIM) or f.dtype != np.float32 or not \
                np.isfinite(f).all():  # a damaged cache file (wrong shape, type or values) is recomputed
            f = geometry_features(*world.graph[scan])
            try:
                atomic_save(path, lambda fh: np.save(fh, f))
            except DataError:
                pass  # a read-only cache costs time, not correctness
            computed += 1
            if log:
                log("\rgeometry features: %d/%d scans, %.0f s" % (k + 1, len(world.scans), time.time() - t0))
        out.append(f)
    if computed and log:
        log("\n")
    feats = np.concatenate(out)  # (G, V, GEOMETRY_DIM)
    return np.ascontiguousarray(feats[..., VIEW_DIMS]) if features == "view" else feats


# ----------------------------------------------------------------------------------------------------------
# ResNet features: the standard R2R TSV


def read_resnet_tsv(path, world):
    """The standard R2R ResNet-152 TSV: scanId, viewpointId, image_w, image_h, vfov, features (base64 f32 36x2048)."""
    if not os.path.isfile(path):
        raise DataError("no ResNet feature file at %s" % path)
    feats = None
    seen = np.zeros(len(world.vp_ids), dtype=bool)
    with open(path, encoding="ascii", errors="replace") as f:  # a binary file fails the field checks below
        for lineno, line in enumerate(f, 1):
            cols = line.rstrip("\n").split("\t")
            if len(cols) != 6:
                raise DataError("%s:%d: expected 6 tab-separated fields, got %d" % (path, lineno, len(cols)))
            g = world.index.get((cols[0], cols[1]))
            if g is None:
                continue  # a viewpoint of a scan we did not load
            try:
                x = np.frombuffer(base64.b64decode(cols[5], validate=True), dtype=np.float32)
            except (ValueError, TypeError):
                raise DataError("%s:%d: features are not base64 float32" % (path, lineno)) from None
            if x.size == 0 or x.size % N_VIEWS:
                raise DataError("%s:%d: %d floats is not 36 views" % (path, lineno, x.size))
            if not np.isfinite(x).all():
                raise DataError("%s:%d: features that are not finite (NaN or infinite)" % (path, lineno))
            x = x.reshape(N_VIEWS, -1)
            if feats is None:
                feats = np.zeros((len(world.vp_ids), N_VIEWS, x.shape[1]), np.float32)
            elif x.shape[1] != feats.shape[2]:
                raise DataError("%s:%d: feature dimension %d, earlier lines %d"
                                % (path, lineno, x.shape[1], feats.shape[2]))
            feats[g] = x
            seen[g] = True
    if not seen.all():
        g = int(np.flatnonzero(~seen)[0])
        raise DataError("%s has no features for viewpoint %s of scan %s (%d missing)"
                        % (path, world.vp_ids[g], world.scans[world.scan_of[g]], (~seen).sum()))
    return feats


# ----------------------------------------------------------------------------------------------------------
# Baseline agents (the original R2R code's), which double as sanity checks; teacher statistics


def run_agent(env, agent, idx, seed=0):
    """Roll out a baseline over episodes idx in batches; returns the results list."""
    rng = np.random.default_rng(seed)
    results = []
    for s in range(0, len(idx), env.batch_size):
        obs = env.reset(idx[s: s + env.batch_size])
        if agent == "shortest":
            results += shortest_trajectories(env)
            continue
        turns = rng.integers(-11, 1, size=len(env.idx))  # random: turn right 0..11 times, then forward x5
        while not obs["ended"].all():
            if agent == "stop":
                a = np.full(len(env.idx), STOP)
            elif agent == "teacher":
                a = obs["teacher"]
            else:
                a = np.where(turns >= 5, STOP, np.where((turns < 0) | ~obs["can_forward"], RIGHT, FORWARD))
                turns = turns + ((turns < 0) | obs["can_forward"])
            obs = env.step(a)
        results += env.trajectories()
    return results


def shortest_trajectories(env):
    """The original ShortestAgent: it moves to any navigable location, so it follows the shortest path."""
    out = []
    w = env.world
    for b, e in enumerate(env.idx):
        vp, goal = env.episodes.start[e], env.episodes.goal[e]
        heading = float((env.view[b] % 12) * HEADING_STEP)
        traj = [[w.vp_ids[vp], heading, 0.0]]
        while vp != goal:
            vp = int(w.next_hop(np.array([vp]), np.array([goal]))[0])
            traj.append([w.vp_ids[vp], heading, 0.0])
        out.append({"instr_id": env.episodes.instr_ids[e], "trajectory": traj})
    return out


def teacher_stats(world, episodes, max_steps=20, cap=300):
    """How the shortest-path teacher fares under the simulator's forward semantics, over every episode.

    Forward goes to navigable location 1, not always the teacher's next hop, so the teacher can take
    detours and, rarely, loop; the rollout is cut at `cap` actions and an episode not at its goal by then
    counts as not reaching it. Returns fractions of episodes: reach_20 (at the goal after at most max_steps
    actions), reach_any (within cap), SR_20 (NE < 3 m after max_steps actions, what a max_steps episode
    scores), mean_actions (actions up to and including the stop, over the episodes that reach the goal),
    and forward_off_path (fraction of the teacher's forward steps that land off its next hop).
    """
    if any(len(p) < 2 for p in episodes.paths):
        raise DataError("the teacher needs goals, which this split does not have")
    env = R2RBatch(world, episodes, len(episodes), max_steps=cap)
    obs = env.reset(np.arange(len(episodes)))
    arrive = np.where(env.vp == env.goal, 0, -1)  # (E,) actions taken when first at the goal
    forward = off_path = 0
    while not obs["ended"].all():
        a, vp = obs["teacher"], env.vp
        go = (a == FORWARD) & ~obs["ended"]
        hop = world.next_hop(vp, env.goal)
        obs = env.step(a)
        forward += int(go.sum())
        off_path += int((go & (env.vp != hop)).sum())
        arrive = np.where((arrive < 0) & (env.vp == env.goal), env.t, arrive)
    vp_20 = env.history[min(max_steps, len(env.history) - 1)][0]
    reached = arrive >= 0
    return {
        "episodes": len(episodes),
        "reach_20": float(np.mean(reached & (arrive <= max_steps))),
        "reach_any": float(np.mean(reached)),
        "mean_actions": float(np.mean(arrive[reached] + 1)) if reached.any() else float("nan"),
        "SR_20": float(np.mean(world.distance(vp_20, env.goal) < SUCCESS_M)),
        "forward_off_path": off_path / max(forward, 1),
    }


# ----------------------------------------------------------------------------------------------------------
# Download


def download(dest, r2r_base=R2R_BASE, connectivity_base=CONNECTIVITY_BASE, log=None):
    """Fetch the four R2R task files and the connectivity graphs into dest, checked, each written atomically.

    Every file is checked before it is written (sha256 where known, else its JSON structure), so a
    damaged download leaves no file behind; scans.txt, which resolve_data_dir takes as the mark of a
    complete data directory, is written last.
    """
    import http.client
    import urllib.request

    log = log or progress
    root = os.path.abspath(dest)

    def fetch(url, rel, check):
        out = os.path.abspath(os.path.join(root, rel))
        if os.path.commonpath([out, root]) != root:
            raise DataError("refusing to write %s outside %s" % (rel, dest))
        try:
            with urllib.request.urlopen(url, timeout=60) as r:
                data = r.read()
        except (OSError, ValueError, http.client.HTTPException) as e:
            raise DataError("download of %s failed: %s" % (url, e)) from None
        want = SHA256.get(rel)
        if want and hashlib.sha256(data).hexdigest() != want:
            raise DataError("%s: sha256 mismatch, the download is damaged; %s not written" % (url, rel))
        try:
            check(data)
        except (ValueError, DataError) as e:
            raise DataError("%s: %s; %s not written" % (url, e, rel)) from None
        return out, data

    def save(out, data):
        atomic_save(out, lambda f: f.write(data))

    for split in SPLITS:
        name = "R2R_%s.json" % split
        log(name + "\n")
        save(*fetch("%s/%s" % (r2r_base, name), name, lambda b: check_tasks(json.loads(b), name)))

    def check_scans(b):
        ids = b.decode().split()
        odd = [x for x in ids if not re.fullmatch(r"[A-Za-z0-9]+", x)]
        if not ids or odd:
            raise DataError("scans.txt names an odd scan id %r" % (odd or [""])[0])

    scans_txt = fetch(connectivity_base + "/scans.txt", "connectivity/scans.txt", check_scans)
    scans = scans_txt[1].decode().split()
    for k, scan in enumerate(scans):
        log("\rconnectivity %d/%d" % (k + 1, len(scans)))
        rel = "connectivity/%s_connectivity.json" % scan
        save(*fetch("%s/%s_connectivity.json" % (connectivity_base, scan), rel,
                    lambda b: check_connectivity(json.loads(b), rel)))
    log("\n")
    save(*scans_txt)


# ----------------------------------------------------------------------------------------------------------
# Bench


def teacher_steps(env, seconds):
    """Whole batches under teacher actions for about `seconds`: (agent steps, seconds taken)."""
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        obs = env.reset()
        while not obs["ended"].all():
            steps += int((~obs["ended"]).sum())  # one agent step per episode still running
            obs = env.step(obs["teacher"])
    return steps, time.perf_counter() - t0


def bench(data_dir, batch=100, seconds=3.0, cache_dir=None, log=None):
    """Agent steps per second of R2RBatch on the train episodes (teacher actions, geometry features)."""
    world, ep, _ = load(data_dir, "train", cache_dir=cache_dir, log=log)
    steps, secs = teacher_steps(R2RBatch(world, ep, batch, seed=0), seconds)
    return steps / secs


# ----------------------------------------------------------------------------------------------------------
# CLI


def metrics_table(rows):
    """A small human-readable table of {name: metrics}."""
    lines = ["%-22s" % "" + "".join("%8s" % k for k in METRIC_KEYS)]
    for name, m in rows.items():
        lines.append("%-22s" % name + "".join(
            "%8.2f" % m[k] if k in ("TL", "NE") else "%8.3f" % m[k] for k in METRIC_KEYS))
    return "\n".join(lines)


def main(argv=None):
    p = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    p.add_argument("--cache-dir", help="feature cache (default: $R2R_CACHE, else <data-dir>/features)")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=ArgParser)
    e = sub.add_parser("eval", help="run a baseline agent and score it")
    e.add_argument("--agent", choices=["shortest", "random", "stop", "teacher"], default="shortest")
    e.add_argument("--split", default="val_unseen")
    e.add_argument("--out", help="write the results JSON here")
    e.add_argument("--seed", type=bounded(int, 0, 2 ** 32 - 1), default=0)  # what NumPy's seeding takes
    e.add_argument("--max-steps", type=bounded(int, 1), default=None,
                   help="default 20 (random agent: 30, as the original)")
    s = sub.add_parser("score", help="score a results JSON with the official metrics")
    s.add_argument("results")
    s.add_argument("--split", default="val_unseen")
    t = sub.add_parser("teacher", help="how often the shortest-path teacher reaches the goal")
    t.add_argument("--split", default="train")
    t.add_argument("--cap", type=bounded(int, 1), default=300,
                   help="actions after which an episode counts as not reaching")
    sub.add_parser("features", help="load all scans of connectivity/scans.txt, computing missing features")
    b = sub.add_parser("bench", help="batched simulator steps per second (batch 100, teacher actions)")
    b.add_argument("--seconds", type=bounded(float, 0.1), default=3.0)
    b.add_argument("--against", metavar="TREE", help="also time TREE/env_r2r.py (another checkout, e.g. a git "
                   "worktree of an older commit), alternating runs, and print the ratio")
    b.add_argument("--rounds", type=bounded(int, 1), default=3, help="--against: runs of each checkout (medians)")
    d = sub.add_parser("download", help="fetch the R2R task files and connectivity graphs")
    d.add_argument("--dest", default=os.path.join("data", "r2r"))
    d.add_argument("--r2r-base", default=R2R_BASE)
    d.add_argument("--connectivity-base", default=CONNECTIVITY_BASE)
    args = p.parse_args(argv)
    kw = {"cache_dir": args.cache_dir, "log": progress}
    try:
        if args.cmd == "download":
            check_output(os.path.join(args.dest, "connectivity", "scans.txt"))
            download(args.dest, args.r2r_base, args.connectivity_base, log=progress)
            print(json.dumps({"dest": args.dest}))
        elif args.cmd == "bench" and args.against:
            flags = ["--data-dir", args.data_dir] * bool(args.data_dir) + ["--cache-dir", args.cache_dir] * bool(
                args.cache_dir) + ["bench", "--seconds", str(args.seconds)]
            print(json.dumps(bench_against("env_r2r.py", flags, args.against, args.rounds)))
        elif args.cmd == "bench":
            sps = bench(args.data_dir, seconds=args.seconds, **kw)
            print("%.0f agent steps per second (batch 100, teacher actions, geometry features)" % sps)
            print(json.dumps({"steps_per_s": round(sps)}))
        elif args.cmd == "features":
            t0 = time.perf_counter()
            data_dir = resolve_data_dir(args.data_dir)
            world = World(data_dir, all_scans(data_dir), **kw)
            dt = time.perf_counter() - t0
            progress("%d scans, %d viewpoints, features (G, V, F) = %s in %.1f s\n"
                     % (len(world.scans), len(world.vp_ids), world.feats.shape, dt))
            print(json.dumps({"scans": len(world.scans), "viewpoints": len(world.vp_ids), "seconds": round(dt, 2)}))
        elif args.cmd == "teacher":
            world, ep, _ = load(args.data_dir, args.split, features="none")
            st = teacher_stats(world, ep, cap=args.cap)
            print("teacher on %s (%d episodes): reaches the goal within 20 actions %.1f %%, within %d %.1f %%, "
                  "mean %.1f actions; SR after 20 actions %.1f %%; %.1f %% of forward steps leave its path"
                  % (args.split, st["episodes"], 100 * st["reach_20"], args.cap, 100 * st["reach_any"],
                     st["mean_actions"], 100 * st["SR_20"], 100 * st["forward_off_path"]))
            print(json.dumps(st))
        elif args.cmd == "eval":
            data_dir = resolve_data_dir(args.data_dir)  # its task files, graphs, scans.txt and feature cache
            check_output(args.out, inputs_of(data_dir, cache_dir=args.cache_dir))
            world, ep, _ = load(args.data_dir, args.split, **kw)
            max_steps = args.max_steps or (30 if args.agent == "random" else 20)
            env = R2RBatch(world, ep, 100, seed=args.seed, max_steps=max_steps)
            goals = all(len(x) > 1 for x in ep.paths)
            if not goals and args.agent in ("shortest", "teacher"):
                raise DataError("the %s agent needs goals, which split %s does not have" % (args.agent, args.split))
            results = run_agent(env, args.agent, np.arange(len(ep)), seed=args.seed)
            m = score(world, ep, results)[0] if goals else None  # test: results for the server, no score
            if args.out:
                write_json(args.out, results)
            if m is None:
                print(json.dumps({"instructions": len(ep), "out": args.out}))
            else:
                print(metrics_table({"%s %s" % (args.agent, args.split): m}))
                print(json.dumps(m))
        elif args.cmd == "score":
            world, ep, _ = load(args.data_dir, args.split, features="none")
            if not os.path.isfile(args.results):
                raise DataError("cannot read results %s: no such file" % args.results)
            try:
                results = read_json(args.results)
            except DataError as err:
                raise DataError("cannot read results (%s)" % err) from None
            if not isinstance(results, list):
                raise DataError("results %s: expected a JSON list" % args.results)
            m, _ = score(world, ep, results)
            print(metrics_table({os.path.basename(args.results): m}))
            print(json.dumps(m))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
