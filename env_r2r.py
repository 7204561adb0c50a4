"""A compact Room-to-Room simulator on the Matterport3D connectivity graphs (NumPy only; SciPy optional).

The simulator's discretized-view mode, as the paper and the R2R baseline use it: 12 headings x 3 elevations, six
actions, forward to navigable location 1 (the neighbour nearest the view's centre). What does not change is tabulated
once per World: a step is a few gathers. All that infer_numpy.py needs; its command line is support/r2r_tools.py.
Shape legend (as rpa.py and infer_numpy.py): B batch, L instruction tokens, F state features, A = 6 actions, G
viewpoints of all loaded scans, N of one scan, V = 36 views of a viewpoint, K directed edges, E episodes, T steps.
"""
import argparse, base64, collections, contextlib, copy, functools, hashlib, io, json, math, os, re, stat, string, sys
import tempfile, time, zipfile

import numpy as np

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
VIEW_DIMS = np.r_[24:32, 80:83, 84:108]  # features=view: what the camera sees (forward target, elevation, frustum)
GEOMETRY_VERSION = 1  # bump when the geometric features change, so stale caches are not read
METRIC_KEYS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")


# ----------------------------------------------------------------------------------------------------------
# Graph: a scan's included viewpoints, undirected edges, shortest paths; World: all loaded scans in one index space
def read_connectivity(data_dir, scan):
    path = os.path.join(data_dir, "connectivity", "%s_connectivity.json" % scan)
    need(os.path.isfile(path), "unknown scan %r: no %s" % (scan, path))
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
    """All-pairs shortest distances and next hops of one scan: weights (N, N) edge lengths, inf where no edge ->
    dist (N, N), nxt (N, N) the viewpoint after i on a shortest path from i to j (nxt[i, i] = i; -1: unreachable)."""
    n = len(weights)
    try:
        if not use_scipy:
            raise ImportError
        from scipy.sparse import csgraph
        dist, pred = csgraph.shortest_path(np.where(np.isfinite(weights), weights, 0.0), method="D", directed=False,
                                           return_predecessors=True)
        nxt = pred.T.copy()  # undirected: the hop after i toward j is i's predecessor on the path j -> i
    except ImportError:  # Floyd-Warshall with next hops, vectorised over the (N, N) matrix
        dist = np.where(np.isfinite(weights), weights, np.inf)
        np.fill_diagonal(dist, 0.0)
        nxt = np.where(np.isfinite(dist), np.arange(n)[None, :], -1)
        for k in range(n):
            alt = dist[:, k, None] + dist[None, k, :]  # (N, N)
            better = alt < dist
            dist, nxt = np.where(better, alt, dist), np.where(better, nxt[:, k, None], nxt)
    nxt = np.where(np.isfinite(dist), nxt, -1)
    np.fill_diagonal(nxt, np.arange(n))
    return dist, nxt.astype(np.int64)

class World:
    """The graphs, shortest paths, forward targets, features and step tables of a set of scans. All viewpoints share
    one index g, a state one index s = g * V + view; each scan's (N, N) is flat: flat[pair_off[scan] + i * n + j]."""

    def __init__(self, data_dir, scans, features="geometry", use_scipy=True, cache_dir=None, log=None):
        self.data_dir, self.features, self.scans = data_dir, features, sorted(set(scans))
        self.graph, self.vp_ids, parts = {}, [], []  # graph: scan -> (pos (N, 3), adj (N, N), vis (N, N))
        g = p = e = 0  # the scan's first viewpoint, pair and edge in the global numbering
        for k, scan in enumerate(self.scans):
            vids, xyz, adj, vis = read_connectivity(data_dir, scan)
            n = len(vids)
            d, x = shortest_paths(np.where(adj, np.linalg.norm(xyz[:, None] - xyz[None], axis=-1), np.inf), use_scipy)
            f, _ = forward_targets(xyz, adj)
            i, j = np.nonzero(adj)  # the directed edges, numbered from 1: hop 0 is "no move"
            edge_id = np.zeros((n, n), np.int64)
            edge_id[i, j] = e + 1 + np.arange(len(i))
            hop = np.where(x >= 0, edge_id[np.arange(n)[:, None], x], 0)  # (N, N) the edge of the first move
            self.graph[scan] = (xyz, adj, vis)
            self.vp_ids += vids
            parts.append((xyz, np.full(n, k), np.arange(n), [n], [g], [p], d.ravel(),
                          np.where(x >= 0, x + g, -1).ravel(), adj.ravel(), hop.ravel(), np.where(f >= 0, f + g, -1),
                          i + g, j + g))
            g, p, e = g + n, p + n * n, e + len(i)
        # pos (G, 3); scan_of, local (G,) the scan of g and g's index in it; n_of, off, pair_off: each scan's size and
        # first viewpoint and pair; dist_flat, next_flat, adj_flat, hop_flat (0 at the goal or without a path): each
        # scan's (N, N), flat, one after the other; fwd (G, V) navigable location 1, or -1; src, dst (K,) the edges
        (self.pos, self.scan_of, self.local, self.n_of, self.off, self.pair_off, self.dist_flat, self.next_flat,
         self.adj_flat, self.hop_flat, self.fwd, src, dst) = map(np.concatenate, zip(*parts))
        self.index = {(self.scans[s], v): i for i, (s, v) in enumerate(zip(self.scan_of, self.vp_ids))}
        self.row_start = self.pair_off[self.scan_of] + self.local * self.n_of[self.scan_of]  # (G,) flat row of g
        # A step and the teacher are one gather each: the teacher's action depends only on the next edge and the view
        self.transition = transitions(self.fwd)  # (G * V, A) the state after each action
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
        """The teacher's action of a batch, looked up by the edge to the next hop and the view (stop at hop 0): (B,)."""
        return self.teacher_by_hop[self.hop_flat[self.pair(vp, goal)], view]

    def pose(self, vp, view):
        """The results format's pose [viewpoint id, heading, elevation] of viewpoint index vp, view index view."""
        return [self.vp_ids[vp], float((view % 12) * HEADING_STEP), float((view // 12 - 1) * HEADING_STEP)]

    def vp(self, scan, viewpoint, where="results"):
        try:
            return self.index[(scan, viewpoint)]
        except (KeyError, TypeError):
            raise DataError("%s: viewpoint %r is not in scan %r" % (where, viewpoint, scan)) from None


# ----------------------------------------------------------------------------------------------------------
# State: a viewpoint and one of its V = 36 views; navigable locations, actions, the teacher, the geometric features
def wrap(a):
    """Angle to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi

def view_angles():
    """Heading and elevation of the 36 discrete views: (V,), (V,)."""
    k = np.arange(N_VIEWS)
    return (k % 12) * HEADING_STEP, (k // 12 - 1) * HEADING_STEP

def forward_targets(pos, adj):
    """Navigable location 1 of every view, fwd (N, V) (-1 where none), and the neighbours in view (N, V, N). As the
    simulator: the neighbour within half the hfov nearest by sqrt(rel_heading^2 + rel_elevation^2)."""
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
    in_view = np.zeros((len(pos), N_VIEWS, len(pos)), dtype=bool)  # (N, V, N)
    ii, vv, kk = np.nonzero(near)
    in_view[ii, vv, nbr[ii, kk]] = True
    return fwd, in_view

def transitions(fwd):
    """The state after each action from every state s = g * V + view: (G * V, A). Turns by 30 degrees, tilts by 30
    within [-30, +30], forward to navigable location 1 keeping the view; stop, and a move not possible, stay put."""
    s = np.arange(fwd.size)  # (G * V,)
    g, view = np.divmod(s, N_VIEWS)
    heading, level, f = view % 12, view // 12, fwd.ravel()
    out = np.empty((fwd.size, N_ACTIONS), np.int64)
    out[:, LEFT] = g * N_VIEWS + (heading - 1) % 12 + 12 * level
    out[:, RIGHT] = g * N_VIEWS + (heading + 1) % 12 + 12 * level
    out[:, UP] = g * N_VIEWS + heading + 12 * np.minimum(level + 1, 2)
    out[:, DOWN] = g * N_VIEWS + heading + 12 * np.maximum(level - 1, 0)
    out[:, FORWARD] = np.where(f >= 0, f * N_VIEWS + view, s)
    out[:, STOP] = s
    return out

def teacher_toward(d, view):
    """The R2R baseline's shortest-path teacher: the action toward a next hop at d (..., 3) from the view (...)."""
    heading, level = (view % 12) * HEADING_STEP, view // 12  # level 0 looks down, 1 level, 2 up
    target = np.arctan2(d[..., 0], d[..., 1])  # heading of the next hop, clockwise from +y
    rh = wrap(target - heading)
    re_ = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1])) - (level - 1) * HEADING_STEP
    seen = np.select(
        [rh > np.pi / 6, rh < -np.pi / 6, (re_ > np.pi / 6) & (level < 2), (re_ < -np.pi / 6) & (level > 0)],
        [RIGHT, LEFT, UP, DOWN], FORWARD)
    # Not in view: level the camera first, then turn by the shorter side (the original's two tests).
    dh = target % (2 * np.pi) - heading
    turn = np.where(((dh < 0) & (dh > -np.pi)) | (dh > np.pi), LEFT, RIGHT)
    unseen = np.select([level == 0, level == 2], [UP, DOWN], turn)
    return np.where(np.abs(rh) <= HALF_HFOV, seen, unseen).astype(np.int64)

def geometry_features(pos, adj, vis):
    """The offline state s_t of every view of one scan, (N, V, F = 128) in [0, 1], from positions pos (N, 3), edges adj
    and visibility vis (N, N). Headings relative to the view's, in 8 sectors of 45 degrees (docs/simulator.md)."""
    n = len(pos)
    hk, ek = view_angles()
    d = pos[None, :, :] - pos[:, None, :]  # (N, N, 3) from i to j
    dist = np.linalg.norm(d, axis=-1)  # (N, N)
    rh = wrap(np.arctan2(d[..., 0], d[..., 1])[:, None, :] - hk[None, :, None])  # (N, V, N)
    re_ = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))[:, None, :] - ek[None, :, None]  # (N, V, N)
    sector = np.round(rh / (np.pi / 4)).astype(np.int64) % 8  # (N, V, N)
    adj3, vis3, dist3, dz3 = (np.broadcast_to(x[:, None], rh.shape)  # (N, V, N) each; dz3: the height step i -> j
                              for x in (adj, vis & ~np.eye(n, dtype=bool), dist, d[..., 2]))

    def hist(mask, bins, nbins, cap):  # count of j with mask per bin -> (N, V, nbins) / cap
        onehot = (bins[..., None] == np.arange(nbins)) & mask[..., None]  # (N, V, N, nbins)
        return np.minimum(onehot.sum(2), cap) / cap

    def per_sector(mask, value):  # the largest value of a j with mask in each sector (0 if none) -> (N, V, 8)
        return np.where(mask[..., None] & (sector[..., None] == np.arange(8)), value[..., None], 0).max(2)

    fwd_j, in_view = forward_targets(pos, adj)  # (N, V), (N, V, N)
    has, deg = fwd_j >= 0, adj.sum(1)
    ii, jj, vv = np.arange(n)[:, None], np.where(has, fwd_j, 0), np.arange(N_VIEWS)[None, :]  # jj: the forward target
    ahead, zbin = np.abs(rh) < np.pi / 2, np.digitize(dz3, [-0.5, 0.0, 0.5])
    frustum = (np.abs(rh) <= HALF_HFOV) & (np.abs(re_) <= HALF_VFOV)
    fbin = np.clip(((rh + HALF_HFOV) / (2 * HALF_HFOV) * 4).astype(np.int64), 0, 3) * 3 + np.digitize(dist3, [3.0, 6.0])
    feats = [
        hist(adj3, sector * 3 + np.digitize(dist3, [1.5, 3.0]), 24, 2),  # 0-23 navigable neighbours per sector
        np.stack([has, np.minimum(dist[ii, jj] / 5, 1), (rh[ii, vv, jj] / HALF_HFOV + 1) / 2,
                  np.clip(re_[ii, vv, jj] / np.pi + 0.5, 0, 1), np.clip(d[ii, jj, 2] / 2 + 0.5, 0, 1),
                  np.minimum(in_view.sum(2) / 4, 1), np.minimum(deg[jj] / 8, 1), np.minimum(vis.sum(1)[jj] / 40, 1)],
                 -1) * has[..., None],  # 24-31 the forward target
        hist(vis3, sector * 4 + np.digitize(dist3, [2.0, 4.0, 8.0]), 32, 4),  # 32-63 visible viewpoints per sector
        np.minimum(per_sector(vis3, dist3) / 15, 1),  # 64-71 the furthest visible viewpoint per sector
        hist(adj3 & ahead, zbin, 4, 3),  # 72-75 height steps of the navigable viewpoints ahead
        hist(vis3 & ahead, zbin, 4, 3),  # 76-79 height steps of the visible viewpoints ahead
        np.broadcast_to(np.eye(3)[np.arange(N_VIEWS) // 12][None], (n, N_VIEWS, 3)),  # 80-82 the view's elevation
        np.broadcast_to(np.minimum((pos[:, 2] - pos[:, 2].min()) / 10, 1)[:, None, None],
                        (n, N_VIEWS, 1)),  # 83 the height above the scan's lowest viewpoint
        hist(frustum & adj3, fbin, 12, 2),  # 84-95 navigable viewpoints in the frustum: 4 columns x 3 distances
        hist(frustum & vis3 & ~adj3, fbin, 12, 2),  # 96-107 only visible viewpoints inside it
        per_sector(adj3, 1 - np.minimum(dist3, 5) / 5),  # 108-115 the nearest navigable neighbour per sector
        per_sector(adj3, np.minimum(deg / 8, 1)[None, None, :]),  # 116-123 its largest degree per sector
        np.broadcast_to(np.stack([np.minimum(deg / 8, 1), np.minimum(vis.sum(1) / 40, 1), vis.sum(1) / max(n - 1, 1)],
                                 -1)[:, None, :], (n, N_VIEWS, 3)),  # 124-126 degree, visible count and fraction
        (has & (deg[jj] == 1))[..., None],  # 127 the forward target is a dead end
    ]
    out = np.concatenate([np.asarray(f, dtype=np.float32) for f in feats], -1)  # (N, V, F)
    assert out.shape[-1] == GEOMETRY_DIM
    return np.clip(out, 0, 1)


# ----------------------------------------------------------------------------------------------------------
# Instructions, episodes and R2RBatch, the batched environment
_SPLIT_RE = re.compile(r"(\W+)")
BASE_VOCAB = ("<PAD>", "<UNK>", "<EOS>")
PAD, UNK, EOS = range(3)

def tokenize(sentence):
    """The original R2R tokenizer: split on non-alphanumerics, lowercase, punctuation as tokens; a run of punctuation
    is split into characters ("!?" -> "!", "?") unless only full stops ("...") or holding others (a space: ". ,")."""
    toks = []
    for word in [s.strip().lower() for s in _SPLIT_RE.split(sentence.strip()) if len(s.strip()) > 0]:
        toks += list(word) if all(c in string.punctuation for c in word) and not all(c == "." for c in word) else [word]
    return toks

def build_vocab(tasks, min_count=5):
    """Vocabulary of the train instructions: words seen at least min_count times, most frequent first."""
    count = collections.Counter(w for t in tasks for s in t["instructions"] for w in tokenize(s))
    return list(BASE_VOCAB) + [w for w, n in count.most_common() if n >= min_count]

def encode(sentence, word_to_index, max_len=MAX_INSTR_LEN):
    """Token ids of the reversed sentence (as the R2R baseline the paper builds on), cut to max_len - 1 (keeping the
    instruction's end), then <EOS>. The original cuts after appending <EOS>, so 0.6 % of train instructions lose it."""
    ids = [word_to_index.get(w, UNK) for w in tokenize(sentence)[::-1]][: max_len - 1]
    return ids + [EOS]

class Episodes:
    """One entry per instruction of a set of task items: ids, scan, start, goal, heading, tokens."""

    def __init__(self, world, tasks, vocab):
        w2i = {w: i for i, w in enumerate(vocab)}
        items = [(t, k, s) for t in tasks for k, s in enumerate(t["instructions"])]  # one per instruction
        need(items, "the split has no instructions")
        self.instr_ids = ["%s_%d" % (t["path_id"], k) for t, k, _ in items]
        self.scans, self.instructions = [t["scan"] for t, _, _ in items], [s for _, _, s in items]
        self.paths = [[world.vp(t["scan"], v, "task %s" % t["path_id"]) for v in t["path"]] for t, _, _ in items]
        self.start, self.goal = np.array([p[0] for p in self.paths]), np.array([p[-1] for p in self.paths])
        self.heading = np.array([t["heading"] for t, _, _ in items])
        tokens = [encode(s, w2i) for s in self.instructions]
        self.instr_len, L = np.array([len(x) for x in tokens]), max(map(len, tokens))  # (E,), the longest
        self.instr = np.array([x + [PAD] * (L - len(x)) for x in tokens], dtype=np.int64)  # (E, L)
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

class R2RBatch:
    """A batch of episodes: reset() and step(actions) return (B, ...) arrays (observe); a step is one gather in
    World.transition, an ended episode stays. reset() walks a seeded permutation (state_dict), reset(idx) given ones."""

    def __init__(self, world, episodes, batch_size=100, seed=0, max_steps=20):
        self.world, self.episodes, self.batch_size, self.max_steps = world, episodes, batch_size, max_steps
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
        self.vp, self.goal = ep.start[self.idx].copy(), ep.goal[self.idx]
        self.view = np.round(ep.heading[self.idx] / HEADING_STEP).astype(np.int64) % 12 + 12  # elevation 0
        self.instr_len = ep.instr_len[self.idx]  # (B,)
        self.instr = ep.instr[self.idx][:, : self.instr_len.max()]  # (B, L)
        self.ended, self.t = np.zeros(len(self.idx), dtype=bool), 0
        self.history, self.active = [(self.vp, self.view)], []  # the trajectories: (vp, view) and live per step
        return self.observe()

    def observe(self):
        w = self.world
        return {
            "feature": w.feats[self.vp, self.view],  # (B, F) the current view's state s_t
            "teacher": np.where(self.ended, STOP, w.teacher(self.vp, self.view, self.goal)),  # (B,)
            "can_forward": w.fwd[self.vp, self.view] >= 0, "ended": self.ended.copy(),  # (B,), (B,)
            "distance": w.dist_flat[w.pair(self.vp, self.goal)],  # (B,) metres to the goal
            "instr": self.instr.copy(), "instr_len": self.instr_len.copy(),  # (B, L) token ids, (B,)
            "view": self.view.copy(), "vp": self.vp.copy(),  # (B,), (B,)
        }

    def step(self, actions):
        a, live = np.asarray(actions), ~self.ended
        s = self.vp * N_VIEWS + self.view  # (B,) state index
        self.vp, self.view = np.divmod(np.where(live, self.world.transition[s, a], s), N_VIEWS)
        self.t += 1
        self.ended = self.ended | (a == STOP) | (self.t >= self.max_steps)
        self.history.append((self.vp, self.view))
        self.active.append(live)
        return self.observe()

    def action_rewards(self):
        """(B, A) the true reward r_t = D(s_t) - D(s_{t+1}) (Eq. 10) of every action from each episode's state, one
        lookup in World.transition: the progress head's labels (rpa.py, Config.progress); 0 once an episode ended."""
        w, s = self.world, self.vp * N_VIEWS + self.view  # (B,)
        d1 = w.distance(w.transition[s] // N_VIEWS, self.goal[:, None])  # (B, A) metres to the goal after each action
        return np.where(self.ended[:, None], 0.0, w.distance(self.vp, self.goal)[:, None] - d1).astype(np.float32)

    def trajectories(self):
        """The batch's episodes in the official results format, start position included."""
        out = []
        for b, e in enumerate(self.idx):
            steps = [self.history[0]] + [self.history[t + 1] for t, live in enumerate(self.active) if live[b]]
            out.append({"instr_id": self.episodes.instr_ids[e],
                        "trajectory": [self.world.pose(vp[b], view[b]) for vp, view in steps]})
        return out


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
    """Metrics of one episode from viewpoints pred, ref and dist(a, b) of arrays: TL, NE, SR, OSR, SPL as the official
    evaluator; nDTW, SDTW (Ilharco et al. 2019), CLS (Jain et al. 2019) on pred without repeats (turns in place)."""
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
    """(means, per-episode list) of results [{"instr_id", "trajectory": [[vp, heading, elevation], ...]}], checked as
    the official evaluator: each instruction of the split once, from its start position, moving only along edges."""
    need(all(len(p) >= 2 for p in episodes.paths),
         "results: the split has no goals to score against (test is scored by the leaderboard server)")
    seen, per = set(), []
    for r in results:
        iid = r.get("instr_id") if isinstance(r, dict) else None
        need(isinstance(iid, str) and iid in episodes.by_id, "results: unknown instruction id %r" % (iid,))
        need(iid not in seen, "results: instruction id %r appears twice" % iid)
        seen.add(iid)
        e = episodes.by_id[iid]
        try:
            pred = np.array([world.vp(episodes.scans[e], p[0], "results %s" % iid) for p in r["trajectory"]])
        except (KeyError, TypeError, IndexError):
            raise DataError("results %s: trajectory is not a list of [viewpoint, heading, elevation]" % iid) from None
        need(len(pred) > 0 and pred[0] == episodes.start[e],
             "results %s: the trajectory must start at the episode's start position" % iid)
        bad = (pred[1:] != pred[:-1]) & ~world.is_edge(pred[:-1], pred[1:])  # (T,) a move along no edge
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            raise DataError("results %s: step %d jumps from %s to %s, which is no edge of the graph"
                            % (iid, t + 1, world.vp_ids[pred[t]], world.vp_ids[pred[t + 1]]))
        per.append(dict(path_metrics(pred, episodes.paths[e], world.distance), instr_id=iid))
    need(len(seen) == len(episodes), "results: %d instruction ids of the split are missing, e.g. %s"
         % (len(episodes) - len(seen), next((i for i in episodes.instr_ids if i not in seen), None)))
    return {k: float(np.mean([m[k] for m in per])) for k in METRIC_KEYS}, per

def metrics_table(rows):
    """A small human-readable table of {name: metrics}."""
    lines = ["%-22s" % "" + "".join("%8s" % k for k in METRIC_KEYS)]
    lines += ["%-22s" % name + "".join(("%8.2f" if k in ("TL", "NE") else "%8.3f") % m[k] for k in METRIC_KEYS)
              for name, m in rows.items()]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# Loading: the data folder, task and graph files, the cache of the geometric features, the ResNet TSV
def load(data_dir=None, splits="val_unseen", features="geometry", vocab=None, log=None, **world_kw):
    """(world, episodes, vocab) of the given splits; the vocabulary is built from train unless given."""
    data_dir = resolve_data_dir(data_dir)
    tasks = load_tasks(data_dir, splits)
    vocab = build_vocab(load_tasks(data_dir, "train")) if vocab is None else vocab
    world = World(data_dir, {t["scan"] for t in tasks}, features, log=log, **world_kw)
    return world, Episodes(world, tasks, vocab), vocab

def resolve_data_dir(data_dir=None):
    """--data-dir, else $R2R_DATA, else ./data/r2r; the first that holds the connectivity graphs."""
    tried = [d for d in (data_dir, os.environ.get("R2R_DATA"), os.path.join("data", "r2r")) if d]
    for d in tried:
        if os.path.isfile(os.path.join(d, "connectivity", "scans.txt")):
            return d
        if d == data_dir:
            break  # an explicit --data-dir that is wrong is an error, not a hint to look elsewhere
    raise DataError("no R2R data in %s; fetch it with: python -m support.r2r_tools download --dest data/r2r"
                    % " or ".join(tried))

def load_tasks(data_dir, splits):
    """The task items of one or more splits ("train" or "train,val_seen"), one per path."""
    items, splits = [], splits.split(",") if isinstance(splits, str) else list(splits)
    for k, split in enumerate(splits):
        need(split not in splits[:k], "split %s is named twice" % split)
        need(split in SPLITS, "unknown split %r; choose from %s" % (split, ", ".join(SPLITS)))
        path = os.path.join(data_dir, "R2R_%s.json" % split)
        need(os.path.isfile(path), "missing %s; fetch it with: python -m support.r2r_tools download" % path)
        split_items = read_json(path)
        check_tasks(split_items, path)
        need(split_items, "%s holds no tasks: the split %s is empty" % (path, split))
        items += split_items
    return items

def is_task(t):
    return (isinstance(t, dict) and all(k in t for k in ("scan", "path_id", "path", "heading", "instructions"))
            and isinstance(t["scan"], str) and isinstance(t["path_id"], (int, str))
            and not isinstance(t["path_id"], bool) and is_list_of(t["path"], str) and len(t["path"]) > 0
            and is_number(t["heading"]) and is_list_of(t["instructions"], str))

def check_tasks(items, where):
    """Raise DataError unless items is a list of R2R task items (the fields its message names)."""
    bad = next((k for k, t in enumerate(items) if not is_task(t)), None) if isinstance(items, list) else 0
    need(bad is None, "%s: item %s is not an R2R task (needs scan, path_id, path: a list of viewpoint ids, "
         "heading: a number, instructions: a list of strings)" % (where, bad))

def check_connectivity(data, where):
    """Raise DataError unless data is a connectivity graph: viewpoints with a 4x4 pose and flags over all of them."""
    ok = isinstance(data, list) and len(data) > 0 and all(
        isinstance(x, dict) and isinstance(x.get("image_id"), str) and isinstance(x.get("included"), bool)
        and isinstance(x.get("pose"), list) and len(x["pose"]) == 16 and all(map(is_number, x["pose"]))
        and all(is_list_of(x.get(k), bool) and len(x[k]) == len(data) for k in ("visible", "unobstructed"))
        for x in data)
    need(ok, "%s is not a connectivity graph (a list of viewpoints with image_id, pose: 16 numbers, "
         "included, visible, unobstructed: booleans)" % where)

def _cache_dir(data_dir):
    """$R2R_CACHE, else <data_dir>/features when writable, else $XDG_CACHE_HOME (~/.cache)/rpa_r2r/features."""
    if os.environ.get("R2R_CACHE"):
        return os.environ["R2R_CACHE"]
    if os.stat(data_dir).st_mode & stat.S_IWUSR:  # mode bits, not os.access: root may write to a read-only folder
        return os.path.join(data_dir, "features")
    return os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "rpa_r2r", "features")

def inputs_of(data_dir, features=(), cache_dir=None):
    """What a command reads beside its checkpoints (for check_output): the data, its feature cache, resnet files."""
    resnet = [f[len("resnet:"):] for f in features if f and f.startswith("resnet:")]
    return [data_dir, cache_dir or _cache_dir(data_dir)] + resnet

def geometry_cache_path(cache_dir, scan, graph):
    """The cache file of a scan's geometric features, named by a digest of its graph: an edited one never reuses it."""
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in graph)).hexdigest()[:16]
    return os.path.join(cache_dir, "geometry-v%d" % GEOMETRY_VERSION, "%s-%s.npy" % (scan, digest))

def load_features(world, features, cache_dir=None, log=None):
    """State features of every view (G, V, F): geometry, view (VIEW_DIMS: what the camera sees), none or resnet:PATH."""
    if features == "none":
        return np.broadcast_to(np.zeros(GEOMETRY_DIM, np.float32), (len(world.vp_ids), N_VIEWS, GEOMETRY_DIM))
    if features.startswith("resnet:"):
        return read_resnet_tsv(features[len("resnet:"):], world)
    need(features in ("geometry", "view"), "unknown features %r; use geometry, view, none or resnet:PATH" % features)
    cache_dir, out, computed, t0 = cache_dir or _cache_dir(world.data_dir), [], 0, time.time()
    for k, scan in enumerate(world.scans):
        path = geometry_cache_path(cache_dir, scan, world.graph[scan])
        try:  # a plain .npy of the scan's shape (its header read first), else recomputed: a zip, a pickle, NaN
            with open(path, "rb") as fh:
                head = NPY_HEADERS[np.lib.format.read_magic(fh)](fh)
                f = np.fromfile(fh, np.float32) if head == ((world.n_of[k], N_VIEWS, GEOMETRY_DIM), False,
                                                             np.dtype(np.float32)) else None
            f = f.reshape(head[0]) if f is not None and np.isfinite(f).all() else None
        except (KeyError, ValueError, OSError, EOFError, MemoryError):
            f = None  # no cache file yet, or an unreadable one
        if f is None:
            f = geometry_features(*world.graph[scan])
            with contextlib.suppress(DataError):  # a read-only cache costs time, not correctness
                atomic_save(path, lambda fh: np.save(fh, f))
            computed += 1
            if log:
                log("\rgeometry features: %d/%d scans, %.0f s" % (k + 1, len(world.scans), time.time() - t0))
        out.append(f)
    if computed and log:
        log("\n")
    feats = np.concatenate(out)  # (G, V, GEOMETRY_DIM)
    return np.ascontiguousarray(feats[..., VIEW_DIMS]) if features == "view" else feats

def read_resnet_tsv(path, world):
    """The standard R2R ResNet-152 TSV: scanId, viewpointId, image_w, image_h, vfov, features (base64 f32 36x2048)."""
    need(os.path.isfile(path), "no ResNet feature file at %s" % path)
    feats, seen = None, np.zeros(len(world.vp_ids), dtype=bool)
    with open(path, encoding="ascii", errors="replace") as f:  # a binary file fails the field checks below
        for lineno, line in enumerate(f, 1):
            cols, where = line.rstrip("\n").split("\t"), "%s:%d:" % (path, lineno)
            need(len(cols) == 6, "%s expected 6 tab-separated fields, got %d" % (where, len(cols)))
            g = world.index.get((cols[0], cols[1]))
            if g is None:
                continue  # a viewpoint of a scan we did not load
            try:
                x = np.frombuffer(base64.b64decode(cols[5], validate=True), dtype=np.float32)
            except (ValueError, TypeError):
                raise DataError("%s features are not base64 float32" % where) from None
            need(x.size > 0 and x.size % N_VIEWS == 0, "%s %d floats is not 36 views" % (where, x.size))
            need(np.isfinite(x).all(), "%s features that are not finite (NaN or infinite)" % where)
            x = x.reshape(N_VIEWS, -1)
            if feats is None:
                feats = np.zeros((len(world.vp_ids), N_VIEWS, x.shape[1]), np.float32)
            need(x.shape[1] == feats.shape[2], "%s feature dimension %d, earlier lines %d"
                 % (where, x.shape[1], feats.shape[2]))
            feats[g], seen[g] = x, True
    g = int(np.argmax(~seen))  # the first viewpoint without features, if any
    need(seen.all(), "%s has no features for viewpoint %s of scan %s (%d missing)"
         % (path, world.vp_ids[g], world.scans[world.scan_of[g]], (~seen).sum()))
    return feats


# ----------------------------------------------------------------------------------------------------------
# The edges every command shares, NumPy only (so that the two files run alone): checked reads, atomic writes, errors
MAX_JSON_BYTES = 256 << 20  # refused unread: the largest real file (R2R_train.json, results of train) is under 30 MB
MAX_MODEL_BYTES = 4 << 30  # checkpoints and exports: a resumable paper-preset last.pt is about 0.2 GB
TMP_PREFIX = ".tmp-"  # atomic_save's temp files: one left by a killed write is never a file of the user's
NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
STREAMS = ("/dev/null", "/dev/stdout", "/dev/stderr")  # the outputs that are no regular file: written in place

class DataError(Exception):
    """A user's mistake (missing data, bad file, bad argument): the CLIs print it on one line, exit 2."""

def need(ok, msg):
    """The one check of the edges: a DataError saying msg unless ok."""
    if not ok:
        raise DataError(msg)

def check_size(path, limit):
    """Refuse a file far larger than any real one before reading it whole."""
    size = os.path.getsize(path)
    need(size <= limit, "%s is %.1f GB, far larger than any file of this kind (at most %.2f GB); refused unread"
         % (path, size / 1e9, limit / 1e9))

def read_json(path):
    """A JSON file's content; a file that is too large, unreadable or not JSON is a DataError naming it."""
    try:
        check_size(path, MAX_JSON_BYTES)
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise DataError("cannot read %s: %s" % (path, e.strerror or e)) from None
    except ValueError as e:
        raise DataError("%s is not valid JSON: %s" % (path, e)) from None
    except RecursionError:
        raise DataError("%s is nested too deeply to be a file of this project; refused" % path) from None

def read_npz(path, what, meta=None):
    """The arrays of an .npz file, read without pickles once every .npy header claims no more than the zip holds (no
    array allocated that the file lacks), else `path: not <what> (why)`; given meta, (the rest, that key's JSON)."""
    need(os.path.isfile(path), "%s: no such file" % path)
    check_size(path, MAX_MODEL_BYTES)
    try:
        with zipfile.ZipFile(path) as z:
            claimed = sum(i.file_size for i in z.infolist())
            need(claimed <= MAX_MODEL_BYTES, "%s claims %.1f GB of arrays, more than any file of this kind"
                 % (path, claimed / 1e9))
            for info in z.infolist():
                with z.open(info) as fh:
                    shape, _, dtype = NPY_HEADERS[np.lib.format.read_magic(fh)](fh)
                need(math.prod(shape) * dtype.itemsize <= info.file_size, "%s: %s claims shape %s, more than the "
                     "file holds; refused" % (path, info.filename, shape))
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataError("%s: not %s (%s)" % (path, what, str(err).splitlines()[0][:150])) from None
    try:
        return arrays if meta is None else (arrays, json.loads(str(arrays.pop(meta)[()])))
    except (KeyError, ValueError) as err:
        raise DataError("%s: no %s JSON, not %s (%s)" % (path, meta, what, err)) from None

def checked_arrays(path, arrays, want, whose, why):
    """float32 copies nested by key ("a.b": out["a"]["b"]), once exactly want's keys {key: shape}, float and finite."""
    missing, unexpected = sorted(set(want) - set(arrays)), sorted(set(arrays) - set(want))
    need(not missing + unexpected, "%s: %d missing and %d unexpected key(s) for %s, e.g. %s"
         % (path, len(missing), len(unexpected), whose, (missing + unexpected + [""])[0]))
    out = {}
    for key, v in arrays.items():
        need(v.shape == want[key] and v.dtype.kind == "f", "%s: %s is %s %s; %s need float %s"
             % (path, key, v.dtype, v.shape, why, want[key]))
        need(np.isfinite(v).all(), "%s: %s holds NaN or infinite values" % (path, key))
        *parents, leaf = key.split(".")
        functools.reduce(lambda node, k: node.setdefault(k, {}), parents, out)[leaf] = v.astype(np.float32)
    return out

def is_number(x):
    """A finite JSON number (not a boolean)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

def is_list_of(x, kind):
    return isinstance(x, list) and all(isinstance(v, kind) for v in x)

def atomic_save(path, write):
    """Write through a temp file in the same folder, fsync, rename: never a half file, a new file's mode (not 0600); a
    stream (STREAMS) in place (renaming over /dev/null would replace the device). A failed write is a DataError."""
    folder, tmp = os.path.dirname(os.path.abspath(path)), None
    try:
        if is_stream(path):  # written whole from memory: a zip writer seeks, which a stream cannot
            buf = io.BytesIO()
            write(buf)
            with open(path, "wb") as f:
                return f.write(buf.getvalue())
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=TMP_PREFIX)
        umask = os.umask(0)  # read the umask: setting it is the only way
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if tmp and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise DataError("cannot write %s: %s" % (path, err.strerror or err)) from None
        raise

def write_json(path, obj):
    atomic_save(path, lambda f: f.write(json.dumps(obj).encode()))

def is_stream(path):
    return os.path.abspath(path) in STREAMS or os.path.realpath(path) == os.devnull

def model_kind(path):
    """"a checkpoint" (a torch zip: data.pkl) or "an export" (an .npz holding __meta__) of rpa.py, else None."""
    try:
        with zipfile.ZipFile(path) as z:
            names = {n.rsplit("/", 1)[-1] for n in z.namelist()}
    except (OSError, ValueError, zipfile.BadZipFile):
        return None
    return "an export" if "__meta__.npy" in names else "a checkpoint" if "data.pkl" in names else None

def run_mark(folder):
    """The file that makes a folder a run folder (log.jsonl, last.pt) or a record (record.json), else None."""
    return next((n for n in ("log.jsonl", "last.pt", "record.json") if os.path.isfile(os.path.join(folder, n))), None)

def check_output(path, inputs=(), own=None, writes=None):
    """Refuse, before any work and unopened, an output path (None or "": none) that is or lies in one of `inputs` (see
    inputs_of) or the project's data and feature cache (as real paths and files: no link, `..` or hard link gets round
    it); that is no regular file, but for a stream (STREAMS); that is a checkpoint or export of rpa.py, unless the
    command `writes` that kind in its own folder `own`; that lies in a run folder or record (run_mark) not `own`; or
    that cannot be written (a directory, under a file, a read-only place)."""
    if not path or is_stream(path):
        return
    real, own = os.path.realpath(path), own and os.path.realpath(own)
    data = []  # the project's data is never an output, whether this command reads it or not
    with contextlib.suppress(DataError):
        data = inputs_of(resolve_data_dir())
    for inp in (i for i in [*inputs, *data] if i and os.path.realpath(i) != own):
        where = os.path.realpath(inp)
        need(real != where and not (os.path.exists(path) and os.path.exists(inp) and os.path.samefile(path, inp)),
             "%s is an input of this command or the project's data; refusing to overwrite it" % path)
        need(not real.startswith(where.rstrip(os.sep) + os.sep), "%s lies in %s, which this command reads or the "
             "project's data; refusing to write there (choose an output outside it)" % (path, inp))
    need(not os.path.isdir(path), "cannot write %s: it is a directory" % path)
    need(os.path.isfile(path) or not os.path.exists(path),  # os.stat, not open: opening a FIFO would block
         "%s is not a regular file (a FIFO, a device or a socket); refusing to replace it" % path)
    kind = os.path.isfile(path) and model_kind(path)
    need(not kind or (kind == writes and os.path.dirname(real) == own),
         "%s is %s of rpa.py; refusing to replace it" % (path, kind))
    folder = os.path.dirname(real)
    while folder != os.path.dirname(folder):  # the folders above it, up to the root
        if folder != own and run_mark(folder):
            raise DataError("%s lies in %s, a run folder or record (it holds %s) not this command's; refusing to write "
                            "there" % (path, folder, run_mark(folder)))
        folder = os.path.dirname(folder)
    folder = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(folder):  # the nearest folder that exists: the rest will be created in it
        folder = os.path.dirname(folder)
    need(os.path.isdir(folder), "cannot write %s: %s is a file" % (path, folder))
    try:  # a nameless file, gone when closed: the only test of writing that holds for root too
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as err:
        raise DataError("cannot write %s: %s" % (path, err.strerror or err)) from None

class ArgParser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line and exit 2, as every other mistake (rpa.py and infer_numpy.py too)."""

    def error(self, message):
        print("error: %s (see --help)" % message, file=sys.stderr)
        sys.exit(2)

def bounded(kind, lo, hi=None):
    """An argparse type: a finite int or float from lo to hi (inclusive); else a usage error (one line, exit 2)."""
    def parse(s):
        try:
            x = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError("%r is not a%s number" % (s, "n integer" if kind is int else "")) from None
        if not (math.isfinite(x) and x >= lo and (hi is None or x <= hi)):
            raise argparse.ArgumentTypeError("%s is out of range (%s)" % (
                s, "%s to %s" % (lo, hi) if hi is not None else "at least %s" % lo))
        return x
    return parse

PLAIN_EVERY_S = 30.0  # off a terminal, one plain progress line at most this often (as tqdm's mininterval)
_progress = {"open": False, "last": -PLAIN_EVERY_S}  # a line on a terminal waits for its newline; last plain line

def progress(msg):
    """A progress message on stderr: on a terminal as it is (a \\r line rewrites itself; end the last with \\n), else
    each \\r line a plain line, one per PLAIN_EVERY_S at most. An open terminal line is remembered for cli_exit."""
    if not msg:
        return
    if not sys.stderr.isatty():
        now, line = time.monotonic(), msg.strip("\r\n").rstrip()
        rewrites = msg.startswith("\r") and not msg.endswith("\n")
        if not line or (rewrites and now - _progress["last"] < PLAIN_EVERY_S):
            return
        if rewrites:
            _progress["last"] = now
        print(line, file=sys.stderr, flush=True)
        return
    print(msg, end="", file=sys.stderr, flush=True)
    _progress["open"] = not msg.endswith("\n")

def cli_exit(err):
    """How a CLI stops on err: one line on stderr, exit 2 (DataError) or 130 (Ctrl-C); quietly 141 for a reader gone."""
    if isinstance(err, BrokenPipeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        for fd in (1, 2):  # Python flushes both at exit: a closed pipe must not raise again there
            os.dup2(devnull, fd)
        return 141
    if _progress["open"]:
        progress("\n")
    if isinstance(err, KeyboardInterrupt):
        print("error: interrupted; every file written so far is complete (a training continues with --resume)",
              file=sys.stderr)
        return 130
    print("error: %s" % err, file=sys.stderr)
    return 2
